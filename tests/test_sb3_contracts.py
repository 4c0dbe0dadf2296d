"""The contracts SB3's own test suite checks for DQN and DDPG, checked for HJDQN and HJDDPG.

Save/load of models, parameters and replay buffers; callbacks; predict; every supported observation space and
policy; train/eval mode; custom policies; determinism; the logger; what the reach-avoid target refuses.
Environments without a margin use ``margin="reward"``; :class:`MarginEnv` reports ``info["margin"]``.
"""

import copy
import io
import json

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from helpers import TINY_CNN
from stable_baselines3 import DDPG, DQN, HerReplayBuffer
from stable_baselines3.common.buffers import NStepReplayBuffer
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    CheckpointCallback,
    EvalCallback,
    EveryNTimesteps,
    StopTrainingOnMaxEpisodes,
)
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import BitFlippingEnv, FakeImageEnv, IdentityEnv, IdentityEnvBox, SimpleMultiObsEnv
from stable_baselines3.common.logger import configure
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.save_util import save_to_pkl
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import VecNormalize
from stable_baselines3.dqn.policies import DQNPolicy
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

from sb3_hjsafe import HJDDPG, HJDQN
from sb3_hjsafe.hj.buffers import MarginDictReplayBuffer, MarginReplayBuffer

pytestmark = pytest.mark.usefixtures("one_thread")

MODELS = [HJDQN, HJDDPG]
PARENT = {HJDQN: DQN, HJDDPG: DDPG}
ENV_ID = {HJDQN: "CartPole-v1", HJDDPG: "Pendulum-v1"}
ACTIONS = {HJDQN: gym.spaces.Discrete(3), HJDDPG: gym.spaces.Box(-2.0, 2.0, (2,), np.float32)}


def margin_of(observation_space: gym.Space, observation) -> float:
    """The margin :class:`MarginEnv` reports: the first entry of the flattened observation."""
    return float(gym.spaces.flatten(observation_space, observation)[0])


class MarginEnv(gym.Env):
    """Random observations from any space; ``info["margin"]`` (and the reward) is :func:`margin_of` the observation.

    :param observation_space: the observation space (default: a 3-d box).
    :param action_space: the action space (default: two discrete actions).
    :param ep_length: steps before the time limit truncates an episode.
    """

    def __init__(self, observation_space=None, action_space=None, ep_length: int = 20):
        self.observation_space = observation_space or gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
        self.action_space = action_space or gym.spaces.Discrete(2)
        self.ep_length = ep_length

    def _observe(self):
        obs = self.observation_space.sample()
        return obs, {"margin": margin_of(self.observation_space, obs)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.observation_space.seed(seed)
        self.t = 0
        return self._observe()

    def step(self, action):
        self.t += 1
        obs, info = self._observe()
        return obs, info["margin"], False, self.t >= self.ep_length, info


def margin_env(cls, n_envs=1, seed=0, **env_kwargs):
    return make_vec_env(MarginEnv, n_envs=n_envs, seed=seed, env_kwargs={"action_space": ACTIONS[cls], **env_kwargs})


def make(cls, env=None, policy="MlpPolicy", seed=0, **kwargs):
    """A tiny model (one 16-unit layer) on ``env`` (default: CartPole for HJDQN, Pendulum for HJDDPG)."""
    defaults = dict(
        margin="reward",
        buffer_size=1_000,
        learning_starts=50,
        batch_size=16,
        policy_kwargs=dict(net_arch=[16]),
        seed=seed,
        device="cpu",
    )
    return cls(policy, ENV_ID[cls] if env is None else env, **{**defaults, **kwargs})


def parameters(model) -> th.Tensor:
    return th.nn.utils.parameters_to_vector(model.policy.parameters()).detach().clone()


def observations(cls, n=5):
    env = gym.make(ENV_ID[cls])
    return np.stack([env.reset(seed=seed)[0] for seed in range(n)])


# ---------------------------------------------------------------------------------------------- save / load
@pytest.mark.parametrize("cls", MODELS)
def test_get_and_set_parameters(cls):
    model = make(cls)
    model.learn(80)
    params = copy.deepcopy(model.get_parameters())  # its state dicts share the model's tensors
    expected = {"policy", "policy.optimizer"} if cls is HJDQN else {"policy", "actor.optimizer", "critic.optimizer"}
    assert set(params) == expected
    obs = observations(cls)
    before = model.predict(obs, deterministic=True)[0]

    changed = copy.deepcopy(params)
    changed["policy"] = {key: th.rand_like(value) for key, value in params["policy"].items()}
    model.set_parameters(changed, exact_match=True)
    for key, value in model.policy.state_dict().items():
        assert th.equal(value, changed["policy"][key])
    model.set_parameters(params, exact_match=True)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], before)
    # a part of the parameters, and what does not fit
    model.set_parameters({"policy": params["policy"]}, exact_match=False)
    with pytest.raises(ValueError):
        model.set_parameters({"policy": params["policy"]}, exact_match=True)
    with pytest.raises(ValueError):
        model.set_parameters({"not_a_module": {}}, exact_match=False)


