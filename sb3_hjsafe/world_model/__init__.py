"""DINO-WM-style latent world models on any registry backbone, and WM-R (a ResNet encoder trained with one).

>>> from sb3_hjsafe.world_model import PRESETS, make_config
>>> make_config(preset="dino_wm").depth, sorted(PRESETS)
(6, ['cpu', 'dino_wm'])

Train one with :func:`train_world_model` (or ``sb3-hjsafe train-wm``); load it with
:meth:`LatentWorldModel.load`.
"""

from sb3_hjsafe.world_model.config import PRESETS, WorldModelConfig, load_config, make_config
from sb3_hjsafe.world_model.decoder import TokenDecoder
from sb3_hjsafe.world_model.encoders import VectorEncoder
from sb3_hjsafe.world_model.figures import plot_rollouts
from sb3_hjsafe.world_model.metrics import psnr, rollout_metrics
from sb3_hjsafe.world_model.model import LatentWorldModel
from sb3_hjsafe.world_model.predictor import ViTPredictor, block_causal_mask
from sb3_hjsafe.world_model.trainer import TrainResult, compute_losses, train_world_model
from sb3_hjsafe.world_model.windows import LatentCache, PixelWindows, WindowBatch

__all__ = [
    "PRESETS",
    "LatentCache",
    "LatentWorldModel",
    "PixelWindows",
    "TokenDecoder",
    "TrainResult",
    "VectorEncoder",
    "ViTPredictor",
    "WindowBatch",
    "WorldModelConfig",
    "block_causal_mask",
    "compute_losses",
    "load_config",
    "make_config",
    "plot_rollouts",
    "psnr",
    "rollout_metrics",
    "train_world_model",
]
