"""Pixels for the envs: camera rigs, MJX (Warp) batch ray-tracing renderer, image helpers.

This package is the project's only path to pixels (``mujoco.Renderer`` is used only as a test
and benchmark baseline).
"""
from envs.render.image import center_crop, random_crop, stack_frames, to_float
from envs.render.renderer import BatchRenderer, near_clearance
from envs.render.rig import ANT_CAMERAS, METAWORLD_CAMERAS, Camera, add_cameras, ant_cameras, lookat_quat, pinned_z

__all__ = [
    "Camera", "add_cameras", "ant_cameras", "lookat_quat", "pinned_z",
    "METAWORLD_CAMERAS", "ANT_CAMERAS",
    "BatchRenderer", "near_clearance",
    "center_crop", "random_crop", "stack_frames", "to_float",
]
