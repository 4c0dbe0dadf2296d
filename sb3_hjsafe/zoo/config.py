"""rl-baselines3-zoo-format hyperparameter files: ``<algo>.yml`` keyed by env id, with an optional ``default``.

Files are read with ``yaml.safe_load`` and nothing in them is evaluated: ``policy_kwargs`` and ``env_kwargs``
are mappings, schedules are written ``lin_<start>`` (linear decay to 0, as in the zoo).
"""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Any

import yaml
from stable_baselines3.common.utils import LinearSchedule

#: Keys the zoo reads itself; the rest go to the algorithm's constructor.
RUN_KEYS = ("n_timesteps", "policy", "n_envs", "env_kwargs", "noise_type", "noise_std")

CONFIG_DIR = Path(__file__).resolve().parents[2] / "zoo_configs"


def config_path(algo: str, config: str | Path | None = None) -> Path:
    """The YAML file for ``algo``: ``config`` if given, else ``zoo_configs/<algo>.yml`` of this package."""
    path = Path(config) if config is not None else CONFIG_DIR / f"{algo.lower()}.yml"
    if not path.is_file():
        raise FileNotFoundError(f"no hyperparameter file at {path}")
    return path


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


def split_hyperparameters(hyperparams: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(run settings, algorithm keyword arguments)``."""
    run = {key: hyperparams[key] for key in RUN_KEYS if key in hyperparams}
    algo = {key: value for key, value in hyperparams.items() if key not in RUN_KEYS}
    if "train_freq" in algo and isinstance(algo["train_freq"], list):
        algo["train_freq"] = tuple(algo["train_freq"])
    return run, algo
