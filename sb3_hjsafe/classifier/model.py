"""The latent failure classifier ``h(z)``: a registry backbone's tokens, pooled with proprioception, then an MLP.

The latent state ``z`` is what every other part of the package computes from an observation: the backbone's
tokens ``(T, D)``, pooled and fused with a proprioception embedding by
:class:`~sb3_hjsafe.backbones.LatentExtractor` (the same head the HJ critics use). The MLP maps ``z`` (``d``
features) through ``512 -> 256 -> 1`` to ``h``; ``h > 0`` means safe.

The backbone is frozen (the classifier trains on latents computed once), fine-tuned (the loss backpropagates into
it, in its own optimizer parameter group), or trained from scratch (a random-init backbone such as
``scratch_vit``, fine-tuned end to end: the paper's "Scratch").

A classifier is saved as one safetensors file: the weights of the backbone and the head, with its options, its
backbone spec (:func:`~sb3_hjsafe.common.backbone_setup.make_backbone_spec`), its training config and the
package versions in the file's metadata. Loading rebuilds the backbone from the spec without fetching weights.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.utils import is_vectorized_observation
from torch import nn

from sb3_hjsafe.backbones import Backbone, LatentExtractor, make_backbone
from sb3_hjsafe.backbones.weights import state_sha256
from sb3_hjsafe.common.backbone_setup import make_backbone_spec
from sb3_hjsafe.common.utils import atomic_path, check_observation, package_versions, read_safetensors
from sb3_hjsafe.wrappers.latent import ENCODE_BATCH, channels_first, image_space_of, is_latent_observation

#: what a classifier file says it is, in its safetensors metadata
FILE_FORMAT = "sb3_hjsafe.failure_classifier"
FORMAT_VERSION = 1
#: the paper's head: d -> 512 -> 256 -> 1
HIDDEN = (512, 256)
#: the options of a classifier that shape its head
HEAD_OPTIONS = ("pool", "proprio_dim", "proprio_hidden", "proprio_fusion", "hidden", "image_key", "proprio_key")
#: constructor options saved with a classifier (everything but the backbone module)
OPTION_NAMES = (
    "image_shape",
    "proprio_size",
    "finetune",
    "pool",
    "proprio_dim",
    "proprio_hidden",
    "proprio_fusion",
    "hidden",
    "image_key",
    "proprio_key",
)


def latent_space(
    n_tokens: int, embed_dim: int, proprio_size: int | None, image_key: str = "image", proprio_key: str = "proprio"
) -> spaces.Space:
    """The latent observation a classifier head reads: tokens ``(T, D)``, with the proprioception beside them.

    :param n_tokens: tokens per image ``T``.
    :param embed_dim: token size ``D``.
    :param proprio_size: length of the proprioception vector, ``None`` without proprioception.
    :param image_key: key of the tokens in the Dict space.
    :param proprio_key: key of the proprioception in the Dict space.
    """
    tokens = spaces.Box(-np.inf, np.inf, (n_tokens, embed_dim), dtype=np.float32)
    if proprio_size is None:
        return tokens
    return spaces.Dict({image_key: tokens, proprio_key: spaces.Box(-np.inf, np.inf, (proprio_size,), dtype=np.float32)})


class ClassifierHead(nn.Module):
    """``h`` on latents: :class:`~sb3_hjsafe.backbones.LatentExtractor` (pooling, proprioception) then the MLP.

    :param space: the latent space (from :func:`latent_space`).
    :param pool: ``"flatten"`` or ``"mean"`` over tokens.
    :param proprio_dim: size of the proprioception embedding.
    :param proprio_hidden: hidden width of the proprioception encoder.
    :param proprio_fusion: ``"concat"`` or ``"tokens"``.
    :param hidden: widths of the MLP's hidden layers.
    :param image_key: key of the tokens in Dict latents.
    :param proprio_key: key of the proprioception in Dict latents.
    """

    def __init__(
        self,
        space: spaces.Space,
        *,
        pool: str = "flatten",
        proprio_dim: int = 16,
        proprio_hidden: int = 64,
        proprio_fusion: str = "concat",
        hidden: Sequence[int] = HIDDEN,
        image_key: str = "image",
        proprio_key: str = "proprio",
    ) -> None:
        super().__init__()
        if not (len(hidden) > 0 and all(isinstance(w, int) and not isinstance(w, bool) and w > 0 for w in hidden)):
            raise ValueError(f"hidden must be a non-empty list of positive ints (the paper: [512, 256]), got {hidden!r}")
        self.image_key = image_key
        #: the latents it reads
        self.latent_space = space
        self.extractor = LatentExtractor(
            space,
            pool=pool,
            image_key=image_key,
            proprio_key=proprio_key,
            proprio_dim=proprio_dim,
            proprio_hidden=proprio_hidden,
            proprio_fusion=proprio_fusion,
        )
        layers: list[nn.Module] = []
        width = self.extractor.features_dim
        for size in hidden:
            layers += [nn.Linear(width, size), nn.ReLU()]
            width = size
        #: the MLP from ``z`` (``(B, d)``) to ``h`` (``(B,)``)
        self.mlp = nn.Sequential(*layers, nn.Linear(width, 1), nn.Flatten(0))

    @property
    def latent_dim(self) -> int:
        """Size ``d`` of the latent state ``z`` the MLP reads."""
        return self.extractor.features_dim

    def features(self, latents: torch.Tensor | dict[str, torch.Tensor]) -> torch.Tensor:
        """The latent state ``z`` ``(B, d)``: tokens pooled and fused with the proprioception embedding."""
        return self.extractor(latents)

    def forward(self, latents: torch.Tensor | dict[str, torch.Tensor]) -> torch.Tensor:
        """``h`` ``(B,)`` of latents (tokens ``(B, T, D)``, or a dict of them and the proprioception)."""
        return self.mlp(self.features(latents))

    def predict_margin(self, latents: Any, batch_size: int = ENCODE_BATCH) -> np.ndarray:
        """``h`` of latents in numpy (tokens ``(T, D)`` or ``(B, T, D)`` in any float dtype, or a dict of them).

        :param latents: the latents, as :class:`~sb3_hjsafe.wrappers.latent.LatentVecEnv` returns them.
        :param batch_size: latents per forward pass.
        :return: ``h``, shape ``(B,)`` for a batch, ``()`` for one.
        """
        tokens = np.asarray(latents[self.image_key] if isinstance(latents, Mapping) else latents)
        if not np.all(np.isfinite(tokens)):
            raise ValueError("the latents contain NaN or infinite values")
        return _batched(self, latents, tokens.ndim == 3, batch_size, self.image_key)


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
            "pool": pool,
            "proprio_dim": proprio_dim,
            "proprio_hidden": proprio_hidden,
            "proprio_fusion": proprio_fusion,
            "hidden": list(hidden),
            "image_key": image_key,
            "proprio_key": proprio_key,
        }
        self.finetune, self.image_key, self.proprio_key = finetune, image_key, proprio_key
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
        if not finetune:
            backbone.eval()
        if backbone_kwargs is None and backbone_weights is None:
            backbone_weights = "those of the module passed in (saved with the classifier)"
        self._spec = make_backbone_spec(backbone, dict(backbone_kwargs or {}), finetune, backbone_weights)
        #: the training config it was saved with (filled by :meth:`load`)
        self.config: dict[str, Any] = {}

    @property
    def backbone_spec(self) -> dict[str, Any]:
        """The backbone's spec, with the checksum of its current weights (fine-tuning changes them)."""
        return {**self._spec, "sha256": state_sha256(self.backbone.state_dict())}

    def train(self, mode: bool = True) -> FailureClassifier:
        """Set training mode, keeping a frozen backbone in eval mode (no dropout, no BatchNorm statistics updates).

        :param mode: training (``True``) or evaluation mode.
        """
        super().train(mode)
        if not self.finetune:
            self.backbone.eval()
        return self

    # ------------------------------------------------------------------ torch interface
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """Tokens ``(B, T, D)`` (float32) of raw channel-first images, with autograd only when fine-tuning.

        :param images: ``(B, 3, H, W)``, uint8 or float pixel values in [0, 255].
        """
        with torch.set_grad_enabled(self.finetune and torch.is_grad_enabled()):
            return self.backbone(images).float()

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
        """``h`` of raw observations or of their latents (numpy; one observation or a batch), without autograd.

        Raw images may be channel-last (as environments and datasets give them) or channel-first (as SB3 stores
        them); latents are the backbone's tokens ``(T, D)`` (any float dtype), as
        :class:`~sb3_hjsafe.wrappers.latent.LatentVecEnv` computes them: then only the head runs.

        :param observation: an image ``(H, W, 3)``/``(3, H, W)``, tokens ``(T, D)``, a batch of either, or a dict
            holding one of them under ``image_key`` (and the proprioception when the classifier reads it).
        :param batch_size: observations per forward pass.
        :return: ``h``, shape ``(B,)`` for a batch, ``()`` for one observation.
        """
        obs = select_inputs(observation, self.options)
        if is_latent_observation(obs, self.latent_space, self.image_key):
            return self.head.predict_margin(obs, batch_size)
        obs = channels_first(obs, self.raw_space)
        check_observation(obs, self.raw_space)  # names a wrong shape or dtype before the backbone sees it
        return _batched(self, obs, is_vectorized_observation(obs, self.raw_space), batch_size, self.image_key)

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
            "backbone_spec": json.dumps(self.backbone_spec),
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
        options, spec = json.loads(metadata["options"]), json.loads(metadata["backbone_spec"])
        backbone = make_backbone(spec["name"], size=spec["size"], image_size=spec["image_size"], **spec["builder_kwargs"])
        if not isinstance(backbone, Backbone):
            raise TypeError(
                f"backbone {spec['name']!r} built a {type(backbone).__name__}, not a sb3_hjsafe.backbones.Backbone"
            )
        kwargs = {key: options[key] for key in OPTION_NAMES if key not in ("image_shape",)}
        classifier = cls(
            backbone,
            options["image_shape"],
            backbone_kwargs={"size": spec["size"], "image_size": spec["image_size"], **spec["builder_kwargs"]},
            backbone_weights=spec["weights"],
            **kwargs,
        )
        try:
            classifier.load_state_dict(dict(state), strict=True)
        except RuntimeError as error:
            raise ValueError(
                f"{where} does not hold the weights of a classifier with backbone {spec['name']!r}: {error}"
            ) from error
        if state_sha256(classifier.backbone.state_dict()) != spec["sha256"]:
            raise ValueError(
                f"the backbone weights in {where} do not match the checksum saved with them ({spec['sha256'][:12]}...): "
                "the file is corrupt or was modified"
            )
        classifier._spec = {**spec}
        classifier.config = json.loads(metadata.get("config", "{}"))
        return classifier


