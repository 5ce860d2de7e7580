"""Pixels for the envs: camera rigs, MJX (Warp) batch ray-tracing renderer, image helpers.

This package is the project's only path to pixels (``mujoco.Renderer`` is used only as a test
and benchmark baseline).

The names are resolved on first use (PEP 562), so that ``envs.render.image`` -- pure JAX, which
the learner needs -- imports on a machine without mujoco (the device machine before its wheels
arrive, where the learner alone is benchmarked on toy/reach).
"""
import importlib

_SOURCE = {
    "center_crop": "image", "random_crop": "image", "stack_frames": "image", "to_float": "image",
    "BatchRenderer": "renderer", "near_clearance": "renderer",
    "Camera": "rig", "add_cameras": "rig", "ant_cameras": "rig", "lookat_quat": "rig",
    "pinned_z": "rig", "METAWORLD_CAMERAS": "rig", "ANT_CAMERAS": "rig",
}

__all__ = list(_SOURCE)


def __getattr__(name):
    if name not in _SOURCE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_SOURCE[name]}"), name)


def __dir__():
  return sorted(set(globals()) | set(_SOURCE))
