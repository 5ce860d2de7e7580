"""Camera rigs: cameras described in Python and added to an ``MjSpec`` before compiling.

A :class:`Camera` is either

* fixed in the world, given by ``pos`` + ``quat`` (MuJoCo (w, x, y, z), camera looks along its
  local -z with +y up, as everywhere in MuJoCo) or by ``pos`` + ``lookat`` (+ ``up``); or
* tracking a body (``track_body="torso"``): MuJoCo camera mode ``track``. In that mode the
  camera keeps a constant *world-frame* offset from the body's frame origin and a constant
  *world-frame* orientation: it follows the body's position, never its rotation. (``trackcom``
  does the same relative to the subtree centre of mass, which moves when the legs move, so we use
  ``track``; ``targetbody`` modes would rotate the camera, which the paper's views do not.)

  For a tracking camera, ``pos`` and ``lookat`` are given relative to the point
  ``(body_x, body_y, 0)``: x and y are offsets from the body's ground projection, z is an absolute
  height. ``add_cameras`` converts this to the body frame at the model's reference pose
  (``qpos0``). Mode ``track`` then follows all three coordinates of the body, so the camera's
  height is ``pos.z + (body_z - body_z0)``: it bobs with the torso. The spec asks for (x, y)
  only; pass ``BatchRenderer(..., pinned_z=pinned_z(cameras))`` to hold the height at ``pos.z``
  exactly (the renderer overwrites the camera's world z before ray casting; orientation is
  world-fixed either way, so nothing else changes).

Camera names, their order and the resolution are part of an environment's configuration.

Camera matrices (:meth:`Camera.intrinsics`, :meth:`Camera.extrinsics`, :func:`camera_matrices`)
describe each camera as a pinhole in pixels, for methods that reason about 3-D geometry
(Keypoint3D, ``mfsc_jax/keypoint3d.py``). Conventions: the extrinsic ``E`` (4, 4) maps
homogeneous world points to MuJoCo's camera frame (x right, y up, looking along -z); the
intrinsic ``K`` (3, 3) maps a camera point to pixels ``(u, v)`` with u to the right and v DOWN
the image (row 0 at the top, as ``mujoco.Renderer`` and the batch renderer return images),
continuous coordinates in which pixel ``(row i, column j)`` covers ``[j, j + 1) x [i, i + 1)``:
``u = cx + f x / (-z)``, ``v = cy - f y / (-z)``, ``f = (H / 2) / tan(fovy / 2)`` (MuJoCo's
fovy is vertical and its pixels square), ``(cx, cy) = (W / 2, H / 2)``. :func:`project` applies
both. For a tracking camera the frame is the rig frame (see above): world coordinates minus
``(body_x, body_y, 0)``, exact when the height is pinned (``track_z=False``).
"""

from __future__ import annotations

import dataclasses
from typing import Iterable, Sequence

import mujoco
import numpy as np

__all__ = [
  "Camera",
  "add_cameras",
  "camera_matrices",
  "project",
  "lookat_quat",
  "pinned_z",
  "METAWORLD_CAMERAS",
  "ANT_CAMERAS",
  "TOY_CAMERAS",
  "ant_cameras",
]


@dataclasses.dataclass(frozen=True)
class Camera:
  """One camera of a rig.

  Attributes:
    name: MuJoCo camera name (must be unique in the model).
    pos: position (world frame; for tracking cameras see the module docstring).
    quat: orientation (w, x, y, z), MuJoCo camera convention. Exclusive with ``lookat``.
    lookat: point the camera looks at (same frame as ``pos``).
    up: world up hint for ``lookat`` (must not be parallel to the viewing direction).
    fovy: vertical field of view, degrees.
    track_body: name of a body to follow (MuJoCo mode "track"), or None for a fixed camera.
    track_z: for tracking cameras, whether the height follows the body (True, MuJoCo's
      behaviour) or stays at ``pos[2]`` (False; needs ``pinned_z`` in the renderer).
  """

  name: str
  pos: tuple[float, float, float]
  quat: tuple[float, float, float, float] | None = None
  lookat: tuple[float, float, float] | None = None
  up: tuple[float, float, float] = (0.0, 0.0, 1.0)
  fovy: float = 80.0
  track_body: str | None = None
  track_z: bool = True

  def __post_init__(self):
    if (self.quat is None) == (self.lookat is None):
      raise ValueError(f"Camera {self.name!r}: give exactly one of quat or lookat")
    if len(self.pos) != 3:
      raise ValueError(f"Camera {self.name!r}: pos must have 3 entries")

  def world_quat(self) -> np.ndarray:
    """Orientation as a unit quaternion (w, x, y, z) in the world frame."""
    if self.quat is not None:
      q = np.asarray(self.quat, np.float64)
      return q / np.linalg.norm(q)
    return lookat_quat(self.pos, self.lookat, self.up)

  def intrinsics(self, width: int, height: int) -> np.ndarray:
    """(3, 3) pinhole matrix in pixels of a ``width`` x ``height`` render (module docstring)."""
    f = 0.5 * height / np.tan(np.deg2rad(self.fovy) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])

  def extrinsics(self) -> np.ndarray:
    """(4, 4) world (rig frame for tracking cameras) -> MuJoCo camera frame."""
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, self.world_quat())
    rot = rot.reshape(3, 3)  # columns: the camera's x, y, z axes in the world
    e = np.eye(4)
    e[:3, :3] = rot.T
    e[:3, 3] = -rot.T @ np.asarray(self.pos, np.float64)
    return e


