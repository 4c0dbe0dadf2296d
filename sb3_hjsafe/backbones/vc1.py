"""VC-1 (Majumdar et al., 2023): an MAE-trained ViT/16, here on timm's ``vit_*_patch16_224``.

The embedding is the CLS token after the final norm, ``(B, 1, D)``, as ``vc_models`` returns it
(``classifier_feature="use_cls_token"``). The official checkpoints (``vc1_vitb.pth``, ``vc1_vitl.pth``) are MAE
pre-training checkpoints: the state dict sits under ``["model"]`` with MAE's ViT key names, plus the MAE decoder and
``mask_token``, which are dropped here as ``vc_models`` does.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import Literal, TypedDict, cast

import torch
from torch import nn

from sb3_hjsafe.backbones.registry import BackboneCfg, TokenLayout, WeightSource, get_backbone_cfg, register_backbone
from sb3_hjsafe.backbones.vit_utils import TimmViTBackbone, check_vit_size, fit_pos_embed
from sb3_hjsafe.backbones.weights import build_backbone

_LICENCE = "CC-BY-NC-4.0"


class VC1Backbone(TimmViTBackbone):
    """VC-1 ViT/16 returning its CLS token after the final norm.

    :param cfg: configuration (``vc1`` at one size).
    :param image_size: side of the square image the ViT runs on (a multiple of 16).
    :param resize: resize inputs of another size (otherwise they raise).
    """

    accepted_layouts = ("timm-vit",)

    def convert_checkpoint(self, state: Mapping[str, torch.Tensor], layout: str) -> dict[str, torch.Tensor]:
        # MAE pre-training extras (decoder, mask token) and any classifier head are not part of the encoder.
        drop = ("decoder", "mask_token", "head.")
        state = {key: value for key, value in state.items() if not key.startswith(drop)}
        check_vit_size(state, self.cfg, len(self.net.blocks))
        if "pos_embed" in state:
            state["pos_embed"] = fit_pos_embed(state["pos_embed"], self.image_size // cast(int, self.cfg.patch_size), "size")
        return state


def vc1(
    *,
    pretrained: bool = False,
    weights: object = None,
    size: str | None = None,
    image_size: int | None = None,
    resize: bool = True,
) -> VC1Backbone:
    """VC-1 CLS token after the final norm, ``(B, 1, D)``.

    :param pretrained: load the official checkpoint (``vc1_vitb.pth`` / ``vc1_vitl.pth``; CC-BY-NC licence).
    :param weights: ``"official"``, a checkpoint path (MAE layout, state under ``["model"]``) or a state dict.
    :param size: ``"B"`` (default, VC-1-base, 768), ``"L"`` (VC-1, 1024) or ``"tiny"`` (random init, for tests).
    :param image_size: side of the square input of the ViT, a multiple of 16 (default 224).
    :param resize: resize inputs of another size (otherwise they raise).
    """
    cfg = get_backbone_cfg("vc1", size)
    factory = functools.partial(VC1Backbone, cfg, image_size=image_size, resize=resize)
    return build_backbone(factory, cfg, pretrained=pretrained, weights=weights)


def _source(tag: str) -> tuple[WeightSource, ...]:
    return (
        WeightSource(
            name="official",
            url=f"https://dl.fbaipublicfiles.com/eai-vc/vc1_vit{tag}.pth",
            licence=_LICENCE,
            notes=f"MAE checkpoint; also on the Hugging Face hub as facebook/vc1-{'base' if tag == 'b' else 'large'}.",
        ),
    )


class _Common(TypedDict):
    """The fields shared by every size of ``vc1``."""

    name: str
    family: str
    builder: Callable[..., nn.Module]
    token_layout: TokenLayout
    input_size: int
    patch_size: int
    interpolation: Literal["bilinear", "bicubic"]
    licence: str
    min_image_size: int


_COMMON = _Common(
    name="vc1",
    family="vc1",
    builder=vc1,
    token_layout="cls",
    input_size=224,
    patch_size=16,
    interpolation="bicubic",
    licence=_LICENCE,
    min_image_size=16,
)
register_backbone(
    BackboneCfg(
        size="B",
        arch="vit_base_patch16_224",
        embed_dim=768,
        sources=_source("b"),
        default=True,
        notes="VC-1-base ViT-B/16 CLS token after the final norm; ImageNet mean/std, no centre crop.",
        **_COMMON,
    ),
    BackboneCfg(
        size="L",
        arch="vit_large_patch16_224",
        embed_dim=1024,
        sources=_source("l"),
        notes="VC-1 ViT-L/16 CLS token after the final norm; ImageNet mean/std, no centre crop.",
        **_COMMON,
    ),
    BackboneCfg(
        size="tiny",
        arch="vit_base_patch16_224",
        embed_dim=32,
        arch_kwargs={"embed_dim": 32, "depth": 1, "num_heads": 2},
        notes="one-block random ViT/16 for tests; no weights",
        **_COMMON,
    ),
)
