import copy

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from helpers import SMALL_IMAGE, TINY_CNN
from stable_baselines3 import DDPG, DQN
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

from sb3_hjsafe import HJDDPG, HJDQN, GammaSchedule
from sb3_hjsafe.hj.buffers import MarginDictReplayBuffer, MarginReplayBuffer

CASES = [(HJDQN, "sb3_hjsafe/DubinsCar-v0"), (HJDDPG, "sb3_hjsafe/DubinsCarContinuous-v0")]
TRAIN_ENV = {"image_size": SMALL_IMAGE, "start_box": 3.0, "start_in_failure": True, "terminate_on_failure": False}


TINY_MULTI = {"features_extractor_kwargs": {"cnn_output_dim": 16}, "net_arch": [16]}


def make(cls, env_id, n_envs=2, seed=0, env_kwargs=None, policy="CnnPolicy", **kwargs):
    env = make_vec_env(env_id, n_envs=n_envs, seed=seed, env_kwargs={**TRAIN_ENV, **(env_kwargs or {})})
    # a copy: SB3's DDPG writes n_critics into the policy_kwargs it is given
    tiny = copy.deepcopy(TINY_CNN if policy == "CnnPolicy" else TINY_MULTI)
    defaults = dict(buffer_size=2_000, learning_starts=50, batch_size=16, policy_kwargs=tiny, seed=seed, device="cpu")
    return cls(policy, env, **{**defaults, **kwargs})


@pytest.mark.parametrize("cls, env_id", CASES)
def test_learn_logs_gamma_loss_and_unsafe_fraction(cls, env_id):
    model = make(cls, env_id, gamma_schedule={"start": 0.8, "decay": 0.5, "period": 5})
    model.set_logger(configure(None, ["csv"]))
    model.learn(200)
    logged = model.logger.name_to_value
    assert {"train/gamma", "train/critic_loss", "train/unsafe_fraction"} <= set(logged)
    assert 0.0 <= logged["train/unsafe_fraction"] <= 1.0
    # the discount of the last train() call, made when one gradient step was still to come
    assert model.gamma == GammaSchedule(start=0.8, decay=0.5, period=5)(model._n_updates - 1)
    assert model.gamma > 0.8