@pytest.mark.parametrize("cls", MODELS)
def test_save_load_gives_the_same_model(cls, tmp_path):
    model = make(cls, margin_scale=2.0, gamma=0.95)
    model.learn(100)
    obs = observations(cls)
    model.save(tmp_path / "model.zip")
    buffer = io.BytesIO()
    model.save(buffer)
    buffer.seek(0)
    for loaded in (cls.load(tmp_path / "model.zip", device="cpu"), cls.load(buffer, device="cpu")):
        assert th.equal(parameters(loaded), parameters(model))
        np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
        np.testing.assert_allclose(loaded.value(obs), model.value(obs))
        assert (loaded.margin_source.name, loaded.margin_scale, loaded.gamma) == ("reward", 2.0, 0.95)
        assert loaded.num_timesteps == model.num_timesteps and loaded._n_updates == model._n_updates
    # with an environment it trains on; another observation space is refused
    loaded = cls.load(tmp_path / "model.zip", env=make_vec_env(ENV_ID[cls], n_envs=2), device="cpu")
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.num_timesteps >= 140 and loaded.get_env().num_envs == 2
    with pytest.raises(ValueError, match="Observation spaces do not match"):
        cls.load(tmp_path / "model.zip", env=margin_env(cls, observation_space=gym.spaces.Box(-1, 1, (7,))))


