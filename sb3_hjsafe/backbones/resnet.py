"""ResNet-50 trained on ImageNet (supervised), on torchvision's ``resnet50``.

The embedding is the global-average-pooled output of the last stage, ``(B, 1, 2048)``; the classifier is removed.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence

import torch
import torchvision
from torch import nn

from sb3_hjsafe.backbones.base import Backbone
from sb3_hjsafe.backbones.registry import BackboneCfg, WeightSource, get_backbone_cfg, register_backbone
from sb3_hjsafe.backbones.weights import build_backbone

_LICENCE = "BSD-3-Clause"


class ResNetBackbone(Backbone):
    """A torchvision ResNet without its classifier, returning the pooled features as one token.

    :param cfg: configuration; ``cfg.arch`` names the torchvision constructor (``"resnet50"``).
    :param image_size: side of the square image the network runs on.
    :param resize: resize inputs of another size (otherwise they raise).
    """

    accepted_layouts: tuple[str, ...] = ("torchvision-resnet",)
    net: torchvision.models.ResNet

    def __init__(self, cfg: BackboneCfg, *, image_size: int | None = None, resize: bool = True) -> None:
        super().__init__(cfg, image_size=image_size, resize=resize)
        self.net = getattr(torchvision.models, cfg.arch)(weights=None)
        self.net.fc = nn.Identity()

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        net = self.net
        return net.maxpool(net.relu(net.bn1(net.conv1(x))))

    def blocks(self) -> Sequence[nn.Module]:
        return [self.net.layer1, self.net.layer2, self.net.layer3, self.net.layer4]

    def finish(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.net.fc(torch.flatten(self.net.avgpool(hidden), 1)).unsqueeze(1)

    def convert_checkpoint(self, state: Mapping[str, torch.Tensor], layout: str) -> dict[str, torch.Tensor]:
        # The ImageNet classifier is not part of the representation.
        return {key: value for key, value in state.items() if not key.startswith("fc.")}


def resnet50(
    *,
    pretrained: bool = False,
    weights: object = None,
    size: str | None = None,
    image_size: int | None = None,
    resize: bool = True,
) -> ResNetBackbone:
    """ImageNet ResNet-50 pooled features, ``(B, 1, 2048)``.

    :param pretrained: load torchvision's ``IMAGENET1K_V1`` weights (what ``pretrained=True`` gave in torchvision).
    :param weights: ``"official"`` (V1), ``"imagenet1k_v2"``, a torchvision/timm ResNet-50 state dict path, or a
        state dict.
    :param size: ``"50"`` (the only size).
    :param image_size: side of the square input (default 224).
    :param resize: resize inputs of another size (otherwise they raise).
    """
    cfg = get_backbone_cfg("resnet50", size)
    factory = functools.partial(ResNetBackbone, cfg, image_size=image_size, resize=resize)
    return build_backbone(factory, cfg, pretrained=pretrained, weights=weights)


register_backbone(
    BackboneCfg(
        name="resnet50",
        family="resnet",
        size="50",
        builder=resnet50,
        arch="resnet50",
        embed_dim=2048,
        token_layout="cls",
        input_size=224,
        sources=(
            WeightSource(
                name="official",
                url="https://download.pytorch.org/models/resnet50-0676ba61.pth",
                sha256="0676ba61",
                licence=_LICENCE,
                notes="torchvision ResNet50_Weights.IMAGENET1K_V1",
            ),
            WeightSource(
                name="imagenet1k_v2",
                url="https://download.pytorch.org/models/resnet50-11ad3fa6.pth",
                sha256="11ad3fa6",
                licence=_LICENCE,
                notes="torchvision ResNet50_Weights.IMAGENET1K_V2",
            ),
        ),
        licence=_LICENCE,
        notes="ImageNet-supervised ResNet-50, global-average-pooled last stage; ImageNet mean/std.",
        default=True,
        min_image_size=32,
    )
)
