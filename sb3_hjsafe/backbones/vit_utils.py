"""What the ViT backbones share: the timm ViT module split into blocks, position-embedding resampling, size checks."""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from typing import Literal, cast

import timm
import torch
import torch.nn.functional as F
from timm.models.vision_transformer import VisionTransformer
from torch import nn

from sb3_hjsafe.backbones.base import Backbone
from sb3_hjsafe.backbones.registry import BackboneCfg, backbone_sizes, get_backbone_cfg

#: how each implementation resamples a position-embedding grid to another image size:
#: "offset": DINOv2 torch.hub (bicubic, scale factor (n + 0.1) / M, no antialias);
#: "size": Hugging Face transformers and MAE/VC-1 (bicubic to the target size, no antialias);
#: "antialias": timm (bicubic to the target size, antialiased).
PosEmbedResample = Literal["offset", "size", "antialias"]


def fit_pos_embed(pos: torch.Tensor, grid: int, mode: PosEmbedResample, n_prefix: int = 1) -> torch.Tensor:
    """Resample a ``(1, n_prefix + M*M, D)`` position embedding to a ``grid x grid`` patch grid.

    Each checkpoint is resampled the way its own implementation does it, so a model loaded here gives the outputs
    of the original at any image size.

    :param pos: the position embedding, prefix (CLS) tokens first.
    :param grid: the target number of patches per side.
    :param mode: the resampling rule, see :data:`PosEmbedResample`.
    :param n_prefix: number of prefix tokens, which are kept as they are.
    :return: the embedding ``(1, n_prefix + grid*grid, D)``.
    """
    prefix, patches = pos[:, :n_prefix], pos[:, n_prefix:]
    side = math.isqrt(patches.shape[1])
    if side * side != patches.shape[1]:
        raise ValueError(f"position embedding with {patches.shape[1]} patch positions is not a square grid")
    if side == grid:
        return pos
    dim = pos.shape[-1]
    x = patches.float().reshape(1, side, side, dim).permute(0, 3, 1, 2)
    if mode == "offset":
        scale = (grid + 0.1) / side
        x = F.interpolate(x, scale_factor=(scale, scale), mode="bicubic", antialias=False)
    else:
        x = F.interpolate(x, size=(grid, grid), mode="bicubic", antialias=mode == "antialias", align_corners=False)
    x = x.permute(0, 2, 3, 1).reshape(1, grid * grid, dim).to(pos.dtype)
    return torch.cat([prefix, x], dim=1)


def n_blocks(state: Mapping[str, torch.Tensor]) -> int:
    """Number of transformer blocks in a state dict with timm key names (``blocks.N.*``).

    :param state: the state dict.
    """
    indices = {int(m.group(1)) for key in state if (m := re.match(r"blocks\.(\d+)\.", key))}
    return len(indices)


def check_vit_size(state: Mapping[str, torch.Tensor], cfg: BackboneCfg, depth: int) -> None:
    """Refuse a ViT checkpoint of another width or depth than the model, naming the matching size.

    :param state: the checkpoint, in timm key names.
    :param cfg: the configuration of the model it is loaded into.
    :param depth: the model's number of blocks.
    """
    if "cls_token" not in state:
        return
    width, blocks = int(state["cls_token"].shape[-1]), n_blocks(state)
    if (width, blocks) == (cfg.embed_dim, depth):
        return
    match = [s for s in backbone_sizes(cfg.name) if get_backbone_cfg(cfg.name, s).embed_dim == width]
    hint = f": use size={match[0]!r}" if match else ""
    raise ValueError(
        f"checkpoint is a ViT {width} wide with {blocks} blocks, but {cfg.name} size {cfg.size!r} is "
        f"{cfg.embed_dim} wide with {depth} blocks{hint}"
    )


class TimmViTBackbone(Backbone):
    """A timm ``VisionTransformer`` as a registry backbone: the CLS token after the final norm, ``(B, 1, D)``.

    Its :meth:`blocks` are the transformer blocks; :meth:`finish` is the final norm and the token selection
    (:meth:`select_tokens`, which subclasses returning patch tokens override).

    :param cfg: configuration; ``cfg.arch`` names the timm architecture, ``cfg.arch_kwargs`` its options.
    :param image_size: side of the square image the ViT runs on (a multiple of the patch size).
    :param resize: resize inputs of another size (otherwise they raise).
    """

    net: VisionTransformer

    def __init__(self, cfg: BackboneCfg, *, image_size: int | None = None, resize: bool = True) -> None:
        super().__init__(cfg, image_size=image_size, resize=resize)
        self.net = cast(
            VisionTransformer,
            timm.create_model(cfg.arch, pretrained=False, img_size=self.image_size, num_classes=0, **cfg.arch_kwargs),
        )

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        # timm's VisionTransformer.forward_features up to its blocks
        net = self.net
        return net.norm_pre(net.patch_drop(net._pos_embed(net.patch_embed(x))))

    def blocks(self) -> Sequence[nn.Module]:
        return list(self.net.blocks)

    def finish(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.select_tokens(self.net.norm(hidden))

    def finish_modules(self) -> list[nn.Module]:
        return [self.net.norm]

    def select_tokens(self, tokens: torch.Tensor) -> torch.Tensor:
        """The output tokens among all of them after the final norm, ``(B, 1 + N, D)``: here the CLS token."""
        return tokens[:, :1]
