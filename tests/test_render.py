"""envs/render against mujoco.Renderer (OSMesa on CPU) and the image helpers.

Warp's CPU device runs the ray tracer here. Each render function is compiled once per module
(module-scoped fixtures). mujoco.Renderer draws sites, Warp does not: the baseline hides them
(MjvOption.sitegroup = 0) so that like is compared with like. Backgrounds: the renderer draws
the skybox (render_skybox=True), as mujoco.Renderer does.
"""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")  # before mujoco is imported (no-op if set)

import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

try:
  import warp as wp

  wp.config.quiet = True
except Exception:  # pragma: no cover
  pass

from envs.render import (
  METAWORLD_CAMERAS,
  BatchRenderer,
  Camera,
  add_cameras,
  ant_cameras,
  center_crop,
  near_clearance,
  pinned_z,
  random_crop,
  stack_frames,
)
from envs.render import renderer as rmod

H = W = 64
MW_VIEWS = ("view1", "view2", "view3")
# Colour bound (mean abs difference, grey levels 0..255, over all pixels and channels).
# Measured (CPU, Warp 1.18, 64x64): primitive scene 7.2, drawer-close 11.7, window-open 14.5;
# view3 (top-down, most table texture) is the worst view at ~21
# (single-hit ray casting vs OpenGL's Phong shading, mipmapped textures and shadows).
COLOUR_MAD_BOUND = 20.0

PRIM_XML = """<mujoco>
<asset><texture name="grid" type="2d" builtin="checker" rgb1=".2 .3 .4" rgb2=".5 .6 .7"
  width="64" height="64"/>
<material name="grid" texture="grid" texrepeat="4 4"/></asset>
<worldbody><light pos="0 0 3" dir="0 0 -1" diffuse=".6 .6 .6"/>
<geom name="floor" type="plane" size="2 2 .1" material="grid"/>
<geom name="box1" type="box" pos=".3 0 .1" size=".1 .1 .1" rgba="1 0 0 1"/>
<geom name="box2" type="box" pos="-.3 .2 .15" size=".08 .12 .15" euler="0 0 30" rgba="0 1 0 1"/>
<geom name="sph1" type="sphere" pos="0 .4 .12" size=".12" rgba="0 0 1 1"/>
<geom name="cap1" type="capsule" pos="0 -.3 .08" size=".06 .15" euler="0 90 20" rgba="1 1 0 1"/>
<geom name="cyl1" type="cylinder" pos="-.35 -.3 .1" size=".08 .1" rgba="0 1 1 1"/>
<body name="mover" mocap="true" pos="0 0 .1">
  <geom name="sph2" type="sphere" size=".07" rgba="1 0 1 1"/></body>
</worldbody></mujoco>"""
PRIM_CAMS = (
  Camera("oblique", pos=(1.2, -1.0, 1.0), lookat=(0.0, 0.0, 0.1)),
  Camera("top", pos=(0.0, 0.0, 1.5), lookat=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fovy=60.0),
)
PRIM_VIEWS = ("top", "oblique")  # not the model's order on purpose


# --------------------------------------------------------------------------- helpers
def _baseline(m, datas, views, h=H, w=W):
  """mujoco.Renderer rgb (N,V,H,W,3), depth (N,V,H,W), geom-id segmentation (N,V,H,W)."""
  try:
    ren = mujoco.Renderer(m, h, w)
  except Exception as e:  # pragma: no cover
    # a backend asked for by name (the README's command sets MUJOCO_GL=osmesa) must work:
    # skipping then would let the whole reference comparison pass unseen
    msg = f"mujoco.Renderer unavailable (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {e}"
    if os.environ.get("MUJOCO_GL"):
      pytest.fail(msg + "; install libosmesa6 (osmesa) or unset MUJOCO_GL to skip")
    pytest.skip(msg)
  opt = mujoco.MjvOption()
  opt.sitegroup[:] = 0  # Warp draws no sites
  rgb, dep, seg = [], [], []
  for d in datas:
    r1, d1, s1 = [], [], []
    for v in views:
      ren.update_scene(d, camera=v, scene_option=opt)
      r1.append(ren.render().copy())
      ren.enable_depth_rendering()
      ren.update_scene(d, camera=v, scene_option=opt)
      d1.append(ren.render().copy())
      ren.disable_depth_rendering()
      ren.enable_segmentation_rendering()
      ren.update_scene(d, camera=v, scene_option=opt)
      s = ren.render().copy()
      ren.disable_segmentation_rendering()
      s1.append(np.where(s[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), s[..., 0], -1))
    rgb.append(r1), dep.append(d1), seg.append(s1)
  ren.close()
  return np.asarray(rgb), np.asarray(dep, np.float32), np.asarray(seg, np.int32)


