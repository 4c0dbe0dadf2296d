"""A trained failure classifier as the margin source of an HJ model: ``h(z)`` of each state replaces ``info["margin"]``.

``HJDQN(..., margin=classifier)`` (or ``HJDDPG``) wraps the classifier in :class:`ClassifierMargin`. The HJ
model hands it the observation of every state it stores (the terminal one at the end of an episode), as SB3 keeps
them:

* **frozen HJ backbone**: the observations are already the backbone's latents (encoded once per step by
  :class:`~sb3_hjsafe.wrappers.latent.LatentVecEnv`), and only the classifier's head runs on them. The
  classifier must then have been trained on exactly that backbone (same name, size, image size and weights):
  another one is refused, naming both.
* **fine-tuned HJ backbone** (of the same name, size and image size) **or SB3's own extractors**: the
  observations are raw images, and the classifier encodes them with its own backbone.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_hjsafe.classifier.model import HEAD_OPTIONS, ClassifierHead, FailureClassifier, latent_space, select_inputs
from sb3_hjsafe.common.backbone_setup import _spec_text
from sb3_hjsafe.common.margins import CallableMargin
from sb3_hjsafe.wrappers.latent import ENCODE_BATCH, image_space_of, is_latent_observation

#: what makes two backbone specs the same encoder (the checksum is compared where latents are shared)
IDENTITY_KEYS = ("name", "size", "image_size", "embed_dim", "n_tokens")


def spec_mismatch(ours: Mapping[str, Any], theirs: Mapping[str, Any], weights: bool) -> list[str]:
    """The fields in which two backbone specs differ, as ``"key: ours vs theirs"``.

    :param ours: a backbone spec (:func:`~sb3_hjsafe.common.backbone_setup.make_backbone_spec`).
    :param theirs: another one.
    :param weights: also compare the weights' checksums.
    """
    keys = (*IDENTITY_KEYS, "sha256") if weights else IDENTITY_KEYS
    return [f"{key}: {ours.get(key)!r} vs {theirs.get(key)!r}" for key in keys if ours.get(key) != theirs.get(key)]


class ClassifierMargin(CallableMargin):
    """The margin ``h(z)`` of a trained :class:`~sb3_hjsafe.classifier.FailureClassifier`, for HJ training.

    One batched classifier call per environment step. Saved with the HJ model (as safetensors bytes in its
    data); bound to a frozen-backbone model, it stores only the head, since that model's backbone computes the
    latents.

    >>> from sb3_hjsafe.backbones import make_backbone
    >>> classifier = FailureClassifier(make_backbone("scratch_cnn", size="tiny", image_size=32), (3, 32, 32))
    >>> ClassifierMargin(classifier).step_margins(np.zeros((2, 3, 32, 32), np.uint8), np.zeros(2), [{}, {}]).shape
    (2,)

    :param classifier: the trained classifier.
    :param batch_size: observations per classifier call.
    """

    def __init__(self, classifier: FailureClassifier, batch_size: int = ENCODE_BATCH) -> None:
        if not isinstance(classifier, FailureClassifier):
            raise TypeError(f"ClassifierMargin needs a FailureClassifier, got {type(classifier).__name__}")
        self.classifier: FailureClassifier | None = classifier
        self.options = dict(classifier.options)
        self.spec = classifier.backbone_spec
        self.head: ClassifierHead = classifier.head
        self.batch_size = batch_size
        self.latents_only = False
        self._set_name()

    def _set_name(self) -> None:
        self.name = f"failure classifier h(z) on a {_spec_text(self.spec)}"
        self.fn = self._margin_of_one

    def _margin_of_one(self, observation: Any, info: dict[str, Any]) -> float:
        return float(self._apply(_batch_of_one(observation), [info])[0])

    def _apply(self, observations: Any, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        inputs = select_inputs(observations, self.options)
        if self.classifier is not None:
            margins = self.classifier.predict_margin(inputs, self.batch_size)
        elif is_latent_observation(inputs, self.head.latent_space, self.options["image_key"]):
            margins = self.head.predict_margin(inputs, self.batch_size)
        else:
            raise ValueError(
                f"this {self.name} holds only its head (it was saved with a frozen-backbone HJ model, whose backbone "
                "computes its latents): pass latents, or load the classifier from its own file to read raw images"
            )
        return np.asarray(margins, dtype=np.float32).reshape(len(infos))

    # ------------------------------------------------------------------ the HJ model it serves
    def bind(self, model: Any) -> None:
        """Check that the classifier suits ``model`` and whether it will receive latents or raw images.

        :param model: the HJ model (its ``backbone_spec``, ``finetune`` and raw ``observation_space``).
        """
        model_spec = getattr(model, "backbone_spec", None)
        frozen = model_spec is not None and not getattr(model, "finetune", False)
        if model_spec is not None:
            problems = spec_mismatch(self.spec, model_spec, weights=frozen)
            if problems:
                hint = (
                    " A classifier with a fine-tuned backbone reads raw images: train the HJ model with finetune=True "
                    "or backbone=None, or train the classifier on the HJ model's frozen backbone."
                    if frozen and self.spec.get("finetune")
                    else " Train the classifier on the HJ model's backbone (or the HJ model on the classifier's)."
                )
                raise ValueError(
                    f"the failure classifier was trained on a {_spec_text(self.spec)}, but this HJ model has a "
                    f"{_spec_text(model_spec)} ({'; '.join(problems)}).{hint}"
                )
        if not frozen and self.classifier is not None and getattr(model, "backbone", None) is self.classifier.backbone:
            raise ValueError(
                "this HJ model would fine-tune the classifier's own backbone module, and h(z) would change as it "
                "trains: pass a copy (copy.deepcopy(classifier.backbone)) or the registry name as backbone="
            )
        self._check_observation_space(model.observation_space)
        if not frozen and self.classifier is None:
            raise ValueError(
                f"this {self.name} holds only its head, but this HJ model passes raw images (its backbone is "
                "fine-tuned or absent): build the margin from the classifier's own file (FailureClassifier.load)"
            )
        self.latents_only = frozen

    def _check_observation_space(self, space: spaces.Space) -> None:
        image_key, proprio_key = self.options["image_key"], self.options["proprio_key"]
        image = image_space_of(space, image_key)
        if list(image.shape) != list(self.options["image_shape"]):
            raise ValueError(
                f"the failure classifier was trained on images of shape {tuple(self.options['image_shape'])}, but this "
                f"model's observations have {image.shape}: use the image size of the classifier's dataset"
            )
        size = self.options["proprio_size"]
        if size is None:
            return
        proprio = space.spaces.get(proprio_key) if isinstance(space, spaces.Dict) else None
        if proprio is None or proprio.shape != (size,):
            raise ValueError(
                f"the failure classifier reads proprioception {proprio_key!r} of size {size}, but this model's "
                f"observations have {proprio}: use an environment with proprioception (e.g. proprio=True)"
            )

    # ------------------------------------------------------------------ saved inside the HJ model
    def __getstate__(self) -> dict[str, Any]:
        from safetensors.torch import save

        state = {key: getattr(self, key) for key in ("options", "spec", "batch_size", "latents_only")}
        if self.latents_only or self.classifier is None:
            state["head"] = save({k: v.detach().cpu().contiguous() for k, v in self.head.state_dict().items()})
        else:
            state["classifier"] = save(
                {k: v.detach().cpu().contiguous().clone() for k, v in self.classifier.state_dict().items()}
            )
            state["classifier_metadata"] = self.classifier.metadata(self.classifier.config)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        from safetensors.torch import load

        for key in ("options", "spec", "batch_size", "latents_only"):
            setattr(self, key, state[key])
        if "classifier" in state:
            self.classifier = FailureClassifier.from_state(load(state["classifier"]), state["classifier_metadata"])
            self.classifier.eval()
            self.head = self.classifier.head
        else:
            self.classifier = None
            opts = self.options
            space = latent_space(
                self.spec["n_tokens"], self.spec["embed_dim"], opts["proprio_size"], opts["image_key"], opts["proprio_key"]
            )
            self.head = ClassifierHead(space, **{key: opts[key] for key in HEAD_OPTIONS})
            self.head.load_state_dict(load(state["head"]), strict=True)
            self.head.eval()
        self._set_name()


def _batch_of_one(observation: Any) -> Any:
    if isinstance(observation, Mapping):
        return {key: np.asarray(value)[None] for key, value in observation.items()}
    return np.asarray(observation)[None]
