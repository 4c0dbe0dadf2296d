"""The latent failure classifier ``h(z)``: where a simulator gives only failure labels, it defines the margin.

>>> from sb3_hjsafe.classifier import FailureClassifier, train_classifier  # doctest: +SKIP
>>> run = train_classifier("datasets/dubins", output_dir="runs/classifier/dinov2_cls")  # doctest: +SKIP
>>> model = HJDQN("CnnPolicy", env, backbone=run.classifier.backbone, margin=run.classifier)  # doctest: +SKIP

See :mod:`sb3_hjsafe.classifier.trainer` for training (its options: :mod:`~sb3_hjsafe.classifier.config`),
:mod:`~sb3_hjsafe.classifier.metrics` and :mod:`~sb3_hjsafe.classifier.figures` for the paper's probing table
and figure, and :class:`~sb3_hjsafe.classifier.ClassifierMargin` for its use as the margin of an HJ model.
"""

from sb3_hjsafe.classifier.config import ClassifierConfig, config_from_entry, load_classifier_config
from sb3_hjsafe.classifier.figures import accuracy_scatter, margin_map
from sb3_hjsafe.classifier.head import ClassifierHead
from sb3_hjsafe.classifier.losses import classifier_loss, gradient_penalty, hinge_loss
from sb3_hjsafe.classifier.metrics import (
    class_accuracies,
    first_batch_correlation,
    pearson_correlation,
    probe_metrics,
    probe_table,
    trajectory_correlation,
)
from sb3_hjsafe.classifier.model import ClassifierMargin, FailureClassifier
from sb3_hjsafe.classifier.trainer import ClassifierRun, build_classifier, encode_frames, train_classifier

__all__ = [
    "ClassifierConfig",
    "ClassifierHead",
    "ClassifierMargin",
    "ClassifierRun",
    "FailureClassifier",
    "accuracy_scatter",
    "build_classifier",
    "class_accuracies",
    "classifier_loss",
    "config_from_entry",
    "encode_frames",
    "first_batch_correlation",
    "gradient_penalty",
    "hinge_loss",
    "load_classifier_config",
    "margin_map",
    "pearson_correlation",
    "probe_metrics",
    "probe_table",
    "train_classifier",
    "trajectory_correlation",
]