class FallCost(gym.Wrapper):
    """gymnasium's CartPole with Safety-Gymnasium's failure label: ``info["cost"] = 1`` on the step the pole falls,
    which also ends the episode; no reset state is a failure."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "cost": float(terminated)}


def test_failures_that_end_episodes_are_counted_as_next_states():
    env = make_vec_env("CartPole-v1", n_envs=1, seed=0, wrapper_class=FallCost)
    model = HJDQN("MlpPolicy", env, margin="cost", learning_starts=100, batch_size=64, seed=0, device="cpu")
    model.set_logger(configure(None, ["csv"]))
    model.learn(400)  # random pushes: the pole falls within about 20 steps, so about 5% of transitions end on a fall
    logged = model.logger.name_to_value
    assert logged["train/unsafe_fraction"] == 0.0  # the states the agent is in are never failures here
    assert 0.01 < logged["train/unsafe_next_fraction"] < 0.2


@pytest.mark.parametrize("cls, env_id", CASES)
def test_buffer_holds_margins_of_each_state_and_its_successor(cls, env_id):
    # With proprioception the true margin of every stored state can be recomputed from the observation.
    model = make(cls, env_id, env_kwargs={"proprio": True}, policy="MultiInputPolicy", learning_starts=400)
    model.learn(150)
    buffer = model.replay_buffer
    assert isinstance(buffer, MarginDictReplayBuffer)
    n = buffer.pos
    ref = gym.make(env_id).unwrapped
    for key, margins in (("observations", buffer.margins), ("next_observations", buffer.next_margins)):
        proprio = getattr(buffer, key)["proprio"][:n]
        np.testing.assert_allclose(margins[:n], ref.margin(proprio[..., 0], proprio[..., 1]), atol=1e-5)
    assert (buffer.margins[:n] < 0).any(), "training from anywhere should visit the failure set"


def test_reward_and_callable_margins_match_info_margins():
    env_id = "sb3_hjsafe/DubinsCar-v0"
    info_model = make(HJDQN, env_id, learning_starts=1000)
    info_model.learn(120)
    seen = []

    def margin_fn(obs, info):
        seen.append(obs.shape)
        return info["margin"]

    for margin in ("reward", margin_fn):
        other = make(HJDQN, env_id, learning_starts=1000, margin=margin)
        other.learn(120)
        n = other.replay_buffer.pos
        np.testing.assert_allclose(other.replay_buffer.next_margins[:n], info_model.replay_buffer.next_margins[:n])
    # the callable sees observations as the VecEnv hands them to SB3 (images transposed to channel-first)
    assert seen and seen[0] == (3, SMALL_IMAGE, SMALL_IMAGE)


@pytest.mark.parametrize("cls, env_id", CASES)
def test_save_load_round_trip_gives_identical_predictions(cls, env_id, tmp_path):
    model = make(cls, env_id)
    model.learn(150)
    model.save(tmp_path / "model")
    loaded = cls.load(tmp_path / "model", device="cpu")
    obs = np.stack([gym.make(env_id, image_size=SMALL_IMAGE).reset(seed=s)[0] for s in range(5)])
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    np.testing.assert_allclose(model.value(obs), loaded.value(obs))
    assert loaded.margin_source.name == model.margin_source.name and loaded.gamma == model.gamma
    for p, q in zip(model.policy.parameters(), loaded.policy.parameters(), strict=True):
        assert th.equal(p, q)


@pytest.mark.parametrize("cls, env_id", CASES)
def test_same_seed_same_result(cls, env_id):
    params = []
    for _ in range(2):
        model = make(cls, env_id, seed=7)
        model.learn(150)
        params.append(th.nn.utils.parameters_to_vector(model.policy.parameters()).detach())
    assert th.equal(params[0], params[1])


def test_hjdqn_predict_is_argmax_q():
    model = make(HJDQN, "sb3_hjsafe/DubinsCar-v0")
    model.learn(120)
    obs = np.stack([gym.make("sb3_hjsafe/DubinsCar-v0", image_size=SMALL_IMAGE).reset(seed=s)[0] for s in range(6)])
    q = model.q_values(obs).numpy()
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], q.argmax(axis=1))
    np.testing.assert_allclose(model.value(obs), q.max(axis=1), rtol=1e-6)
    np.testing.assert_allclose(
        model.q_value(obs, np.array([0, 1, 2, 0, 1, 2])), q[np.arange(6), [0, 1, 2, 0, 1, 2]], rtol=1e-6
    )


def test_hjddpg_value_is_q_of_actor_action():
    model = make(HJDDPG, "sb3_hjsafe/DubinsCarContinuous-v0")
    model.learn(120)
    obs = np.stack([gym.make("sb3_hjsafe/DubinsCarContinuous-v0", image_size=SMALL_IMAGE).reset(seed=s)[0] for s in range(4)])
    actions = model.safe_action(obs)
    np.testing.assert_allclose(actions, model.predict(obs, deterministic=True)[0], rtol=1e-6)
    np.testing.assert_allclose(model.value(obs), model.q_value(obs, actions), rtol=1e-5)


@pytest.mark.parametrize("cls, parent, env_id", [(HJDQN, DQN, CASES[0][1]), (HJDDPG, DDPG, CASES[1][1])])
def test_data_collection_matches_the_sb3_parent(cls, parent, env_id):
    """With the same seed, the HJ model and its parent collect identical data: only train() differs."""
    hj, base = make(cls, env_id, learning_starts=10_000), make(parent, env_id, learning_starts=10_000)
    hj.learn(60)
    base.learn(60)
    n = hj.replay_buffer.pos
    np.testing.assert_array_equal(hj.replay_buffer.observations[:n], base.replay_buffer.observations[:n])
    np.testing.assert_array_equal(hj.replay_buffer.actions[:n], base.replay_buffer.actions[:n])


def test_progress_bar_and_three_envs(capsys):
    env_id = "sb3_hjsafe/DubinsCar-v0"
    model = make(
        HJDQN, env_id, n_envs=3, env_kwargs={"proprio": True}, policy="MultiInputPolicy", learning_starts=60, train_freq=1
    )
    model.learn(90, progress_bar=True)
    assert model.num_timesteps == 90 and model._n_updates > 0
    assert "90/90" in capsys.readouterr().out  # the bar ran to its end
    # 30 steps of each of the three envs, each its own trajectory, with the true margins of its states
    buffer = model.replay_buffer
    assert buffer.pos == 30 and buffer.margins.shape[1] == 3
    proprio = buffer.observations["proprio"][:30]
    assert len({tuple(proprio[0, e]) for e in range(3)}) == 3
    ref = gym.make(env_id).unwrapped
    np.testing.assert_allclose(buffer.margins[:30], ref.margin(proprio[..., 0], proprio[..., 1]), atol=1e-5)
    next_proprio = buffer.next_observations["proprio"][:30]
    np.testing.assert_allclose(buffer.next_margins[:30], ref.margin(next_proprio[..., 0], next_proprio[..., 1]), atol=1e-5)


def test_missing_margin_key_is_a_clear_error():
    model = make(HJDQN, "sb3_hjsafe/DubinsCar-v0", margin_key="distance")
    with pytest.raises(ValueError, match=r"no info\['distance'\].*margin_key"):
        model.learn(10)


def test_nan_margin_is_a_clear_error():
    model = make(HJDQN, "sb3_hjsafe/DubinsCar-v0", margin=lambda obs, info: float("nan"))
    with pytest.raises(ValueError, match="non-finite margin"):
        model.learn(10)


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        ({"margin": "distance"}, ValueError, "unknown margin source 'distance'"),
        ({"margin": 3}, TypeError, "margin must be"),
        ({"margin_scale": 0.0}, ValueError, "margin_scale"),
        ({"margin_scale": float("inf")}, ValueError, "margin_scale"),
        ({"n_steps": 3}, ValueError, "n_steps=3"),
        ({"replay_buffer_class": ReplayBuffer}, ValueError, "does not keep safety margins"),
    ],
)
def test_bad_arguments_are_refused(kwargs, error, message):
    with pytest.raises(error, match=message):
        make(HJDQN, "sb3_hjsafe/DubinsCar-v0", **kwargs)


def test_default_buffers_follow_the_observation_space():
    assert isinstance(make(HJDQN, "sb3_hjsafe/DubinsCar-v0").replay_buffer, MarginReplayBuffer)
    model = make(HJDQN, "sb3_hjsafe/DubinsCar-v0", env_kwargs={"proprio": True}, policy="MultiInputPolicy")
    assert isinstance(model.replay_buffer, MarginDictReplayBuffer)


def test_advantage_learning_widens_the_action_gaps_on_gymnasiums_cartpole():
    """On an env the package did not write, with a margin function: the same training, gaps at least 1.5x wider."""

    def margin(obs, info):  # the pole within 0.2 rad of upright
        return 0.2 - abs(float(obs[2]))

    gaps = {}
    for alpha in (0.0, 0.9):
        model = HJDQN("MlpPolicy", gym.make("CartPole-v1"), margin=margin, advantage_learning=alpha, learning_starts=200,
                      buffer_size=5000, batch_size=32, target_update_interval=200, gamma=0.9,
                      policy_kwargs={"net_arch": [32, 32]}, seed=0, device="cpu")  # fmt: skip
        model.learn(3000)
        with th.no_grad():
            q = model.q_net(th.as_tensor(model.replay_buffer.observations[:3000, 0])).numpy()
        gaps[alpha] = float(np.abs(q[:, 1] - q[:, 0]).mean())
    assert gaps[0.9] > 1.5 * gaps[0.0], gaps
