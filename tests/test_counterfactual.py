"""Counterfactual actions: the outcomes of the actions not taken, from copies of the simulator, stored by HJDQN."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import VecNormalize

import sb3_hjsafe  # noqa: F401  (registers the envs)
from sb3_hjsafe import HJDQN
from sb3_hjsafe.hj.buffers import MarginReplayBuffer
from sb3_hjsafe.hj.compact_buffers import CompactMarginReplayBuffer
from sb3_hjsafe.hj.counterfactual import action_gap_loss, widened_gaps
from sb3_hjsafe.wrappers.counterfactual import CounterfactualActions


def cart_margin(obs: np.ndarray, info: dict) -> float:
    """CartPole's own failure bound on the cart position: ``h = 2.4 - |x|``."""
    return float(2.4 - abs(obs[0]))


@pytest.mark.parametrize("env_id", ["sb3_hjsafe/DubinsCar-v0", "CartPole-v1"])
def test_counterfactuals_are_what_each_other_action_would_have_done(env_id):
    actions = [0, 1, 1, 0, 1, 0, 0, 1]
    wrapped = CounterfactualActions(gym.make(env_id))
    wrapped.reset(seed=3)
    for t, action in enumerate(actions):
        obs, _, terminated, truncated, info = wrapped.step(action)
        n = wrapped.action_space.n
        assert [o["action"] for o in info["counterfactuals"]] == [a for a in range(n) if a != action]
        for outcome in info["counterfactuals"]:
            replay = gym.make(env_id)  # the same history, then the other action
            replay.reset(seed=3)
            for earlier in actions[:t]:
                replay.step(earlier)
            expected, reward, *_ = replay.step(outcome["action"])
            np.testing.assert_array_equal(outcome["observation"], expected)
            assert outcome["reward"] == pytest.approx(float(reward))
        if terminated or truncated:
            break
    # the real episode is the one the unwrapped env runs
    plain = gym.make(env_id)
    plain.reset(seed=3)
    for action in actions[: t + 1]:
        expected, *_ = plain.step(action)
    np.testing.assert_array_equal(obs, expected)


def test_a_monitor_below_writes_only_the_real_episodes(tmp_path):
    env = CounterfactualActions(Monitor(gym.make("CartPole-v1"), str(tmp_path / "run")))
    env.reset(seed=0)
    done, steps = False, 0
    while not done:
        _, _, terminated, truncated, _ = env.step(0)  # always left: the pole falls within a few dozen steps
        done, steps = terminated or truncated, steps + 1
    env.close()
    rows = (tmp_path / "run.monitor.csv").read_text().strip().splitlines()[2:]
    assert len(rows) == 1 and int(rows[0].split(",")[1]) == steps


def test_continuous_actions_are_refused():
    with pytest.raises(ValueError, match="Discrete"):
        CounterfactualActions(gym.make("Pendulum-v1"))


def cart_model(buffer_class, **kwargs) -> HJDQN:
    env = make_vec_env("CartPole-v1", n_envs=2, seed=0, wrapper_class=CounterfactualActions)
    return HJDQN(
        "MlpPolicy",
        env,
        margin=cart_margin,
        counterfactual_actions=True,
        replay_buffer_class=buffer_class,
        learning_starts=10_000,
        buffer_size=1_000,
        policy_kwargs={"net_arch": [16]},
        seed=0,
        **kwargs,
    )


@pytest.mark.parametrize("buffer_class", [MarginReplayBuffer, CompactMarginReplayBuffer])
def test_hjdqn_stores_every_action_of_every_state_with_its_own_next_state(buffer_class):
    model = cart_model(buffer_class)
    model.learn(64)
    buffer = model.replay_buffer
    assert buffer.pos == 32 * 2  # 32 steps of 2 envs, each step 2 rows: the other action and the real one
    pairs = buffer.observations[: buffer.pos].reshape(32, 2, 2, 4)  # (step, row, env, obs)
    np.testing.assert_array_equal(pairs[:, 0], pairs[:, 1])  # both rows of a step start from the same state
    actions = buffer.actions[: buffer.pos, :, 0].reshape(32, 2, 2)
    assert np.all(actions.sum(axis=1) == 1)  # one row with each of CartPole's two actions
    # every transition's next state is what the dynamics give for its action, and its margin is that state's
    samples = buffer.sample(256)
    twin = gym.make("CartPole-v1").unwrapped
    twin.reset(seed=0)
    for obs, action, next_obs, done, next_margin in zip(
        samples.observations.numpy(),
        samples.actions.numpy()[:, 0],
        samples.next_observations.numpy(),
        samples.dones.numpy()[:, 0],
        samples.next_margins.numpy()[:, 0],
        strict=True,
    ):
        twin.state, twin.steps_beyond_terminated = obs.astype(np.float64), None
        expected, _, terminated, _, _ = twin.step(int(action))
        np.testing.assert_allclose(next_obs, expected, atol=1e-5)
        assert bool(done) == terminated
        assert next_margin == pytest.approx(cart_margin(next_obs, {}), abs=1e-5)


