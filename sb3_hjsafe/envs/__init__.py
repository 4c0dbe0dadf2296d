"""Environments with safety signals (``info["margin"]``, ``"failure"``, ``"success"``) and their reference controllers."""

from __future__ import annotations

import difflib
import importlib
import os
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym

from sb3_hjsafe.common.utils import import_user_module
from sb3_hjsafe.envs.dubins import DubinsCarEnv, DubinsConfig
from sb3_hjsafe.envs.nominal import DubinsPID

#: env id -> (entry point, default kwargs, max episode steps)
ENV_SPECS: dict[str, tuple[str, dict, int]] = {
    "sb3_hjsafe/DubinsCar-v0": ("sb3_hjsafe.envs.dubins:DubinsCarEnv", {"continuous": False}, 500),
    "sb3_hjsafe/DubinsCarContinuous-v0": ("sb3_hjsafe.envs.dubins:DubinsCarEnv", {"continuous": True}, 500),
    # highway-env (the [highway] extra) is imported when one of these is made, not on registration
    "sb3_hjsafe/HighwayFollow-v0": ("sb3_hjsafe.envs.highway_follow:HighwayFollowEnv", {"continuous": False}, 200),
    "sb3_hjsafe/HighwayFollowContinuous-v0": ("sb3_hjsafe.envs.highway_follow:HighwayFollowEnv", {"continuous": True}, 200),
    # PyBullet (the [bullet] extra) likewise
    "sb3_hjsafe/BulletCarGoal-v0": ("sb3_hjsafe.envs.bullet_car_goal:BulletCarGoalEnv", {"continuous": False}, 300),
    "sb3_hjsafe/BulletCarGoalContinuous-v0": ("sb3_hjsafe.envs.bullet_car_goal:BulletCarGoalEnv", {"continuous": True}, 300),
    # the privileged goal state alone, no camera: what a nominal agent that ignores hazards is trained on
    "sb3_hjsafe/BulletCarGoalState-v0": (
        "sb3_hjsafe.envs.bullet_car_goal:BulletCarGoalEnv",
        {"continuous": False, "obs_keys": ("state",)},
        300,
    ),
    # ManiSkill (the [maniskill] extra; its renderer needs Vulkan: sb3_hjsafe.envs.software_vulkan)
    "sb3_hjsafe/G1PlaceAppleInBowl-v0": ("sb3_hjsafe.envs.maniskill_apple:G1PlaceAppleInBowlEnv", {}, 100),
    # ManiSkill's privileged state alone, no camera: what a state-based nominal policy is trained on
    "sb3_hjsafe/G1PlaceAppleInBowlState-v0": (
        "sb3_hjsafe.envs.maniskill_apple:G1PlaceAppleInBowlEnv",
        {"obs_keys": ("state",)},
        100,
    ),
}

#: each environment's reference controller (``"module:Class"``, made as ``Class(env)``; SB3's ``predict``), by entry point
REFERENCE_CONTROLLERS: dict[str, str] = {
    "sb3_hjsafe.envs.dubins:DubinsCarEnv": "sb3_hjsafe.envs.nominal:DubinsPID",
    "sb3_hjsafe.envs.highway_follow:HighwayFollowEnv": "sb3_hjsafe.envs.highway_follow:FollowPID",
    "sb3_hjsafe.envs.bullet_car_goal:BulletCarGoalEnv": "sb3_hjsafe.envs.bullet_car_goal:GoalSeeker",
    "sb3_hjsafe.envs.maniskill_apple:G1PlaceAppleInBowlEnv": "sb3_hjsafe.envs.maniskill_apple:PickAndPlaceScript",
}


def register_envs() -> None:
    """Register every environment with gymnasium; safe to call many times."""
    for env_id, (entry_point, kwargs, max_steps) in ENV_SPECS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=entry_point, kwargs=kwargs, max_episode_steps=max_steps)


def import_env_packages(packages: Sequence[str]) -> dict[str, str]:
    """Import the packages that register environments (as rl-zoo3's ``--gym-packages``): ``highway_env``, ...

    Modules in the current folder are found too, as ``python -m`` finds them (a console script does not put the
    current folder on ``sys.path``).

    :param packages: module names.
    :return: each package's name -> the file it was imported from (``"built-in"`` for one without a file).
    """
    imported = {}
    for package in packages:
        try:
            module = import_user_module(package)
        except ImportError as error:
            raise ValueError(
                f"cannot import the environment package {package!r} ({type(error).__name__}: {error}); it must be "
                f"installed, in the current folder ({os.getcwd()}) or on PYTHONPATH"
            ) from error
        imported[package] = str(getattr(module, "__file__", None) or "built-in")
    return imported


