"""The paper's probing figure: accuracy on failure states against accuracy on non-failure states, per backbone."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from sb3_hjsafe.common.utils import atomic_path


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
                str(result["backbone"]),
                bool(result["finetune"]),
                float(result["failure_accuracy"]),
                float(result["non_failure_accuracy"]),
            )
        )
    if not points:
        raise ValueError("accuracy_scatter needs at least one result")
    path = Path(path)
    suffix = path.suffix.lstrip(".").lower()
    if suffix not in ("png", "pdf", "svg"):
        raise ValueError(f"figure path {path} must end in .png, .pdf or .svg")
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
        for backbone, _, x, y in points:
            axes.annotate(backbone, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
        axes.set(xlim=(0, 1.02), ylim=(0, 1.02), xlabel="accuracy on failure states", ylabel="accuracy on non-failure states")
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