def select_inputs(observation: Any, options: Mapping[str, Any]) -> Any:
    """The parts of an observation a classifier reads: the image (or its tokens), with the proprioception if it reads it.

    :param observation: an array, or a dict holding ``options["image_key"]`` (and ``options["proprio_key"]``).
    :param options: the classifier's options (:attr:`FailureClassifier.options`).
    :return: an array, or a dict of the two arrays when the classifier reads proprioception.
    """
    image_key, proprio_key, reads_proprio = options["image_key"], options["proprio_key"], options["proprio_size"] is not None
    if isinstance(observation, Mapping):
        if image_key not in observation:
            raise ValueError(f"observation lacks the image key {image_key!r}; it has {sorted(observation)}")
        if not reads_proprio:
            return observation[image_key]
        if proprio_key not in observation:
            raise ValueError(f"this classifier reads proprioception {proprio_key!r}; observation keys: {sorted(observation)}")
        return {image_key: observation[image_key], proprio_key: observation[proprio_key]}
    if reads_proprio:
        raise ValueError(
            f"this classifier reads images and proprioception: pass a dict with {image_key!r} and {proprio_key!r}"
        )
    return observation


def _batched(module: nn.Module, inputs: Any, vectorized: bool, batch_size: int, image_key: str) -> np.ndarray:
    """``module`` on numpy inputs in batches, in eval mode and without autograd, as float32 numpy."""
    if not vectorized:
        inputs = (
            {k: np.asarray(v)[None] for k, v in inputs.items()} if isinstance(inputs, Mapping) else np.asarray(inputs)[None]
        )
    n = len(inputs[image_key] if isinstance(inputs, Mapping) else inputs)
    device = next(module.parameters()).device
    was_training, parts = module.training, []
    module.eval()
    try:
        with torch.no_grad():
            for start in range(0, n, batch_size):
                parts.append(module(_to_tensors(inputs, slice(start, start + batch_size), device)).float().cpu().numpy())
    finally:
        module.train(was_training)
    margins = np.concatenate(parts) if parts else np.zeros(0, np.float32)
    return margins if vectorized else margins[0]


def _contiguous(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    # safetensors refuses tensors that share memory or are not contiguous: store plain copies.
    return {key: value.detach().cpu().contiguous().clone() for key, value in state.items()}


def _to_tensors(obs: Any, rows: slice, device: torch.device) -> Any:
    if isinstance(obs, Mapping):
        return {
            key: torch.as_tensor(np.ascontiguousarray(np.asarray(value)[rows]), device=device) for key, value in obs.items()
        }
    return torch.as_tensor(np.ascontiguousarray(np.asarray(obs)[rows]), device=device)
