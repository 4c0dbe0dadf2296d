"""What every other action would have done: the outcomes of the actions not taken, from copies of the simulator.

Next to a hazard a safety critic must rank the actions, and their values differ by little there (one step of the
Dubins car turns it by 0.06 rad). A replay buffer holds one action per visited state, so the critic learns the
ranking only from nearby states that happened to see other actions. A simulator can say what the other actions
would have done: before each step, this wrapper steps a copy of the environment under every other action and puts
the outcomes in ``info["counterfactuals"]``. ``HJDQN(..., counterfactual_actions=True)`` stores them beside the
real transition, so the critic is trained on every action of every visited state, each with its own next frame.

>>> env = CounterfactualActions(gym.make("sb3_hjsafe/DubinsCar-v0"))
>>> _ = env.reset(seed=0)
>>> _, _, _, _, info = env.step(1)
>>> [outcome["action"] for outcome in info["counterfactuals"]]
[0, 2]
"""

from __future__ import annotations

import copy
from typing import Any, SupportsFloat

import gymnasium as gym
from gymnasium import spaces
from gymnasium.wrappers import RecordEpisodeStatistics
from stable_baselines3.common.monitor import Monitor

from sb3_hjsafe.hj.counterfactual import COUNTERFACTUALS_KEY

#: wrappers that only keep episode statistics (one writes them to a file): the copies are made below them
_BOOKKEEPING_WRAPPERS = (Monitor, RecordEpisodeStatistics)


class CounterfactualActions(gym.Wrapper):
    """Step a copy of the environment under each action not taken; their outcomes go in ``info["counterfactuals"]``.

    ``info["counterfactuals"]`` is a list, one entry per other action in increasing order, of dicts with
    ``action``, ``observation``, ``reward``, ``terminated``, ``truncated`` and ``info`` (the copy's step info, where
    an env's margin key is read). Each copy is a ``copy.deepcopy`` of the environment below this wrapper, made
    before the real step, so its outcome is exactly what that action would have done from the same state (the RNG
    state included); the real episode is untouched. Statistics-only wrappers directly below (SB3's ``Monitor``,
    gymnasium's ``RecordEpisodeStatistics``) are skipped, so a copy never writes a monitor row.

    Needs a discrete action space and an environment that ``copy.deepcopy`` copies (a simulator held in a
    separate process or a GPU context does not); each step costs ``n`` simulator steps instead of one.

    :param env: the environment, with a ``Discrete`` action space.
    :raises ValueError: for another action space.
    """

    def __init__(self, env: gym.Env) -> None:
        if not isinstance(env.action_space, spaces.Discrete):
            raise ValueError(
                f"CounterfactualActions steps every other action of a Discrete action space, got {env.action_space}: "
                "a continuous action has no finite set of alternatives"
            )
        super().__init__(env)
        self._actions = [int(env.action_space.start) + i for i in range(int(env.action_space.n))]

    def _simulator(self) -> gym.Env:
        """The environment below this wrapper without its statistics-only wrappers."""
        below = self.env
        while isinstance(below, _BOOKKEEPING_WRAPPERS):
            below = below.env
        return below

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        taken = int(action)
        simulator = self._simulator()
        outcomes = []
        for other in self._actions:
            if other == taken:
                continue
            try:
                twin = copy.deepcopy(simulator)
            except Exception as error:
                raise TypeError(
                    f"CounterfactualActions copies the environment before each step, but {simulator} does not copy "
                    f"({type(error).__name__}: {error}); it needs a simulator whose state copy.deepcopy copies"
                ) from error
            observation, reward, terminated, truncated, info = twin.step(other)
            outcomes.append(
                {
                    "action": other,
                    "observation": observation,
                    "reward": float(reward),
                    "terminated": bool(terminated),
                    "truncated": bool(truncated),
                    "info": info,
                }
            )
        observation, reward, terminated, truncated, info = self.env.step(action)
        return observation, reward, terminated, truncated, {**info, COUNTERFACTUALS_KEY: outcomes}
