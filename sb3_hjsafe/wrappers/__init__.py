from sb3_hjsafe.wrappers.shield import SafetyShieldWrapper, ShieldedPolicy

__all__ = ["SafetyShieldWrapper", "ShieldedPolicy"]
