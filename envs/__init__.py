"""Jittable, batch-level environments on MuJoCo MJX (Warp backend) with multi-view pixels."""
from envs.core import State, make, register, registered

__all__ = ["State", "make", "register", "registered"]
