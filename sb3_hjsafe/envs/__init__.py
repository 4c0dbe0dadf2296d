"""Environments with safety signals (``info["margin"]``, ``"failure"``, ``"success"``) and their reference controllers."""

from __future__ import annotations

import difflib

import gymnasium as gym

from sb3_hjsafe.envs.dubins import DubinsCarEnv, DubinsConfig
from sb3_hjsafe.envs.nominal import DubinsPID

#: env id -> (entry point, default kwargs, max episode steps)
ENV_SPECS: dict[str, tuple[str, dict, int]] = {
    "sb3_hjsafe/DubinsCar-v0": ("sb3_hjsafe.envs.dubins:DubinsCarEnv", {"continuous": False}, 500),
    "sb3_hjsafe/DubinsCarContinuous-v0": ("sb3_hjsafe.envs.dubins:DubinsCarEnv", {"continuous": True}, 500),
}


def register_envs() -> None:
    """Register every environment with gymnasium; safe to call many times."""
    for env_id, (entry_point, kwargs, max_steps) in ENV_SPECS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=entry_point, kwargs=kwargs, max_episode_steps=max_steps)


def check_env_id(env_id: str) -> str:
    """Return ``env_id`` if gymnasium knows it, else raise a ``ValueError`` with the closest registered ids."""
    if env_id in gym.registry:
        return env_id
    ours = list(ENV_SPECS)
    close = difflib.get_close_matches(env_id, list(gym.registry), n=3, cutoff=0.5)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise ValueError(f"unknown environment id {env_id!r}.{hint} This package provides {ours}.")


__all__ = ["ENV_SPECS", "DubinsCarEnv", "DubinsConfig", "DubinsPID", "check_env_id", "register_envs"]
