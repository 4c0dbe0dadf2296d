"""Gymnasium and VecEnv wrappers: the shield around an environment, and encode-once latents
(:class:`sb3_hjsafe.wrappers.latent.LatentVecEnv`, imported from its module: it loads the backbones)."""

from sb3_hjsafe.shield.policy import ShieldedPolicy
from sb3_hjsafe.wrappers.shield import SafetyShieldVecEnv, SafetyShieldWrapper

__all__ = ["SafetyShieldVecEnv", "SafetyShieldWrapper", "ShieldedPolicy"]
