from sb3_hjsafe.hj_dqn.hj_dqn import HJDQN

__all__ = ["HJDQN"]
