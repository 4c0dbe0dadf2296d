"""Shared helpers: interleaved timing rounds (this machine is shared and noisy), the spread of a few numbers, and
results files (the speed benchmarks' and the experiments', with the machine's CPU)."""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch as th

from sb3_hjsafe.common.cpu import cpu_flags, cpu_model
from sb3_hjsafe.common.utils import atomic_path, package_versions, write_json_atomic

RESULTS = Path(__file__).resolve().parent / "results"


def interleaved(variants: dict[str, Callable[[], float]], rounds: int = 5) -> dict[str, dict[str, float]]:
    """Run every variant once per round, in turn, so that drift of the host hits all of them alike.

    Each callable returns the seconds its unit of work took; the result gives the median and the spread.
    """
    samples: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(rounds):
        for name, run in variants.items():
            samples[name].append(run())
    return {name: {"median": statistics.median(s), "min": min(s), "max": max(s)} for name, s in samples.items()}


def spread(values: list[float]) -> dict[str, float]:
    """Mean and sample standard deviation of a result over seeds (``nan`` for one draw)."""
    return {"mean": statistics.fmean(values), "sd": statistics.stdev(values) if len(values) > 1 else float("nan")}


def random_steps_seconds(env: Any, steps: int, seed: int = 0) -> float:
    """Seconds ``env`` takes for ``steps`` seeded random actions, reset at every episode end (the reset is timed too)."""
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]

    def run() -> None:
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()

    seconds = timed(run)
    env.close()
    return seconds


def step_rates(timings: dict[str, dict[str, float]], steps: int) -> dict[str, dict[str, float]]:
    """Steps per second of :func:`interleaved` timings of ``steps`` steps: the median round's and the slowest's."""
    return {name: {"steps_per_second": steps / t["median"], "slowest_round": steps / t["max"]} for name, t in timings.items()}


def timed(fn: Callable[[], Any]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def save_figure(fig: Any, path: Path, dpi: int = 100) -> Path:
    """Write a matplotlib figure as PNG, atomically, and close it."""
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return path


def save(name: str, data: dict[str, Any]) -> Path:
    machine = {
        "python": platform.python_version(),
        "cpu_threads": th.get_num_threads(),
        "cpu": cpu_model(),
        "cpu_flags": cpu_flags(),
    }
    return write_json_atomic(RESULTS / f"{name}.json", {"machine": machine, "versions": package_versions(), **data})
