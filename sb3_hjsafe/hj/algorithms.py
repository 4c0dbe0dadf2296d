"""Name -> algorithm class for the CLI and the zoo, and loading a saved safety model whatever its algorithm."""

from __future__ import annotations

import difflib
import json
import zipfile
from pathlib import Path
from typing import Any

from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_hjsafe.hj_ddpg import HJDDPG
from sb3_hjsafe.hj_dqn import HJDQN

ALGOS: dict[str, type[BaseAlgorithm]] = {"hjdqn": HJDQN, "hjddpg": HJDDPG}


def get_algorithm(name: str) -> type[BaseAlgorithm]:
    """The algorithm class called ``name`` (case-insensitive), or a ``ValueError`` with the closest names."""
    key = name.lower()
    if key in ALGOS:
        return ALGOS[key]
    close = difflib.get_close_matches(key, list(ALGOS), n=1, cutoff=0.4)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise ValueError(f"unknown algorithm {name!r}.{hint} Valid algorithms: {sorted(ALGOS)}")


def load_safety_model(path: str | Path, **kwargs: Any) -> HJDQN | HJDDPG:
    """Load an HJDQN or HJDDPG zip, telling which from the policy class stored in it."""
    path = Path(path)
    if not path.exists() and path.with_suffix(".zip").exists():
        path = path.with_suffix(".zip")
    if not path.is_file():
        raise FileNotFoundError(f"no saved model at {path}")
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError) as error:
        raise ValueError(f"{path} is not a saved Stable-Baselines3 model (corrupt or truncated file?): {error}") from error
    module = str(data.get("policy_class", {}).get("__module__", ""))
    families: dict[str, type[HJDQN] | type[HJDDPG]] = {
        "stable_baselines3.dqn.policies": HJDQN,
        "stable_baselines3.td3.policies": HJDDPG,
    }
    if module not in families:
        raise ValueError(f"{path} holds a model with policy module {module!r}; HJDQN or HJDDPG models use {sorted(families)}")
    cls = families[module]
    return cls.load(path, **kwargs)  # type: ignore[return-value]
