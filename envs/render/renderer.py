"""Batch renderer: MJX's (Warp) ray-tracing renderer for a fixed set of cameras and worlds.

This is the project's only path to pixels. ``mujoco.Renderer`` appears only in tests and
benchmarks, as the baseline.

Batching constraint
-------------------
``mjx.render`` is a ``custom_vmap``: under ``jax.vmap`` over worlds it becomes ONE Warp FFI call
over all ``nworld`` worlds of the render context, whose buffers are sized at construction.
Therefore :meth:`BatchRenderer.render` is called at *batch level* (never under ``vmap``) on
data whose leading axis equals ``nworld``; it vmaps ``refit_bvh`` + ``render`` internally.
``lax.scan(render)`` over time works; ``vmap(lax.scan(...))`` does not. Envs and training fold
seeds / replicas into the world batch instead of vmapping over them. Several renderers with
different ``nworld`` may coexist (e.g. training 1024, evaluation 32).

Conventions
-----------
* ``rgb``: uint8 ``(B, V, H, W, 3)``, row 0 is the top of the image, column 0 the left: the
  same orientation as ``mujoco.Renderer.render()`` (Warp builds the ray of pixel (x, y) with
  y growing downwards, so no flip is needed; the tests check this against mujoco.Renderer).
* ``depth``: float32 ``(B, V, H, W)`` metres, planar (distance along the camera's optical axis,
  like MuJoCo's depth buffer), 0 where a ray hits nothing (mujoco.Renderer reports zfar there).
* ``segmentation``: int32 ``(B, V, H, W)`` geom id, -1 for background.
* Geom groups 0, 1, 2 are drawn (MuJoCo's viewer default); sites, tendons, lights' markers etc.
  are not drawn at all (Meta-World's goal site never shows).
* Colours: single-hit ray casting with MuJoCo-style lights/materials/textures; close to
  OpenGL but not identical (measured in tests/test_render.py: mean abs difference 7 grey levels
  on a primitive scene, 12-15 on Meta-World at 64x64). Known visible differences: no
  mipmapping (fine textures alias instead of blurring), and a cube texture on a box (Meta-World's
  wooden table top) is mapped with a finer grain than OpenGL's one-image-per-face
  (docs/render_side_by_side.png); geometry, depth and segmentation match closely.

Near plane
----------
Warp's ray caster has no near clipping plane: a geom between the camera and MuJoCo's znear
(``m.vis.map.znear * m.stat.extent``) is drawn, where OpenGL would clip it. The paper's cameras
are far from every geom (tests check the minimum depth is above znear). :func:`near_clearance`
reports, per camera and for a given ``MjData``, the distance to the closest geom surface seen,
so an env can warn about cameras such as Meta-World's ``gripperPOV`` that sit inside geometry.
The renderer's API does not allow discarding near hits (the ray returns only the first hit).

Batched model fields
--------------------
The model may carry per-world fields (domain randomisation, Meta-World per-world body_pos):
pass ``model_in_axes`` (a pytree of the model's structure with 0 for batched leaves, None
otherwise, as for ``jax.vmap``) to :meth:`BatchRenderer.render`. MJX-Warp's FFI takes a model
leaf of shape ``(nworld, ...)`` where the Warp kernel indexes it per world (``geom_rgba``,
``geom_size``, ``geom_matid``, ``mat_rgba``, ``cam_fovy``, lights ...); fields that only enter
physics (``body_pos``) affect rendering through ``geom_xpos`` computed by the physics step.
A model whose leaves already carry a world axis but is passed with ``model_in_axes=None`` is
not supported (vmap would treat those leaves as shared arrays of the wrong shape). Tested: a
per-world ``geom_rgba`` (tests/test_render.py::test_model_in_axes_per_world_colour).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

__all__ = ["BatchRenderer", "local_render_devices", "near_clearance"]


def local_render_devices() -> list[str] | None:
  """Warp device names of this process's GPUs (``cuda:<local id>``), or None off GPU.

  One render context per entry; a context is only reachable from the device it lives on, so a
  multi-GPU ``shard_map`` needs every local GPU listed.
  """
  gpus = [d for d in jax.local_devices() if d.platform == "gpu"]
  if not gpus:
    return None
  return [f"cuda:{d.local_hardware_id}" for d in gpus]


class BatchRenderer:
  """Renders ``camera_names`` for ``nworld`` worlds at ``height`` x ``width``.

  Args:
    mj_model: compiled ``mujoco.MjModel`` (with the cameras already added, see ``add_cameras``).
    camera_names: cameras to render, in output order (the V axis).
    nworld: world batch size; ``render`` raises if the data's batch differs.
    height, width: image size in pixels (all cameras).
    depth: also return planar depth in metres.
    segmentation: also return per-pixel geom ids.
    use_textures, use_shadows: passed to ``mjx.create_render_context``.
    enabled_geom_groups: geom groups drawn (default MuJoCo's visible groups 0, 1, 2).
    pinned_z: {camera name: world z} for tracking cameras whose height must not follow the
      body (see ``rig.pinned_z``).
    render_skybox: shade missed rays with the model's skybox texture, as mujoco.Renderer
      does (default True; without it the background is black).
    enable_specular: Warp's specular term. Default False: on Meta-World it makes surfaces
      much brighter than OpenGL's (foreground mean abs difference 24 vs 15 grey levels at
      64x64, tests/test_render.py); turn on for glossy scenes.
    devices: Warp device names that get a render context (``["cuda:0", "cuda:1"]``). Default:
      every local GPU JAX sees, so that each device of a ``shard_map`` finds its own context
      (MJX looks the context up by the Warp device the FFI call runs on); on CPU, Warp's one
      CPU device.
    **context_kwargs: extra options for ``mjx.create_render_context``.

  The object keeps the Warp render context alive: keep the renderer alive while any jitted
  function that closes over it may still run.
  """

  def __init__(
    self,
    mj_model: mujoco.MjModel,
    camera_names: Sequence[str],
    nworld: int,
    height: int,
    width: int,
    depth: bool = False,
    segmentation: bool = False,
    use_textures: bool = True,
    use_shadows: bool = False,
    enabled_geom_groups: Sequence[int] = (0, 1, 2),
    pinned_z: Mapping[str, float] | None = None,
    render_skybox: bool = True,
    enable_specular: bool = False,
    devices: Sequence[str] | None = None,
    **context_kwargs: Any,
  ):
    camera_names = tuple(camera_names)
    if not camera_names:
      raise ValueError("camera_names is empty")
    if len(set(camera_names)) != len(camera_names):
      raise ValueError(f"duplicate camera names: {camera_names}")
    cam_ids = []
    for name in camera_names:
      cid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, name)
      if cid < 0:
        known = [
          mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(mj_model.ncam)
        ]
        raise ValueError(f"camera {name!r} not in model; cameras: {known}")
      cam_ids.append(cid)
    if int(nworld) < 1:
      raise ValueError("nworld must be >= 1")
    self.mj_model = mj_model
    self.camera_names = camera_names
    self.camera_ids = tuple(cam_ids)
    self.nworld = int(nworld)
    self.height, self.width = int(height), int(width)
    self.depth, self.segmentation = bool(depth), bool(segmentation)
    self.znear = float(mj_model.vis.map.znear * mj_model.stat.extent)
    self.zfar = float(mj_model.vis.map.zfar * mj_model.stat.extent)
    pinned_z = dict(pinned_z or {})
    unknown = [
      n for n in pinned_z if mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, n) < 0
    ]
    if unknown:
      raise ValueError(f"pinned_z names cameras not in the model: {sorted(unknown)}")
    # entries for model cameras that are not rendered here are ignored
    self._pinned = tuple(
      (cam_ids[camera_names.index(n)], float(z)) for n, z in pinned_z.items() if n in camera_names
    )

    # cam_active as a per-camera boolean mask keeps the model's camera order; the packed
    # buffers follow it, so we map our requested order onto it below.
    active = [False] * mj_model.ncam
    for cid in cam_ids:
      active[cid] = True
    self._ctx = mjx.create_render_context(
      mjm=mj_model,
      nworld=self.nworld,
      cam_res=(self.width, self.height),
      cam_active=active,
      render_rgb=True,
      render_depth=self.depth,
      render_seg=self.segmentation,
      use_textures=use_textures,
      use_shadows=use_shadows,
      enabled_geom_groups=list(enabled_geom_groups),
      render_skybox=render_skybox,
      enable_specular=enable_specular,
      devices=list(devices) if devices is not None else local_render_devices(),
      **context_kwargs,
    )
    id_map = [int(i) for i in self._ctx.cam_id_map.numpy()]
    slot = [id_map.index(cid) for cid in cam_ids]  # render slot of each requested camera
    npix = self.width * self.height
    res = self._ctx.cam_res.numpy()
    assert all(tuple(r) == (self.width, self.height) for r in res), res
    self._rgb_adr = tuple(int(self._ctx.rgb_adr.numpy()[s]) for s in slot)
    self._depth_adr = tuple(int(self._ctx.depth_adr.numpy()[s]) for s in slot) if self.depth else ()
    self._seg_adr = (
      tuple(int(self._ctx.seg_adr.numpy()[s]) for s in slot) if self.segmentation else ()
    )
    self._npix = npix

  # ------------------------------------------------------------------ properties
  @property
  def context(self):
    """The MJX render context (kept alive by this object)."""
    return self._ctx

  @property
  def num_views(self) -> int:
    return len(self.camera_names)

  # ------------------------------------------------------------------ rendering
  def _gather(self, packed: jax.Array, adrs: Sequence[int]) -> jax.Array:
    """(B, P, ...) packed buffer -> (B, V, H, W, ...) in the requested camera order."""
    views = [jax.lax.slice_in_dim(packed, a, a + self._npix, axis=1) for a in adrs]
    x = jnp.stack(views, axis=1)
    return x.reshape(x.shape[:2] + (self.height, self.width) + x.shape[3:])

  def render(self, mx: mjx.Model, data: mjx.Data, model_in_axes: Any = None):
    """Refits the BVH and renders every world. Batch level: do NOT call under ``vmap``.

    Args:
      mx: ``mjx.put_model(m, impl="warp")`` (optionally with per-world leaves, see
        ``model_in_axes``).
      data: batched Warp ``mjx.Data`` with leading axis ``nworld``, kinematics up to date
        (after ``mjx.step``/``mjx.forward``).
      model_in_axes: ``None`` (model shared by all worlds) or a pytree like ``mx`` with 0 on
        leaves that carry a leading world axis and None elsewhere (``jax.vmap`` in_axes).

    Returns:
      ``(data, rgb)``; ``(data, rgb, depth)`` with ``depth=True``; with segmentation the
      segmentation array comes last. ``data`` carries the renderer's execution token: use it
      for the next step so that rendering stays ordered with physics.
    """
    batch = data.qpos.shape[0] if data.qpos.ndim == 2 else None
    if batch != self.nworld:
      raise ValueError(
        f"BatchRenderer(nworld={self.nworld}) got data with batch shape "
        f"{data.qpos.shape[:-1]}; render is batch-level (not under vmap) and the world "
        f"batch must equal nworld (fold seeds/replicas into the world axis)."
      )
    rcp = self._ctx.pytree()
    if self._pinned:
      cam_xpos = data.cam_xpos
      for cid, z in self._pinned:
        cam_xpos = cam_xpos.at[:, cid, 2].set(z)
      data = data.replace(cam_xpos=cam_xpos)
    m_axes = model_in_axes
    data = jax.vmap(mjx.refit_bvh, in_axes=(m_axes, 0, None))(mx, data, rcp)
    if self.segmentation:
      rgb_p, depth_p, seg_p, data = jax.vmap(
        mjx.render_with_segmentation, in_axes=(m_axes, 0, None)
      )(mx, data, rcp)
    else:
      rgb_p, depth_p, data = jax.vmap(mjx.render, in_axes=(m_axes, 0, None))(mx, data, rcp)
    packed = self._gather(rgb_p, self._rgb_adr)  # (B, V, H, W) uint32 ARGB
    rgb = jnp.stack([(packed >> s) & 0xFF for s in (16, 8, 0)], axis=-1).astype(jnp.uint8)
    out = [data, rgb]
    if self.depth:
      out.append(self._gather(depth_p, self._depth_adr).astype(jnp.float32))
    if self.segmentation:
      out.append(self._gather(seg_p, self._seg_adr)[..., 0].astype(jnp.int32))
    return tuple(out)

  __call__ = render


def near_clearance(renderer: BatchRenderer, depth: np.ndarray) -> dict[str, float]:
  """Smallest rendered depth per camera (over worlds and pixels, ignoring misses) minus znear.

  Negative values mean some geometry is closer than MuJoCo's near plane and would have been
  clipped by ``mujoco.Renderer`` but is drawn by the ray tracer. ``depth`` from a renderer
  built with ``depth=True``, shape (B, V, H, W).
  """
  depth = np.asarray(depth)
  out = {}
  for v, name in enumerate(renderer.camera_names):
    d = depth[:, v]
    hit = d[d > 0]
    out[name] = float(hit.min() - renderer.znear) if hit.size else float("inf")
  return out
