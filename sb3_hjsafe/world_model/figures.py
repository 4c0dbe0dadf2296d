"""The figure of decoded k-step rollouts beside the true frames (the paper's "Visual observations predicted")."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sb3_hjsafe.common.utils import atomic_path

_ROWS = (("true", "true frame"), ("reconstructed", "decoded true latent"), ("predicted", "decoded prediction"))


def plot_rollouts(examples: dict[str, np.ndarray], path: str | Path, title: str | None = None) -> Path:
    """Save a grid: for each example, the true frames, their decoded latents and the decoded open-loop predictions.

    :param examples: ``"true"``, ``"predicted"`` and optionally ``"reconstructed"`` uint8 frames ``(n, k, h, w, 3)``
        (the second output of :func:`~sb3_hjsafe.world_model.metrics.rollout_metrics`).
    :param path: the image file to write (atomically; the format follows the suffix).
    :param title: the figure title.
    :return: the path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(key, label) for key, label in _ROWS if key in examples]
    if not {"true", "predicted"} <= {key for key, _ in rows}:
        raise ValueError(f"examples need 'true' and 'predicted' frames, got {sorted(examples)}")
    n, k = examples["true"].shape[:2]
    figure, axes = plt.subplots(n * len(rows), k, figsize=(1.3 * k + 1.2, 1.3 * n * len(rows)), squeeze=False)
    for example in range(n):
        for row, (key, label) in enumerate(rows):
            for step in range(k):
                ax = axes[example * len(rows) + row, step]
                ax.imshow(examples[key][example, step])
                ax.set_xticks([])
                ax.set_yticks([])
                if example == 0 and row == 0:
                    ax.set_title(f"t+{step + 1}", fontsize=8)
                if step == 0:
                    ax.set_ylabel(label, fontsize=6)
    if title:
        figure.suptitle(title, fontsize=9)
    figure.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format=path.suffix.lstrip(".") or "png", dpi=120)
    plt.close(figure)
    return path
