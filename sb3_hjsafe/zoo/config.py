"""rl-baselines3-zoo-format hyperparameter files: ``<algo>.yml`` keyed by env id, with an optional ``default``.

Files are read with ``yaml.safe_load`` and nothing in them is evaluated: ``policy_kwargs`` and ``env_kwargs``
are mappings, schedules are written ``lin_<start>`` (linear decay to 0, as in the zoo). ``env_wrapper`` names
gymnasium wrappers as the zoo does (``module.Class``, or a list of them, each optionally ``{module.Class: kwargs}``),
applied in order to every training env.

The shipped files live in the repository's top-level ``zoo_configs/`` folder, which the wheel installs as the
package data ``sb3_hjsafe/zoo_configs/``; :func:`config_dir` finds either.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

import gymnasium as gym
import yaml
from stable_baselines3.common.utils import LinearSchedule

#: Keys the zoo reads itself; the rest go to the algorithm's constructor.
RUN_KEYS = ("n_timesteps", "policy", "n_envs", "env_kwargs", "env_wrapper", "noise_type", "noise_std")


def config_dir() -> Path:
    """The folder of the shipped hyperparameter files (``hjdqn.yml``, ``world_model.yml``, ``dubins/...``).

    An installed wheel holds them as package data (``sb3_hjsafe/zoo_configs/``); an editable install of a
    checkout reads the repository's ``zoo_configs/`` folder.

    :raises FileNotFoundError: if neither exists (an installation without its package data).
    """
    installed = Path(str(resources.files("sb3_hjsafe") / "zoo_configs"))
    checkout = Path(__file__).resolve().parents[2] / "zoo_configs"
    for folder in (installed, checkout):
        if folder.is_dir():
            return folder
    raise FileNotFoundError(
        f"the hyperparameter files of sb3_hjsafe are missing: neither {installed} (package data) nor {checkout} "
        "(a checkout) exists; reinstall the package, or pass a YAML file explicitly"
    )


def find_config(config: str | Path) -> Path:
    """A YAML file given by path: the file itself if it exists, else the shipped file of that relative name.

    ``zoo_configs/dubins/hjdqn_dinov2_cls.yml`` (a checkout's path) and ``dubins/hjdqn_dinov2_cls.yml`` both name
    the shipped file outside a checkout too.

    :raises FileNotFoundError: naming both places looked at.
    """
    path = Path(config)
    if path.is_file():
        return path
    if not path.is_absolute():
        parts = path.parts[1:] if path.parts[:1] == ("zoo_configs",) else path.parts
        shipped = config_dir().joinpath(*parts)
        if shipped.is_file():
            return shipped
        raise FileNotFoundError(f"no hyperparameter file at {path}, nor {shipped} among the shipped configs")
    raise FileNotFoundError(f"no hyperparameter file at {path}")


def config_path(algo: str, config: str | Path | None = None) -> Path:
    """The YAML file for ``algo``: ``config`` if given (see :func:`find_config`), else :func:`config_dir`'s ``<algo>.yml``."""
    return find_config(config if config is not None else config_dir() / f"{algo.lower()}.yml")


def load_hyperparameters(path: str | Path, env_id: str) -> dict[str, Any]:
    """The entry for ``env_id`` (or ``default``) of an rl-zoo-format YAML file, schedules converted."""
    try:
        table = yaml.safe_load(Path(path).read_text())
    except yaml.YAMLError as error:
        raise ValueError(f"{path} is not valid YAML: {error}") from error
    if not isinstance(table, dict):
        raise ValueError(f"{path} must map env ids to hyperparameters, got {type(table).__name__}")
    if env_id in table:
        entry = table[env_id]
    elif "default" in table:
        entry = table["default"]
    else:
        close = difflib.get_close_matches(env_id, list(table), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"{path} has no entry for {env_id!r} and no 'default'.{hint} Entries: {sorted(table)}")
    if not isinstance(entry, dict):
        raise ValueError(f"the entry for {env_id!r} in {path} must be a mapping, got {type(entry).__name__}")
    for key in ("policy_kwargs", "env_kwargs", "replay_buffer_kwargs"):
        if key in entry and not isinstance(entry[key], dict):
            raise ValueError(f"{key} in {path} must be a mapping (strings are never evaluated), got {entry[key]!r}")
    return {key: _schedule(value) if key in ("learning_rate",) else value for key, value in entry.items()}


def _schedule(value: Any) -> Any:
    if isinstance(value, str) and value.startswith("lin_"):
        try:
            start = float(value[len("lin_") :])
        except ValueError as error:
            raise ValueError(f"bad schedule {value!r}; write lin_<number>, e.g. lin_1e-3") from error
        return LinearSchedule(start, 0.0, 1.0)
    return value


def env_wrapper(spec: Any) -> Callable[[gym.Env], gym.Env] | None:
    """The function that wraps each env as the config's ``env_wrapper`` says (rl-zoo3's own reading of it).

    :param spec: ``None``, ``"module.Class"``, ``{"module.Class": kwargs}`` or a list of these.
    """
    if spec is None:
        return None
    try:
        from rl_zoo3.utils import get_wrapper_class
    except ImportError as error:
        raise ImportError("env_wrapper is read by rl-zoo3: pip install 'sb3-hjsafe[zoo]'") from error
    try:
        return get_wrapper_class({"env_wrapper": spec})
    except (ImportError, AttributeError, AssertionError, ValueError) as error:
        raise ValueError(
            f"env_wrapper {spec!r} is not a wrapper: write module.Class (importable), or a list of module.Class / "
            f"{{module.Class: {{kwargs}}}} entries ({error})"
        ) from error


def split_hyperparameters(hyperparams: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(run settings, algorithm keyword arguments)``."""
    run = {key: hyperparams[key] for key in RUN_KEYS if key in hyperparams}
    algo = {key: value for key, value in hyperparams.items() if key not in RUN_KEYS}
    if "train_freq" in algo and isinstance(algo["train_freq"], list):
        algo["train_freq"] = tuple(algo["train_freq"])
    return run, algo
