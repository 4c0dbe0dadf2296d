"""ReferenceRollIn: episodes handed over after a controller's steps, counted in the env's time limit."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sb3_hjsafe.wrappers.roll_in import ReferenceRollIn


def test_hands_over_after_the_drawn_number_of_controller_steps():
    plain = gym.make("sb3_hjsafe/DubinsCar-v0")
    plain.reset(seed=3)
    start = np.array(plain.unwrapped.state)
    env = ReferenceRollIn(gym.make("sb3_hjsafe/DubinsCar-v0"), min_steps=7, max_steps=7)
    env.reset(seed=3)
    assert env.roll_in_steps == 7
    time_limit = env.env
    assert isinstance(time_limit, gym.wrappers.TimeLimit) and time_limit._elapsed_steps == 7
    # the PID turned the car towards its goal: the car moved from where the seed put it
    assert np.linalg.norm(np.array(env.unwrapped.state)[:2] - start[:2]) > 0.05


def test_roll_in_lengths_are_drawn_in_range_and_repeat_per_seed():
    env = ReferenceRollIn(gym.make("sb3_hjsafe/DubinsCar-v0", terminate_on_failure=False), min_steps=2, max_steps=9)
    lengths = []
    for seed in range(12):
        env.reset(seed=seed)
        lengths.append(env.roll_in_steps)
    assert min(lengths) >= 2 and max(lengths) <= 9 and len(set(lengths)) > 2
    env.reset(seed=5)
    again = env.roll_in_steps
    env.reset(seed=5)
    assert env.roll_in_steps == again


def test_an_episode_that_ends_in_the_roll_in_starts_over():
    env = ReferenceRollIn(gym.make("sb3_hjsafe/DubinsCar-v0", max_episode_steps=3), min_steps=5, max_steps=5)
    env.reset(seed=0)
    assert env.roll_in_steps == 0 and env.env._elapsed_steps == 0


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="min_steps \\(5\\) must not exceed max_steps \\(2\\)"):
        ReferenceRollIn(gym.make("sb3_hjsafe/DubinsCar-v0"), min_steps=5, max_steps=2)
    with pytest.raises(ValueError, match="max_steps must be an int >= 0"):
        ReferenceRollIn(gym.make("sb3_hjsafe/DubinsCar-v0"), max_steps=-1)
    with pytest.raises(ValueError, match="CartPoleEnv has no reference controller"):
        ReferenceRollIn(gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="controller must be 'module:Class'"):
        ReferenceRollIn(gym.make("CartPole-v1"), controller="Planner")
    with pytest.raises(ValueError, match="cannot import the controller 'nowhere:Planner'"):
        ReferenceRollIn(gym.make("CartPole-v1"), controller="nowhere:Planner")


class AlwaysLeft:
    def __init__(self, env):
        self.env = env

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        return 0, state


def test_any_controller_by_name_on_another_packages_env():
    env = ReferenceRollIn(gym.make("CartPole-v1"), min_steps=4, max_steps=4, controller=f"{__name__}:AlwaysLeft")
    env.reset(seed=0)
    assert env.roll_in_steps == 4
    assert env.unwrapped.state[1] < 0  # four pushes to the left: the cart moves left


def test_random_roll_ins_start_any_env_where_a_seed_puts_it():
    for env_id in ("CartPole-v1", "MountainCarContinuous-v0"):  # Discrete and Box actions, another package's envs
        env = ReferenceRollIn(gym.make(env_id), min_steps=3, max_steps=8, controller="random")
        starts = []
        for seed in (0, 1, 0):
            env.reset(seed=seed)
            starts.append((env.roll_in_steps, np.array(env.unwrapped.state, dtype=float).round(6).tolist()))
        assert starts[0] == starts[2] and starts[0] != starts[1]  # reproducible per seed, different across seeds
        assert all(3 <= steps <= 8 for steps, _ in starts)  # no episode of either ends within 8 steps
    plain = gym.make("CartPole-v1")
    plain.action_space.seed(7)
    before = [plain.action_space.sample() for _ in range(5)]
    plain.action_space.seed(7)
    ReferenceRollIn(plain, max_steps=5, controller="random").reset(seed=0)
    assert [plain.action_space.sample() for _ in range(5)] == before  # the env's own action generator is untouched


def test_random_roll_ins_refuse_actions_they_cannot_draw():
    class Switches(gym.Wrapper):
        def __init__(self, env):
            super().__init__(env)
            self.action_space = gym.spaces.MultiBinary(2)

    with pytest.raises(ValueError, match=r"'random' draws Discrete or bounded Box actions; this env's are MultiBinary"):
        ReferenceRollIn(Switches(gym.make("CartPole-v1")), controller="random")