def _ious(seg, ref, min_pixels=20):
  """{(world, view, geom): IoU} for geoms covering >= min_pixels in either image."""
  out = {}
  for b in range(seg.shape[0]):
    for v in range(seg.shape[1]):
      for g in np.union1d(np.unique(seg[b, v]), np.unique(ref[b, v])):
        if g < 0:
          continue
        a, r = seg[b, v] == g, ref[b, v] == g
        n = (a | r).sum()
        if n >= min_pixels:
          out[(b, v, int(g))] = (a & r).sum() / n
  return out


def _warp_data(m, n):
  return jax.vmap(lambda _: mjx.make_data(m, impl="warp", naconmax=32 * n, njmax=128))(
    jnp.arange(n)
  )


# --------------------------------------------------------------------------- primitive scene
@pytest.fixture(scope="module")
def prim():
  spec = mujoco.MjSpec.from_string(PRIM_XML)
  add_cameras(spec, PRIM_CAMS)
  m = spec.compile()
  mx = mjx.put_model(m, impl="warp")
  n = 2
  r = BatchRenderer(m, PRIM_VIEWS, nworld=n, height=H, width=W, depth=True, segmentation=True)
  render = jax.jit(r.render)
  fwd = jax.jit(jax.vmap(mjx.forward, in_axes=(None, 0)))
  d_still = fwd(mx, _warp_data(m, n))
  moved = d_still.mocap_pos.at[0, 0].set(jnp.array([0.25, -0.2, 0.1]))  # world 0 only
  d_moved = fwd(mx, d_still.replace(mocap_pos=moved))
  out_still = [np.asarray(x) for x in render(mx, d_still)[1:]]
  out_moved = [np.asarray(x) for x in render(mx, d_moved)[1:]]
  hd = []
  for b in range(n):
    d = mujoco.MjData(m)
    d.mocap_pos[:] = np.asarray(moved[b])
    mujoco.mj_forward(m, d)
    hd.append(d)
  ref = _baseline(m, hd, PRIM_VIEWS)
  return dict(m=m, mx=mx, r=r, d=d_moved, still=out_still, moved=out_moved, ref=ref)


def test_prim_segmentation_iou(prim):
  ious = _ious(prim["moved"][2], prim["ref"][2])
  names = {k: mujoco.mj_id2name(prim["m"], mujoco.mjtObj.mjOBJ_GEOM, k[2]) for k in ious}
  assert {"floor", "box1", "box2", "sph1", "cap1", "cyl1", "sph2"} <= set(names.values())
  bad = {names[k]: round(float(v), 3) for k, v in ious.items() if v < 0.95}
  print("primitive IoU min", min(ious.values()), "mean", np.mean(list(ious.values())))
  assert not bad, f"per-geom IoU < 0.95: {bad}"


def test_prim_depth(prim):
  seg, dep = prim["moved"][2], prim["moved"][1]
  rseg, rdep = prim["ref"][2], prim["ref"][1]
  same = (seg >= 0) & (seg == rseg)
  rel = np.abs(dep[same] - rdep[same]) / rdep[same]
  print("primitive depth rel err max", rel.max(), "median", np.median(rel))
  assert rel.max() < 0.01
  assert np.all(dep[seg < 0] == 0.0)  # misses report 0


def test_prim_colour(prim):
  mad = np.abs(prim["moved"][0].astype(int) - prim["ref"][0].astype(int)).mean()
  print("primitive colour MAD", mad)
  assert mad < COLOUR_MAD_BOUND


