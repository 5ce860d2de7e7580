"""Pixels for the envs: camera rigs, MJX (Warp) batch ray-tracing renderer, image helpers.

This package is the project's only path to pixels (``mujoco.Renderer`` is used only as a test
and benchmark baseline).

The image helpers are pure JAX and imported here; the names that need mujoco (rig, renderer) are
resolved on first use (PEP 562), so the learner, which needs only the helpers, imports on a
machine without mujoco (the device machine before its wheels arrive).
"""

import importlib

from envs.render.image import center_crop, random_crop, stack_frames

_NEEDS_MUJOCO = {
  "BatchRenderer": "renderer",
  "near_clearance": "renderer",
  "Camera": "rig",
  "add_cameras": "rig",
  "ant_cameras": "rig",
  "lookat_quat": "rig",
  "pinned_z": "rig",
  "METAWORLD_CAMERAS": "rig",
  "ANT_CAMERAS": "rig",
}

__all__ = ["center_crop", "random_crop", "stack_frames", *_NEEDS_MUJOCO]


def __getattr__(name):
  if name not in _NEEDS_MUJOCO:
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
  return getattr(importlib.import_module(f"{__name__}.{_NEEDS_MUJOCO[name]}"), name)


def __dir__():
  return sorted(set(globals()) | set(_NEEDS_MUJOCO))
