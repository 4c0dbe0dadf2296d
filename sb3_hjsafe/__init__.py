"""sb3-hjsafe: latent Hamilton-Jacobi safety filters for vision-based control, as a Stable-Baselines3 plugin.

Importing the package registers its environments with gymnasium (``sb3_hjsafe/DubinsCar-v0``, ...).
"""

from __future__ import annotations

from pathlib import Path

from sb3_hjsafe.envs import DubinsCarEnv, DubinsPID, register_envs
from sb3_hjsafe.hj.reach_avoid import GammaSchedule, reach_avoid_target
from sb3_hjsafe.hj_ddpg import HJDDPG
from sb3_hjsafe.hj_dqn import HJDQN
from sb3_hjsafe.shield import SafetyFilter, ShieldedPolicy
from sb3_hjsafe.wrappers import CounterfactualActions, SafeActionMask, SafetyShieldVecEnv, SafetyShieldWrapper

register_envs()

__version__ = (Path(__file__).parent / "version.txt").read_text().strip()

__all__ = [
    "HJDDPG",
    "HJDQN",
    "CounterfactualActions",
    "DubinsCarEnv",
    "DubinsPID",
    "GammaSchedule",
    "SafeActionMask",
    "SafetyFilter",
    "SafetyShieldVecEnv",
    "SafetyShieldWrapper",
    "ShieldedPolicy",
    "reach_avoid_target",
]