def test_orientation_upright(prim):
  """Top camera with image-up = +y: the sphere at y=+0.4 is in the upper half, the capsule
  at y=-0.3 in the lower half; box1 at x=+0.3 right of centre (no flip, no mirror)."""
  seg = prim["moved"][2][1, 0]  # world 1 (unmoved), view "top"
  ids = {
    n: mujoco.mj_name2id(prim["m"], mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("sph1", "cap1", "box1")
  }
  rows = lambda g: np.nonzero(seg == g)[0].mean()
  cols = lambda g: np.nonzero(seg == g)[1].mean()
  assert rows(ids["sph1"]) < H / 2 < rows(ids["cap1"])
  assert cols(ids["box1"]) > W / 2


def test_world_isolation(prim):
  rgb_s, dep_s, seg_s = prim["still"]
  rgb_m, dep_m, seg_m = prim["moved"]
  np.testing.assert_array_equal(rgb_m[1], rgb_s[1])
  np.testing.assert_array_equal(dep_m[1], dep_s[1])
  np.testing.assert_array_equal(seg_m[1], seg_s[1])
  assert (seg_m[0] != seg_s[0]).sum() > 20
  assert (np.abs(rgb_m[0].astype(int) - rgb_s[0]).sum(-1) > 0).sum() > 20


def test_shapes_dtypes(prim):
  rgb, dep, seg = prim["moved"]
  assert rgb.shape == (2, 2, H, W, 3) and rgb.dtype == np.uint8
  assert dep.shape == (2, 2, H, W) and dep.dtype == np.float32
  assert seg.shape == (2, 2, H, W) and seg.dtype == np.int32


def test_batch_must_equal_nworld(prim):
  d1 = jax.tree.map(lambda x: x[:1] if getattr(x, "ndim", 0) and x.shape[0] == 2 else x, prim["d"])
  with pytest.raises(ValueError, match="nworld"):
    prim["r"].render(prim["mx"], d1)


def test_unknown_camera(prim):
  with pytest.raises(ValueError, match="not in model"):
    BatchRenderer(prim["m"], ("nope",), nworld=1, height=8, width=8)


def test_model_in_axes_per_world_colour(prim):
  """A batched model leaf (per-world geom_rgba) renders per world through model_in_axes."""
  mx, m = prim["mx"], prim["m"]
  g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "box1")
  rgba = jnp.stack([mx.geom_rgba, mx.geom_rgba.at[g].set(jnp.array([0.0, 0.0, 1.0, 1.0]))])
  axes = jax.tree.map(lambda _: None, mx).tree_replace({"geom_rgba": 0})
  out = jax.jit(lambda mm, d: prim["r"].render(mm, d, model_in_axes=axes))(
    mx.tree_replace({"geom_rgba": rgba}), prim["d"]
  )
  rgb, seg = np.asarray(out[1]), np.asarray(out[3])
  c0 = rgb[0][seg[0] == g].mean(0)
  c1 = rgb[1][seg[1] == g].mean(0)
  assert c0[0] > 100 and c0[2] < 20  # red
  assert c1[2] > 100 and c1[0] < 20  # blue


