"""The module every registry backbone is: raw images in, the backbone's own preprocessing, tokens out."""

from __future__ import annotations

import abc
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import nn

from sb3_hjsafe.backbones.registry import BackboneCfg

#: what to do with a stack of frames, which no backbone encodes as one image
STACKED_HINT = (
    ": a stack of frames is not one image. Encode each frame (RGB or grayscale) and stack their latents, or keep "
    "the last frame"
)
#: where low-rank adapters go: the attention projections of a transformer block, as module names inside it (timm's
#: ViT blocks, which every registry ViT is)
ADAPTER_TARGETS = ("attn.qkv", "attn.proj")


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

    def forward_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Run the network on preprocessed images and return tokens ``(B, T, D)``: embed, every block, finish.

        :param x: the output of :meth:`preprocess`.
        """
        return self.finish(self.run_blocks(self.embed(x), 0))

    # ------------------------------------------------------------------ the network as embed -> blocks -> finish
    # Partial fine-tuning trains the last k blocks and what follows them: the frozen part before them (the trunk)
    # runs once per observation, its output is stored, and a gradient step runs only the trained top.
    @abc.abstractmethod
    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """What runs before the first block: patch embedding and position embedding (ViTs), the stem (CNNs).

        :param x: the output of :meth:`preprocess`.
        """

    @abc.abstractmethod
    def blocks(self) -> Sequence[nn.Module]:
        """The blocks partial fine-tuning counts, in order: transformer blocks (ViTs), stages (CNNs)."""

    @abc.abstractmethod
    def finish(self, hidden: torch.Tensor) -> torch.Tensor:
        """What runs after the last block (final norm, pooling, projection), returning tokens ``(B, T, D)``.

        :param hidden: the output of the last block.
        """

    def finish_modules(self) -> list[nn.Module]:
        """The modules :meth:`finish` runs that hold parameters; they train with any trained block."""
        return []

    @property
    def n_blocks(self) -> int:
        """Number of :meth:`blocks`."""
        return len(self.blocks())

    def run_blocks(self, hidden: torch.Tensor, start: int, stop: int | None = None) -> torch.Tensor:
        """Run the blocks of ``blocks()[start:stop]`` (Python slice bounds) on ``hidden``."""
        for block in list(self.blocks())[start:stop]:
            hidden = block(hidden)
        return hidden

    def check_trainable_blocks(self, trainable_blocks: object) -> int:
        """Validate a number of trained last blocks: an int from 1 to :attr:`n_blocks`.

        :param trainable_blocks: the requested number.
        :return: it, as an int.
        """
        total = self.n_blocks
        if isinstance(trainable_blocks, bool) or not isinstance(trainable_blocks, int):
            raise TypeError(f"finetune_blocks must be an int from 1 to {total}, got {trainable_blocks!r}")
        if not 1 <= trainable_blocks <= total:
            raise ValueError(
                f"finetune_blocks={trainable_blocks} is out of range for {self.cfg.name}, which has {total} blocks: "
                f"use 1 to {total} (finetune=True without finetune_blocks trains the whole backbone)"
            )
        return trainable_blocks

    def forward_trunk(self, images: torch.Tensor, trainable_blocks: int) -> torch.Tensor:
        """The frozen part's output for raw images: preprocessing, embedding and every block but the last ``k``.

        :param images: raw images ``(B, 3, H, W)``, uint8 or float in [0, 255].
        :param trainable_blocks: ``k``, the number of last blocks that train.
        :return: the input of the first trained block (``(B, N, D)`` tokens for ViTs, ``(B, C, H, W)`` maps for CNNs).
        """
        k = self.check_trainable_blocks(trainable_blocks)
        return self.run_blocks(self.embed(self.preprocess(images)), 0, -k)

    def forward_top(self, hidden: torch.Tensor, trainable_blocks: int) -> torch.Tensor:
        """The trained part: the last ``k`` blocks and :meth:`finish`, on what :meth:`forward_trunk` returned.

        :param hidden: the trunk's output.
        :param trainable_blocks: ``k``, the number of last blocks that train.
        :return: tokens ``(B, T, D)``.
        """
        k = self.check_trainable_blocks(trainable_blocks)
        return self.finish(self.run_blocks(hidden, -k))

    def top_modules(self, trainable_blocks: int) -> list[nn.Module]:
        """The modules that train with the last ``k`` blocks: those blocks and :meth:`finish_modules`."""
        k = self.check_trainable_blocks(trainable_blocks)
        return [*list(self.blocks())[self.n_blocks - k :], *self.finish_modules()]

    def freeze_trunk(self, trainable_blocks: int, adapter_rank: int | None = None) -> Backbone:
        """Freeze everything but the last ``k`` blocks and :meth:`finish_modules` (in place; returns ``self``).

        The frozen modules also stay in eval mode (no dropout, no BatchNorm statistics updates); the trained ones
        follow ``train()`` / ``eval()`` as usual.

        With ``adapter_rank``, low-rank adapters (LoRA, Hu et al., 2022, from ``peft``) on the attention projections
        of the last ``k`` blocks train instead of those blocks' own weights, which freeze too: each ``qkv`` and
        ``proj`` gains ``B @ A`` of that rank (scaled by 1; ``B`` starts at zero, so the outputs are unchanged until
        it trains). The final norm still trains, and the trunk before the blocks stays as it was, so its outputs can
        still be cached. Transformer blocks only; call it once per module.

        :param trainable_blocks: ``k``, the number of last blocks that train.
        :param adapter_rank: the adapters' rank, a positive int; ``None`` trains the blocks whole.
        """
        top = self.top_modules(trainable_blocks)
        adapters = None if adapter_rank is None else self._adapter_config(trainable_blocks, adapter_rank)
        self.requires_grad_(False)
        if adapters is not None:
            from peft import inject_adapter_in_model

            inject_adapter_in_model(adapters, self)  # leaves only the adapters' weights trainable
            top = self.finish_modules()
        for module in top:
            module.requires_grad_(True)
        self.trunk_eval(trainable_blocks)
        return self

    def _adapter_config(self, trainable_blocks: int, rank: object) -> Any:
        """peft's ``LoraConfig`` for the attention projections of the last ``k`` blocks; bad ranks, CNNs refused."""
        if isinstance(rank, bool) or not isinstance(rank, int) or rank < 1:
            raise ValueError(f"adapter_rank must be a positive int (the rank of the low-rank adapters), got {rank!r}")
        blocks = list(self.blocks())[self.n_blocks - trainable_blocks :]
        names = {id(module): name for name, module in self.named_modules()}
        targets = [
            f"{names[id(block)]}.{name}" for block in blocks for name, _ in block.named_modules() if name in ADAPTER_TARGETS
        ]
        if len(targets) != len(ADAPTER_TARGETS) * len(blocks):
            raise ValueError(
                f"adapter_rank={rank}: low-rank adapters go on the attention projections {list(ADAPTER_TARGETS)} of "
                f"transformer blocks, which {self.cfg.name}'s blocks do not have. Use a ViT backbone (dinov2_cls, "
                "dinov2_patch, vc1, scratch_vit), or finetune_blocks without adapter_rank to train the last blocks whole"
            )
        try:
            from peft import LoraConfig
        except ImportError as error:
            raise ImportError(f"adapter_rank={rank} needs peft: pip install 'sb3_hjsafe[adapters]'") from error
        return LoraConfig(r=rank, lora_alpha=rank, lora_dropout=0.0, target_modules=targets)

    def trunk_eval(self, trainable_blocks: int) -> None:
        """Put the frozen modules (all but :meth:`top_modules`) in eval mode, leaving the trained ones as they are."""
        top = {id(sub) for module in self.top_modules(trainable_blocks) for sub in module.modules()}
        for module in self.modules():
            if id(module) not in top:
                module.training = False  # not .eval(): that would recurse into the trained modules below it

    def trunk_output_shape(self, trainable_blocks: int) -> tuple[int, ...]:
        """Shape of :meth:`forward_trunk`'s output for one image at the size this module runs on."""
        probe = torch.zeros((1, 3, self.image_size, self.image_size), dtype=torch.uint8, device=self.pixel_mean.device)
        with self.evaluating(), torch.no_grad():
            return tuple(self.forward_trunk(probe, trainable_blocks).shape[1:])

    @contextmanager
    def evaluating(self) -> Iterator[Backbone]:
        """Eval mode inside the block; each module's own mode is restored after it (a frozen trunk stays in eval)."""
        modes = [(module, module.training) for module in self.modules()]
        if not any(mode for _, mode in modes):  # already in eval (a loaded critic): nothing to switch, per frame
            yield self
            return
        self.eval()
        try:
            yield self
        finally:
            for module, mode in modes:
                module.training = mode

    def convert_checkpoint(self, state: Mapping[str, torch.Tensor], layout: str) -> dict[str, torch.Tensor]:
        """Turn a state dict of an accepted ``layout`` into the key names and shapes of :attr:`net`.

        :param state: the checkpoint's state dict.
        :param layout: its layout, as detected by ``weights.detect_layout``.
        :return: a state dict to load strictly into :attr:`net`.
        """
        return dict(state)

    def extra_repr(self) -> str:
        return f"name={self.cfg.name!r}, size={self.cfg.size!r}, image_size={self.image_size}, tokens={self.n_tokens()}"