@pytest.mark.parametrize("cls", MODELS)
def test_save_load_policy(cls, tmp_path):
    model = make(cls)
    model.learn(60)
    model.policy.save(tmp_path / "policy.pkl")
    policy = type(model.policy).load(tmp_path / "policy.pkl", device="cpu")
    obs = observations(cls)
    np.testing.assert_array_equal(policy.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


@pytest.mark.parametrize("cls", MODELS)
@pytest.mark.parametrize("policy_kwargs", [{"net_arch": [16]}, {"net_arch": [16], "activation_fn": "Tanh"}])
def test_load_accepts_the_policy_kwargs_the_model_was_built_with(cls, policy_kwargs, tmp_path):
    given = copy.deepcopy(policy_kwargs)
    model = cls("MlpPolicy", ENV_ID[cls], margin="reward", buffer_size=100, policy_kwargs=given, device="cpu")
    assert given == policy_kwargs  # the caller's dict is left as it was
    model.save(tmp_path / "model")
    loaded = cls.load(tmp_path / "model", policy_kwargs=given, device="cpu")
    assert loaded.policy_kwargs == model.policy_kwargs and given == policy_kwargs
    with pytest.raises(ValueError, match="policy kwargs do not equal the stored policy kwargs"):
        cls.load(tmp_path / "model", policy_kwargs={"net_arch": [32]}, device="cpu")


@pytest.mark.parametrize("cls", MODELS)
def test_load_without_reset_continues_from_the_saved_state_and_its_margin(cls, tmp_path):
    env = margin_env(cls, n_envs=2, ep_length=50)
    model = make(cls, env, margin="info", learning_starts=10_000)
    model.learn(15)  # stops in the middle of the episodes
    model.save(tmp_path / "model")
    last_obs = model._last_obs.copy()

    def assert_margins_match(buffer, n):
        np.testing.assert_allclose(buffer.margins[:n], buffer.observations[:n, :, 0], rtol=1e-6)
        np.testing.assert_allclose(buffer.next_margins[:n], buffer.next_observations[:n, :, 0], rtol=1e-6)

    loaded = cls.load(tmp_path / "model", env=model.get_env(), force_reset=False, device="cpu")
    loaded.learn(10, reset_num_timesteps=False)
    np.testing.assert_array_equal(loaded.replay_buffer.observations[0], last_obs)  # it continued where it stopped
    assert_margins_match(loaded.replay_buffer, loaded.replay_buffer.pos)
    # the default resets the environment, and the margins are those of the new first states
    reset = cls.load(tmp_path / "model", env=model.get_env(), device="cpu")
    reset.learn(10, reset_num_timesteps=False)
    assert not np.array_equal(reset.replay_buffer.observations[0], last_obs)
    assert_margins_match(reset.replay_buffer, reset.replay_buffer.pos)


# ---------------------------------------------------------------------------------------------- replay buffers
@pytest.mark.parametrize("cls", MODELS)
@pytest.mark.parametrize("optimize_memory_usage", [False, True])
def test_save_load_replay_buffer(cls, optimize_memory_usage, tmp_path):
    kwargs = {"replay_buffer_kwargs": {"handle_timeout_termination": False}} if optimize_memory_usage else {}
    model = make(cls, buffer_size=150, optimize_memory_usage=optimize_memory_usage, **kwargs)
    model.learn(200)  # the buffer is full and has wrapped around
    old = copy.deepcopy(model.replay_buffer)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    model.replay_buffer = None
    model.load_replay_buffer(tmp_path / "buffer.pkl")
    buffer = model.replay_buffer
    assert isinstance(buffer, MarginReplayBuffer) and buffer.full and buffer.pos == old.pos
    for name in ("observations", "actions", "rewards", "dones", "margins", "next_margins"):
        np.testing.assert_array_equal(getattr(buffer, name), getattr(old, name), err_msg=name)
    assert np.isfinite(buffer.margins).all()

    # extend, as SB3's buffer test does: with the margins, they are stored beside the transitions
    n = 20
    next_observations = old.observations[1 : n + 1] if optimize_memory_usage else old.next_observations[:n]
    batch = (old.observations[:n], next_observations, old.actions[:n], old.rewards[:n], old.dones[:n], [[{}]] * n)
    start = buffer.pos
    buffer.extend(*batch, margins=old.margins[:n] + 1.0, next_margins=old.next_margins[:n] + 1.0)
    assert buffer.pos == (start + n) % buffer.buffer_size
    np.testing.assert_array_equal(buffer.margins[start : start + n], old.margins[:n] + 1.0)
    np.testing.assert_array_equal(buffer.next_margins[start : start + n], old.next_margins[:n] + 1.0)
    np.testing.assert_array_equal(buffer.actions[start : start + n], old.actions[:n])
    model.learn(40, reset_num_timesteps=False)  # trains on them
    # without margins (SB3's own call): stored as unknown, and refused when sampled
    buffer.extend(*batch)
    added = np.arange(buffer.pos - n, buffer.pos) % buffer.buffer_size
    assert np.isnan(buffer.margins[added]).all() and np.isnan(buffer.next_margins[added]).all()
    with pytest.raises(ValueError, match="sampled transitions that have no safety margins"):
        buffer._get_samples(added)


@pytest.mark.parametrize("cls", MODELS)
def test_buffer_add_takes_the_margins_of_the_transition(cls):
    model = make(cls, env=margin_env(cls, n_envs=2))
    buffer = model.replay_buffer
    env = model.get_env()
    obs = env.reset()
    actions = np.array([env.action_space.sample() for _ in range(2)])
    next_obs, rewards, dones, infos = env.step(actions)
    buffer.add(obs, next_obs, actions, rewards, dones, infos, margins=[0.5, -0.5], next_margins=np.array([1.0, 2.0]))
    np.testing.assert_array_equal(buffer.margins[0], [0.5, -0.5])
    np.testing.assert_array_equal(buffer.next_margins[0], [1.0, 2.0])
    sample = buffer.sample(4)
    assert set(sample.margins.flatten().tolist()) <= {0.5, -0.5} and sample.margins.shape == (4, 1)
    step = (obs, next_obs, actions, rewards, dones, infos)
    with pytest.raises(ValueError, match=r"one margin per environment \(2\), got an array of shape \(3,\)"):
        buffer.add(*step, margins=[0.0, 0.0, 0.0], next_margins=[0.0, 0.0])
    with pytest.raises(ValueError, match=r"next_margins must be finite, got \[nan, 0\.0\]"):
        buffer.add(*step, margins=[0.0, 0.0], next_margins=[np.nan, 0.0])
    with pytest.raises(ValueError, match="got margins without next_margins"):
        buffer.add(*step, margins=[0.0, 0.0])
    with pytest.raises(ValueError, match="only one of margins and next_margins"):
        buffer.extend(*[[item] for item in step], next_margins=[[0.0, 0.0]])
    assert buffer.pos == 1  # nothing refused was stored
    buffer.add(*step)
    with pytest.raises(ValueError, match=r"\(2 of the 4 stored transitions were added without them\).*add\(\.\.\., margins="):
        buffer._get_samples(np.array([1]))


@pytest.mark.parametrize("cls", MODELS)
def test_load_replay_buffer_refuses_a_buffer_without_margins(cls, tmp_path):
    plain = PARENT[cls]("MlpPolicy", ENV_ID[cls], buffer_size=100, learning_starts=10, policy_kwargs=dict(net_arch=[16]))
    plain.learn(20)
    plain.save_replay_buffer(tmp_path / "plain.pkl")
    save_to_pkl(tmp_path / "other.pkl", {"not": "a buffer"})
    model = make(cls)
    model.learn(60)
    buffer = model.replay_buffer
    with pytest.raises(TypeError, match=r"plain\.pkl holds a ReplayBuffer, which keeps no safety margins.*save_replay_buffer"):
        model.load_replay_buffer(tmp_path / "plain.pkl")
    with pytest.raises(TypeError, match=r"other\.pkl holds a dict, which keeps no safety margins"):
        model.load_replay_buffer(tmp_path / "other.pkl")
    assert model.replay_buffer is buffer  # the model keeps its buffer and trains on
    model.learn(20, reset_num_timesteps=False)


def test_dict_buffer_extend_takes_margins():
    env = SimpleMultiObsEnv(random_start=False)
    tiny = {"features_extractor_kwargs": {"cnn_output_dim": 16}, "net_arch": [16]}
    model = make(HJDQN, env=env, policy="MultiInputPolicy", learning_starts=10_000, policy_kwargs=tiny)
    model.learn(20)
    buffer = model.replay_buffer
    assert isinstance(buffer, MarginDictReplayBuffer)
    n = buffer.pos

    def rows(observations):
        return [{key: value[index] for key, value in observations.items()} for index in range(n)]

    old = copy.deepcopy(buffer)
    batch = (rows(old.observations), rows(old.next_observations), old.actions[:n], old.rewards[:n], old.dones[:n], [[{}]] * n)
    buffer.extend(*batch, margins=old.margins[:n] - 1.0, next_margins=old.next_margins[:n] - 1.0)
    np.testing.assert_array_equal(buffer.margins[n : 2 * n], old.margins[:n] - 1.0)
    np.testing.assert_array_equal(buffer.next_margins[n : 2 * n], old.next_margins[:n] - 1.0)
    np.testing.assert_array_equal(buffer.observations["vec"][n : 2 * n], old.observations["vec"][:n])
    buffer.extend(*batch)
    with pytest.raises(ValueError, match="sampled transitions that have no safety margins"):
        buffer._get_samples(np.arange(2 * n, 3 * n))


# ---------------------------------------------------------------------------------------------- callbacks
class RecordingCallback(BaseCallback):
    """Counts the calls SB3 makes and checks what each ``_on_step`` can read."""

    def __init__(self, stop_at: int | None = None):
        super().__init__()
        self.calls = {"training_start": 0, "rollout_start": 0, "step": 0, "rollout_end": 0, "training_end": 0}
        self.stop_at = stop_at

    def _on_training_start(self) -> None:
        self.calls["training_start"] += 1

    def _on_rollout_start(self) -> None:
        self.calls["rollout_start"] += 1

    def _on_step(self) -> bool:
        self.calls["step"] += 1
        assert {"new_obs", "rewards", "dones", "infos"} <= set(self.locals)
        assert self.model.replay_buffer is self.locals["replay_buffer"]
        return self.stop_at is None or self.num_timesteps < self.stop_at

    def _on_rollout_end(self) -> None:
        self.calls["rollout_end"] += 1

    def _on_training_end(self) -> None:
        self.calls["training_end"] += 1


@pytest.mark.parametrize("cls", MODELS)
def test_callbacks(cls, tmp_path):
    model = make(cls, env=margin_env(cls), margin="info", learning_starts=20)
    recording, every = RecordingCallback(), RecordingCallback()
    checkpoint = CheckpointCallback(save_freq=50, save_path=str(tmp_path / "checkpoints"), save_replay_buffer=True)
    evaluation = EvalCallback(
        margin_env(cls, seed=1),
        eval_freq=50,
        n_eval_episodes=2,
        best_model_save_path=str(tmp_path / "best"),
        log_path=str(tmp_path / "eval"),
        warn=False,
    )
    model.learn(160, callback=CallbackList([recording, checkpoint, evaluation, EveryNTimesteps(40, every)]))
    assert recording.calls["step"] == 160 and every.calls["step"] == 4
    assert recording.calls["training_start"] == recording.calls["training_end"] == 1
    assert recording.calls["rollout_start"] == recording.calls["rollout_end"] > 1
    for steps in (50, 100, 150):
        checkpoint_model = cls.load(tmp_path / "checkpoints" / f"rl_model_{steps}_steps.zip", device="cpu")
        assert checkpoint_model.num_timesteps == steps
    # a checkpointed buffer loads into a fresh model with its margins
    fresh = make(cls, env=margin_env(cls), margin="info")
    fresh.load_replay_buffer(tmp_path / "checkpoints" / "rl_model_replay_buffer_100_steps.pkl")
    n = fresh.replay_buffer.pos
    assert n == 99  # SB3 calls the callbacks of a step before it stores the step's transition
    np.testing.assert_array_equal(fresh.replay_buffer.margins[:n], model.replay_buffer.margins[:n])
    np.testing.assert_array_equal(fresh.replay_buffer.next_margins[:n], model.replay_buffer.next_margins[:n])
    evaluations = np.load(tmp_path / "eval" / "evaluations.npz")
    assert evaluations["timesteps"].tolist() == [50, 100, 150] and evaluations["results"].shape == (3, 2)
    assert (tmp_path / "best" / "best_model.zip").is_file()


@pytest.mark.parametrize("cls", MODELS)
def test_callbacks_stop_training(cls):
    model = make(cls, env=margin_env(cls, ep_length=20), margin="info", learning_starts=20)
    model.learn(1_000, callback=StopTrainingOnMaxEpisodes(max_episodes=2))
    assert model.num_timesteps == 40
    model.learn(1_000, callback=RecordingCallback(stop_at=30))
    assert model.num_timesteps == 30


# ---------------------------------------------------------------------------------------------- predict
@pytest.mark.parametrize("cls", MODELS)
def test_predict_single_and_vectorized(cls):
    model = make(cls)
    model.learn(60)
    env = gym.make(ENV_ID[cls])
    obs, _ = env.reset(seed=0)
    action, state = model.predict(obs, deterministic=True)
    assert state is None and env.action_space.contains(action)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], action)
    vec_env = make_vec_env(ENV_ID[cls], n_envs=3, seed=1)
    vec_obs = vec_env.reset()
    actions, _ = model.predict(vec_obs, deterministic=True)
    assert actions.shape == (3, *env.action_space.shape)
    for index in range(3):
        np.testing.assert_array_equal(actions[index], model.predict(vec_obs[index], deterministic=True)[0])
    vec_env.step(actions)
    with pytest.raises(ValueError, match="Unexpected observation shape"):
        model.predict(np.zeros((2, 7), dtype=np.float32))


