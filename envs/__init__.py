"""Jittable, batch-level environments on MuJoCo MJX (Warp backend) with multi-view pixels."""

from envs.core import Env, State, is_added_leaf, is_scratch_leaf, make, register, registered

__all__ = ["Env", "State", "is_added_leaf", "is_scratch_leaf", "make", "register", "registered"]
