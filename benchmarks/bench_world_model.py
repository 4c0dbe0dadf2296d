"""World-model training speed: precomputed latents vs encoding every batch on the fly, per backbone.

A frozen backbone's tokens never change, so ``train-wm`` encodes every distinct frame of the dataset once
(:class:`~sb3_hjsafe.world_model.LatentCache`) and trains the predictor and decoder on those tokens. This
benchmark times one training step (losses, backward, AdamW step; batch 32, CPU preset, history 3) from cached
tokens and from pixels encoded by the backbone inside the step, alternating the two step by step so that the load
of a shared host hits both alike, and records what building the cache cost. WM-R trains its encoder, so it has
only the on-the-fly path. The dataset is a small noisy-PID Dubins collection written to a temporary folder.
Results: ``benchmarks/results/world_model_speed.json``.

    python -m benchmarks.bench_world_model           # ~5 minutes on one core
    python -m benchmarks.bench_world_model --quick   # tiny models, nothing written
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from benchmarks.common import save
from experiments.world_model_quality import BACKBONES, LABELS
from sb3_hjsafe.data import TrajectoryDataset, collect_dataset
from sb3_hjsafe.world_model import LatentCache, LatentWorldModel, PixelWindows, compute_losses, make_config
from sb3_hjsafe.world_model.model import backbone_from_config
from sb3_hjsafe.world_model.trainer import make_optimizer

BATCH = 32
EPISODES = 8
#: name -> WorldModelConfig fields (the CPU preset; the offline weights where they exist): the backbones of the
#: quality benchmark, and a random-init scratch CNN
CASES: dict[str, dict[str, Any]] = {"scratch_cnn": {"backbone": "scratch_cnn", "image_size": 64}, **BACKBONES}
_TINY = {"depth": 1, "heads": 2, "dim_head": 8, "mlp_dim": 32, "embed_hidden": 8, "decoder_width": 8}
QUICK_CASES: dict[str, dict[str, Any]] = {
    "scratch_cnn tiny": {**_TINY, "backbone": "scratch_cnn", "backbone_size": "tiny", "image_size": 64},
    "wmr tiny": {**_TINY, "backbone": "wmr", "backbone_size": "tiny"},
}


def step_timer(model: LatentWorldModel, source: Any, config: Any, seed: int) -> Callable[[], float]:
    """One training step on a random batch of ``source``'s windows per call; returns its seconds."""
    optimizer = make_optimizer(model, config)
    generator = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)

    def step() -> float:
        batch = source.batch("train", rng.choice(source.size("train"), BATCH, replace=False))
        start = time.perf_counter()
        model.train()
        loss = compute_losses(model, batch, config, generator)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        return time.perf_counter() - start

    return step


def measure(name: str, fields: dict[str, Any], windows: Any, steps: int) -> dict[str, Any]:
    """Windows per second of both paths for one backbone, alternating them step by step."""
    config = make_config(fields)
    backbone, kwargs = backbone_from_config(config)
    model = LatentWorldModel(backbone, config, image_shape=(64, 64), proprio_size=3, action_size=3, backbone_kwargs=kwargs)
    sources: dict[str, Any] = {"on_the_fly": PixelWindows({"train": windows})}
    row: dict[str, Any] = {"config": fields}
    if not config.trains_encoder:
        start = time.perf_counter()
        sources["precomputed"] = LatentCache.build(model.backbone, {"train": windows}, progress_bar=False)
        row["cache_build_s"] = time.perf_counter() - start
        row["cache_frames"] = sources["precomputed"].info["frames"]
        row["cache_dtype"] = sources["precomputed"].info["dtype"]
    timers = {mode: step_timer(model, source, config, seed=0) for mode, source in sources.items()}
    samples: dict[str, list[float]] = {mode: [] for mode in timers}
    for index in range(steps + 2):
        for mode, timer in timers.items():
            seconds = timer()
            if index >= 2:  # the first steps allocate the optimizer state and warm the allocator
                samples[mode].append(seconds)
    for mode, values in samples.items():
        row[f"{mode}_windows_per_s"] = BATCH / statistics.median(values)
    if "precomputed" in samples:
        row["speedup_precomputed_over_on_the_fly"] = row["precomputed_windows_per_s"] / row["on_the_fly_windows_per_s"]
    return row


def table(results: dict[str, Any]) -> list[str]:
    """The markdown table of the results (quoted by the README)."""
    lines = [
        f"| world-model training step, batch {BATCH} (CPU preset) | on the fly (windows/s) | precomputed (windows/s) "
        "| speed-up | encoding the dataset once (s) |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, row in results.items():
        cached = row.get("precomputed_windows_per_s")
        lines.append(
            f"| {LABELS.get(name, name)} | {row['on_the_fly_windows_per_s']:.1f} | "
            + (
                f"{cached:.1f} | {row['speedup_precomputed_over_on_the_fly']:.1f}x | {row['cache_build_s']:.1f} |"
                if cached
                else "n/a (trains its encoder) | | |"
            )
        )
    return lines


def main(
    cases: dict[str, dict[str, Any]] | None = None, steps: int = 10, episodes: int = EPISODES, write: bool = True
) -> dict:
    torch.set_num_threads(1)
    cases = cases or CASES
    with tempfile.TemporaryDirectory() as folder:
        path = collect_dataset(folder, n_episodes=episodes, seed=0, progress_bar=False)
        windows = TrajectoryDataset.open(path).windows(3)
        results = {name: measure(name, fields, windows, steps) for name, fields in cases.items()}
    if write:
        save("world_model_speed", {"batch_size": BATCH, "episodes": episodes, "windows": len(windows), "results": results})
    print("\n".join(table(results)))
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny models, 3 steps, nothing written")
    parser.add_argument("--steps", type=int, default=10, help="timed steps per path")
    args = parser.parse_args()
    if args.quick:
        main(QUICK_CASES, steps=3, episodes=2, write=False)
    else:
        main(steps=args.steps)
