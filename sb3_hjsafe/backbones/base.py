"""The module every registry backbone is: raw images in, the backbone's own preprocessing, tokens out."""

from __future__ import annotations

import abc
from collections.abc import Mapping
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from sb3_hjsafe.backbones.registry import BackboneCfg

#: what to do with a stack of frames, which no backbone encodes as one image
STACKED_HINT = (
    ": a stack of frames is not one image. Encode each frame (RGB or grayscale) and stack their latents, or keep "
    "the last frame"
)


def check_image_size(cfg: BackboneCfg, image_size: object) -> int:
    """Validate the side of the square image a backbone runs on.

    :param cfg: the backbone configuration.
    :param image_size: the requested side, in pixels.
    :return: ``image_size`` as an int.
    """
    if isinstance(image_size, bool) or not isinstance(image_size, int):
        raise TypeError(f"image_size must be an int (pixels), got {type(image_size).__name__}: {image_size!r}")
    if image_size < cfg.min_image_size:
        raise ValueError(f"image_size={image_size} is too small for {cfg.name}; it must be >= {cfg.min_image_size}")
    patch = cfg.patch_size
    if patch and image_size % patch:
        lower, upper = image_size // patch * patch, (image_size // patch + 1) * patch
        raise ValueError(
            f"image_size={image_size} must be a multiple of the patch size {patch} of {cfg.name}: try {lower} or {upper}"
        )
    return image_size


