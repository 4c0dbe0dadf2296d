"""Registry slot of WM-R: the ResNet encoder the paper trains jointly with a DINO-WM world model.

WM-R has no standalone weights: it exists only as the encoder of a trained world model, which registers its own
builder here (``register_backbone(cfg, overwrite=True)``). Until then, building it explains where it comes from.
"""

from __future__ import annotations

from torch import nn

from sb3_hjsafe.backbones.registry import BackboneCfg, register_backbone


def wmr(
    *,
    pretrained: bool = False,
    weights: object = None,
    size: str | None = None,
    image_size: int | None = None,
    **kwargs: object,
) -> nn.Module:
    """Refuse to build WM-R on its own: it is provided by a trained world model.

    :param pretrained: ignored.
    :param weights: ignored.
    :param size: ignored.
    :param image_size: ignored.
    :param kwargs: ignored.
    """
    raise ValueError(
        "backbone 'wmr' (WM-R) is provided by a trained world model: it is the ResNet encoder trained jointly with a "
        "DINO-WM world model (sb3_hjsafe.world_model), so it has no weights of its own. Train or load the world model "
        "and use its encoder; for a randomly initialised encoder trained with the task loss, use 'scratch_cnn'."
    )


register_backbone(
    BackboneCfg(
        name="wmr",
        family="wmr",
        size="default",
        builder=wmr,
        arch="world-model ResNet encoder",
        embed_dim=None,
        token_layout="cls",
        input_size=64,
        notes="encoder of a trained DINO-WM world model (WM-R in the paper); built by the world model",
        default=True,
    )
)
