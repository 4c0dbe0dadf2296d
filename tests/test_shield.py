import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from helpers import SMALL_IMAGE, TINY_CNN
from stable_baselines3 import DQN

from sb3_hjsafe import DubinsPID, SafetyFilter, SafetyShieldVecEnv, SafetyShieldWrapper, ShieldedPolicy
from sb3_hjsafe.shield import KeyedPolicy


class LineCritic:
    """Hand-made critic on Dubins images: Q(s, a) = (x of the car's body) - 0.1 * a, safe action always 0.

    It reads raw images (no encoder), channel-last as the env gives them; ``encode_batch`` counts the conversions.
    """

    observation_space = spaces.Box(0, 255, (64, 64, 3), np.uint8)
    action_space = spaces.Discrete(3)
    latent_encoder = backbone_spec = None

    def __init__(self):
        self.calls = 0
        self.encoded = 0

    def encode_batch(self, batch):
        self.encoded += 1
        assert batch.shape[1:] == self.observation_space.shape  # the filter hands over a checked batch
        return batch

    @staticmethod
    def body_column(images):
        blue = (images[..., 2] > 150) & (images[..., 0] < 100)
        cols = np.arange(images.shape[2])[None, None, :]
        return (blue * cols).sum(axis=(1, 2)) / np.maximum(blue.sum(axis=(1, 2)), 1)

    def latent_q_value(self, obs, actions):
        self.calls += 1
        x = self.body_column(obs) / 64 * 6 - 3
        return x - 0.1 * np.asarray(actions, dtype=float).reshape(-1)

    def latent_value(self, obs):
        return self.body_column(obs) / 64 * 6 - 3

    def latent_safe_action(self, obs):
        return np.zeros(len(obs), dtype=np.int64)


def image_at(x, y=0.0, theta=0.0):
    return gym.make("sb3_hjsafe/DubinsCar-v0").unwrapped.render_state(x, y, theta)


def test_value_below_tau_switches_to_safe_action_above_keeps_nominal():
    filt = SafetyFilter(LineCritic(), tau=0.0)
    action, info = filt.decide(image_at(-1.0), 2)  # Q = -1 - 0.2 < 0
    assert action == 0 and info["intervened"] and info["value"] == pytest.approx(-1.2, abs=0.1)
    assert info["nominal_action"] == 2
    action, info = filt.decide(image_at(1.0), 2)  # Q = 1 - 0.2 > 0
    assert action == 2 and not info["intervened"]


def test_tau_moves_the_switching_point():
    obs = image_at(0.5)  # Q(s, 1) ~ 0.4
    assert not SafetyFilter(LineCritic(), tau=0.0).decide(obs, 1)[1]["intervened"]
    assert SafetyFilter(LineCritic(), tau=1.0).decide(obs, 1)[1]["intervened"]


def test_batched_decisions():
    obs = np.stack([image_at(-1.0), image_at(1.0), image_at(-2.0)])
    actions, info = SafetyFilter(LineCritic()).decide(obs, np.array([2, 2, 1]))
    np.testing.assert_array_equal(actions, [0, 2, 0])
    np.testing.assert_array_equal(info["intervened"], [True, False, True])


def test_wrapper_executes_filtered_action_and_counts_interventions():
    env = gym.make("sb3_hjsafe/DubinsCar-v0", terminate_on_failure=False)
    shielded = SafetyShieldWrapper(env, LineCritic(), tau=0.0)
    shielded.reset(options={"state": (-1.0, -2.5, 0.0)})
    _, _, _, _, info = shielded.step(2)  # left turn requested, x < 0: the filter sends 0 (right turn)
    assert info["shield"]["intervened"] and info["shield"]["nominal_action"] == 2
    assert env.unwrapped.state[2] < 0  # it turned right
    for _ in range(3):
        _, _, _, _, info = shielded.step(2)
    assert info["shield"]["episode_interventions"] == 4
    shielded.reset(options={"state": (1.0, -2.5, 0.0)})
    _, _, _, _, info = shielded.step(2)
    assert not info["shield"]["intervened"] and info["shield"]["episode_interventions"] == 0


def test_wrapper_needs_reset_first():
    shielded = SafetyShieldWrapper(gym.make("sb3_hjsafe/DubinsCar-v0"), LineCritic())
    with pytest.raises(RuntimeError, match="reset"):
        shielded.step(1)


