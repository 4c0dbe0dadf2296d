"""Episodes that start where a reference controller has driven the env: HJ training near the states a shield meets.

A shield takes over from a nominal policy in the states that policy reaches; in a long task (carrying an apple over
a bowl after 40 steps of reaching and grasping) random exploration from the reset state rarely gets there. This
wrapper rolls the env's reference controller (or any SB3-style policy) in for a random number of steps at each
reset and hands over the state it reached, so that every transition the learner stores is its own.

>>> env = ReferenceRollIn(gym.make("sb3_hjsafe/G1PlaceAppleInBowl-v0"), max_steps=70)  # doctest: +SKIP
"""

from __future__ import annotations

import importlib
from typing import Any

import gymnasium as gym


class ReferenceRollIn(gym.Wrapper):
    """Start each episode after ``k`` steps of a controller, ``k`` drawn uniformly from ``[min_steps, max_steps]``.

    Steps of the roll-in count towards the env's own time limit (wrap outside ``TimeLimit``, as ``gym.make`` and
    rl-zoo3's ``env_wrapper`` do), so the learner's episodes are the rest of the task's. An episode that ends during
    the roll-in is reset again and handed over at its start.

    :param env: the environment.
    :param max_steps: the most roll-in steps.
    :param min_steps: the fewest roll-in steps.
    :param controller: ``"module:Class"`` of a controller made as ``Class(env)`` with SB3's ``predict``;
        ``"random"``: uniform draws of the action space (seeded with the wrapper's ``reset(seed=...)``), random
        starts for any environment; default: the package's reference controller of the env
        (``sb3_hjsafe.envs.REFERENCE_CONTROLLERS``).
    :param deterministic: passed to the controller's ``predict`` (noisy controllers vary their roll-ins when False).
    """

    def __init__(
        self,
        env: gym.Env,
        max_steps: int = 50,
        min_steps: int = 0,
        controller: str | None = None,
        deterministic: bool = False,
    ) -> None:
        super().__init__(env)
        for name, value in (("min_steps", min_steps), ("max_steps", max_steps)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an int >= 0, got {value!r}")
        if min_steps > max_steps:
            raise ValueError(f"min_steps ({min_steps}) must not exceed max_steps ({max_steps})")
        self.min_steps, self.max_steps, self.deterministic = min_steps, max_steps, deterministic
        self.controller = RandomActions(self) if controller == "random" else _controller_class(env, controller)(env)
        self.roll_in_steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        observation, info = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self.np_random, _ = gym.utils.seeding.np_random(seed)
        steps = int(self.np_random.integers(self.min_steps, self.max_steps + 1))
        self.roll_in_steps = 0
        for _ in range(steps):
            action, _ = self.controller.predict(observation, deterministic=self.deterministic)
            observation, _, terminated, truncated, info = self.env.step(action)
            self.roll_in_steps += 1
            if terminated or truncated:
                observation, info = self.env.reset()
                self.roll_in_steps = 0
                break
        return observation, info


class RandomActions:
    """Uniform draws of ``wrapper``'s action space, from the wrapper's own generator (``reset(seed=...)`` seeds it):
    the roll-in of ``controller="random"``."""

    def __init__(self, wrapper: gym.Wrapper) -> None:
        space = wrapper.action_space
        if not (isinstance(space, gym.spaces.Discrete) or (isinstance(space, gym.spaces.Box) and space.is_bounded())):
            raise ValueError(f"controller='random' draws Discrete or bounded Box actions; this env's are {space}")
        self.wrapper, self.space = wrapper, space

    def predict(self, observation: Any, deterministic: bool = False) -> tuple[Any, None]:
        rng = self.wrapper.np_random
        if isinstance(self.space, gym.spaces.Discrete):
            return int(self.space.start + rng.integers(self.space.n)), None
        return rng.uniform(self.space.low, self.space.high).astype(self.space.dtype), None


def _controller_class(env: gym.Env, controller: str | None) -> Any:
    if controller is None:
        from sb3_hjsafe.envs import REFERENCE_CONTROLLERS

        base = type(env.unwrapped)
        entry = f"{base.__module__}:{base.__name__}"
        if entry not in REFERENCE_CONTROLLERS:
            raise ValueError(
                f"{base.__name__} has no reference controller in this package (it has one for "
                f"{sorted(REFERENCE_CONTROLLERS)}); pass controller='module:Class', or 'random' for random starts"
            )
        controller = REFERENCE_CONTROLLERS[entry]
    module, _, name = controller.partition(":")
    if not module or not name:
        raise ValueError(f"controller must be 'module:Class', got {controller!r}")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as error:
        raise ValueError(f"cannot import the controller {controller!r}: {error}") from error