def test_hjdqn_predict_explores_unless_deterministic():
    model = make(HJDQN)
    model.exploration_rate = 1.0
    obs = observations(HJDQN, 1)[0]
    assert len({int(model.predict(obs)[0]) for _ in range(40)}) == 2
    assert len({int(model.predict(obs, deterministic=True)[0]) for _ in range(10)}) == 1


# ---------------------------------------------------------------------------------------------- spaces and policies
OBSERVATION_SPACES = {
    "discrete": gym.spaces.Discrete(5),
    "multi_discrete": gym.spaces.MultiDiscrete([3, 4]),
    "multi_binary": gym.spaces.MultiBinary(4),
    "box_2d_float64": gym.spaces.Box(-1.0, 1.0, (2, 3), np.float64),
}


@pytest.mark.parametrize("cls", MODELS)
@pytest.mark.parametrize("space", list(OBSERVATION_SPACES))
def test_run_on_each_observation_space(cls, space):
    observation_space = OBSERVATION_SPACES[space]
    model = make(cls, env=margin_env(cls, n_envs=2, observation_space=observation_space), margin="info", learning_starts=20)
    model.learn(60)
    assert model._n_updates > 0
    buffer = model.replay_buffer
    # the env's reward is its margin: the buffer holds the margin of each stored next state
    np.testing.assert_allclose(buffer.next_margins[: buffer.pos], buffer.rewards[: buffer.pos])
    action, _ = model.predict(observation_space.sample(), deterministic=True)
    assert ACTIONS[cls].contains(np.asarray(action, dtype=ACTIONS[cls].dtype))