def test_tracking_camera_and_pinned_z():
  xml = """<mujoco><worldbody><geom type="plane" size="5 5 .1"/>
    <body name="torso" pos="0.5 -0.5 0.75"><freejoint/><geom type="sphere" size=".25"/></body>
    </worldbody></mujoco>"""
  spec = mujoco.MjSpec.from_string(xml)
  cams = ant_cameras("torso", track_z=False)
  add_cameras(spec, cams)
  m = spec.compile()
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, c.name) for c in cams]
  np.testing.assert_allclose(d.cam_xpos[ids[0]], [0.5, -0.5, 1.6], atol=1e-6)
  np.testing.assert_allclose(d.cam_xpos[ids[1]], [0.5, 1.3, 0.5], atol=1e-6)
  xmat0 = d.cam_xmat.copy()
  # top camera looks straight down with image-up = -y
  np.testing.assert_allclose(d.cam_xmat[ids[0]].reshape(3, 3)[:, 2], [0, 0, 1], atol=1e-6)
  np.testing.assert_allclose(d.cam_xmat[ids[0]].reshape(3, 3)[:, 1], [0, -1, 0], atol=1e-6)
  d.qpos[:3] = [2.0, 3.0, 0.5]
  d.qpos[3:7] = [0.9238795, 0.0, 0.0, 0.3826834]  # yaw the torso: cameras must not rotate
  mujoco.mj_forward(m, d)
  np.testing.assert_allclose(d.cam_xpos[ids[0]], [2.0, 3.0, 1.35], atol=1e-6)  # MuJoCo: z follows
  np.testing.assert_allclose(d.cam_xmat, xmat0, atol=1e-6)
  assert pinned_z(cams) == {"top": 1.6, "side": 0.5, "front": 0.5}

  # through the renderer: pinned height holds while the torso rises (world 0) or not (world 1)
  r = BatchRenderer(m, ("top",), nworld=2, height=8, width=8, depth=True, pinned_z=pinned_z(cams))
  mx = mjx.put_model(m, impl="warp")
  dx = _warp_data(m, 2)
  dx = dx.replace(qpos=dx.qpos.at[0, 2].set(1.0))
  dx = jax.jit(jax.vmap(mjx.forward, in_axes=(None, 0)))(mx, dx)
  # MuJoCo's values
  np.testing.assert_allclose(np.asarray(dx.cam_xpos[:, ids[0], 2]), [1.85, 1.6], atol=1e-5)
  dx, _, dep = jax.jit(r.render)(mx, dx)
  np.testing.assert_allclose(np.asarray(dx.cam_xpos[:, ids[0], 2]), [1.6, 1.6], atol=1e-6)
  centre = np.asarray(dep)[:, 0, 3:5, 3:5].mean((1, 2))  # sphere top at torso z + 0.25
  np.testing.assert_allclose(centre, [1.6 - 1.25, 1.6 - 1.0], atol=0.03)  # unpinned: 0.6, 0.6


def test_lookat_quat_points_at_target():
  spec = mujoco.MjSpec.from_string("<mujoco><worldbody/></mujoco>")
  add_cameras(spec, [Camera("c", pos=(1.0, 2.0, 3.0), lookat=(0.0, 0.0, 0.5))])
  m = spec.compile()
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  fwd = -d.cam_xmat[0].reshape(3, 3)[:, 2]
  want = -np.array([1.0, 2.0, 2.5]) / np.linalg.norm([1.0, 2.0, 2.5])
  np.testing.assert_allclose(fwd, want, atol=1e-6)
  with pytest.raises(ValueError):
    add_cameras(spec, [Camera("c", pos=(0, 0, 1), quat=(1, 0, 0, 0))])


# --------------------------------------------------------------------------- Meta-World
MW_XML = {
  "drawer-close": "sawyer_drawer.xml",
  "window-open": "sawyer_window_horizontal.xml",
}


@pytest.fixture(scope="module", params=sorted(MW_XML))
def metaworld_scene(request):
  metaworld = pytest.importorskip("metaworld")
  path = pathlib.Path(metaworld.__file__).parent / "assets/sawyer_xyz" / MW_XML[request.param]
  spec = mujoco.MjSpec.from_file(str(path))
  add_cameras(spec, METAWORLD_CAMERAS)
  m = spec.compile()
  mx = mjx.put_model(m, impl="warp")
  r = BatchRenderer(m, MW_VIEWS, nworld=1, height=H, width=W, depth=True, segmentation=True)
  dx = jax.jit(jax.vmap(mjx.forward, in_axes=(None, 0)))(mx, _warp_data(m, 1))
  out = [np.asarray(x) for x in jax.jit(r.render)(mx, dx)[1:]]
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  ref = _baseline(m, [d], MW_VIEWS)
  return dict(name=request.param, m=m, r=r, out=out, ref=ref)


