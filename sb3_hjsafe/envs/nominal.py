"""Reference (nominal) controllers with Stable-Baselines3's ``predict`` signature, so they are shielded like agents."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from sb3_hjsafe.envs.dubins import DISCRETE_TURNS, DubinsCarEnv, wrap_angle


class DubinsPID:
    """The paper's reference controller: a PID on the heading error toward the goal that ignores the hazards.

    The controller needs the car's true state, as in the paper. It reads it from the ``"proprio"`` entry of a
    ``Dict`` observation when there is one, else from the environment it is bound to (a ``gym.Env`` or a
    ``VecEnv`` of Dubins cars), so that it can drive image-only environments.

    >>> import gymnasium as gym, sb3_hjsafe
    >>> env = gym.make("sb3_hjsafe/DubinsCar-v0")
    >>> pid = DubinsPID(env)
    >>> obs, _ = env.reset(seed=1)
    >>> action, _ = pid.predict(obs)

    :param env: the environment whose state is read when observations carry no proprioception.
    :param kp: proportional gain on the heading error (rad -> turn command).
    :param ki: integral gain.
    :param kd: derivative gain.
    """

    def __init__(self, env: gym.Env | VecEnv | None = None, kp: float = 2.0, ki: float = 0.0, kd: float = 0.1) -> None:
        self.env = env
        self.kp, self.ki, self.kd = kp, ki, kd
        template = _dubins_of(env) if env is not None else DubinsCarEnv()
        self.dt = template.config.dt
        self.goal = np.asarray(template.config.goal, dtype=np.float64)
        self.continuous = template.continuous
        self._integral = np.zeros(0)
        self._previous_error = np.zeros(0)

    def predict(
        self,
        observation: Any,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Turn command(s) for one observation or a batch, as SB3's ``BasePolicy.predict``."""
        states, vectorized = self._car_states(observation)
        n = len(states)
        if self._integral.shape != (n,):
            self._integral, self._previous_error = np.zeros(n), np.full(n, np.nan)
        if episode_start is not None:
            starts = np.asarray(episode_start, dtype=bool).reshape(-1)
            self._integral[starts], self._previous_error[starts] = 0.0, np.nan
        bearing = np.arctan2(self.goal[1] - states[:, 1], self.goal[0] - states[:, 0])
        error = wrap_angle(bearing - states[:, 2])
        derivative = np.where(np.isnan(self._previous_error), 0.0, wrap_angle(error - self._previous_error) / self.dt)
        self._integral += error * self.dt
        self._previous_error = error
        turn = np.clip(self.kp * error + self.ki * self._integral + self.kd * derivative, -1.0, 1.0)
        if self.continuous:
            actions: np.ndarray = turn.astype(np.float32)[:, None]
        else:
            actions = np.abs(turn[:, None] - DISCRETE_TURNS[None, :]).argmin(axis=1)
        return (actions if vectorized else actions[0]), state

    def reset(self) -> None:
        """Forget the integral and derivative memory (start of new episodes)."""
        self._integral, self._previous_error = np.zeros(0), np.zeros(0)

    def _car_states(self, observation: Any) -> tuple[np.ndarray, bool]:
        if isinstance(observation, dict) and "proprio" in observation:
            proprio = np.asarray(observation["proprio"], dtype=np.float64)
            return proprio.reshape(-1, 3), proprio.ndim == 2
        if self.env is None:
            raise ValueError(
                "DubinsPID needs the car's state: pass observations with a 'proprio' entry (proprio=True) "
                "or bind the controller to its environment, DubinsPID(env)"
            )
        if isinstance(self.env, VecEnv):
            return np.stack(self.env.get_attr("state")).astype(np.float64), True
        return np.asarray(self.env.unwrapped.state, dtype=np.float64)[None], False  # type: ignore[attr-defined]


def _dubins_of(env: gym.Env | VecEnv) -> DubinsCarEnv:
    base = env.unwrapped if isinstance(env, gym.Env) else None
    if isinstance(env, VecEnv):
        base = env.get_attr("unwrapped", indices=[0])[0]
    if not isinstance(base, DubinsCarEnv):
        raise TypeError(f"DubinsPID drives sb3_hjsafe Dubins cars only, got {type(base).__name__}")
    return base