@pytest.mark.parametrize("cls, env", [(HJDQN, IdentityEnv(4, ep_length=10)), (HJDDPG, IdentityEnvBox(eps=0.5, ep_length=10))])
def test_run_on_sb3_identity_envs_with_episode_train_freq(cls, env):
    model = make(cls, env=env, learning_starts=20, train_freq=(1, "episode"), gradient_steps=-1)
    model.learn(60)
    assert model._n_updates == 40  # one gradient step per collected step, from the first episode after learning_starts
    with pytest.raises(ValueError, match="epoch"):
        make(cls, env=env, train_freq=(1, "epoch"))


@pytest.mark.parametrize("cls", MODELS)
def test_cnn_policy_on_images(cls, tmp_path):
    env = FakeImageEnv(screen_height=40, screen_width=40, n_channels=1, discrete=cls is HJDQN)
    model = make(cls, env=env, policy="CnnPolicy", buffer_size=200, learning_starts=30, policy_kwargs=copy.deepcopy(TINY_CNN))
    model.learn(50)
    buffer = model.replay_buffer
    assert buffer.observations.dtype == np.uint8 and buffer.observations.shape[2:] == (1, 40, 40)  # SB3 transposes
    model.save(tmp_path / "model")
    loaded = cls.load(tmp_path / "model", env=FakeImageEnv(screen_height=40, screen_width=40, discrete=cls is HJDQN))
    obs = np.stack([env.observation_space.sample() for _ in range(3)])  # channel-last, as the env returns them
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    loaded.learn(20, reset_num_timesteps=False)