#: the spaces SB3's VecEnvs and buffers hold, alone or as the values of a ``Dict`` observation
BATCHABLE_SPACES = (gym.spaces.Box, gym.spaces.Discrete, gym.spaces.MultiDiscrete, gym.spaces.MultiBinary)


def check_observation_space(space: gym.Space, env_id: str) -> None:
    """Refuse, naming the key and the fix, an observation space that SB3 cannot batch (before its VecEnv fails on it).

    :param space: the env's observation space.
    :param env_id: the env's id, for the message.
    :raises ValueError: a ``Text``, ``Graph``, ``Sequence``, nested ``Dict`` or ``Tuple`` space, or a ``Dict`` holding one.
    """
    named = dict(space.spaces) if isinstance(space, gym.spaces.Dict) else {None: space}
    for key, subspace in named.items():
        if isinstance(subspace, BATCHABLE_SPACES):
            continue
        kind = type(subspace).__name__
        valid = [cls.__name__ for cls in BATCHABLE_SPACES]
        if key is None:
            raise ValueError(
                f"the observations of {env_id} are a {kind} space ({subspace}), which Stable-Baselines3 cannot batch "
                f"(it holds {valid}, or a Dict of them): wrap the env in an ObservationWrapper that encodes them as a "
                "Box (env_wrapper in the config)"
            )
        kept = [k for k, s in named.items() if isinstance(s, BATCHABLE_SPACES)]
        raise ValueError(
            f"observation key {key!r} of {env_id} is a {kind} space ({subspace}), which Stable-Baselines3's VecEnvs "
            f"cannot batch (they hold {valid}): drop it with gymnasium.wrappers.FilterObservation (config: "
            f"env_wrapper: {{gymnasium.wrappers.FilterObservation: {{filter_keys: {kept}}}}}), or encode it as a Box "
            "with an ObservationWrapper of your own"
        )


def check_env_id(env_id: str, packages: Sequence[str] = ()) -> str:
    """Return ``env_id`` if gymnasium knows it, else raise a ``ValueError`` with the closest registered ids.

    ``env_id`` may name the module that registers it, as ``gym.make`` accepts: ``"highway_env:highway-fast-v0"``.

    :param env_id: a gymnasium id, optionally ``"module:id"``.
    :param packages: modules to import first (they register their environments on import).
    """
    import_env_packages(packages)
    module, _, name = env_id.rpartition(":")
    if module:
        import_env_packages([module])
    if name in gym.registry:
        return env_id
    ours = list(ENV_SPECS)
    close = difflib.get_close_matches(name, list(gym.registry), n=3, cutoff=0.5)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise ValueError(
        f"unknown environment id {env_id!r}.{hint} This package provides {ours}; an id of another package needs "
        "that package imported: --gym-packages <module> (or write the id as '<module>:<id>')"
    )


def observation_options(env_id: str) -> tuple[str, ...]:
    """The env options that decide what an agent sees (``observation_options`` of the env class; ``()`` if none).

    :param env_id: a registered gymnasium id, optionally ``"module:id"``.
    """
    spec = gym.spec(env_id.rpartition(":")[2])
    entry = spec.entry_point
    creator = gym.envs.registration.load_env_creator(entry) if isinstance(entry, str) else entry
    return tuple(getattr(creator, "observation_options", ()))


def reference_controller(env_id: str) -> Callable[[gym.Env], Any]:
    """The reference controller class of a registered env (``Class(env)`` drives it), by the env's entry point.

    :param env_id: a registered gymnasium id, optionally ``"module:id"``.
    """
    entry = gym.spec(env_id.rpartition(":")[2]).entry_point
    if entry not in REFERENCE_CONTROLLERS:
        known = sorted(name for name, (point, _, _) in ENV_SPECS.items() if point in REFERENCE_CONTROLLERS)
        raise ValueError(
            f"{env_id} has no reference controller (the package has one for {known}); use a trained agent instead "
            "(any object with SB3's predict, e.g. a saved PPO)"
        )
    module, _, name = REFERENCE_CONTROLLERS[str(entry)].partition(":")
    return getattr(importlib.import_module(module), name)  # type: ignore[no-any-return]


def is_package_env(env_id: str) -> bool:
    """Whether ``env_id`` is one of this package's environments (they take ``terminate_on_failure`` and the like)."""
    return env_id.rpartition(":")[2] in ENV_SPECS


__all__ = [
    "ENV_SPECS",
    "REFERENCE_CONTROLLERS",
    "DubinsCarEnv",
    "DubinsConfig",
    "DubinsPID",
    "check_env_id",
    "import_env_packages",
    "is_package_env",
    "observation_options",
    "reference_controller",
    "register_envs",
]
