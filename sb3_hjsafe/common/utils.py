"""Small shared helpers: atomic file writes, input checks, package versions, target-network updates."""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import maybe_transpose
from stable_baselines3.common.utils import is_vectorized_observation, polyak_update

_UMASK = os.umask(0)
os.umask(_UMASK)  # reading the umask means setting it: set it straight back


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` and rename it to ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        if os.path.isfile(tmp):  # mkstemp makes files private (0600): give the result the usual umask mode
            os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def replace_folder(new: Path, path: Path) -> None:
    """Put the folder ``new`` at ``path``; a folder already there is moved aside first, and removed after."""
    if not path.exists():
        os.replace(new, path)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
    try:
        os.replace(path, old / path.name)
        try:
            os.replace(new, path)
        except BaseException:
            os.replace(old / path.name, path)  # put the previous folder back rather than leave none
            raise
    finally:
        shutil.rmtree(old, ignore_errors=True)


def read_safetensors(path: str | Path, what: str = "safetensors file") -> tuple[dict[str, th.Tensor], dict[str, str]]:
    """All tensors and the metadata of a safetensors file, on the CPU.

    :param path: the file.
    :param what: what the file should be, for the error message (``"checkpoint"``, ...).
    :raises ValueError: the file is corrupt or truncated (safetensors raises its own error types for those).
    """
    from safetensors import safe_open  # a light import, but only the readers need it

    try:
        with safe_open(str(path), framework="pt", device="cpu") as handle:
            metadata = dict(handle.metadata() or {})
            tensors = {key: handle.get_tensor(key) for key in handle.keys()}
    except Exception as error:
        raise ValueError(f"{path} is not a readable {what} (corrupt or truncated?): {error}") from error
    return tensors, metadata


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 digest of a file's bytes, read in 1 MiB chunks.

    :param path: the file.
    """
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def write_text_atomic(path: str | Path, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json_atomic(path: str | Path, data: Any) -> Path:
    return write_text_atomic(path, json.dumps(data, indent=2, sort_keys=False, default=to_jsonable) + "\n")


def to_jsonable(value: Any) -> Any:
    """``json.dumps``' ``default=`` for numpy scalars and arrays and paths."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def is_number(value: Any) -> bool:
    """Whether ``value`` is a real number (a Python or NumPy int or float; ``bool`` is not)."""
    return not isinstance(value, bool) and isinstance(value, int | float | np.integer | np.floating)


def is_finite_number(value: Any) -> bool:
    """Whether ``value`` is a real number (:func:`is_number`) and finite."""
    return is_number(value) and math.isfinite(float(value))


def check_finite_number(name: str, value: Any) -> float:
    """``value`` as a float, or a ``TypeError``/``ValueError`` naming ``name``."""
    if not is_number(value):
        raise TypeError(f"{name} must be a finite number, got {type(value).__name__} {value!r}")
    if not is_finite_number(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def check_observation(observation: Any, space: spaces.Space) -> None:
    """Raise a clear error for an observation of the wrong shape, dtype or with NaNs (single or batched)."""
    if isinstance(space, spaces.Dict):
        if not isinstance(observation, dict):
            raise TypeError(f"expected a dict observation with keys {sorted(space.spaces)}, got {type(observation).__name__}")
        missing = set(space.spaces) - set(observation)
        if missing:
            raise ValueError(f"observation lacks key(s) {sorted(missing)}; expected keys {sorted(space.spaces)}")
        for key, subspace in space.spaces.items():
            check_observation(observation[key], subspace)
        return
    if not isinstance(space, spaces.Box):
        return
    array = np.asarray(observation)
    shape = tuple(space.shape)
    if array.shape != shape and array.shape[1:] != shape:
        raise ValueError(f"observation has shape {array.shape}; expected {shape} or (n_envs, *{shape})")
    if np.issubdtype(space.dtype, np.integer) and array.dtype != space.dtype:
        raise TypeError(f"observation has dtype {array.dtype}; expected {space.dtype} (images are uint8 in [0, 255])")
    if np.issubdtype(array.dtype, np.floating) and not np.all(np.isfinite(array)):
        raise ValueError("observation contains NaN or infinite values")


def channels_first(observation: Any, space: spaces.Space) -> Any:
    """Channel-last images, as gymnasium environments return them, in the channel-first layout of ``space``.

    :param observation: one observation or a batch (an array, or a dict of arrays).
    :param space: the channel-first observation space (as SB3's image policies see it).
    """
    if isinstance(space, spaces.Dict) and isinstance(observation, dict):
        return {key: channels_first(value, space[key]) if key in space.spaces else value for key, value in observation.items()}
    if isinstance(space, spaces.Box):
        return maybe_transpose(np.asarray(observation), space)
    return observation


def observation_batch(observation: Any, space: spaces.Space) -> tuple[Any, bool]:
    """One observation or a batch, in the layout of ``space``, checked, as a batch.

    The one place where what an environment returns becomes what a model reads: images channel-first, a clear
    error for a wrong shape, dtype or a NaN, and a leading batch dimension.

    :param observation: a raw observation or a batch (channel-last or channel-first images).
    :param space: the observation space the model was built with.
    :return: the batch, and whether ``observation`` already was one.
    """
    observation = channels_first(observation, space)
    check_observation(observation, space)
    if is_vectorized_observation(observation, space):
        return observation, True
    if isinstance(observation, dict):
        return {key: np.asarray(value)[None] for key, value in observation.items()}, False
    return np.asarray(observation)[None], False


def select_keys(observation: Any, keys: str | Sequence[str] | None, who: str) -> Any:
    """The part of a Dict observation that one reader takes: one key's value, a dict of several, or all of it.

    :param observation: an observation (or batch); a dict when ``keys`` is given.
    :param keys: a key, a sequence of keys, or ``None`` for the whole observation.
    :param who: the reader, for the error message (``"the critic"``, ``"the nominal policy"``).
    """
    if keys is None:
        return observation
    names = [keys] if isinstance(keys, str) else list(keys)
    if not isinstance(observation, Mapping):
        raise TypeError(f"{who} reads the keys {names} of Dict observations, got a {type(observation).__name__}")
    missing = [key for key in names if key not in observation]
    if missing:
        raise ValueError(f"{who} reads the keys {missing}, which the observation lacks (its keys: {sorted(observation)})")
    return observation[keys] if isinstance(keys, str) else {key: observation[key] for key in names}


def package_versions() -> dict[str, str]:
    """Versions of the packages a saved artefact depends on."""
    versions = {}
    for name in ("sb3_hjsafe", "stable_baselines3", "gymnasium", "torch", "numpy"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def _same_memory(a: th.Tensor, b: th.Tensor) -> bool:
    return a.data_ptr() == b.data_ptr() and a.shape == b.shape


def polyak_update_unshared(params: Iterable[th.Tensor], target_params: Iterable[th.Tensor], tau: float) -> None:
    """SB3's ``polyak_update``, skipping the tensors that the online and target networks share.

    A backbone shared by both networks is its own target: the in-place update would scale it by
    ``(1 - tau) * (1 + tau)`` each call (zero for ``tau=1``). Sharing is told by memory, not by object: SB3 gathers
    BatchNorm statistics from ``state_dict()``, whose tensors are new views of the module's buffers at every call.

    :param params: parameters (or BatchNorm statistics) of the online network.
    :param target_params: the matching tensors of the target network, in the same order.
    :param tau: the soft update coefficient (1 copies).
    """
    pairs = [(p, t) for p, t in zip(params, target_params, strict=True) if not _same_memory(p, t)]
    polyak_update([p for p, _ in pairs], [t for _, t in pairs], tau)


def import_user_module(name: str) -> Any:
    """``importlib.import_module(name)`` with the current folder on ``sys.path`` too, as ``python -m`` has it (a
    console script does not), after the installed packages: a user's own module (an env, a margin function) is
    found, and a local file never shadows an installed package."""
    import importlib
    import sys

    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.append(os.getcwd())
    return importlib.import_module(name)
