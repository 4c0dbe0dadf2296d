"""Open-loop quality of a world model: k-step latent error against "no change", and decoded-image PSNR."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from sb3_hjsafe.world_model.model import LatentWorldModel
from sb3_hjsafe.world_model.windows import PixelWindows


def psnr(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Peak signal-to-noise ratio (dB) of each image, for pixel values in [0, 255].

    >>> images = torch.full((1, 2, 2, 3), 100, dtype=torch.uint8)
    >>> round(float(psnr(images, images + 10)[0]), 2)
    28.13

    :param prediction: images ``(N, ...)``.
    :param target: images of the same shape.
    :return: ``(N,)`` PSNR values (capped at 100 dB for identical images).
    """
    error = (prediction.float() - target.float()).pow(2).flatten(1).mean(1) / 255.0**2
    return 10.0 * torch.log10(1.0 / error.clamp_min(1e-10))


def evaluation_indices(n: int, limit: int) -> np.ndarray:
    """Up to ``limit`` window indices spread evenly over ``n`` windows (all of them when ``limit`` is 0).

    :param n: number of windows.
    :param limit: most indices to return.
    """
    if limit <= 0 or limit >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, limit).astype(np.int64))


@torch.no_grad()
def rollout_metrics(
    model: LatentWorldModel,
    windows: Dataset,
    horizons: Sequence[int] = (1, 5),
    *,
    max_windows: int = 256,
    batch_size: int = 32,
    examples: int = 0,
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """k-step open-loop errors of a world model on windows of ``H + max(horizons)`` frames.

    The first ``H`` frames are encoded as the history; the model then rolls out ``max(horizons)`` steps under
    the recorded actions, feeding back its own predictions. For each ``k``: the MSE between the predicted and
    the true visual tokens after ``k`` steps, the same for the "no change" baseline (the last history frame's
    tokens), their ratio, and the PSNR of the decoded prediction (and of the last history frame) against the
    true frame. ``psnr_reconstruction`` decodes the true latents: the decoder's own limit.

    :param model: the world model.
    :param windows: windows of ``H + max(horizons)`` frames (``TrajectoryDataset.windows(history=H + k - 1)``).
    :param horizons: the ``k`` to report.
    :param max_windows: most windows to score (spread evenly over the dataset; 0: all).
    :param batch_size: windows per batch.
    :param examples: number of windows whose frames are returned for a figure.
    :return: ``(metrics, examples)``; examples hold uint8 ``"true"``, ``"reconstructed"`` and ``"predicted"``
        frames ``(examples, K, h, w, 3)``.
    """
    k_max, history = max(horizons), model.history
    source = PixelWindows({"eval": windows})
    indices = evaluation_indices(source.size("eval"), max_windows)
    if len(indices) == 0:
        raise ValueError(f"no windows of {history + k_max} frames to evaluate on (episodes too short?)")
    model.eval()
    sums = {name: torch.zeros(k_max) for name in ("latent", "no_change", "psnr", "psnr_no_change", "psnr_reconstruction")}
    shown: dict[str, list[np.ndarray]] = {"true": [], "reconstructed": [], "predicted": []}
    # the figure's windows are spread over the evaluated ones (neighbouring windows show nearly the same frames)
    show = evaluation_indices(len(indices), examples) if examples > 0 else np.zeros(0, np.int64)
    for start in range(0, len(indices), batch_size):
        batch = source.batch("eval", indices[start : start + batch_size])
        if batch.pixels.shape[1] != history + k_max:
            raise ValueError(f"windows must hold H + k = {history + k_max} frames, got {batch.pixels.shape[1]}")
        z = model.encode(batch.pixels, model.proprio_of(batch.proprio))
        predicted = model.rollout(z[:, :history], batch.actions[:, : history + k_max - 1])
        true, last = model.visual_tokens(z[:, history:]), model.visual_tokens(z[:, history - 1 : history])
        sums["latent"] += (model.visual_tokens(predicted) - true).pow(2).mean((2, 3)).sum(0).cpu()
        sums["no_change"] += (last - true).pow(2).mean((2, 3)).sum(0).cpu()
        frames, images = batch.pixels[:, history:], model.decode(predicted).cpu()
        reconstructed = model.decode(z[:, history:]).cpu()
        size = (len(frames), k_max)
        sums["psnr"] += psnr(images.flatten(0, 1), frames.flatten(0, 1)).view(size).sum(0)
        sums["psnr_reconstruction"] += psnr(reconstructed.flatten(0, 1), frames.flatten(0, 1)).view(size).sum(0)
        previous = batch.pixels[:, history - 1 : history].expand_as(frames)
        sums["psnr_no_change"] += psnr(previous.flatten(0, 1), frames.flatten(0, 1)).view(size).sum(0)
        rows = show[(show >= start) & (show < start + len(frames))] - start
        if len(rows):
            for name, value in (("true", frames), ("reconstructed", reconstructed), ("predicted", images)):
                shown[name].append(value[rows].numpy())
    n = len(indices)
    metrics: dict[str, Any] = {"windows": n, "history": history, "k": {}}
    for k in sorted(set(horizons)):
        latent, baseline = float(sums["latent"][k - 1]) / n, float(sums["no_change"][k - 1]) / n
        metrics["k"][str(k)] = {
            "latent_mse": latent,
            "no_change_mse": baseline,
            "ratio_to_no_change": latent / baseline if baseline > 0 else math.inf,
            "psnr": float(sums["psnr"][k - 1]) / n,
            "psnr_no_change": float(sums["psnr_no_change"][k - 1]) / n,
            "psnr_reconstruction": float(sums["psnr_reconstruction"][k - 1]) / n,
        }
    return metrics, {name: np.concatenate(parts) for name, parts in shown.items() if parts}