def test_the_compact_buffer_samples_what_the_plain_one_holds():
    """Frozen-backbone latents on the Dubins car: the compact buffer chains each step past its counterfactual rows."""
    samples = []
    for buffer_class in (MarginReplayBuffer, CompactMarginReplayBuffer):
        th.manual_seed(1)  # the backbone is built before SB3 seeds torch: the same weights for both
        env = make_vec_env(
            "sb3_hjsafe/DubinsCar-v0", n_envs=2, seed=1, wrapper_class=CounterfactualActions, env_kwargs={"image_size": 32}
        )
        model = HJDQN(
            "CnnPolicy",
            env,
            backbone="scratch_cnn",
            backbone_kwargs={"size": "tiny", "image_size": 32},
            counterfactual_actions=True,
            replay_buffer_class=buffer_class,
            learning_starts=10_000,
            buffer_size=600,
            seed=1,
        )
        model.learn(120)
        assert model.replay_buffer.pos == 60 * 3
        np.random.seed(5)
        samples.append(model.replay_buffer.sample(128))
    plain, compact = samples
    for field in ("observations", "actions", "next_observations", "dones", "margins", "next_margins"):
        np.testing.assert_array_equal(getattr(plain, field).numpy(), getattr(compact, field).numpy(), err_msg=field)


def test_an_env_without_the_wrapper_is_refused_by_name():
    env = make_vec_env("CartPole-v1", n_envs=1, seed=0)
    model = HJDQN("MlpPolicy", env, margin=cart_margin, counterfactual_actions=True, learning_starts=10_000)
    with pytest.raises(ValueError, match="CounterfactualActions"):
        model.learn(5)


def test_wrappers_the_counterfactual_observations_cannot_follow_are_refused():
    env = VecNormalize(make_vec_env("CartPole-v1", n_envs=1, seed=0, wrapper_class=CounterfactualActions))
    model = HJDQN("MlpPolicy", env, margin=cart_margin, counterfactual_actions=True, learning_starts=10_000)
    with pytest.raises(ValueError, match="VecNormalize"):
        model.learn(5)


def test_counterfactual_actions_must_be_a_bool():
    with pytest.raises(ValueError, match="counterfactual_actions"):
        HJDQN("MlpPolicy", "CartPole-v1", margin=cart_margin, counterfactual_actions="yes")


def test_the_option_is_saved_and_training_goes_on_after_loading(tmp_path):
    model = cart_model(MarginReplayBuffer, train_freq=1, gradient_steps=1)
    model.learning_starts = 20
    model.learn(40)
    model.save(tmp_path / "model")
    loaded = HJDQN.load(tmp_path / "model", env=model.get_env(), margin=cart_margin)
    assert loaded.counterfactual_actions is True
    loaded.learn(20, reset_num_timesteps=False)  # a fresh buffer (not saved here): 10 steps of 2 envs, 2 rows each
    assert loaded.replay_buffer.pos == 20


def test_the_gap_loss_compares_the_centred_values_of_each_state():
    values = th.tensor([[1.0], [2.0], [3.0], [0.0], [0.0], [0.0]])
    targets = th.tensor([[1.0], [1.0], [4.0], [5.0], [5.0], [5.0]])  # second state: same value shift for all actions
    loss = action_gap_loss(values, targets, th.tensor([[0], [1], [2], [2], [0], [1]]), 3)
    assert loss.item() == pytest.approx((0 + 1 + 1 + 0 + 0 + 0) / 6)  # centred: [-1, 0, 1] vs [-1, -1, 2]; [0]*3 vs [0]*3
    with pytest.raises(ValueError, match="each action once"):
        action_gap_loss(values, targets, th.tensor([[0], [0], [2], [2], [0], [1]]), 3)


