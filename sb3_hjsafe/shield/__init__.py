"""The shield: the safety-critic protocol, the switching rule (Algorithm 1), the lookahead and the shielded agent.

The environment-side face, :class:`~sb3_hjsafe.wrappers.SafetyShieldWrapper`, lives with the other wrappers.
"""

from sb3_hjsafe.shield.critic import FALLBACKS, SafetyCritic, check_safety_critic
from sb3_hjsafe.shield.filter import ENCODER_DTYPES, MODES, SafetyFilter
from sb3_hjsafe.shield.lookahead import Lookahead
from sb3_hjsafe.shield.policy import KeyedPolicy, NominalPolicy, ShieldedPolicy, as_filter

__all__ = [
    "ENCODER_DTYPES",
    "FALLBACKS",
    "MODES",
    "KeyedPolicy",
    "Lookahead",
    "NominalPolicy",
    "SafetyCritic",
    "SafetyFilter",
    "ShieldedPolicy",
    "as_filter",
    "check_safety_critic",
]
