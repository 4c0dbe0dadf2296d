"""Vision backbones as Stable-Baselines3 feature extractors: a timm-style registry of pre-trained representations.

>>> from sb3_hjsafe.backbones import list_backbones, make_backbone
>>> list_backbones()
['dinov2_cls', 'dinov2_patch', 'efficientnet_lite0', 'r3m', 'resnet50', 'scratch_cnn', 'scratch_vit', 'vc1', 'wmr']

Every backbone takes raw images ``(B, 3, H, W)`` (uint8) and returns tokens ``(B, T, D)``: ``T = 1`` for
CLS-type backbones, one per patch for ``dinov2_patch``.
"""

from sb3_hjsafe.backbones import dinov2, efficientnet, onnx_dinov2, r3m, resnet, scratch, vc1, wmr  # noqa: F401  (register)
from sb3_hjsafe.backbones.base import Backbone
from sb3_hjsafe.backbones.extractor import (
    BackboneExtractor,
    LatentExtractor,
    backbone_param_groups,
    polyak_update_unshared,
    set_group_learning_rates,
)
from sb3_hjsafe.backbones.registry import (
    BackboneCfg,
    WeightSource,
    backbone_sizes,
    get_backbone_cfg,
    list_backbones,
    make_backbone,
    register_backbone,
)
from sb3_hjsafe.backbones.weights import WeightsUnavailableError, cache_dir, read_checkpoint

__all__ = [
    "Backbone",
    "BackboneCfg",
    "BackboneExtractor",
    "LatentExtractor",
    "WeightSource",
    "WeightsUnavailableError",
    "backbone_param_groups",
    "backbone_sizes",
    "cache_dir",
    "get_backbone_cfg",
    "list_backbones",
    "make_backbone",
    "polyak_update_unshared",
    "read_checkpoint",
    "register_backbone",
    "set_group_learning_rates",
]
