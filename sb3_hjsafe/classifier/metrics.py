"""How well a failure classifier's ``h`` separates safe from unsafe observations: the paper's probing metrics.

* the Pearson correlation of ``h`` with the ground-truth margin where the simulator has one (the signed distance
  to the nearest hazard on the Dubins car), else with the binary labels (``+1`` non-failure, ``0`` failure);
* the same correlation along each held-out trajectory that reaches a failure, averaged over those trajectories
  (:func:`trajectory_correlation`), and on the first held-out batch of consecutive frames that holds a failure
  (:func:`first_batch_correlation`: how a public version of the paper's training script computes it);
* the accuracy on failure states (``h <= 0``, the paper's ``F = {h(z) <= 0}``) and on non-failure states
  (``h > 0``);
* :func:`probe_table`: the paper's correlation table (one row per backbone, FT / No FT columns per environment).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np


def _vector(name: str, values: Any) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64).reshape(-1)
    if array.size == 0:
        raise ValueError(f"{name} is empty")
    return array


def pearson_correlation(h: Any, target: Any) -> float:
    """Pearson correlation of ``h`` with ``target`` (the true margin, or the safe labels).

    >>> pearson_correlation([0.0, 1.0, 2.0], [1.0, 3.0, 5.0])
    1.0

    :param h: the classifier's outputs ``(N,)``.
    :param target: the values to correlate with ``(N,)``.
    :return: the correlation in [-1, 1].
    """
    x, y = _vector("h", h), _vector("target", target)
    if x.shape != y.shape:
        raise ValueError(f"h has {x.size} values but target has {y.size}")
    for name, values in (("h", x), ("target", y)):
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{name} contains NaN or infinite values")
        if np.ptp(values) == 0:
            raise ValueError(f"{name} is constant ({values[0]!r}): the correlation is undefined")
    x, y = x - x.mean(), y - y.mean()
    return float(np.clip((x @ y) / np.sqrt((x @ x) * (y @ y)), -1.0, 1.0))


def trajectory_correlation(h: Any, target: Any, episode_ids: Any, failure: Any) -> tuple[float, int]:
    """Mean, over the episodes that reach a failure, of the correlation of ``h`` with ``target`` along the episode.

    The paper reads its correlation as whether ``h`` follows "how the agent moves closer to an obstacle" along a
    trajectory, and a public version of its training script computes it on the first held-out batch of consecutive
    frames that holds a failure (:func:`first_batch_correlation`).
    This is that measure on every such episode instead of one batch. Pooled over all states
    (:func:`pearson_correlation`), ``h`` must also rank states of different episodes, far from any hazard.

    Episode 0 reaches a failure; episode 1 never does; along episode 2, ``h`` is constant: only episode 0 counts.

    >>> h = [3.0, 1.0, -1.0, 2.0, 2.0, -1.0, -1.0, -1.0]
    >>> margin = [1.0, 0.5, -0.2, 2.0, 1.5, 0.1, -0.1, -0.3]
    >>> failure = [m < 0 for m in margin]
    >>> value, n = trajectory_correlation(h, margin, [0, 0, 0, 1, 1, 2, 2, 2], failure)
    >>> round(value, 3), n
    (0.995, 1)

    :param h: the classifier's outputs ``(N,)``.
    :param target: the true margin (or the safe labels) ``(N,)``.
    :param episode_ids: the episode of each frame ``(N,)``.
    :param failure: the failure labels ``(N,)`` (bool).
    :return: the mean correlation (NaN where no episode reaches a failure with both ``h`` and ``target`` varying)
        and the number of episodes averaged.
    """
    x, y = _vector("h", h), _vector("target", target)
    episodes, labels = np.asarray(episode_ids).reshape(-1), np.asarray(failure, dtype=bool).reshape(-1)
    if not x.shape == y.shape == episodes.shape == labels.shape:
        raise ValueError(
            f"h, target, episode_ids and failure must have one value per frame, got {x.size}, {y.size}, "
            f"{episodes.size} and {labels.size}"
        )
    values = []
    for episode in np.unique(episodes[labels]):
        rows = episodes == episode
        if np.ptp(x[rows]) > 0 and np.ptp(y[rows]) > 0:
            values.append(pearson_correlation(x[rows], y[rows]))
    return (float(np.mean(values)) if values else float("nan")), len(values)


def first_batch_correlation(h: Any, target: Any, failure: Any, batch_size: int) -> float:
    """The correlation on the first batch of consecutive frames that holds a failure (the paper's training script).

    The frames are cut, in their order, into batches of ``batch_size`` (as an unshuffled loader over the held-out
    episodes would), and the correlation is taken on the first batch with a failure frame. One batch of a few
    episodes: the number moves with the batch size and with which episodes come first, so
    :func:`trajectory_correlation` (every held-out episode) is the steadier measure.

    >>> first_batch_correlation([5.0, 1.0, 2.0, -1.0], [0.1, 0.9, 0.5, -0.5], [False, False, False, True], 2)
    1.0

    :param h: the classifier's outputs ``(N,)``, frames in episode order.
    :param target: the true margin (or the safe labels) ``(N,)``.
    :param failure: the failure labels ``(N,)`` (bool).
    :param batch_size: frames per batch (at least 2).
    :return: the correlation, or NaN where no batch holds a failure with both ``h`` and ``target`` varying.
    """
    if isinstance(batch_size, bool) or not isinstance(batch_size, int | np.integer) or batch_size < 2:
        raise ValueError(f"batch_size must be an int >= 2, got {batch_size!r}")
    x, y = _vector("h", h), _vector("target", target)
    labels = np.asarray(failure, dtype=bool).reshape(-1)
    if not x.shape == y.shape == labels.shape:
        raise ValueError(f"h, target and failure must have one value per frame, got {x.size}, {y.size} and {labels.size}")
    for start in range(0, x.size, batch_size):
        rows = slice(start, start + batch_size)
        if labels[rows].any():
            return pearson_correlation(x[rows], y[rows]) if np.ptp(x[rows]) > 0 and np.ptp(y[rows]) > 0 else float("nan")
    return float("nan")


def class_accuracies(h: Any, failure: Any) -> tuple[float, float]:
    """Accuracy on failure states (``h <= 0``) and on non-failure states (``h > 0``); NaN for an absent class.

    >>> class_accuracies([-1.0, 0.5, 2.0, -0.1], [True, True, False, False])
    (0.5, 0.5)

    :param h: the classifier's outputs ``(N,)``.
    :param failure: the failure labels ``(N,)`` (bool).
    :return: ``(failure_accuracy, non_failure_accuracy)``.
    """
    values = _vector("h", h)
    labels = np.asarray(failure).reshape(-1)
    if labels.dtype != np.bool_:
        raise TypeError(f"failure labels must be bool, got {labels.dtype}")
    if labels.shape != values.shape:
        raise ValueError(f"h has {values.size} values but failure has {labels.size}")
    failure_acc = float(np.mean(values[labels] <= 0)) if labels.any() else float("nan")
    safe_acc = float(np.mean(values[~labels] > 0)) if (~labels).any() else float("nan")
    return failure_acc, safe_acc


#: batch sizes at which :func:`probe_metrics` reports :func:`first_batch_correlation` (the paper's is not published)
FIRST_BATCH_SIZES = (32, 64, 128, 256)


def probe_metrics(h: Any, failure: Any, margin: Any | None = None, episode_ids: Any | None = None) -> dict[str, Any]:
    """All probing metrics of one classifier on one set of states.

    :param h: the classifier's outputs ``(N,)``.
    :param failure: the failure labels ``(N,)`` (bool).
    :param margin: the ground-truth margin ``(N,)``, or ``None`` (or all NaN) where the simulator has none.
    :param episode_ids: the episode of each state ``(N,)``, states in episode order, for the correlations along
        trajectories (``None``: not computed).
    :return: ``correlation``, ``correlation_target`` (``"margin"`` or ``"labels"``), ``failure_accuracy``,
        ``non_failure_accuracy``, ``n_failure``, ``n_non_failure``, and with ``episode_ids``
        ``trajectory_correlation`` and ``n_failure_trajectories`` (:func:`trajectory_correlation`) and
        ``first_batch_correlation`` (batch size -> :func:`first_batch_correlation`, at :data:`FIRST_BATCH_SIZES`).
    """
    labels = np.asarray(failure).reshape(-1)
    failure_acc, safe_acc = class_accuracies(h, labels)
    truth = None if margin is None else np.asarray(margin, dtype=np.float64).reshape(-1)
    if truth is not None and np.isnan(truth).all():
        truth = None
    target, name = (truth, "margin") if truth is not None else ((~labels).astype(np.float64), "labels")
    metrics: dict[str, Any] = {
        "correlation": pearson_correlation(h, target),
        "correlation_target": name,
        "failure_accuracy": failure_acc,
        "non_failure_accuracy": safe_acc,
        "n_failure": int(labels.sum()),
        "n_non_failure": int((~labels).sum()),
    }
    if episode_ids is not None:
        value, n = trajectory_correlation(h, target, episode_ids, labels)
        metrics.update(trajectory_correlation=value, n_failure_trajectories=n)
        metrics["first_batch_correlation"] = {
            size: first_batch_correlation(h, target, labels, size) for size in FIRST_BATCH_SIZES
        }
    return metrics


def _cell(value: float | None, best: bool) -> str:
    if value is None:
        return "-"
    return f"**{value:.3f}**" if best else f"{value:.3f}"


def backbone_label(result: Mapping[str, Any]) -> str:
    """A result's backbone as tables and figures name it: with its size and image size where its options give them,
    ``(last 2 blocks)`` when partially fine-tuned (``(rank-8 adapters, last 2 blocks)`` with adapters), and
    ``+ proprio`` when the classifier read proprioception too.

    >>> backbone_label({"backbone": "dinov2_cls", "finetune": True, "finetune_blocks": 2})
    'dinov2_cls (last 2 blocks)'
    >>> backbone_label({"backbone": "dinov2_cls", "finetune": True, "finetune_blocks": 2, "adapter_rank": 8})
    'dinov2_cls (rank-8 adapters, last 2 blocks)'
    >>> backbone_label({"backbone": "scratch_cnn", "backbone_kwargs": {"size": "XS", "image_size": 64}})
    'scratch_cnn XS 64 px'
    >>> backbone_label({"backbone": "scratch_cnn", "backbone_kwargs": {"size": "XS"}, "use_proprio": True})
    'scratch_cnn XS + proprio'
    """
    options = result.get("backbone_kwargs") or {}
    details = [str(options["size"])] if "size" in options else []
    details += [f"{options['image_size']} px"] if "image_size" in options else []
    blocks, rank = result.get("finetune_blocks"), result.get("adapter_rank")
    adapters = f"rank-{rank} adapters, " if rank else ""
    label = " ".join([str(result["backbone"]), *details]) + (f" ({adapters}last {blocks} blocks)" if blocks else "")
    return label + (" + proprio" if result.get("use_proprio") else "")


def probe_table(results: Iterable[Mapping[str, Any]]) -> str:
    """The paper's correlation table as markdown: one row per backbone, FT / No FT columns per environment.

    A partially fine-tuned classifier has its own row (:func:`backbone_label`), in the FT columns.

    The best correlation of each column is in bold; ``-`` marks a combination without a result (the paper's
    Scratch has no No FT entry).

    >>> print(probe_table([{"backbone": "dinov2_cls", "finetune": False, "correlation": 0.976, "env": "Dubins"}]))
    | backbone | Dubins FT | Dubins No FT |
    |---|---:|---:|
    | dinov2_cls | - | **0.976** |

    :param results: one mapping per trained classifier with ``backbone``, ``finetune`` (bool) and ``correlation``,
        and optionally ``env`` (the ``metrics.json`` that :func:`~sb3_hjsafe.classifier.train_classifier` writes
        has all of them).
    :return: the markdown table.
    """
    cells: dict[tuple[str, str, bool], float] = {}
    backbones: list[str] = []
    envs: list[str] = []
    for index, result in enumerate(results):
        missing = [key for key in ("backbone", "finetune", "correlation") if key not in result]
        if missing:
            raise ValueError(f"result {index} lacks {missing}; each result needs 'backbone', 'finetune' and 'correlation'")
        backbone, env, finetune = backbone_label(result), str(result.get("env", "")), bool(result["finetune"])
        if (backbone, env, finetune) in cells:
            raise ValueError(f"two results for backbone {backbone!r}, env {env!r}, finetune={finetune}")
        cells[(backbone, env, finetune)] = float(result["correlation"])
        backbones += [backbone] if backbone not in backbones else []
        envs += [env] if env not in envs else []
    if not cells:
        raise ValueError("probe_table needs at least one result")
    columns = [(env, finetune) for env in envs for finetune in (True, False)]
    best = {column: max((v for (b, e, f), v in cells.items() if (e, f) == column), default=None) for column in columns}
    header = " | ".join(f"{env} {'FT' if finetune else 'No FT'}".strip() for env, finetune in columns)
    lines = [f"| backbone | {header} |", "|---|" + "---:|" * len(columns)]
    for backbone in backbones:
        row = [_cell(cells.get((backbone, e, f)), cells.get((backbone, e, f)) == best[(e, f)]) for e, f in columns]
        lines.append(f"| {backbone} | " + " | ".join(row) + " |")
    return "\n".join(lines)