def test_metaworld_segmentation_iou(metaworld_scene):
  ious = _ious(metaworld_scene["out"][2], metaworld_scene["ref"][2])
  mean = float(np.mean(list(ious.values())))
  agree = float((metaworld_scene["out"][2] == metaworld_scene["ref"][2]).mean())
  print(
    metaworld_scene["name"], "mean IoU", mean, "min", min(ious.values()), "pixel agreement", agree
  )
  assert len(ious) >= 5
  assert mean >= 0.9


def test_metaworld_depth(metaworld_scene):
  (_, dep, seg), (_, rdep, rseg) = metaworld_scene["out"], metaworld_scene["ref"]
  same = (seg >= 0) & (seg == rseg)
  rel = np.abs(dep[same] - rdep[same]) / rdep[same]
  print(metaworld_scene["name"], "depth rel err max", rel.max())
  assert rel.max() < 0.01


def test_metaworld_colour(metaworld_scene):
  rgb, ref = metaworld_scene["out"][0], metaworld_scene["ref"][0]
  mad = np.abs(rgb.astype(int) - ref.astype(int)).mean()
  print(
    metaworld_scene["name"],
    "colour MAD",
    mad,
    "per view",
    np.abs(rgb.astype(int) - ref).mean((0, 2, 3, 4)),
  )
  assert mad < COLOUR_MAD_BOUND


def test_metaworld_cameras_clear_of_near_plane(metaworld_scene):
  """Warp has no near plane: the paper's cameras must see nothing closer than MuJoCo's znear."""
  clear = near_clearance(metaworld_scene["r"], metaworld_scene["out"][1])
  assert all(v > 0 for v in clear.values()), clear


# --------------------------------------------------------------------------- image helpers
def test_center_crop():
  x = jnp.arange(2 * 3 * 10 * 10 * 3).reshape(2, 3, 10, 10, 3)
  y = center_crop(x, 6)
  assert y.shape == (2, 3, 6, 6, 3)
  np.testing.assert_array_equal(y, x[:, :, 2:8, 2:8])


def test_random_crop_offsets_in_range_and_independent():
  b, v, h, size = 64, 3, 12, 8
  grid = jnp.arange(h)[:, None] * 100 + jnp.arange(h)[None, :]
  x = jnp.broadcast_to(grid, (b, v, h, h))[..., None]
  y, off = random_crop(jax.random.PRNGKey(0), x, size, return_offsets=True)
  y, off = np.asarray(y), np.asarray(off)
  assert y.shape == (b, v, size, size, 1)
  assert off.min() >= 0 and off.max() <= h - size
  assert off.max() == h - size and off.min() == 0  # both ends reached over 384 draws
  # top-left pixel
  np.testing.assert_array_equal(y[..., 0, 0, 0], off[..., 0] * 100 + off[..., 1])
  assert (off[:, 0] != off[:, 1]).any(axis=-1).mean() > 0.5  # views differ within a sample
  assert len({tuple(o) for o in off[:, 0]}) > 10  # samples differ
  y2 = random_crop(jax.random.PRNGKey(0), x, size)
  np.testing.assert_array_equal(np.asarray(y2), y)


def test_stack_frames_order():
  f = lambda k: jnp.full((1, 2, 4, 4, 3), k, jnp.uint8)
  s = jnp.concatenate([f(0), f(1)], -1)
  s = stack_frames(s, f(2))
  assert s.shape == (1, 2, 4, 4, 6)
  np.testing.assert_array_equal(s[..., :3], 1)
  np.testing.assert_array_equal(s[..., 3:], 2)  # newest last
  np.testing.assert_array_equal(stack_frames(f(5), f(7)), f(7))  # single frame: replaced


def test_render_contexts_on_every_local_gpu(monkeypatch):
  """One render context per local GPU (MJX picks it by the Warp device a shard runs on)."""
  assert rmod.local_render_devices() is None  # CPU: Warp's one CPU device

  class FakeGpu:
    platform = "gpu"

    def __init__(self, i):
      self.local_hardware_id = i

  monkeypatch.setattr(rmod.jax, "local_devices", lambda: [FakeGpu(2), FakeGpu(3)])
  assert rmod.local_render_devices() == ["cuda:2", "cuda:3"]