@pytest.mark.parametrize("cls", MODELS)
def test_multi_input_policy_on_dict_observations(cls, tmp_path):
    def env():
        return SimpleMultiObsEnv(random_start=False, discrete_actions=cls is HJDQN)

    tiny = {"features_extractor_kwargs": {"cnn_output_dim": 16}, "net_arch": [16]}
    model = make(cls, env=env(), policy="MultiInputPolicy", buffer_size=200, learning_starts=30, policy_kwargs=tiny)
    model.learn(50)
    assert isinstance(model.replay_buffer, MarginDictReplayBuffer) and set(model.replay_buffer.observations) == {"vec", "img"}
    model.save(tmp_path / "model")
    loaded = cls.load(tmp_path / "model", device="cpu")
    obs = make_vec_env(env, n_envs=2).reset()
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    # VecNormalize on one key of a dict observation (SB3 stores its original images: they must be channel-first)
    channel_first = SimpleMultiObsEnv(random_start=False, discrete_actions=cls is HJDQN, channel_last=False)
    normalized = VecNormalize(make_vec_env(lambda: channel_first, n_envs=1), norm_obs_keys=["vec"])
    make(cls, env=normalized, policy="MultiInputPolicy", buffer_size=200, learning_starts=30, policy_kwargs=tiny).learn(40)
    with pytest.raises(ValueError, match="You must use `MultiInputPolicy` when working with dict observation space"):
        make(cls, env=env())


# ---------------------------------------------------------------------------------------------- train / eval mode
class BatchNormDropoutExtractor(BaseFeaturesExtractor):
    """Flatten, a linear layer, batch norm and dropout: layers that behave differently in train and eval mode."""

    def __init__(self, observation_space: gym.Space, features_dim: int = 8):
        super().__init__(observation_space, features_dim)
        self.net = nn.Sequential(
            nn.Flatten(),
            nn.Linear(get_flattened_obs_dim(observation_space), features_dim),
            nn.BatchNorm1d(features_dim),
            nn.Dropout(0.5),
        )

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.net(observations)


def batch_norm_model(cls, **kwargs):
    policy_kwargs = dict(net_arch=[16], features_extractor_class=BatchNormDropoutExtractor)
    return make(cls, policy_kwargs=policy_kwargs, tau=0.0, **kwargs)


def running_means(module: nn.Module) -> th.Tensor:
    return th.cat([m.running_mean.clone() for m in module.modules() if isinstance(m, nn.BatchNorm1d)])


def biases(module: nn.Module) -> th.Tensor:
    return th.cat([m.bias.detach().clone() for m in module.modules() if isinstance(m, nn.Linear)])


@pytest.mark.parametrize("cls", MODELS)
def test_collecting_rollouts_leaves_batch_norm_statistics_alone(cls):
    # the policy acts from the first step, and never trains
    model = batch_norm_model(cls, learning_starts=0, gradient_steps=0)
    before = running_means(model.policy)
    model.learn(60)
    assert th.equal(running_means(model.policy), before)
    assert not model.policy.training


@pytest.mark.parametrize("cls", MODELS)
def test_training_updates_batch_norm_and_copies_its_statistics_to_the_target(cls):
    extra = {"target_update_interval": 10_000} if cls is HJDQN else {}
    model = batch_norm_model(cls, learning_starts=20, **extra)
    online, target = (model.q_net, model.q_net_target) if cls is HJDQN else (model.critic, model.critic_target)
    online_mean, target_mean = running_means(online), running_means(target)
    online_bias, target_bias = biases(online), biases(target)
    model.learn(100)
    if cls is HJDQN:
        model.target_update_interval = 1
        model._on_step()  # a target update: tau=0 keeps the weights, the statistics are copied
    assert not th.equal(running_means(online), online_mean) and not th.equal(biases(online), online_bias)
    assert th.equal(running_means(target), running_means(online)) and not th.equal(running_means(target), target_mean)
    assert th.equal(biases(target), target_bias)


