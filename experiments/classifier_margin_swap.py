"""A failure classifier's ``h(z)`` as the margin of a critic on another backbone, read from the raw frames.

``sb3-hjsafe train`` binds a classifier margin to the critic's own backbone (``FailureClassifier.bind``: a frozen
critic hands it latents). To ask whether a pre-trained critic's result comes from its features or from its margin
(a classifier on the same frozen features), a critic from scratch is trained on the pre-trained classifier's margin
instead; this module is that margin, as a ``"module:function"`` a config names (saved with the model by name):

    sb3-hjsafe train --algo hjddpg --env sb3_hjsafe/G1PlaceAppleInBowl-v0 --seed 3 --output runs/g1_hj_swap_s3 \\
        --hyperparams "margin=experiments.classifier_margin_swap:classifier_margin" n_timesteps=15000

The classifier file is ``$SB3_HJSAFE_MARGIN_CLASSIFIER`` (default: the ManiSkill pre-trained grid's frozen
EfficientNet-Lite0 classifier). It is read once per process, on the CPU.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Any

import numpy as np

from sb3_hjsafe.classifier import FailureClassifier
from sb3_hjsafe.classifier.head import select_inputs

#: the environment variable naming the classifier file, and its default
CLASSIFIER_VARIABLE = "SB3_HJSAFE_MARGIN_CLASSIFIER"
DEFAULT_CLASSIFIER = "runs/grid/maniskill_standardized/classifiers/efficientnet_lite0/classifier.safetensors"


@functools.cache
def _classifier(path: str) -> FailureClassifier:
    if not Path(path).is_file():
        raise FileNotFoundError(f"no failure classifier at {path} (set {CLASSIFIER_VARIABLE} to a classifier.safetensors)")
    return FailureClassifier.load(path, device="cpu")


def classifier_margin(observation: Any, info: dict[str, Any]) -> float:
    """``h`` of one raw observation (an image, or a dict holding the classifier's image and proprioception keys)."""
    classifier = _classifier(os.environ.get(CLASSIFIER_VARIABLE, DEFAULT_CLASSIFIER))
    return float(np.asarray(classifier.predict_margin(select_inputs(observation, classifier.options))).reshape(-1)[0])
