"""Where training windows come from: the dataset's pixels (encoded at every step) or tokens encoded once.

A window holds ``H + 1`` frames and the ``H`` actions between them, as ``TrajectoryDataset.windows`` gives
them: ``"pixels"`` uint8 ``(H + 1, h, w, 3)``, ``"proprio"`` ``(H + 1, P)``, ``"actions"`` ``(H, A)``.

Precomputed-latent mode (:class:`LatentCache`) runs a frozen backbone once per distinct frame of the dataset:
its tokens are a pure function of the pixels, so frames are looked up by the hash of their bytes, and the
frames that consecutive windows share are encoded once. The tokens are kept as float16 where the rounding is
negligible (:func:`sb3_hjsafe.backbones.encoding.resolve_latent_dtype`), beside the frames' pixels (the decoder's
targets); each window is then a row of frame indices. The cache is saved next to the run, so a resumed run does
not encode again.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from torch.utils.data._utils.collate import default_collate
from tqdm.auto import tqdm

from sb3_hjsafe.backbones import Backbone
from sb3_hjsafe.backbones.encoding import ENCODE_BATCH, encode_images, resolve_latent_dtype
from sb3_hjsafe.common.utils import atomic_path

CACHE_FORMAT = "sb3_hjsafe.latent_cache"
#: windows whose proprioception and actions give the standardisation statistics (when not cached)
STATISTICS_WINDOWS = 2048
#: frames whose per-pixel median is the decoder's background image
BACKGROUND_FRAMES = 512


@dataclass
class WindowBatch:
    """A batch of windows, as the training step takes it.

    :param pixels: uint8 frames ``(B, H + 1, h, w, 3)``.
    :param proprio: proprioception ``(B, H + 1, P)``, or ``None``.
    :param actions: action vectors ``(B, H, A)``.
    :param visual: cached tokens of the frames ``(B, H + 1, T, D)`` (precomputed mode), or ``None``.
    """

    pixels: torch.Tensor
    proprio: torch.Tensor | None
    actions: torch.Tensor
    visual: torch.Tensor | None = None


def window_batch(batch: Mapping[str, Any]) -> WindowBatch:
    """Read a collated batch of dataset windows, with clear errors for a layout that is not a window's.

    :param batch: the collated windows (``"pixels"``, ``"actions"``, optionally ``"proprio"``).
    """
    missing = [key for key in ("pixels", "actions") if key not in batch]
    if missing:
        raise ValueError(
            f"dataset windows lack {missing} (they have {sorted(batch)}): a world model needs image observations "
            "('pixels') and actions"
        )
    pixels, actions = torch.as_tensor(batch["pixels"]), torch.as_tensor(batch["actions"]).float()
    if pixels.dtype != torch.uint8 or pixels.ndim != 5 or pixels.shape[-1] != 3:
        raise ValueError(
            f"window pixels must be uint8 RGB frames (B, H + 1, h, w, 3), got {pixels.dtype} {tuple(pixels.shape)}"
        )
    if actions.ndim != 3 or actions.shape[1] != pixels.shape[1] - 1:
        raise ValueError(f"window actions must be (B, H, A) for {pixels.shape[1]} frames, got {tuple(actions.shape)}")
    proprio = batch.get("proprio")
    proprio = None if proprio is None else torch.as_tensor(proprio).float()
    if proprio is not None and proprio.shape[-1] == 0:
        proprio = None
    return WindowBatch(pixels, proprio, actions)


def _collate(windows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    keys = ("pixels", "proprio", "actions")
    return default_collate([{key: window[key] for key in keys if key in window} for window in windows])


class WindowSource(Protocol):
    """What the trainer reads windows from, per split (``"train"``, ``"val"``)."""

    def size(self, split: str) -> int: ...

    def batch(self, split: str, indices: np.ndarray) -> WindowBatch: ...

    def statistics(self, split: str) -> dict[str, Any]: ...


def _mean_std(x: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor] | None:
    if x is None:
        return None
    flat = x.reshape(-1, x.shape[-1]).double()
    return flat.mean(0).float(), flat.std(0, correction=0).float()


def _background(pixels: torch.Tensor) -> torch.Tensor:
    """Per-pixel median ``(3, h, w)`` in [0, 1] of up to :data:`BACKGROUND_FRAMES` frames ``(N, h, w, 3)``."""
    rows = np.unique(np.linspace(0, len(pixels) - 1, min(len(pixels), BACKGROUND_FRAMES)).astype(np.int64))
    return pixels[torch.as_tensor(rows)].permute(0, 3, 1, 2).float().median(0).values / 255.0


class PixelWindows:
    """Windows read from the dataset at every step, for encoding on the fly (and for trained encoders).

    :param splits: split name -> the dataset's windows (``TrajectoryDataset.windows(...)``).
    """

    def __init__(self, splits: Mapping[str, Dataset]) -> None:
        self.splits = dict(splits)

    def size(self, split: str) -> int:
        return len(self.splits[split]) if split in self.splits else 0  # type: ignore[arg-type]

    def batch(self, split: str, indices: np.ndarray) -> WindowBatch:
        dataset = self.splits[split]
        return window_batch(_collate([dataset[int(i)] for i in indices]))

    def statistics(self, split: str) -> dict[str, Any]:
        """``proprio`` and ``actions`` (mean, std) and the ``background`` image of evenly spread windows."""
        n = self.size(split)
        indices = np.unique(np.linspace(0, n - 1, min(n, STATISTICS_WINDOWS)).astype(np.int64))
        batch = self.batch(split, indices)
        stats = {"proprio": _mean_std(batch.proprio), "actions": _mean_std(batch.actions)}
        return {**stats, "background": _background(batch.pixels[:, -1])}


@dataclass
class _Split:
    frames: torch.Tensor  # (W, H + 1) indices into the frame table
    proprio: torch.Tensor | None  # (W, H + 1, P)
    actions: torch.Tensor  # (W, H, A)


class LatentCache:
    """Tokens of a frozen backbone for every distinct frame of the windows, with each window's frame indices.

    :param tokens: ``(N, T, D)`` tokens of the distinct frames (float16 or float32).
    :param pixels: ``(N, h, w, 3)`` uint8 frames.
    :param splits: split name -> its windows.
    :param info: how the cache was made (dtype, float16 error, what it was built from).
    """

    def __init__(self, tokens: torch.Tensor, pixels: torch.Tensor, splits: Mapping[str, _Split], info: dict[str, Any]) -> None:
        self.tokens, self.pixels, self.splits, self.info = tokens, pixels, dict(splits), info

    def size(self, split: str) -> int:
        return len(self.splits[split].frames) if split in self.splits else 0

    def batch(self, split: str, indices: np.ndarray) -> WindowBatch:
        part, rows = self.splits[split], torch.as_tensor(indices, dtype=torch.int64)
        frames = part.frames[rows]
        proprio = None if part.proprio is None else part.proprio[rows]
        return WindowBatch(self.pixels[frames], proprio, part.actions[rows], visual=self.tokens[frames].float())

    def statistics(self, split: str) -> dict[str, Any]:
        """``proprio`` and ``actions`` (mean, std) over the split, and the ``background`` image of its frames."""
        part = self.splits[split]
        stats = {"proprio": _mean_std(part.proprio), "actions": _mean_std(part.actions)}
        return {**stats, "background": _background(self.pixels[torch.unique(part.frames)])}

    # ------------------------------------------------------------------ building
    @classmethod
    def build(
        cls,
        backbone: Backbone,
        splits: Mapping[str, Dataset],
        *,
        latent_dtype: str = "auto",
        key: Mapping[str, Any] | None = None,
        progress_bar: bool = True,
    ) -> LatentCache:
        """Encode every distinct frame of the windows once, in batches.

        :param backbone: the frozen backbone.
        :param splits: split name -> the dataset's windows.
        :param latent_dtype: ``"auto"``, ``"float16"`` or ``"float32"``.
        :param key: what identifies the inputs (backbone, dataset, split), stored to validate a reload.
        :param progress_bar: show a progress bar.
        """
        index: dict[bytes, int] = {}
        pending: list[np.ndarray] = []
        token_parts: list[torch.Tensor] = []
        pixel_parts: list[np.ndarray] = []
        dtype: str | None = None
        info: dict[str, Any] = {"key": dict(key or {})}

        def flush() -> None:
            images = np.stack(pending)
            latents = encode_images(backbone, images.transpose(0, 3, 1, 2), np.dtype(dtype))
            token_parts.append(torch.from_numpy(latents))
            pixel_parts.append(images)
            pending.clear()

        parts: dict[str, _Split] = {}
        total = sum(len(windows) for windows in splits.values())  # type: ignore[misc, arg-type]
        with tqdm(total=total, desc="encoding frames", unit="window", disable=not progress_bar) as bar:
            for split, windows in splits.items():
                rows, proprio, actions = [], [], []
                for collated in DataLoader(windows, batch_size=64, collate_fn=_collate):  # type: ignore[arg-type]
                    batch = window_batch(collated)
                    if dtype is None:
                        dtype, info["float16_error"] = resolve_latent_dtype(
                            latent_dtype, backbone, (3, *batch.pixels.shape[2:4])
                        )
                    frames = batch.pixels.numpy()
                    row = np.empty(frames.shape[:2], dtype=np.int64)
                    for w, s in np.ndindex(*row.shape):
                        digest = hashlib.blake2b(frames[w, s].tobytes(), digest_size=16).digest()
                        if digest not in index:
                            index[digest] = len(index)
                            pending.append(frames[w, s])
                            if len(pending) == ENCODE_BATCH:
                                flush()
                        row[w, s] = index[digest]
                    rows.append(torch.from_numpy(row))
                    actions.append(batch.actions)
                    if batch.proprio is not None:
                        proprio.append(batch.proprio)
                    bar.update(len(row))
                if not rows:
                    continue
                parts[split] = _Split(torch.cat(rows), torch.cat(proprio) if proprio else None, torch.cat(actions))
        if pending:
            flush()
        if not token_parts:
            raise ValueError("the dataset has no windows to encode")
        info["dtype"] = dtype
        info["frames"] = len(index)
        return cls(torch.cat(token_parts), torch.from_numpy(np.concatenate(pixel_parts)), parts, info)

    # ------------------------------------------------------------------ saving
    def save(self, path: str | Path) -> Path:
        """Write the cache as one safetensors file (atomically).

        :param path: the file.
        """
        from safetensors.torch import save_file

        tensors = {"tokens": self.tokens.contiguous(), "pixels": self.pixels.contiguous()}
        for split, part in self.splits.items():
            tensors[f"{split}.frames"], tensors[f"{split}.actions"] = part.frames, part.actions.contiguous()
            if part.proprio is not None:
                tensors[f"{split}.proprio"] = part.proprio.contiguous()
        metadata = {
            "format": CACHE_FORMAT,
            "info": json.dumps(self.info, default=str),
            "splits": json.dumps(list(self.splits)),
        }
        with atomic_path(path) as tmp:
            save_file(tensors, str(tmp), metadata=metadata)
        return Path(path)

    @classmethod
    def load(cls, path: str | Path, key: Mapping[str, Any]) -> LatentCache | None:
        """The cache saved at ``path`` if it was built from the same inputs (``key``), else ``None``.

        :param path: the file.
        :param key: what identifies the inputs, as given to :meth:`build`.
        """
        from safetensors import safe_open

        path = Path(path)
        if not path.is_file():
            return None
        try:
            with safe_open(str(path), framework="pt") as file:
                metadata = file.metadata() or {}
                info = json.loads(metadata.get("info", "{}"))
                if metadata.get("format") != CACHE_FORMAT or info.get("key") != json.loads(json.dumps(dict(key), default=str)):
                    return None
                tensors = {name: file.get_tensor(name) for name in file.keys()}
                splits = json.loads(metadata["splits"])
        except Exception:  # an unreadable cache (e.g. truncated by a crash) is rebuilt, never trusted
            return None
        parts = {
            split: _Split(tensors[f"{split}.frames"], tensors.get(f"{split}.proprio"), tensors[f"{split}.actions"])
            for split in splits
        }
        return cls(tensors["tokens"], tensors["pixels"], parts, info)
