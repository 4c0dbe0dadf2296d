"""Gymnasium and VecEnv wrappers: the shield around an environment, the critic's action mask (MaskablePPO), a frame
history in one image, the outcomes of the actions not taken (counterfactual actions), and encode-once
latents (:class:`sb3_hjsafe.wrappers.latent.LatentVecEnv`, imported from its module: it loads the backbones)."""

from sb3_hjsafe.shield.policy import ShieldedPolicy
from sb3_hjsafe.wrappers.action_mask import SafeActionMask
from sb3_hjsafe.wrappers.counterfactual import CounterfactualActions
from sb3_hjsafe.wrappers.history import GreyscaleHistory
from sb3_hjsafe.wrappers.shield import SafetyShieldVecEnv, SafetyShieldWrapper

__all__ = [
    "CounterfactualActions",
    "GreyscaleHistory",
    "SafeActionMask",
    "SafetyShieldVecEnv",
    "SafetyShieldWrapper",
    "ShieldedPolicy",
]
