"""Backbones trained from scratch, end to end with the task loss (the paper's "Scratch" baseline).

``scratch_vit`` is a small ViT/8 returning its CLS token after the final norm; ``scratch_cnn`` a small CNN whose
flattened feature map is projected to one embedding (keeping where things are in the image, which pooling
would lose). Both take pixels scaled to [-1, 1] and have no published weights: ``weights=`` loads their own
state dicts (``backbone.net.state_dict()``).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import TypedDict, cast

import torch
from torch import nn

from sb3_hjsafe.backbones.base import Backbone
from sb3_hjsafe.backbones.registry import BackboneCfg, TokenLayout, ValueRange, get_backbone_cfg, register_backbone
from sb3_hjsafe.backbones.vit_utils import TimmViTBackbone, fit_pos_embed
from sb3_hjsafe.backbones.weights import build_backbone


class ScratchViTBackbone(TimmViTBackbone):
    """Small randomly initialised ViT/8 returning its CLS token after the final norm.

    :param cfg: configuration (``scratch_vit`` at one size).
    :param image_size: side of the square image the ViT runs on (a multiple of 8).
    :param resize: resize inputs of another size (otherwise they raise).
    """

    accepted_layouts = ("timm-vit",)

    def convert_checkpoint(self, state: Mapping[str, torch.Tensor], layout: str) -> dict[str, torch.Tensor]:
        state = dict(state)
        if "pos_embed" in state:  # a model saved at another image size
            state["pos_embed"] = fit_pos_embed(
                state["pos_embed"], self.image_size // cast(int, self.cfg.patch_size), "antialias"
            )
        return state


class SmallCNN(nn.Module):
    """Stride-2 3x3 convolutions with ReLU, then a linear projection of the flattened map and a LayerNorm.

    :param image_size: side of the square input.
    :param channels: output channels of each convolution.
    :param embed_dim: size of the output embedding.
    """

    def __init__(self, image_size: int, channels: Sequence[int], embed_dim: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        side, in_channels = image_size, 3
        for out_channels in channels:
            layers += [nn.Conv2d(in_channels, out_channels, 3, stride=2, padding=1), nn.ReLU()]
            side, in_channels = (side + 1) // 2, out_channels
        self.convs = nn.Sequential(*layers)
        self.proj = nn.Sequential(nn.Flatten(), nn.Linear(in_channels * side * side, embed_dim), nn.LayerNorm(embed_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.convs(x))


class ScratchCNNBackbone(Backbone):
    """Small randomly initialised CNN returning one embedding token.

    :param cfg: configuration (``scratch_cnn`` at one size).
    :param image_size: side of the square image the CNN runs on.
    :param resize: resize inputs of another size (otherwise they raise).
    """

    net: SmallCNN

    def __init__(self, cfg: BackboneCfg, *, image_size: int | None = None, resize: bool = True) -> None:
        super().__init__(cfg, image_size=image_size, resize=resize)
        self.net = SmallCNN(self.image_size, cfg.arch_kwargs["channels"], cast(int, cfg.embed_dim))  # set for both sizes
        # A block is one convolution and its ReLU, which sit side by side in ``convs`` (whose keys checkpoints use).
        # The pairs are a plain list, built once: not submodules, so the state dict keeps its keys.
        layers = list(self.net.convs)
        self._blocks = [nn.Sequential(conv, relu) for conv, relu in zip(layers[::2], layers[1::2], strict=True)]

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        return x

    def blocks(self) -> Sequence[nn.Module]:
        return self._blocks

    def finish(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.net.proj(hidden).unsqueeze(1)

    def finish_modules(self) -> list[nn.Module]:
        return [self.net.proj]


def scratch_vit(
    *,
    pretrained: bool = False,
    weights: object = None,
    size: str | None = None,
    image_size: int | None = None,
    resize: bool = True,
) -> ScratchViTBackbone:
    """Small ViT/8 trained end to end, CLS token ``(B, 1, D)``.

    :param pretrained: must be ``False``: there are no published weights.
    :param weights: a path to, or a state dict of, a trained ``scratch_vit`` (``backbone.net.state_dict()``).
    :param size: ``"S"`` (default: width 128, 4 blocks) or ``"tiny"`` (width 32, 1 block).
    :param image_size: side of the square input, a multiple of 8 (default 64).
    :param resize: resize inputs of another size (otherwise they raise).
    """
    cfg = get_backbone_cfg("scratch_vit", size)
    factory = functools.partial(ScratchViTBackbone, cfg, image_size=image_size, resize=resize)
    return build_backbone(factory, cfg, pretrained=pretrained, weights=weights)


def scratch_cnn(
    *,
    pretrained: bool = False,
    weights: object = None,
    size: str | None = None,
    image_size: int | None = None,
    resize: bool = True,
) -> ScratchCNNBackbone:
    """Small CNN trained end to end, one embedding token ``(B, 1, D)``.

    :param pretrained: must be ``False``: there are no published weights.
    :param weights: a path to, or a state dict of, a trained ``scratch_cnn`` (``backbone.net.state_dict()``).
    :param size: ``"S"`` (default: 32-64-128-128 channels, 256-d), ``"XS"`` (16-32-64-64 channels, 256-d, about a
        quarter of the compute) or ``"tiny"`` (8-16 channels, 16-d).
    :param image_size: side of the square input (default 64).
    :param resize: resize inputs of another size (otherwise they raise).
    """
    cfg = get_backbone_cfg("scratch_cnn", size)
    factory = functools.partial(ScratchCNNBackbone, cfg, image_size=image_size, resize=resize)
    return build_backbone(factory, cfg, pretrained=pretrained, weights=weights)


class _Common(TypedDict):
    """The fields shared by every size of ``scratch_vit`` and ``scratch_cnn``."""

    token_layout: TokenLayout
    input_size: int
    value_range: ValueRange
    mean: tuple[float, float, float] | None
    std: tuple[float, float, float] | None
    licence: str


_COMMON = _Common(token_layout="cls", input_size=64, value_range="-1-1", mean=None, std=None, licence="MIT")
register_backbone(
    BackboneCfg(
        name="scratch_vit",
        family="scratch",
        size="S",
        builder=scratch_vit,
        arch="vit_small_patch8_224",
        embed_dim=128,
        patch_size=8,
        min_image_size=8,
        default=True,
        arch_kwargs={"embed_dim": 128, "depth": 4, "num_heads": 4},
        notes="random-init ViT/8 (width 128, 4 blocks), CLS token after the final norm",
        **_COMMON,
    ),
    BackboneCfg(
        name="scratch_vit",
        family="scratch",
        size="tiny",
        builder=scratch_vit,
        arch="vit_small_patch8_224",
        embed_dim=32,
        patch_size=8,
        min_image_size=8,
        arch_kwargs={"embed_dim": 32, "depth": 1, "num_heads": 2},
        notes="random-init ViT/8 (width 32, 1 block), CLS token after the final norm",
        **_COMMON,
    ),
    BackboneCfg(
        name="scratch_cnn",
        family="scratch",
        size="S",
        builder=scratch_cnn,
        arch="SmallCNN",
        embed_dim=256,
        min_image_size=16,
        default=True,
        arch_kwargs={"channels": (32, 64, 128, 128)},
        notes="random-init CNN, 4 stride-2 convolutions, flattened and projected to 256",
        **_COMMON,
    ),
    BackboneCfg(
        name="scratch_cnn",
        family="scratch",
        size="XS",
        builder=scratch_cnn,
        arch="SmallCNN",
        embed_dim=256,
        min_image_size=16,
        arch_kwargs={"channels": (16, 32, 64, 64)},
        notes="random-init CNN, 4 stride-2 convolutions of half the S width, flattened and projected to 256",
        **_COMMON,
    ),
    BackboneCfg(
        name="scratch_cnn",
        family="scratch",
        size="tiny",
        builder=scratch_cnn,
        arch="SmallCNN",
        embed_dim=16,
        min_image_size=16,
        arch_kwargs={"channels": (8, 16)},
        notes="random-init CNN, 2 stride-2 convolutions, flattened and projected to 16",
        **_COMMON,
    ),
)