def test_shielded_policy_around_pid_counts_per_episode():
    env = gym.make("sb3_hjsafe/DubinsCar-v0", terminate_on_failure=False)
    agent = ShieldedPolicy(DubinsPID(env), LineCritic(), tau=0.0)
    obs, _ = env.reset(options={"state": (-1.0, 0.0, 0.0)})
    action, _ = agent.predict(obs, episode_start=np.array([True]))
    assert action == 0 and agent.last_info["intervened"] and agent.episode_interventions.tolist() == [1]
    agent.predict(obs)
    assert agent.episode_interventions.tolist() == [2]
    agent.predict(obs, episode_start=np.array([True]))
    assert agent.episode_interventions.tolist() == [1]


def test_shielded_policy_around_an_sb3_model_loaded_from_a_file(tmp_path):
    env = gym.make("sb3_hjsafe/DubinsCar-v0", image_size=SMALL_IMAGE)
    DQN("CnnPolicy", env, buffer_size=200, learning_starts=50, policy_kwargs=TINY_CNN, seed=0).learn(80).save(
        tmp_path / "nominal"
    )
    nominal = DQN.load(tmp_path / "nominal", device="cpu")

    class Small(LineCritic):
        observation_space = spaces.Box(0, 255, (SMALL_IMAGE, SMALL_IMAGE, 3), np.uint8)

    agent = ShieldedPolicy(nominal, Small(), tau=-100.0)  # never intervenes: actions are the nominal's
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(agent.predict(obs, deterministic=True)[0], nominal.predict(obs, deterministic=True)[0])
    agent = ShieldedPolicy(nominal, Small(), tau=100.0)  # always intervenes
    assert agent.predict(obs, deterministic=True)[0] == 0 and agent.last_info["intervened"]


@pytest.mark.parametrize("tau", [float("nan"), float("inf"), "0.1", None, True])
def test_tau_must_be_a_finite_number(tau):
    with pytest.raises((TypeError, ValueError), match="tau must be a finite number"):
        SafetyFilter(LineCritic(), tau=tau)


def test_unknown_mode_lists_valid_modes():
    with pytest.raises(ValueError, match=r"unknown shield mode 'lookahed'; valid modes: \['critic', 'lookahead'\]"):
        SafetyFilter(LineCritic(), mode="lookahed")


def test_object_without_critic_methods_is_refused():
    with pytest.raises(TypeError, match="cannot act as a safety critic"):
        SafetyFilter(DubinsPID())  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="predict"):
        ShieldedPolicy(object(), LineCritic())  # type: ignore[arg-type]


def test_wrong_observation_shape_or_dtype_is_a_clear_error():
    filt = SafetyFilter(LineCritic())
    with pytest.raises(ValueError, match=r"shape \(32, 32, 3\).*expected \(64, 64, 3\)"):
        filt.decide(np.zeros((32, 32, 3), np.uint8), 1)
    with pytest.raises(TypeError, match=r"dtype float32.*uint8"):
        filt.decide(np.zeros((64, 64, 3), np.float32), 1)
    with pytest.raises(ValueError, match="nominal action"):
        filt.decide(np.zeros((2, 64, 64, 3), np.uint8), np.array([1, 1, 1]))


def test_shielded_predict_returns_what_sb3_returns_for_one_observation(tmp_path):
    env = gym.make("sb3_hjsafe/DubinsCar-v0")
    nominal = DubinsPID(env)
    obs, _ = env.reset(seed=0)
    expected, _ = nominal.predict(obs, deterministic=True)
    for tau in (-100.0, 100.0):  # keeping the nominal action, and switching to the safe one
        action, _ = ShieldedPolicy(nominal, LineCritic(), tau=tau).predict(obs, deterministic=True)
        assert isinstance(action, np.ndarray) and action.shape == np.shape(expected) and action.dtype == np.int64