def lookat_quat(
  eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0, 0, 1)
) -> np.ndarray:
  """Quaternion (w, x, y, z) of a MuJoCo camera at ``eye`` looking at ``target``.

  MuJoCo cameras look along their local -z axis with local +y up in the image, +x to the right.
  """
  eye = np.asarray(eye, np.float64)
  fwd = np.asarray(target, np.float64) - eye
  n = np.linalg.norm(fwd)
  if n < 1e-9:
    raise ValueError("lookat target coincides with the camera position")
  fwd /= n
  right = np.cross(fwd, np.asarray(up, np.float64))
  if np.linalg.norm(right) < 1e-9:
    raise ValueError("camera up vector is parallel to the viewing direction")
  right /= np.linalg.norm(right)
  true_up = np.cross(right, fwd)
  mat = np.stack([right, true_up, -fwd], axis=1)  # columns = camera x, y, z in world
  q = np.zeros(4)
  mujoco.mju_mat2Quat(q, mat.reshape(-1))
  return q


def _body_pose0(spec: mujoco.MjSpec, body: str) -> tuple[np.ndarray, np.ndarray]:
  """World position and quaternion of ``body`` at the reference pose (qpos0)."""
  model = spec.copy().compile() if hasattr(spec, "copy") else spec.compile()
  bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
  if bid < 0:
    raise ValueError(f"track_body {body!r} not found in the model")
  data = mujoco.MjData(model)
  mujoco.mj_kinematics(model, data)
  return data.xpos[bid].copy(), data.xquat[bid].copy()


def add_cameras(spec: mujoco.MjSpec, cameras: Iterable[Camera]) -> mujoco.MjSpec:
  """Adds ``cameras`` to ``spec`` (in place, before ``spec.compile()``); returns ``spec``.

  Fixed cameras go to the worldbody; tracking cameras become children of their body with
  mode ``track`` (see the module docstring for the frame of ``pos``/``lookat``).
  Raises ``ValueError`` on a duplicate name.
  """
  cameras = list(cameras)
  existing = {c.name for c in spec.cameras}
  names = [c.name for c in cameras]
  dup = (set(names) & existing) | {n for n in names if names.count(n) > 1}
  if dup:
    raise ValueError(f"duplicate camera names: {sorted(dup)}")
  pose0 = {}
  for cam in cameras:
    if cam.track_body is None:
      spec.worldbody.add_camera(
        name=cam.name,
        pos=list(map(float, cam.pos)),
        quat=list(cam.world_quat()),
        fovy=float(cam.fovy),
      )
      continue
    if cam.track_body not in pose0:
      pose0[cam.track_body] = _body_pose0(spec, cam.track_body)
    bpos, bquat = pose0[cam.track_body]
    eye_w = np.array([bpos[0] + cam.pos[0], bpos[1] + cam.pos[1], cam.pos[2]])
    qw = cam.world_quat()  # lookat/up: translation-invariant, so the rig frame is fine
    # body-frame pose: p_b = R0^T (p_w - x0), q_b = q0^-1 q_w
    rot0 = np.zeros(9)
    mujoco.mju_quat2Mat(rot0, bquat)
    p_b = rot0.reshape(3, 3).T @ (eye_w - bpos)
    q0inv = np.zeros(4)
    mujoco.mju_negQuat(q0inv, bquat)
    q_b = np.zeros(4)
    mujoco.mju_mulQuat(q_b, q0inv, qw)
    body = spec.body(cam.track_body)
    body.add_camera(
      name=cam.name,
      pos=list(map(float, p_b)),
      quat=list(map(float, q_b)),
      fovy=float(cam.fovy),
      mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACK,
    )
  return spec