@pytest.mark.parametrize("buffer_class", [MarginReplayBuffer, CompactMarginReplayBuffer])
def test_sampled_groups_are_one_state_with_every_action(buffer_class):
    model = cart_model(buffer_class)
    model.learn(64)
    samples = model.replay_buffer.sample_groups(20, 2)
    observations = samples.observations.numpy().reshape(20, 2, 4)
    np.testing.assert_array_equal(observations[:, 0], observations[:, 1])
    assert np.all(np.sort(samples.actions.numpy().reshape(20, 2), axis=1) == [0, 1])
    with pytest.raises(ValueError, match="multiples of 3"):
        model.replay_buffer.sample_groups(4, 3)


def test_hjdqn_fits_the_gaps_with_its_own_loss():
    model = cart_model(MarginReplayBuffer, action_gap_weight=5.0, train_freq=1, gradient_steps=1, batch_size=16)
    model.learning_starts = 20
    model.learn(100)
    gap = model.logger.name_to_value.get("train/action_gap_loss")
    assert model._n_updates > 0 and gap is not None and np.isfinite(gap)


def test_the_gap_loss_needs_counterfactual_actions_and_whole_states():
    with pytest.raises(ValueError, match="counterfactual_actions=True"):
        HJDQN("MlpPolicy", "CartPole-v1", margin=cart_margin, action_gap_weight=1.0)
    with pytest.raises(ValueError, match="action_gap_weight"):
        HJDQN("MlpPolicy", "CartPole-v1", margin=cart_margin, action_gap_weight=-1.0)
    env = make_vec_env("CartPole-v1", n_envs=1, seed=0, wrapper_class=CounterfactualActions)
    model = HJDQN("MlpPolicy", env, margin=cart_margin, counterfactual_actions=True, action_gap_weight=1.0, buffer_size=1001)
    with pytest.raises(ValueError, match="multiple of 2"):
        model.learn(5)


def test_widened_gaps_are_advantage_learnings_fixed_point_of_each_state():
    targets = th.tensor([[0.5], [0.25], [0.375], [1.0], [0.75], [0.75]])
    widened = widened_gaps(targets, th.tensor([[2], [0], [1], [0], [1], [2]]), 3, alpha=0.5)
    # each state's best target stays, every gap to it doubles (1 / (1 - 0.5)), whatever the order of the rows
    np.testing.assert_allclose(widened.numpy().ravel(), [0.5, 0.0, 0.25, 1.0, 0.5, 0.5])


def test_counterfactual_advantage_trains_on_whole_states_and_needs_its_parts():
    model = cart_model(
        MarginReplayBuffer,
        advantage_learning=0.5,
        counterfactual_advantage=True,
        train_freq=1,
        gradient_steps=1,
        batch_size=16,
    )
    assert model.samples_whole_states
    model.learning_starts = 20
    model.learn(100)
    assert model._n_updates > 0 and np.isfinite(model.logger.name_to_value["train/loss"])
    with pytest.raises(ValueError, match="advantage_learning > 0"):
        HJDQN("MlpPolicy", "CartPole-v1", margin=cart_margin, counterfactual_actions=True, counterfactual_advantage=True)
    with pytest.raises(ValueError, match="counterfactual_actions=True"):
        HJDQN("MlpPolicy", "CartPole-v1", margin=cart_margin, advantage_learning=0.5, counterfactual_advantage=True)


def test_a_buffer_that_would_take_truncations_for_terminations_is_refused():
    env = make_vec_env("CartPole-v1", n_envs=1, seed=0, wrapper_class=CounterfactualActions)
    model = HJDQN(
        "MlpPolicy",
        env,
        margin=cart_margin,
        counterfactual_actions=True,
        learning_starts=10_000,
        replay_buffer_kwargs={"handle_timeout_termination": False},
    )
    with pytest.raises(ValueError, match="handle_timeout_termination"):
        model.learn(5)
