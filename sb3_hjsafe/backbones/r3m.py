"""R3M (Nair et al., 2022): a ResNet-18/34/50 trained on Ego4D, with torchvision's ResNet layout.

R3M takes pixels in [0, 255]: its forward divides by 255 and applies the ImageNet mean/std itself, which this module
reproduces. The embedding is the pooled last stage, ``(B, 1, D)`` with D = 512 (ResNet-18/34) or 2048 (ResNet-50).
Official checkpoints hold the state dict under ``["r3m"]`` with ``module.convnet.*`` keys; the language heads
(``module.lang_enc.*``, ``module.lang_rew.*``) are dropped, as R3M's ``load_r3m`` does.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import torch

from sb3_hjsafe.backbones.registry import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    BackboneCfg,
    WeightSource,
    get_backbone_cfg,
    register_backbone,
)
from sb3_hjsafe.backbones.resnet import ResNetBackbone
from sb3_hjsafe.backbones.weights import build_backbone

_LICENCE = "MIT"
#: size -> (embedding size, Google Drive id of the official model.pt, as R3M's load_r3m downloads it)
_SIZES = {
    "18": (512, "1A1ic-p4KtYlKXdXHcV2QV0cUzI4kn0u-"),
    "34": (512, "15bXD3QRhspIRacOKyWPw5y2HpoWUCEnE"),
    "50": (2048, "1Xu0ssuG0N1zjZS54wmWzJ7-nb0-7XzbA"),
}


class R3MBackbone(ResNetBackbone):
    """R3M ResNet: pixels in [0, 255], divided by 255 and ImageNet-normalised inside, as R3M's own forward.

    :param cfg: configuration (``r3m`` at one size).
    :param image_size: side of the square image the network runs on.
    :param resize: resize inputs of another size (otherwise they raise).
    """

    accepted_layouts = ("r3m", "torchvision-resnet")
    #: R3M's own ImageNet statistics, buffers registered in ``__init__``
    r3m_mean: torch.Tensor
    r3m_std: torch.Tensor

    def __init__(self, cfg: BackboneCfg, *, image_size: int | None = None, resize: bool = True) -> None:
        super().__init__(cfg, image_size=image_size, resize=resize)
        self.register_buffer("r3m_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("r3m_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        return super().embed((x / 255.0 - self.r3m_mean) / self.r3m_std)

    def convert_checkpoint(self, state: Mapping[str, torch.Tensor], layout: str) -> dict[str, torch.Tensor]:
        if layout == "r3m":
            language = ("module.lang_enc.", "module.lang_rew.")
            state = {
                key.removeprefix("module.convnet."): value for key, value in state.items() if not key.startswith(language)
            }
        return super().convert_checkpoint(state, layout)


def r3m(
    *,
    pretrained: bool = False,
    weights: object = None,
    size: str | None = None,
    image_size: int | None = None,
    resize: bool = True,
) -> R3MBackbone:
    """R3M pooled ResNet features, ``(B, 1, D)``.

    :param pretrained: load the official R3M checkpoint of this size.
    :param weights: ``"official"``, a checkpoint path (``["r3m"]`` with ``module.convnet.*`` keys, or a plain
        torchvision ResNet state dict) or a state dict.
    :param size: ``"50"`` (default, as in the paper), ``"34"`` or ``"18"``.
    :param image_size: side of the square input (default 224).
    :param resize: resize inputs of another size (otherwise they raise).
    """
    cfg = get_backbone_cfg("r3m", size)
    factory = functools.partial(R3MBackbone, cfg, image_size=image_size, resize=resize)
    return build_backbone(factory, cfg, pretrained=pretrained, weights=weights)


register_backbone(
    *(
        BackboneCfg(
            name="r3m",
            family="r3m",
            size=size,
            builder=r3m,
            arch=f"resnet{size}",
            embed_dim=dim,
            token_layout="cls",
            input_size=224,
            value_range="0-255",
            mean=None,
            std=None,
            sources=(
                WeightSource(
                    name="official",
                    url=f"https://drive.google.com/uc?export=download&confirm=t&id={drive_id}",
                    filename=f"r3m_{size}.pt",
                    licence=_LICENCE,
                    notes="R3M model.pt (Google Drive file of r3m.load_r3m)",
                ),
            ),
            licence=_LICENCE,
            notes=f"R3M ResNet-{size}, pooled last stage; takes [0, 255] pixels, /255 and ImageNet mean/std inside.",
            default=size == "50",
            min_image_size=32,
        )
        for size, (dim, drive_id) in _SIZES.items()
    )
)