def camera_matrices(
  cameras: Sequence[Camera], width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
  """``(K (V, 3, 3), E (V, 4, 4))`` of ``cameras`` for ``width`` x ``height`` renders."""
  cams = list(cameras)
  return (
    np.stack([c.intrinsics(width, height) for c in cams]),
    np.stack([c.extrinsics() for c in cams]),
  )


def project(points: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
  """World points ``(..., 3)`` -> ``(..., 3)`` = pixel ``(u, v)`` and depth in front of the
  camera (metres along the optical axis) for one camera's ``K (3, 3)``, ``E (4, 4)``."""
  p = np.asarray(points, np.float64)
  cam = p @ extrinsics[:3, :3].T + extrinsics[:3, 3]
  depth = -cam[..., 2]
  u = intrinsics[0, 2] + intrinsics[0, 0] * cam[..., 0] / depth
  v = intrinsics[1, 2] - intrinsics[1, 1] * cam[..., 1] / depth
  return np.stack([u, v, depth], -1)


def pinned_z(cameras: Iterable[Camera]) -> dict[str, float]:
  """{name: height} for tracking cameras with ``track_z=False`` (for
  ``BatchRenderer(pinned_z=)``)."""
  return {c.name: float(c.pos[2]) for c in cameras if c.track_body is not None and not c.track_z}


# The paper's three Meta-World views (docs: shared/spec/MFSC.md), fovy 80.
METAWORLD_CAMERAS: tuple[Camera, ...] = (
  Camera(
    "view1", pos=(-0.4, 0.6, 0.4), quat=(0.6123724, 0.3535534, -0.3535534, -0.6123724), fovy=80.0
  ),
  Camera(
    "view2", pos=(0.3, 0.3, 0.5), quat=(0.8001031, 0.4619398, 0.1913417, 0.3314136), fovy=80.0
  ),
  Camera(
    "view3", pos=(0.2, 0.7, 0.7), quat=(0.3794095, 0.0499502, 0.1205905, 0.9159756), fovy=80.0
  ),
)


def ant_cameras(body: str = "torso", track_z: bool = False) -> tuple[Camera, ...]:
  """The paper's Ant views (top, side from +y, front from +x), fovy 80, following ``body``.

  Positions are relative to the body's (x, y) at absolute heights (see module docstring).
  ``track_z=False`` (default) means the spec's (x, y)-only following, which needs
  ``BatchRenderer(pinned_z=pinned_z(cams))``; without it the height follows the body.
  """
  return (
    Camera(
      "top",
      pos=(0.0, 0.0, 1.6),
      lookat=(0.0, 0.0, 1.0),
      up=(0.0, -1.0, 0.0),
      fovy=80.0,
      track_body=body,
      track_z=track_z,
    ),
    Camera(
      "side",
      pos=(0.0, 1.8, 0.5),
      lookat=(0.0, 0.0, 0.3),
      fovy=80.0,
      track_body=body,
      track_z=track_z,
    ),
    Camera(
      "front",
      pos=(1.8, 0.0, 0.5),
      lookat=(0.0, 0.0, 0.3),
      fovy=80.0,
      track_body=body,
      track_z=track_z,
    ),
  )


ANT_CAMERAS: tuple[Camera, ...] = ant_cameras("torso")


def _toy_camera(name: str, right: tuple[float, float], up: tuple[float, float]) -> Camera:
  """A camera above toy/reach's plane whose image of the plane z = 0 is the env's drawing."""
  scale = float(np.hypot(*right))  # the drawing's map is a similarity: rows of equal norm
  height = 0.6
  # pixel centre j of an S-pixel image shows x = (j + 0.5) / S * 2.4 - 1.2 (envs/toy.py), i.e.
  # the image spans 2.4 / scale plane units at the camera's height
  fovy = float(np.rad2deg(2.0 * np.arctan(1.2 / (scale * height))))
  del right  # fixed by up and the viewing direction (straight down)
  return Camera(name, pos=(0.0, 0.0, height), lookat=(0.0, 0.0, 0.0), up=(*up, 0.0), fovy=fovy)


# toy/reach's views (envs/toy.py) are drawn, not rendered; they are exact pinhole images of its
# plane z = 0 under these cameras (straight down, rotated in the plane as each view's 2x2 map).
TOY_CAMERAS: tuple[Camera, ...] = (
  _toy_camera("view1", (1.0, 0.0), (0.0, 1.0)),
  _toy_camera("view2", (0.0, 1.0), (-1.0, 0.0)),
  _toy_camera("view3", (0.7, 0.7), (-0.7, 0.7)),
)