class ReadsState:
    """A nominal policy on the car's state alone (as a kinematics agent reads no image): always asks for a left turn."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        observation = np.asarray(observation)
        assert observation.shape[-1] == 3 and observation.dtype == np.float32  # (x, y, theta), never the image
        return np.full(observation.shape[:-1], 2, dtype=np.int64), state


def test_an_agent_and_a_critic_that_read_different_observations():
    env = gym.make("sb3_hjsafe/DubinsCar-v0", proprio=True, terminate_on_failure=False)
    agent = ShieldedPolicy(ReadsState(), LineCritic(), tau=0.0, nominal_keys="proprio", critic_keys="image")
    obs, _ = env.reset(options={"state": (-1.0, -2.5, 0.0)})
    action, _ = agent.predict(obs)
    assert action == 0 and agent.last_info["intervened"]  # the critic read the image: x < 0 is unsafe
    obs, _ = env.reset(options={"state": (1.0, -2.5, 0.0)})
    assert agent.predict(obs)[0] == 2 and not agent.last_info["intervened"]
    shielded = SafetyShieldWrapper(env, LineCritic(), tau=0.0, critic_keys="image")
    obs, _ = shielded.reset(options={"state": (-1.0, -2.5, 0.0)})
    _, _, _, _, info = shielded.step(ReadsState().predict(obs["proprio"])[0])
    assert info["shield"]["intervened"] and info["shield"]["nominal_action"] == 2
    with pytest.raises(TypeError, match=r"the critic reads the keys \['image'\] of Dict observations, got a ndarray"):
        SafetyFilter(LineCritic(), critic_keys="image").decide(image_at(0.0), 1)
    with pytest.raises(ValueError, match=r"the nominal policy reads the keys \['kinematics'\], which the observation lacks"):
        ShieldedPolicy(ReadsState(), LineCritic(), nominal_keys="kinematics", critic_keys="image").predict(obs)
    with pytest.raises(ValueError, match="critic_keys='image' applies to a critic; the filter given reads None"):
        ShieldedPolicy(ReadsState(), SafetyFilter(LineCritic()), critic_keys="image")
    alone = KeyedPolicy(ReadsState(), "proprio")  # the same agent without the shield reads the same key
    assert alone.predict(obs)[0] == ReadsState().predict(obs["proprio"])[0] == 2
    trained_on_a_box = ReadsState()
    trained_on_a_box.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,))  # as an SB3 model has one
    with pytest.raises(ValueError, match=r"reads a Box.*Dict with keys \['image', 'proprio'\]: name the key it reads"):
        KeyedPolicy(trained_on_a_box).predict(obs)
    for make in (lambda: ShieldedPolicy(object(), LineCritic()), lambda: KeyedPolicy(object(), "proprio")):
        with pytest.raises(TypeError, match=r"the nominal policy must have SB3's predict\(observation, \.\.\.\); got object"):
            make()


def test_the_vec_env_face_filters_every_env_in_one_decision():
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=2, env_kwargs={"terminate_on_failure": False}, seed=0)
    critic = LineCritic()
    shielded = SafetyShieldVecEnv(venv, critic, tau=0.0)
    with pytest.raises(RuntimeError, match="reset"):
        shielded.step(np.array([2, 2]))
    obs = shielded.reset()
    expected, decision = SafetyFilter(LineCritic(), tau=0.0).decide(obs, np.array([2, 2]))
    _, _, _, infos = shielded.step(np.array([2, 2]))
    assert critic.encoded == 1  # both envs in one decision
    assert [info["shield"]["intervened"] for info in infos] == decision["intervened"].tolist()
    assert [info["shield"]["value"] for info in infos] == pytest.approx(decision["value"].tolist())
    assert [info["shield"]["episode_interventions"] for info in infos] == decision["intervened"].astype(int).tolist()
    assert all(info["shield"]["nominal_action"] == 2 for info in infos) and expected.shape == (2,)
    always = SafetyShieldVecEnv(make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=2, seed=0), LineCritic(), tau=100.0)
    always.reset()
    for step in range(1, 4):
        _, _, dones, infos = always.step(np.array([2, 2]))
        assert [info["shield"]["episode_interventions"] for info in infos] == [0 if d else step for d in dones]
    with pytest.raises(TypeError, match="for an SB3 VecEnv use SafetyShieldVecEnv"):
        SafetyShieldWrapper(venv, LineCritic())
    # (rl-zoo3, once imported, replaces gymnasium's TimeLimit by its PatchedTimeLimit)
    with pytest.raises(TypeError, match=r"wraps an SB3 VecEnv, got \w*TimeLimit"):
        SafetyShieldVecEnv(gym.make("sb3_hjsafe/DubinsCar-v0"), LineCritic())
