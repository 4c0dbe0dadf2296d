"""The one boundary between raw observations and latents: :class:`LatentEncoder`.

A frozen backbone's latent ``z = backbone(image)`` of an observation never changes, so every part of the package
that reads latents (the HJ critics and their replay buffer, the shield, the lookahead, the failure classifier's
margin) gets them from one :class:`LatentEncoder`: it owns the backbone, the raw and latent observation spaces,
the image and proprioception keys and the dtype latents are stored in. Raw observations are converted (channel
order, checks, batching) once, here; code past this boundary is handed latents and never guesses which it holds.

Latents are stored as float16 where the rounding is negligible next to their spread (``latent_dtype="auto"``):
:func:`float16_error` encodes probe images and float16 is kept when the largest rounding error is at most
:data:`FP16_TOLERANCE` of the latents' standard deviation, float32 otherwise; every encoding also checks that
the latents are finite (an overflow of float16 is reported with the fix).
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
import torch
from gymnasium import spaces
from numpy.typing import DTypeLike

from sb3_hjsafe.backbones.base import STACKED_HINT, Backbone
from sb3_hjsafe.common.utils import observation_batch

#: what ``latent_dtype`` accepts: ``"auto"`` picks float16 where :func:`float16_error` allows it
LATENT_DTYPES = ("auto", "float16", "float32")
#: largest float16 rounding error accepted by ``latent_dtype="auto"``, relative to the latents' standard deviation
FP16_TOLERANCE = 1e-2
#: images encoded per backbone call when a large batch of raw observations is encoded (bounds the memory)
ENCODE_BATCH = 256


def image_space_of(space: spaces.Space, image_key: str = "image") -> spaces.Box:
    """The channel-first uint8 image space (RGB or grayscale) inside an observation space (a Box, or a Dict).

    :param space: the observation space, as SB3 sees it (after ``VecTransposeImage``).
    :param image_key: key of the image in Dict spaces.
    """
    image = space.spaces.get(image_key) if isinstance(space, spaces.Dict) else space
    if isinstance(space, spaces.Dict) and image is None:
        raise ValueError(f"Dict observations need the image under {image_key!r}, got keys {sorted(space.spaces)}")
    if not (isinstance(image, spaces.Box) and image.dtype == np.uint8):
        raise TypeError(f"a backbone needs uint8 images, observations Box(0, 255, (3, H, W), uint8), got {image}")
    if len(image.shape) != 3 or image.shape[0] not in (1, 3):
        hint = STACKED_HINT if len(image.shape) == 3 and image.shape[-1] not in (1, 3) else ""
        raise ValueError(
            f"a backbone needs RGB (3, H, W) or grayscale (1, H, W) images (channels last from the env), "
            f"got {image.shape}{hint}"
        )
    return image


def latent_space_of(
    space: spaces.Space, backbone: Backbone, dtype: DTypeLike, image_key: str = "image", trainable_blocks: int = 0
) -> spaces.Space:
    """The observation space with the image replaced by the backbone's tokens ``Box(-inf, inf, (T, D), dtype)``.

    :param space: the raw observation space (a Box image, or a Dict holding ``image_key``).
    :param backbone: a registry backbone (``.n_tokens()``, ``.embed_dim``).
    :param dtype: ``"float16"`` or ``"float32"``.
    :param image_key: key of the image in Dict spaces.
    :param trainable_blocks: with ``k > 0``, the image is replaced by the output of the frozen trunk before the
        last ``k`` blocks (:meth:`~sb3_hjsafe.backbones.base.Backbone.forward_trunk`) instead.
    """
    image_space_of(space, image_key)
    if backbone.embed_dim is None:
        raise ValueError(f"backbone {backbone.cfg.name} does not know its embedding size (embed_dim=None)")
    shape = backbone.trunk_output_shape(trainable_blocks) if trainable_blocks else (backbone.n_tokens(), backbone.embed_dim)
    latent_dtype = np.dtype(dtype)
    if latent_dtype.kind != "f":
        raise ValueError(f"latents are floating point: dtype must be float16 or float32, got {dtype!r}")
    tokens = spaces.Box(-np.inf, np.inf, shape, dtype=cast("np.dtype[np.floating[Any]]", latent_dtype))
    if isinstance(space, spaces.Dict):
        return spaces.Dict({key: tokens if key == image_key else sub for key, sub in space.spaces.items()})
    return tokens


def encode_images(backbone: Backbone, images: np.ndarray, dtype: DTypeLike, trainable_blocks: int = 0) -> np.ndarray:
    """Tokens ``(B, T, D)`` of a batch of raw images ``(B, 3, H, W)`` (uint8), in ``dtype``, without autograd.

    :param backbone: a frozen registry backbone (with ``trainable_blocks``: one whose trunk is frozen).
    :param images: the images.
    :param dtype: the dtype of the returned latents (``"float16"`` or ``"float32"``).
    :param trainable_blocks: with ``k > 0``, the frozen trunk's output before the last ``k`` blocks instead.
    """
    device, parts = next(iter(backbone.parameters()), torch.empty(0)).device, []
    # Overflow in the cast to float16 is reported below, with what to do about it. The frozen part encodes in eval
    # mode (no dropout, no BatchNorm statistics updates); trained blocks keep their mode.
    with backbone.evaluating(), torch.inference_mode(), np.errstate(over="ignore"):
        for start in range(0, len(images), ENCODE_BATCH):
            batch = torch.as_tensor(np.ascontiguousarray(images[start : start + ENCODE_BATCH]), device=device)
            out = backbone.forward_trunk(batch, trainable_blocks) if trainable_blocks else backbone(batch)
            parts.append(out.float().cpu().numpy().astype(dtype, copy=False))
    latents = np.concatenate(parts) if len(parts) != 1 else parts[0]
    if not np.all(np.isfinite(latents)):
        hint = " (they overflow float16: use latent_dtype='float32')" if np.dtype(dtype) == np.float16 else ""
        raise ValueError(f"the backbone {backbone.cfg.name} produced non-finite latents{hint}")
    return latents


def float16_error(
    backbone: Backbone, image_shape: tuple[int, ...], seed: int = 0, trainable_blocks: int = 0
) -> dict[str, float]:
    """How much storing the backbone's latents in float16 changes them, on probe images.

    The probes are uniform noise, flat grey levels and smooth gradients, so that no environment needs resetting.

    :param backbone: a frozen registry backbone.
    :param image_shape: the raw image shape ``(C, H, W)`` (RGB or grayscale).
    :param seed: seed of the noise images.
    :param trainable_blocks: the latents are the trunk's outputs before the last ``k`` blocks (see
        :func:`encode_images`). What counts is then what the rounding does to the tokens those blocks compute from
        them: a ViT's residual stream holds a few channels far larger than the rest, whose float16 rounding is
        large next to the stream's spread and small next to everything after the blocks' LayerNorm.
    :return: ``max_abs_error`` and ``std`` of the tokens the model reads (the latents themselves, or the trained
        blocks' outputs on them), ``relative_error`` (max error / std), and ``max_abs`` of the stored latents.
    """
    channels, height, width = image_shape
    noise = np.random.default_rng(seed).integers(0, 256, (4, *image_shape), dtype=np.uint8)
    grey = np.stack([np.full(image_shape, level, dtype=np.uint8) for level in (0, 85, 170, 255)])
    columns = np.linspace(0, 255, width, dtype=np.float32)[None, None, :] * np.ones((channels, height, 1), np.float32)
    rows = np.linspace(0, 255, height, dtype=np.float32)[None, :, None] * np.ones((channels, 1, width), np.float32)
    gradients = np.stack([columns, 255 - columns, rows, 255 - rows]).astype(np.uint8)
    probes = np.concatenate([noise, grey, gradients])
    stored = encode_images(backbone, probes, np.float32, trainable_blocks)
    with np.errstate(over="ignore"):
        rounded = stored.astype(np.float16).astype(np.float32)
    latents, rounded_latents = stored.astype(np.float64), rounded.astype(np.float64)
    if trainable_blocks:
        device = next(iter(backbone.parameters()), torch.empty(0)).device
        with backbone.evaluating(), torch.inference_mode():
            latents, rounded_latents = (
                backbone.forward_top(torch.as_tensor(array, device=device), trainable_blocks).double().cpu().numpy()
                for array in (stored, rounded)
            )
    error = np.abs(latents - rounded_latents)
    std = float(latents.std())
    max_error = float(error.max())
    return {
        "max_abs_error": max_error,
        "std": std,
        "max_abs": float(np.abs(stored).max()),
        "relative_error": max_error / std if std > 0 else (0.0 if max_error == 0 else float("inf")),
    }


def resolve_latent_dtype(
    requested: str, backbone: Backbone, image_shape: tuple[int, ...], trainable_blocks: int = 0
) -> tuple[str, dict[str, float]]:
    """The dtype latents are stored in: ``requested``, or for ``"auto"`` float16 where it is lossless enough.

    :param requested: one of :data:`LATENT_DTYPES`.
    :param backbone: the frozen backbone.
    :param image_shape: the raw image shape ``(3, H, W)``.
    :param trainable_blocks: the latents are the trunk's output before the last ``k`` blocks.
    :return: ``"float16"`` or ``"float32"``, and the measured float16 error (see :func:`float16_error`).
    """
    if requested not in LATENT_DTYPES:
        raise ValueError(f"latent_dtype must be one of {LATENT_DTYPES}, got {requested!r}")
    error = float16_error(backbone, image_shape, trainable_blocks=trainable_blocks)
    if requested != "auto":
        return requested, error
    return ("float16" if error["relative_error"] <= FP16_TOLERANCE else "float32"), error


class LatentEncoder:
    """A frozen backbone's raw-observation -> latent-observation map, with both spaces and the keys they use.

    The latent observation is the raw one with the image replaced by the backbone's tokens ``(T, D)``; the
    proprioception of Dict observations passes through unchanged.

    >>> from sb3_hjsafe.backbones import make_backbone
    >>> backbone = make_backbone("scratch_cnn", size="tiny", image_size=32)
    >>> encoder = LatentEncoder(backbone, spaces.Box(0, 255, (3, 32, 32), np.uint8), "float16")
    >>> encoder.latent_space
    Box(-inf, inf, (1, 16), float16)
    >>> encoder.encode(np.zeros((32, 32, 3), np.uint8)).shape  # one channel-last frame, as an env returns it
    (1, 16)

    :param backbone: the registry backbone; a wholly frozen one (``trainable_blocks=0``) is frozen by the encoder (no
        gradients, eval mode).
    :param raw_space: the raw observation space, channel-first (a uint8 image Box, or a Dict holding ``image_key``).
    :param latent_dtype: ``"float16"`` or ``"float32"`` (:meth:`resolved` measures ``"auto"``).
    :param image_key: key of the image in Dict observations.
    :param proprio_key: key of the proprioception in Dict observations (absent keys are fine: then there is none).
    :param trainable_blocks: partial fine-tuning: the latent is the output of the trunk before the last ``k``
        blocks, frozen by :meth:`~sb3_hjsafe.backbones.base.Backbone.freeze_trunk` first; the encoder puts it in eval
        mode and leaves the parameters' ``requires_grad`` as they are. ``0``: the whole backbone is frozen.
    """

    def __init__(
        self,
        backbone: Backbone,
        raw_space: spaces.Space,
        latent_dtype: str = "float16",
        image_key: str = "image",
        proprio_key: str = "proprio",
        trainable_blocks: int = 0,
    ) -> None:
        if not isinstance(backbone, Backbone):
            raise TypeError(f"a LatentEncoder needs a sb3_hjsafe.backbones.Backbone, got {type(backbone).__name__}")
        if latent_dtype not in ("float16", "float32"):
            raise ValueError(f"latent_dtype must be 'float16' or 'float32' (resolve 'auto' first), got {latent_dtype!r}")
        if trainable_blocks:
            # which parameters train (the blocks, or adapters in them) is the owner's choice (Backbone.freeze_trunk);
            # the encoder only needs the trunk in eval mode, and runs it without autograd
            backbone.trunk_eval(backbone.check_trainable_blocks(trainable_blocks))
            self.backbone = backbone
        else:
            self.backbone = backbone.requires_grad_(False).eval()
        self.trainable_blocks = trainable_blocks
        self.raw_space = raw_space
        self.image_key, self.proprio_key = image_key, proprio_key
        self.image_space = image_space_of(raw_space, image_key)
        self.latent_dtype = np.dtype(latent_dtype)
        self.latent_space = latent_space_of(raw_space, backbone, latent_dtype, image_key, trainable_blocks)

    @classmethod
    def resolved(
        cls,
        backbone: Backbone,
        raw_space: spaces.Space,
        latent_dtype: str = "auto",
        image_key: str = "image",
        proprio_key: str = "proprio",
        trainable_blocks: int = 0,
    ) -> tuple[LatentEncoder, dict[str, float]]:
        """An encoder whose dtype is ``latent_dtype``, ``"auto"`` resolved by :func:`resolve_latent_dtype`.

        :return: the encoder and the measured float16 error.
        """
        shape = image_space_of(raw_space, image_key).shape
        dtype, error = resolve_latent_dtype(latent_dtype, backbone, shape, trainable_blocks)
        return cls(backbone, raw_space, dtype, image_key, proprio_key, trainable_blocks), error

    @property
    def has_proprio(self) -> bool:
        """Whether the observations hold proprioception under ``proprio_key``."""
        return isinstance(self.raw_space, spaces.Dict) and self.proprio_key in self.raw_space.spaces

    # ------------------------------------------------------------------ raw -> latent
    def encode(self, observation: Any) -> Any:
        """The latent observation of a raw one, single or batched, channel-last (env) or channel-first (SB3).

        :param observation: a raw observation or a batch of them.
        :return: the latent observation, batched as ``observation`` was.
        """
        batch, vectorized = observation_batch(observation, self.raw_space)
        latents = self.encode_batch(batch)
        if vectorized:
            return latents
        return {key: value[0] for key, value in latents.items()} if isinstance(latents, dict) else latents[0]

    def encode_batch(self, batch: Any) -> Any:
        """The latents of a batch already in the raw space's layout (:func:`~sb3_hjsafe.common.utils.observation_batch`).

        :param batch: images ``(B, 3, H, W)`` uint8, or a dict holding them under ``image_key``.
        """
        return self.with_tokens(batch, self.tokens_of_images(self.images(batch)))

    def tokens_of_images(self, images: np.ndarray) -> np.ndarray:
        """Tokens ``(B, T, D)`` in the latent dtype of a batch of channel-first uint8 images ``(B, 3, H, W)``."""
        return encode_images(self.backbone, images, self.latent_dtype, self.trainable_blocks)

    # ------------------------------------------------------------------ parts of an observation
    def images(self, observation: Any) -> np.ndarray:
        """The image part of a raw observation (the tokens of a latent one: both sit under ``image_key``)."""
        return np.asarray(observation[self.image_key] if isinstance(observation, dict) else observation)

    def proprio(self, observation: Any) -> np.ndarray | None:
        """The proprioception of an observation (raw or latent), ``None`` where there is none."""
        return np.asarray(observation[self.proprio_key]) if self.has_proprio else None

    def with_tokens(self, observation: Any, tokens: np.ndarray) -> Any:
        """``observation`` with its image (or tokens) replaced by ``tokens``."""
        return {**observation, self.image_key: tokens} if isinstance(observation, dict) else tokens