class Backbone(nn.Module, abc.ABC):
    """Base class of the registry backbones.

    ``forward`` takes raw images ``(B, 3, H, W)``: uint8, or float holding the same pixel values in [0, 255]
    (not images already divided by 255: see :class:`~sb3_hjsafe.backbones.extractor.BackboneExtractor` for SB3's
    ``normalize_images``). It resizes them to ``image_size`` with the official filter (the whole frame is kept: no
    centre crop, so hazards at the border stay visible), scales them to ``cfg.value_range``, applies
    ``cfg.mean``/``cfg.std`` and returns tokens ``(B, T, D)``.

    :param cfg: the configuration of the backbone, as it preprocesses (its ``value_range``/``mean``/``std``).
    :param image_size: side of the square image the network runs on (default ``cfg.input_size``).
    :param resize: resize inputs of another size; with ``False`` such inputs raise ``ValueError`` instead.
    """

    #: checkpoint layouts (names in ``weights.LAYOUTS``) this backbone can load
    accepted_layouts: tuple[str, ...] = ()
    #: the module checkpoints are loaded into, strictly
    net: nn.Module
    #: buffers registered in ``__init__``: ``cfg.mean`` / ``cfg.std`` as ``(1, 3, 1, 1)``
    pixel_mean: torch.Tensor
    pixel_std: torch.Tensor

    def __init__(self, cfg: BackboneCfg, *, image_size: int | None = None, resize: bool = True) -> None:
        super().__init__()
        self.cfg = cfg
        self.image_size = check_image_size(cfg, cfg.input_size if image_size is None else image_size)
        self.resize = resize
        self.embed_dim = cfg.embed_dim
        mean = torch.tensor(cfg.mean if cfg.mean is not None else (0.0, 0.0, 0.0)).view(1, 3, 1, 1)
        std = torch.tensor(cfg.std if cfg.std is not None else (1.0, 1.0, 1.0)).view(1, 3, 1, 1)
        # Not persistent: they follow from cfg, and keeping them out of state_dict keeps checkpoints layout-pure.
        self.register_buffer("pixel_mean", mean, persistent=False)
        self.register_buffer("pixel_std", std, persistent=False)

    def n_tokens(self, image_size: int | None = None) -> int:
        """Number of tokens ``T`` per image at ``image_size`` (default: the size this module runs on).

        :param image_size: side of the square image the network runs on.
        """
        if self.cfg.token_layout == "cls":
            return 1
        side = check_image_size(self.cfg, self.image_size if image_size is None else image_size)
        return (side // cast(int, self.cfg.patch_size)) ** 2  # patch layouts are ViTs: patch_size is set

    def check_images(self, images: torch.Tensor) -> None:
        """Raise a clear error when ``images`` is not a batch of RGB images ``(B, 3, H, W)``.

        :param images: the input batch.
        """
        if not isinstance(images, torch.Tensor):
            raise TypeError(f"{self.cfg.name} expects a torch.Tensor of images, got {type(images).__name__}")
        if images.dtype != torch.uint8 and not images.is_floating_point():
            raise TypeError(
                f"{self.cfg.name} expects uint8 images, or float images with pixel values in [0, 255]; got {images.dtype}"
            )
        shape = tuple(images.shape)
        if images.ndim != 4 or shape[1] not in (1, 3):
            hint = " (channels last: permute to (B, 3, H, W))" if images.ndim == 4 and shape[-1] in (1, 3) else ""
            if images.ndim == 4 and shape[1] not in (1, 3) and shape[-1] not in (1, 3):
                hint = STACKED_HINT
            raise ValueError(f"{self.cfg.name} expects RGB (B, 3, H, W) or grayscale (B, 1, H, W) images, got {shape}{hint}")
        if not self.resize and shape[-2:] != (self.image_size, self.image_size):
            raise ValueError(
                f"{self.cfg.name} was built with resize=False for {self.image_size}x{self.image_size} images, "
                f"got {shape[-2]}x{shape[-1]}"
            )
        if images.is_floating_point() and images.numel() and not torch.compiler.is_compiling():
            top = float(images.detach().amax())
            if top != top:
                raise ValueError(f"{self.cfg.name} got images containing NaN")
            if 0.0 < top <= 1.0:
                raise ValueError(
                    f"{self.cfg.name} got float images with maximum {top:.3g}: they look already divided by 255. "
                    "Pass raw pixel values (uint8, or float in [0, 255]); with SB3's normalize_images=True use "
                    "BackboneExtractor(normalize_images=True), which undoes the division."
                )

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """Apply the official preprocessing: resize, value range, mean/std.

        Grayscale images become three equal channels; a frame that is not square is padded with black to a
        square (its aspect ratio kept) before the resize.

        :param images: raw images ``(B, 3, H, W)`` or ``(B, 1, H, W)``, uint8 or float in [0, 255].
        :return: the network input, in the dtype of the module's buffers.
        """
        self.check_images(images)
        x = images.to(self.pixel_mean.dtype)
        if x.shape[1] == 1:  # grayscale: the network was trained on RGB, where grey is three equal channels
            x = x.expand(-1, 3, -1, -1)
        height, width = x.shape[-2:]
        if height != width:  # letterbox: keep the aspect ratio (a squashed frame changes every shape in it)
            side = max(height, width)
            top, left = (side - height) // 2, (side - width) // 2
            x = F.pad(x, (left, side - width - left, top, side - height - top), value=0.0)
        if x.shape[-2:] != (self.image_size, self.image_size):
            mode = self.cfg.interpolation
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode=mode, antialias=True, align_corners=False)
            if mode == "bicubic":
                x = x.clamp(0.0, 255.0)  # bicubic overshoots; image libraries clip back to the pixel range
        if self.cfg.value_range == "0-1":
            x = x / 255.0
        elif self.cfg.value_range == "-1-1":
            x = x / 127.5 - 1.0
        if self.cfg.mean is not None or self.cfg.std is not None:
            x = (x - self.pixel_mean) / self.pixel_std
        return x

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Encode raw images into tokens.

        :param images: raw images ``(B, 3, H, W)``, uint8 or float in [0, 255].
        :return: tokens ``(B, T, D)``, ``T = self.n_tokens()``.
        """
        return self.forward_tokens(self.preprocess(images))

    @abc.abstractmethod
    def forward_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Run the network on preprocessed images and return tokens ``(B, T, D)``.

        :param x: the output of :meth:`preprocess`.
        """

    def convert_checkpoint(self, state: Mapping[str, torch.Tensor], layout: str) -> dict[str, torch.Tensor]:
        """Turn a state dict of an accepted ``layout`` into the key names and shapes of :attr:`net`.

        :param state: the checkpoint's state dict.
        :param layout: its layout, as detected by ``weights.detect_layout``.
        :return: a state dict to load strictly into :attr:`net`.
        """
        return dict(state)

    def extra_repr(self) -> str:
        return f"name={self.cfg.name!r}, size={self.cfg.size!r}, image_size={self.image_size}, tokens={self.n_tokens()}"
