from sb3_hjsafe.hj_ddpg.hj_ddpg import HJDDPG

__all__ = ["HJDDPG"]
