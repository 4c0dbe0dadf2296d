"""The latent failure classifier ``h(z)``: a registry backbone's tokens, pooled with proprioception, then an MLP.

The latent state ``z`` is what every other part of the package computes from an observation: the backbone's
tokens ``(T, D)``, pooled and fused with a proprioception embedding by
:class:`~sb3_hjsafe.backbones.LatentExtractor` (the same head the HJ critics use). The MLP maps ``z`` (``d``
features) through ``512 -> 256 -> 1`` to ``h``; ``h > 0`` means safe.

The backbone is frozen (the classifier trains on latents computed once), fine-tuned (the loss backpropagates into
it, in its own optimizer parameter group), or trained from scratch (a random-init backbone such as
``scratch_vit``, fine-tuned end to end: the paper's "Scratch").

A classifier is saved as one safetensors file: the weights of the backbone and the head, with its options, its
backbone spec (:class:`~sb3_hjsafe.backbones.spec.BackboneSpec`), its training config and the
package versions in the file's metadata. Loading rebuilds the backbone from the spec without fetching weights.

As the margin source of an HJ model (``HJDQN(..., margin=classifier)``, or ``HJDDPG``; the classifier offers
itself as one, :meth:`FailureClassifier.as_margin_source`), :class:`ClassifierMargin` receives the observation of
every state the HJ model stores (the terminal one at the end of an episode), as SB3 keeps them:

* **frozen HJ backbone**: the observations are already the backbone's latents (encoded once per step by the HJ
  model's :class:`~sb3_hjsafe.backbones.encoding.LatentEncoder`), and only the classifier's head runs on them. The
  classifier must then have been trained on exactly that backbone (same name, size, image size and weights):
  another one is refused, naming both.
* **partially fine-tuned HJ backbone** (``finetune_blocks=k``): the observations are the outputs of the HJ
  backbone's frozen trunk (every block but the last ``k``). The classifier runs its own last ``k`` blocks on them,
  then its head; its trunk must compute what the HJ model's does (checked on a probe image), which holds for a
  classifier on the same frozen backbone, or one that fine-tuned at most its own last ``k`` blocks.
* **fine-tuned HJ backbone** (of the same name, size and image size) **or SB3's own extractors**: the
  observations are raw images, and the classifier encodes them with its own backbone.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from sb3_hjsafe.backbones import Backbone
from sb3_hjsafe.backbones.encoding import ENCODE_BATCH, LatentEncoder, image_space_of
from sb3_hjsafe.backbones.spec import BackboneSpec
from sb3_hjsafe.classifier.head import HEAD_OPTIONS, HIDDEN, ClassifierHead, batched_forward, latent_space, select_inputs
from sb3_hjsafe.common.utils import atomic_path, observation_batch, package_versions, read_safetensors
from sb3_hjsafe.hj.margins import CallableMargin

#: what a classifier file says it is, in its safetensors metadata
FILE_FORMAT = "sb3_hjsafe.failure_classifier"
FORMAT_VERSION = 1
#: largest difference between two trunks' outputs on a probe image that still counts as the same trunk
TRUNK_TOLERANCE = 1e-4
#: constructor options saved with a classifier (everything but the backbone module)
OPTION_NAMES = (
    "image_shape",
    "proprio_size",
    "finetune",
    "finetune_blocks",
    "adapter_rank",
    "pool",
    "proprio_dim",
    "proprio_hidden",
    "proprio_fusion",
    "hidden",
    "image_key",
    "proprio_key",
)


class FailureClassifier(nn.Module):
    """The failure classifier ``h(z)`` over a registry backbone: ``h > 0`` safe, ``h <= 0`` failure.

    >>> from sb3_hjsafe.backbones import make_backbone
    >>> backbone = make_backbone("scratch_cnn", size="tiny", image_size=32)
    >>> classifier = FailureClassifier(backbone, (3, 32, 32), backbone_kwargs={"size": "tiny", "image_size": 32})
    >>> classifier.predict_margin(np.zeros((2, 32, 32, 3), dtype=np.uint8)).shape
    (2,)

    :param backbone: the backbone module (from :func:`~sb3_hjsafe.backbones.make_backbone`).
    :param image_shape: the raw image shape, channel-first ``(3, H, W)``.
    :param proprio_size: length of the proprioception vector it reads; ``None`` for images alone (the paper's
        Dubins setting: the state can be read off the image).
    :param finetune: train the backbone with the head; ``False`` freezes it (kept in eval mode, run without
        autograd).
    :param finetune_blocks: with ``finetune=True``, train only the backbone's last ``k`` blocks (and what follows
        them); the trunk before them is frozen, and training runs it once per frame (see the trainer).
    :param adapter_rank: with ``finetune_blocks``, low-rank adapters of this rank on the attention projections of
        those blocks train instead of the blocks (:meth:`~sb3_hjsafe.backbones.base.Backbone.freeze_trunk`).
    :param backbone_kwargs: the ``make_backbone`` arguments the backbone was built with (other than its name),
        recorded in its spec.
    :param backbone_weights: description of the backbone's weights for its spec (default: from
        ``backbone_kwargs``; without them, "those of the module passed in").
    :param pool: ``"flatten"`` or ``"mean"`` over tokens.
    :param proprio_dim: size of the proprioception embedding.
    :param proprio_hidden: hidden width of the proprioception encoder.
    :param proprio_fusion: ``"concat"`` or ``"tokens"``.
    :param hidden: widths of the MLP's hidden layers.
    :param image_key: key of the image in Dict observations.
    :param proprio_key: key of the proprioception in Dict observations.
    """

    def __init__(
        self,
        backbone: Backbone,
        image_shape: Sequence[int],
        *,
        proprio_size: int | None = None,
        finetune: bool = False,
        finetune_blocks: int | None = None,
        adapter_rank: int | None = None,
        backbone_kwargs: Mapping[str, Any] | None = None,
        backbone_weights: str | None = None,
        pool: str = "flatten",
        proprio_dim: int = 16,
        proprio_hidden: int = 64,
        proprio_fusion: str = "concat",
        hidden: Sequence[int] = HIDDEN,
        image_key: str = "image",
        proprio_key: str = "proprio",
    ) -> None:
        super().__init__()
        if not isinstance(backbone, Backbone):
            raise TypeError(f"backbone must be a sb3_hjsafe.backbones.Backbone (make_backbone), got {type(backbone).__name__}")
        if not isinstance(finetune, bool):
            raise TypeError(f"finetune must be True or False, got {type(finetune).__name__} {finetune!r}")
        if finetune_blocks is not None:
            if not finetune:
                raise ValueError(f"finetune_blocks={finetune_blocks!r} trains the backbone's last blocks: set finetune=True")
            backbone.check_trainable_blocks(finetune_blocks)
        if adapter_rank is not None and finetune_blocks is None:
            raise ValueError(f"adapter_rank={adapter_rank!r} puts adapters in the backbone's last blocks: set finetune_blocks")
        if backbone.embed_dim is None:
            raise ValueError(f"backbone {backbone.cfg.name} does not know its embedding size (embed_dim=None)")
        if proprio_size is not None and (
            isinstance(proprio_size, bool) or not isinstance(proprio_size, int) or proprio_size < 1
        ):
            raise ValueError(f"proprio_size must be a positive int or None, got {proprio_size!r}")
        image = spaces.Box(0, 255, tuple(int(s) for s in image_shape), dtype=np.uint8)
        image_space_of(image)  # names a wrong image shape
        self.options: dict[str, Any] = {
            "image_shape": list(image.shape),
            "proprio_size": proprio_size,
            "finetune": finetune,
            "finetune_blocks": finetune_blocks,
            "adapter_rank": adapter_rank,
            "pool": pool,
            "proprio_dim": proprio_dim,
            "proprio_hidden": proprio_hidden,
            "proprio_fusion": proprio_fusion,
            "hidden": list(hidden),
            "image_key": image_key,
            "proprio_key": proprio_key,
        }
        self.finetune, self.finetune_blocks = finetune, finetune_blocks
        self.image_key, self.proprio_key = image_key, proprio_key
        self.raw_space: spaces.Space = image
        if proprio_size is not None:
            proprio = spaces.Box(-np.inf, np.inf, (proprio_size,), dtype=np.float32)
            self.raw_space = spaces.Dict({image_key: image, proprio_key: proprio})
        self.latent_space = latent_space(backbone.n_tokens(), backbone.embed_dim, proprio_size, image_key, proprio_key)
        self.backbone = backbone
        self.head = ClassifierHead(
            self.latent_space,
            pool=pool,
            proprio_dim=proprio_dim,
            proprio_hidden=proprio_hidden,
            proprio_fusion=proprio_fusion,
            hidden=hidden,
            image_key=image_key,
            proprio_key=proprio_key,
        )
        backbone.requires_grad_(finetune)
        if finetune_blocks is not None:
            backbone.freeze_trunk(finetune_blocks, adapter_rank)
        elif not finetune:
            backbone.eval()
        if backbone_kwargs is None and backbone_weights is None:
            backbone_weights = "those of the module passed in (saved with the classifier)"
        self._spec = BackboneSpec.of(backbone, backbone_kwargs, finetune, backbone_weights).replace(
            finetune_blocks=finetune_blocks, adapter_rank=adapter_rank
        )
        #: a frozen backbone's raw -> latent boundary, the one the HJ models use (``None`` when fine-tuning)
        self.latent_encoder = None if finetune else LatentEncoder(backbone, self.raw_space, "float32", image_key, proprio_key)
        #: the training config it was saved with (filled by :meth:`load`)
        self.config: dict[str, Any] = {}

    @property
    def backbone_spec(self) -> BackboneSpec:
        """The backbone's spec, with the checksum of its current weights (fine-tuning changes them)."""
        return self._spec.with_weights_of(self.backbone)

    def as_margin_source(self) -> ClassifierMargin:
        """This classifier's ``h(z)`` as the margin source of an HJ model (``HJDQN(..., margin=classifier)``)."""
        return ClassifierMargin(self)

    def train(self, mode: bool = True) -> FailureClassifier:
        """Set training mode, keeping a frozen backbone in eval mode (no dropout, no BatchNorm statistics updates).

        :param mode: training (``True``) or evaluation mode.
        """
        super().train(mode)
        if not self.finetune:
            self.backbone.eval()
        elif self.finetune_blocks is not None:
            self.backbone.trunk_eval(self.finetune_blocks)
        return self

    # ------------------------------------------------------------------ torch interface
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """Tokens ``(B, T, D)`` (float32) of raw channel-first images, with autograd only when fine-tuning.

        :param images: ``(B, 3, H, W)``, uint8 or float pixel values in [0, 255].
        """
        with torch.set_grad_enabled(self.finetune and torch.is_grad_enabled()):
            return self.backbone(images).float()

    def encode_trunk_outputs(self, hidden: torch.Tensor) -> torch.Tensor:
        """Tokens ``(B, T, D)`` (float32) from the frozen trunk's outputs of a partially fine-tuned backbone.

        :param hidden: what ``backbone.forward_trunk(images, finetune_blocks)`` returned (cached, any float dtype).
        """
        if self.finetune_blocks is None:
            raise ValueError("only a classifier with finetune_blocks reads trunk outputs; this one reads images or tokens")
        return self.backbone.forward_top(hidden.float(), self.finetune_blocks).float()

    def latents(self, tokens: torch.Tensor, proprio: torch.Tensor | None = None) -> torch.Tensor | dict[str, torch.Tensor]:
        """The head's input: tokens, or a dict of tokens and proprioception when the classifier reads it.

        :param tokens: backbone tokens ``(B, T, D)``.
        :param proprio: proprioception ``(B, P)`` (required when ``proprio_size`` is set).
        """
        if self.options["proprio_size"] is None:
            return tokens
        if proprio is None:
            raise ValueError(f"this classifier reads proprioception ({self.proprio_key!r}); got none")
        return {self.image_key: tokens, self.proprio_key: proprio.float()}

    def features(self, images: torch.Tensor, proprio: torch.Tensor | None = None) -> torch.Tensor:
        """The latent state ``z`` ``(B, d)`` of raw images (and proprioception).

        :param images: ``(B, 3, H, W)`` raw images.
        :param proprio: proprioception ``(B, P)`` when the classifier reads it.
        """
        return self.head.features(self.latents(self.encode(images), proprio))

    def forward(self, observations: torch.Tensor | dict[str, torch.Tensor]) -> torch.Tensor:
        """``h`` ``(B,)`` of raw observations: channel-first images, or a dict of them and the proprioception."""
        if isinstance(observations, dict):
            return self.head.mlp(self.features(observations[self.image_key], observations.get(self.proprio_key)))
        return self.head.mlp(self.features(observations))

    # ------------------------------------------------------------------ numpy interface
    def predict_margin(self, observation: Any, batch_size: int = ENCODE_BATCH) -> np.ndarray:
        """``h`` of raw observations (numpy; one observation or a batch), without autograd.

        Images may be channel-last (as environments and datasets give them) or channel-first (as SB3 stores them).
        For latents (the backbone's tokens, as a frozen HJ model's encoder makes them) use :meth:`latent_margin`.

        :param observation: an image ``(H, W, 3)``/``(3, H, W)``, a batch of them, or a dict holding one of them
            under ``image_key`` (and the proprioception when the classifier reads it).
        :param batch_size: observations per forward pass.
        :return: ``h``, shape ``(B,)`` for a batch, ``()`` for one observation.
        """
        batch, vectorized = observation_batch(select_inputs(observation, self.options), self.raw_space)
        if self.latent_encoder is not None:
            margins = self.head.predict_margin(self.latent_encoder.encode_batch(batch), batch_size)
        else:
            margins = batched_forward(self, batch, True, batch_size, self.image_key)
        return margins if vectorized else margins[0]

    def latent_margin(self, latents: Any, batch_size: int = ENCODE_BATCH) -> np.ndarray:
        """``h`` of latents: the backbone's tokens ``(T, D)`` or a batch of them (any float dtype), or a dict of them
        and the proprioception; only the head runs.

        :param latents: the latents.
        :param batch_size: latents per forward pass.
        :return: ``h``, shape ``(B,)`` for a batch, ``()`` for one.
        """
        return self.head.predict_margin(select_inputs(latents, self.options), batch_size)

    # ------------------------------------------------------------------ saving and loading
    def save(self, path: str | Path, config: Mapping[str, Any] | None = None) -> Path:
        """Write the classifier to one safetensors file (atomically), with its options, spec, config and versions.

        :param path: the file (``.safetensors`` by convention).
        :param config: the training config to record.
        :return: the path.
        """
        from safetensors.torch import save_file

        path = Path(path)
        with atomic_path(path) as tmp:
            save_file(_contiguous(self.state_dict()), str(tmp), metadata=self.metadata(config))
        return path

    def metadata(self, config: Mapping[str, Any] | None = None) -> dict[str, str]:
        """The file metadata :meth:`save` writes: format, options, backbone spec, config and package versions.

        :param config: the training config to record.
        """
        return {
            "format": FILE_FORMAT,
            "format_version": str(FORMAT_VERSION),
            "options": json.dumps(self.options),
            "backbone_spec": json.dumps(self.backbone_spec.to_dict()),
            "config": json.dumps(dict(config or {})),
            "versions": json.dumps(package_versions()),
        }

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "cpu") -> FailureClassifier:
        """Rebuild a classifier saved by :meth:`save` (no weights are fetched: all of them are in the file).

        :param path: the file.
        :param device: where to put the module.
        :return: the classifier, in eval mode, its saved config in ``.config``.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no classifier file at {path}")
        state, metadata = read_safetensors(path)
        classifier = cls.from_state(state, metadata, where=str(path))
        return classifier.to(device).eval()

    @classmethod
    def from_state(
        cls, state: Mapping[str, torch.Tensor], metadata: Mapping[str, str], where: str = "the state"
    ) -> FailureClassifier:
        """Rebuild a classifier from a state dict and the metadata :meth:`metadata` wrote.

        :param state: the tensors (backbone and head).
        :param metadata: the metadata.
        :param where: what to call the source in error messages.
        """
        if metadata.get("format") != FILE_FORMAT:
            raise ValueError(
                f"{where} is not a failure classifier (format {metadata.get('format')!r}, expected {FILE_FORMAT!r})"
            )
        if metadata.get("format_version") != str(FORMAT_VERSION):
            raise ValueError(
                f"{where} has classifier format version {metadata.get('format_version')!r}; "
                f"this package reads {FORMAT_VERSION}"
            )
        options, spec = json.loads(metadata["options"]), BackboneSpec.from_dict(json.loads(metadata["backbone_spec"]))
        # files written before an option existed lack it: the constructor's default applies
        kwargs = {key: options[key] for key in OPTION_NAMES if key != "image_shape" and key in options}
        classifier = cls(
            spec.build(),
            options["image_shape"],
            backbone_kwargs={"size": spec.size, "image_size": spec.image_size, **spec.builder_kwargs},
            backbone_weights=spec.weights,
            **kwargs,
        )
        try:
            classifier.load_state_dict(dict(state), strict=True)
        except RuntimeError as error:
            raise ValueError(
                f"{where} does not hold the weights of a classifier with backbone {spec.name!r}: {error}"
            ) from error
        spec.verify(classifier.backbone, where)
        classifier._spec = spec
        classifier.config = json.loads(metadata.get("config", "{}"))
        return classifier


def _contiguous(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    # safetensors refuses tensors that share memory or are not contiguous: store plain copies.
    return {key: value.detach().cpu().contiguous().clone() for key, value in state.items()}


# ---------------------------------------------------------------------------------------------- as a margin source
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

    saved_with_model = True  # its weights, not code: the HJ model keeps them

    def __init__(self, classifier: FailureClassifier, batch_size: int = ENCODE_BATCH) -> None:
        if not isinstance(classifier, FailureClassifier):
            raise TypeError(f"ClassifierMargin needs a FailureClassifier, got {type(classifier).__name__}")
        self.classifier: FailureClassifier | None = classifier
        self.options = dict(classifier.options)
        self.spec = classifier.backbone_spec
        self.head: ClassifierHead = classifier.head
        self.batch_size = batch_size
        self.latents_only = False
        #: ``k`` when bound to an HJ model that fine-tunes its last ``k`` blocks (it then hands over trunk outputs)
        self.trunk_blocks: int | None = None
        self._set_name()

    def _set_name(self) -> None:
        self.name = f"failure classifier h(z) on a {self.spec.describe()}"

    @property
    def reads_trunk_outputs(self) -> bool:
        return self.trunk_blocks is not None

    def _apply(self, observations: Any, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        inputs = select_inputs(observations, self.options)
        if self.latents_only:  # bound to a frozen-backbone HJ model: it hands over latents
            margins = self.head.predict_margin(inputs, self.batch_size)
        elif self.trunk_blocks is not None:  # bound to a partially fine-tuned HJ model: it hands over trunk outputs
            assert self.classifier is not None  # bind refuses a head alone
            top = _TopAndHead(self.classifier, self.trunk_blocks)
            margins = batched_forward(top, inputs, True, self.batch_size, self.options["image_key"])
        elif self.classifier is not None:
            margins = self.classifier.predict_margin(inputs, self.batch_size)
        else:
            raise ValueError(
                f"this {self.name} holds only its head (it was saved with a frozen-backbone HJ model, whose backbone "
                "computes its latents): load the classifier from its own file to read raw images"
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
            problems = self.spec.differences(model_spec, weights=frozen)
            if problems:
                hint = (
                    " A classifier with a fine-tuned backbone reads raw images: train the HJ model with finetune=True "
                    "or backbone=None, or train the classifier on the HJ model's frozen backbone."
                    if frozen and self.spec.get("finetune")
                    else " Train the classifier on the HJ model's backbone (or the HJ model on the classifier's)."
                )
                raise ValueError(
                    f"the failure classifier was trained on a {self.spec.describe()}, but this HJ model has a "
                    f"{BackboneSpec.from_dict(model_spec).describe()} ({'; '.join(problems)}).{hint}"
                )
        if not frozen and self.classifier is not None and getattr(model, "backbone", None) is self.classifier.backbone:
            raise ValueError(
                "this HJ model would fine-tune the classifier's own backbone module, and h(z) would change as it "
                "trains: pass a copy (copy.deepcopy(classifier.backbone)) or the registry name as backbone="
            )
        self._check_observation_space(model.observation_space)
        if not frozen and self.classifier is None:
            raise ValueError(
                f"this {self.name} holds only its head, but this HJ model passes raw images or trunk outputs (its "
                "backbone is fine-tuned or absent): build the margin from the classifier's own file "
                "(FailureClassifier.load)"
            )
        self.latents_only = frozen
        blocks = getattr(model, "finetune_blocks", None) if model_spec is not None and not frozen else None
        if blocks:
            assert self.classifier is not None
            self._check_trunk(self.classifier, blocks, getattr(model, "backbone", None))
        self.trunk_blocks = blocks or None

    @staticmethod
    def _check_trunk(classifier: FailureClassifier, blocks: int, hj_backbone: Any) -> None:
        """Refuse a classifier whose trunk computes other outputs than a partially fine-tuned HJ backbone's.

        :param classifier: the classifier.
        :param blocks: ``k``, the HJ model's trained last blocks.
        :param hj_backbone: the HJ model's backbone module (``None`` while a saved model loads: it was checked when
            the model was built, and its trunk never trains).
        """
        own = classifier.finetune_blocks
        if classifier.finetune and (own is None or own > blocks):
            trained = "its whole backbone" if own is None else f"its last {own} blocks"
            raise ValueError(
                f"the failure classifier fine-tuned {trained}, but this HJ model hands it the outputs of a trunk "
                f"frozen up to its last {blocks} blocks, which the classifier's own trunk no longer computes: use a "
                f"classifier on the frozen backbone (or one that fine-tuned at most its last {blocks} blocks)"
            )
        if hj_backbone is None:
            return
        side = hj_backbone.image_size
        probe = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (2, 3, side, side), np.uint8))
        with torch.no_grad(), hj_backbone.evaluating(), classifier.backbone.evaluating():
            ours = classifier.backbone.forward_trunk(probe.to(classifier.backbone.pixel_mean.device), blocks).float()
            theirs = hj_backbone.forward_trunk(probe.to(hj_backbone.pixel_mean.device), blocks).float()
        gap = (ours.cpu() - theirs.cpu()).abs().max().item()
        if gap > TRUNK_TOLERANCE:
            raise ValueError(
                f"the failure classifier's backbone and this HJ model's compute different trunk outputs (largest "
                f"difference {gap:.3g} on a probe image): they hold different weights. Train the classifier on the "
                "HJ model's pre-trained backbone"
            )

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

        state = {key: getattr(self, key) for key in ("options", "batch_size", "latents_only", "trunk_blocks")}
        state["spec"] = self.spec.to_dict()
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

        for key in ("options", "batch_size", "latents_only"):
            setattr(self, key, state[key])
        self.trunk_blocks = state.get("trunk_blocks")  # absent from models saved before partial fine-tuning read it
        self.spec = BackboneSpec.from_dict(state["spec"])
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


class _TopAndHead(nn.Module):
    """``h`` of trunk outputs: the classifier's last ``k`` backbone blocks (with what follows them), then its head."""

    def __init__(self, classifier: FailureClassifier, blocks: int) -> None:
        super().__init__()
        self.classifier, self.blocks = classifier, blocks

    def forward(self, inputs: torch.Tensor | dict[str, torch.Tensor]) -> torch.Tensor:
        hidden = inputs[self.classifier.image_key] if isinstance(inputs, dict) else inputs
        tokens = self.classifier.backbone.forward_top(hidden.float(), self.blocks).float()
        proprio = inputs.get(self.classifier.proprio_key) if isinstance(inputs, dict) else None
        return self.classifier.head(self.classifier.latents(tokens, proprio))
