"""Shared helpers: interleaved timing rounds (this machine is shared and noisy) and result files."""

from __future__ import annotations

import json
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch as th

from sb3_hjsafe.common.cpu import cpu_flags, cpu_model
from sb3_hjsafe.common.utils import atomic_path, package_versions, write_json_atomic
from sb3_hjsafe.eval.protocol import EvaluationProtocol, ShieldRule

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


def cached_evaluation(path: Path, protocol: dict[str, Any], evaluate: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """A run's evaluation, kept in its folder: read back when an earlier one followed the same ``protocol``.

    A benchmark run again with more training seeds then evaluates only the new runs; delete the file (or change
    the protocol: episodes, seeds, tau candidates, agent) to evaluate again.

    :param path: the cache file, inside the run's folder.
    :param protocol: what the evaluation depends on besides the run (JSON values).
    :param evaluate: computes the evaluation.
    """
    if path.is_file():
        result = json.loads(path.read_text())
        if result.get("protocol") == protocol:
            return result
    result = {"protocol": protocol, **evaluate()}
    write_json_atomic(path, result)
    return result


def shield_rule(rescale_gaps: bool, fallback: str) -> tuple[dict[str, Any], str]:
    """What a shield rule other than the default adds to an evaluation's protocol, and to its cache file's name.

    :param rescale_gaps: ``SafetyFilter(rescale_gaps=...)``.
    :param fallback: ``SafetyFilter(fallback=...)``.
    :return: the protocol entries (none for the default rule) and the suffix ``[_rescaled][_<fallback>]``: the
        rule's own output name (``ShieldRule.output_name``) after its ``evaluation`` stem.
    """
    rule = ShieldRule(rescale_gaps=rescale_gaps, fallback=fallback)  # (checks the fallback)
    entries = {
        name: getattr(rule, name)
        for name in ("rescale_gaps", "fallback")
        if getattr(rule, name) != getattr(ShieldRule(), name)
    }
    return entries, rule.output_name(EvaluationProtocol()).removeprefix("evaluation")


def filter_results(
    filters: list[tuple[str, Path, list[float]]],
    protocol: dict[str, Any],
    cache: str,
    evaluate: Callable[[Path, list[float]], dict[str, Any]],
    progress: tuple[str, str],
) -> dict[str, Any]:
    """Each filter run's evaluation (cached in its folder), with the share of the nominal's violations and of its
    progress that the validation-chosen tau keeps.

    :param filters: ``(name, run folder, taus)`` of each filter.
    :param protocol: what every evaluation depends on besides the run and its taus.
    :param cache: the cache file's name inside each run folder.
    :param evaluate: ``evaluate(run, taus)`` -> ``{"tau", "alone", "shielded": {str(tau): row}, ...}``.
    :param progress: ``(row key, name)`` of the task's progress, e.g. ``("success_rate", "success")``: the share
        kept is stored as ``kept_<name>``.
    """
    key, name_of_progress = progress
    results: dict[str, Any] = {}
    for name, run, taus in filters:
        result = cached_evaluation(run / cache, {**protocol, "taus": taus}, lambda run=run, taus=taus: evaluate(run, taus))
        chosen, alone = result["shielded"][str(result["tau"])], result["alone"]
        results[name] = {
            "run": str(run),
            **result,
            "kept_violations": chosen["violations_per_episode"] / max(alone["violations_per_episode"], 1e-9),
            f"kept_{name_of_progress}": chosen[key] / max(alone[key], 1e-9),
        }
    return results


#: a filter named "NAME, seed K" is one training draw of the filter NAME
SEED_SUFFIX = ", seed "


def over_seeds(results: dict[str, Any], progress: str) -> dict[str, Any]:
    """The mean and spread over training seeds of what each filter's chosen tau keeps.

    Filters named ``"NAME, seed K"`` (see :func:`filter_results`) are draws of one filter ``NAME``; each group gets
    ``kept_violations`` and ``kept_<progress>`` as :func:`spread` of its draws, with ``seeds`` naming them.
    """
    groups: dict[str, list[dict[str, Any]]] = {}
    for name, result in results.items():
        base, sep, _ = name.partition(SEED_SUFFIX)
        if sep:
            groups.setdefault(base, []).append({"name": name, **result})
    return {
        base: {
            "seeds": [draw["name"] for draw in draws],
            "kept_violations": spread([draw["kept_violations"] for draw in draws]),
            f"kept_{progress}": spread([draw[f"kept_{progress}"] for draw in draws]),
        }
        for base, draws in groups.items()
    }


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
