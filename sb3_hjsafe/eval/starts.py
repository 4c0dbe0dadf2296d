"""Recoverable test starts for the Dubins car: episodes that a perfect filter can finish without a violation.

A start inside the true backward reachable set fails whatever the filter does, so a filter's violation ratio
measured over such starts has a ceiling above zero (the oracle shield keeps their violations). Evaluating on
starts outside the true BRS measures every filter against a reachable ceiling: the oracle keeps none.

    >>> import gymnasium as gym, sb3_hjsafe
    >>> from sb3_hjsafe.eval.starts import RecoverableStarts
    >>> env = RecoverableStarts(gym.make("sb3_hjsafe/DubinsCar-v0", terminate_on_failure=False))  # doctest: +SKIP
    >>> obs, info = env.reset(seed=10_000)  # doctest: +SKIP
    >>> info["start_value"] >= 0  # doctest: +SKIP
    True
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from sb3_hjsafe.envs.dubins import DubinsCarEnv
from sb3_hjsafe.eval.brs import DubinsBRS, solve_dubins_brs


class RecoverableStarts(gym.Wrapper):
    """Draw each episode's start from the env's own start distribution, redrawn while it lies in the true BRS.

    ``reset(seed=s)`` seeds the car's random generator as usual and takes its start; while the true value there
    (``truth.value_at``, the grid solver's undiscounted reach-avoid value) is below ``min_value``, the car is reset
    again from the same generator. The starts are therefore deterministic per seed, and a seed whose ordinary start
    is recoverable keeps it: the all-starts and recoverable-starts test sets share those episodes.
    ``info["start_value"]`` holds the true value of the start and ``info["start_redraws"]`` how many starts were
    drawn and refused. A start passed as ``options["state"]`` is taken as it is (and its value reported).

    :param env: a (single) ``sb3_hjsafe`` Dubins car, discrete or continuous, possibly wrapped.
    :param truth: the true values of its geometry (default: solved now with :func:`solve_dubins_brs`).
    :param min_value: the smallest true value a start may have; ``0`` is the BRS boundary, a positive value keeps
        starts that far outside it.
    :param max_draws: give up (with an error naming the settings) after this many refused starts for one seed.
    """

    def __init__(self, env: gym.Env, truth: DubinsBRS | None = None, min_value: float = 0.0, max_draws: int = 1_000) -> None:
        super().__init__(env)
        car = env.unwrapped
        if not isinstance(car, DubinsCarEnv):
            raise TypeError(f"RecoverableStarts needs an sb3_hjsafe Dubins car, got {type(car).__name__}")
        if not np.isfinite(min_value):
            raise ValueError(f"min_value must be a finite number, got {min_value!r}")
        if isinstance(max_draws, bool) or not isinstance(max_draws, int) or max_draws < 1:
            raise ValueError(f"max_draws must be an int >= 1, got {max_draws!r}")
        self.car: DubinsCarEnv = car
        self.truth = truth if truth is not None else solve_dubins_brs(car)
        self.min_value, self.max_draws = float(min_value), max_draws

    def start_value(self) -> float:
        """The true safety value of the car's current state."""
        return float(self.truth.value_at(self.car.state))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        redraws = 0
        if not (options and "state" in options):
            while self.start_value() < self.min_value:
                if redraws == self.max_draws:
                    raise RuntimeError(
                        f"no start with true value >= {self.min_value} in {self.max_draws} draws (seed {seed}): lower "
                        "min_value, or widen the env's start distribution (start_box, start_clearance)"
                    )
                redraws += 1
                obs, info = self.env.reset()  # the same generator: deterministic per seed
        return obs, {**info, "start_value": self.start_value(), "start_redraws": redraws}