@pytest.mark.parametrize("cls", MODELS)
def test_predict_runs_in_eval_mode(cls):
    model = batch_norm_model(cls, learning_starts=20)
    model.learn(60)
    model.policy.set_training_mode(True)
    obs = observations(cls)
    first = model.predict(obs, deterministic=True)[0]
    assert not model.policy.training
    for _ in range(5):  # no dropout at prediction, and no change of the batch statistics
        np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], first)
    np.testing.assert_allclose(model.value(obs), model.value(obs))


# ---------------------------------------------------------------------------------------------- custom policies
def linear_layers(module: nn.Module) -> list[int]:
    return [m.out_features for m in module.modules() if isinstance(m, nn.Linear)]


@pytest.mark.parametrize(
    "cls, policy_kwargs, check",
    [
        (HJDQN, dict(net_arch=[8, 12]), lambda m: linear_layers(m.q_net) == [8, 12, 2]),
        (HJDQN, dict(net_arch=[16], activation_fn=nn.Tanh), lambda m: any(isinstance(x, nn.Tanh) for x in m.q_net.modules())),
        (
            HJDQN,
            dict(net_arch=[16], optimizer_class=th.optim.RMSprop, optimizer_kwargs=dict(alpha=0.8)),
            lambda m: isinstance(m.policy.optimizer, th.optim.RMSprop) and m.policy.optimizer.defaults["alpha"] == 0.8,
        ),
        (
            HJDDPG,
            dict(net_arch=dict(pi=[8], qf=[12])),
            lambda m: linear_layers(m.actor) == [8, 1] and linear_layers(m.critic) == [12, 1],
        ),
        (HJDDPG, dict(net_arch=[16], n_critics=2), lambda m: len(m.critic.q_networks) == 2),
        (
            HJDDPG,
            dict(net_arch=[16], share_features_extractor=True),
            lambda m: m.critic.features_extractor is m.actor.features_extractor,
        ),
        (
            HJDDPG,
            dict(net_arch=[16], activation_fn="Tanh", optimizer_class=th.optim.RMSprop),
            lambda m: (
                isinstance(m.critic.optimizer, th.optim.RMSprop) and any(isinstance(x, nn.Tanh) for x in m.actor.modules())
            ),
        ),
    ],
)
def test_custom_policy_kwargs(cls, policy_kwargs, check, tmp_path):
    model = make(cls, policy_kwargs=policy_kwargs, learning_starts=20)
    assert check(model)
    model.learn(40)
    model.save(tmp_path / "model")
    assert check(cls.load(tmp_path / "model", device="cpu"))


class WideQPolicy(DQNPolicy):
    """A DQN policy class of its own: a 24-unit layer whatever ``net_arch`` says."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **{**kwargs, "net_arch": [24]})


class WideTD3Policy(TD3Policy):
    """A TD3 policy class of its own: 24-unit layers whatever ``net_arch`` says."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **{**kwargs, "net_arch": [24]})


@pytest.mark.parametrize("cls, policy_class", [(HJDQN, WideQPolicy), (HJDDPG, WideTD3Policy)])
def test_custom_policy_class(cls, policy_class, tmp_path):
    model = make(cls, policy=policy_class, learning_starts=20)
    model.learn(40)
    assert isinstance(model.policy, policy_class) and linear_layers(model.policy)[0] == 24
    model.save(tmp_path / "model")
    assert isinstance(cls.load(tmp_path / "model", device="cpu").policy, policy_class)


# ---------------------------------------------------------------------------------------------- determinism
@pytest.mark.parametrize("cls", MODELS)
def test_two_runs_with_one_seed_are_identical(cls):
    runs = []
    for _ in range(2):
        noise = {"action_noise": NormalActionNoise(np.zeros(1), 0.1 * np.ones(1))} if cls is HJDDPG else {}
        model = make(cls, seed=3, **noise)
        model.learn(150)
        obs = observations(cls)
        runs.append((parameters(model), model.replay_buffer, model.predict(obs, deterministic=True)[0]))
    assert th.equal(runs[0][0], runs[1][0])
    for name in ("observations", "actions", "margins", "next_margins"):
        np.testing.assert_array_equal(getattr(runs[0][1], name), getattr(runs[1][1], name))
    np.testing.assert_array_equal(runs[0][2], runs[1][2])
    other = make(cls, seed=4)
    other.learn(150)
    assert not th.equal(parameters(other), runs[0][0])


