"""Probing figures: the paper's accuracy scatter (failure vs non-failure accuracy) and, on Dubins, ``h`` over the arena."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from sb3_hjsafe.classifier.metrics import backbone_label
from sb3_hjsafe.common.utils import atomic_path


def _figure_path(path: str | Path) -> tuple[Path, str]:
    """The path and its format, or a ValueError for a format matplotlib is not asked to write here."""
    path = Path(path)
    suffix = path.suffix.lstrip(".").lower()
    if suffix not in ("png", "pdf", "svg"):
        raise ValueError(f"figure path {path} must end in .png, .pdf or .svg")
    return path, suffix


def accuracy_scatter(results: Iterable[Mapping[str, Any]], path: str | Path, title: str | None = None) -> Path:
    """Scatter of failure accuracy (x) against non-failure accuracy (y), one point per classifier, ``y = x`` dashed.

    Fine-tuned classifiers are drawn as filled circles, frozen ones as open squares, each labelled with its
    backbone. The file is written atomically, in the format its suffix names (``.png``, ``.pdf``, ``.svg``).

    :param results: one mapping per classifier with ``backbone``, ``finetune``, ``failure_accuracy`` and
        ``non_failure_accuracy`` (the ``metrics.json`` of :func:`~sb3_hjsafe.classifier.train_classifier`).
    :param path: where to save the figure.
    :param title: the figure's title.
    :return: the path.
    """
    import matplotlib

    matplotlib.use("Agg")  # files only: no display is needed or assumed
    import matplotlib.pyplot as plt

    points = []
    for index, result in enumerate(results):
        missing = [k for k in ("backbone", "finetune", "failure_accuracy", "non_failure_accuracy") if k not in result]
        if missing:
            raise ValueError(f"result {index} lacks {missing}")
        points.append(
            (
                backbone_label(result),
                bool(result["finetune"]),
                float(result["failure_accuracy"]),
                float(result["non_failure_accuracy"]),
            )
        )
    if not points:
        raise ValueError("accuracy_scatter needs at least one result")
    path, suffix = _figure_path(path)
    figure, axes = plt.subplots(figsize=(4.5, 4.5))
    try:
        axes.plot([0, 1], [0, 1], linestyle="--", color="grey", linewidth=1, label="y = x")
        for finetune, marker, name in ((True, "o", "FT"), (False, "s", "No FT")):
            chosen = [p for p in points if p[1] == finetune]
            if chosen:
                axes.scatter(
                    [p[2] for p in chosen],
                    [p[3] for p in chosen],
                    marker=marker,
                    facecolors="C0" if finetune else "none",
                    edgecolors="C0",
                    label=name,
                )
        # points within a few hundredths of each other get their labels stacked, one line apart, not on top
        placed: list[tuple[float, float]] = []
        for backbone, _, x, y in points:
            line = sum(abs(x - px) < 0.03 and abs(y - py) < 0.03 for px, py in placed)
            placed.append((x, y))
            axes.annotate(backbone, (x, y), textcoords="offset points", xytext=(4, 4 - 9 * line), fontsize=7)
        # the whole square, unless every accuracy is high: then the corner that holds them (the usual case)
        low = min(min(p[2] for p in points), min(p[3] for p in points))
        start = 0.0 if low < 0.5 else max(0.0, np.floor((low - 0.05) * 20) / 20)
        limits = (start, 1.0 + 0.02 * (1.0 - start))
        axes.set(xlim=limits, ylim=limits, xlabel="accuracy on failure states", ylabel="accuracy on non-failure states")
        axes.set_aspect("equal")
        axes.legend(loc="lower left", fontsize=8)
        if title:
            axes.set_title(title)
        figure.tight_layout()
        with atomic_path(path) as tmp:
            figure.savefig(tmp, format=suffix, dpi=150)
    finally:
        plt.close(figure)
    return path


def margin_map(
    classifier: Any,
    env: Any,
    path: str | Path,
    theta: float = 0.0,
    n_points: int = 41,
) -> dict[str, Any]:
    """``h`` of a classifier next to the true margin over the Dubins arena, with the numbers that compare them.

    Every ``(x, y)`` of an ``n_points x n_points`` grid is rendered with the car at heading ``theta`` (as the BRS
    maps are) and scored by the classifier. The held-out frames of a dataset lie where its controller drove; the
    grid weighs the whole arena evenly and shows where ``h`` stops following the distance. Written atomically.

    :param classifier: a trained :class:`~sb3_hjsafe.classifier.FailureClassifier`.
    :param env: a :class:`~sb3_hjsafe.envs.DubinsCarEnv` with the classifier's image size.
    :param path: where to save the figure (``.png``, ``.pdf`` or ``.svg``).
    :param theta: the car's heading in every image.
    :param n_points: grid points per side (at least 2).
    :return: ``grid_correlation`` (Pearson of ``h`` with the margin over the grid), ``failure_set`` (IoU of
        ``{h <= 0}`` with the true failure set, and the shares of each set the other misses, as for BRS maps),
        ``theta``, ``n_points`` and ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm

    from sb3_hjsafe.classifier.metrics import pearson_correlation
    from sb3_hjsafe.envs import DubinsCarEnv
    from sb3_hjsafe.eval.brs import compare_unsafe_sets, learned_value_map

    env = getattr(env, "unwrapped", env)
    if not isinstance(env, DubinsCarEnv):
        raise TypeError(f"margin_map draws the Dubins arena: env must be a DubinsCarEnv, got {type(env).__name__}")
    if isinstance(n_points, bool) or not isinstance(n_points, int) or n_points < 2:
        raise ValueError(f"n_points must be an int >= 2, got {n_points!r}")
    path, suffix = _figure_path(path)
    arena = env.config.arena
    xs = ys = np.linspace(-arena, arena, n_points)
    h = learned_value_map(classifier.predict_margin, env, xs, ys, theta)
    grid_x, grid_y = np.meshgrid(xs, ys, indexing="ij")
    margin = np.asarray(env.margin(grid_x, grid_y))
    # {h <= 0} is the classifier's failure set; compare_unsafe_sets takes sets as {value < 0}
    failure_set = compare_unsafe_sets(np.where(h <= 0, -1.0, 1.0), margin)
    figure, axes = plt.subplots(1, 2, figsize=(8.4, 3.8))
    try:
        extent = (-arena, arena, -arena, arena)
        for ax, values, title in ((axes[0], margin, "true margin"), (axes[1], h, "classifier h(z)")):
            # white at 0 on both panels: red is failure, blue is safe, whatever each one's scale
            spread = max(float(np.abs(values).max()), 1e-6)
            norm = TwoSlopeNorm(0.0, vmin=min(float(values.min()), -spread / 100), vmax=max(float(values.max()), spread / 100))
            image = ax.imshow(values.T, origin="lower", extent=extent, cmap="RdBu", norm=norm)
            ax.contour(xs, ys, values.T, levels=[0.0], colors="k", linewidths=0.8)
            for cx, cy in env.config.hazards:
                ax.add_patch(plt.Circle((cx, cy), env.config.hazard_radius, fill=False, ls="--", color="0.3"))
            ax.set(title=title, xlabel="x", aspect="equal")
            figure.colorbar(image, ax=ax, shrink=0.85)
        axes[0].set_ylabel("y")
        correlation = pearson_correlation(h, margin)
        figure.suptitle(
            f"theta = {theta:.2f} rad: correlation over the grid {correlation:.3f}, failure-set IoU {failure_set['iou']:.3f}",
            fontsize=10,
        )
        figure.tight_layout()
        with atomic_path(path) as tmp:
            figure.savefig(tmp, format=suffix, dpi=120)
    finally:
        plt.close(figure)
    return {
        "grid_correlation": correlation,
        "failure_set": failure_set,
        "theta": theta,
        "n_points": n_points,
        "path": str(path),
    }