# ---------------------------------------------------------------------------------------------- logger
@pytest.mark.parametrize("cls", MODELS)
def test_logger_writes_every_format(cls, tmp_path, capsys):
    model = make(cls, env=margin_env(cls, ep_length=20), margin="info", learning_starts=20, verbose=1)
    model.set_logger(configure(str(tmp_path / "log"), ["stdout", "csv", "json", "tensorboard"]))
    model.learn(100, log_interval=1)
    expected = {
        "time/total_timesteps",
        "time/episodes",
        "rollout/ep_rew_mean",
        "train/learning_rate",
        "train/n_updates",
        "train/gamma",
        "train/critic_loss",
        "train/unsafe_fraction",
        "train/unsafe_next_fraction",
    } | ({"rollout/exploration_rate", "train/loss"} if cls is HJDQN else {"train/actor_loss"})
    lines = (tmp_path / "log" / "progress.json").read_text().splitlines()
    rows = [json.loads(line) for line in lines]
    assert len(rows) == 5  # one per episode (log_interval=1)
    assert expected <= set(rows[-1]) and 0 < rows[-1]["train/n_updates"] <= model._n_updates
    assert [row["time/total_timesteps"] for row in rows] == [20, 40, 60, 80, 100]
    header = (tmp_path / "log" / "progress.csv").read_text().splitlines()[0].split(",")
    assert expected <= set(header)
    assert list((tmp_path / "log").glob("events.out.tfevents.*"))
    assert "unsafe_fraction" in capsys.readouterr().out


@pytest.mark.parametrize("cls", MODELS)
def test_tensorboard_log_folder(cls, tmp_path):
    model = make(cls, env=margin_env(cls), margin="info", learning_starts=20, tensorboard_log=str(tmp_path))
    model.learn(40, tb_log_name="run")
    model.learn(40, tb_log_name="run", reset_num_timesteps=False)
    assert [p.name for p in tmp_path.iterdir()] == ["run_1"]
    assert list((tmp_path / "run_1").glob("events.out.tfevents.*"))


# ---------------------------------------------------------------------------------------------- margins under VecNormalize
@pytest.mark.parametrize("cls", MODELS)
def test_callable_margin_sees_the_original_observations_under_vec_normalize(cls):
    seen = []

    def first_entry(obs, info):
        seen.append(obs)
        return float(obs[0])

    env = VecNormalize(make_vec_env(ENV_ID[cls], n_envs=2, seed=0), norm_reward=False)
    model = make(cls, env=env, margin=first_entry, learning_starts=10_000)
    model.learn(120)
    buffer, n = model.replay_buffer, model.replay_buffer.pos
    # the buffer keeps the original observations (SB3), and the margins are those of these observations
    np.testing.assert_allclose(buffer.margins[:n], buffer.observations[:n, :, 0], atol=1e-5)
    np.testing.assert_allclose(buffer.next_margins[:n], buffer.next_observations[:n, :, 0], atol=1e-5)
    assert len(seen) >= 2 * n and not np.allclose(
        buffer.observations[:n, :, 0], env.normalize_obs(buffer.observations[:n])[..., 0]
    )
    if cls is HJDQN:  # CartPole episodes end within 120 steps: the terminal states' margins are included
        assert buffer.dones[:n].any()


# ---------------------------------------------------------------------------------------------- what the HJ target refuses
@pytest.mark.parametrize("cls", MODELS)
def test_her_is_refused(cls):
    env = BitFlippingEnv(n_bits=4, continuous=cls is HJDDPG, max_steps=4)
    with pytest.raises(ValueError, match="replay_buffer_class=HerReplayBuffer is not supported: HER relabels goals"):
        cls("MultiInputPolicy", env, margin="reward", replay_buffer_class=HerReplayBuffer, device="cpu")


@pytest.mark.parametrize("cls", MODELS)
@pytest.mark.parametrize(
    "kwargs",
    [
        {"n_steps": 3},
        {"replay_buffer_kwargs": {"n_steps": 3}},
        {"replay_buffer_class": NStepReplayBuffer, "replay_buffer_kwargs": {"n_steps": 3, "gamma": 0.99}},
        {"replay_buffer_class": NStepReplayBuffer},
    ],
)
def test_n_step_returns_are_refused(cls, kwargs):
    with pytest.raises(ValueError, match="one-step"):
        make(cls, **kwargs)
