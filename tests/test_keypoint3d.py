"""Keypoint3D (mfsc_jax/keypoint3d.py): its losses against numpy statements, its camera geometry
against MuJoCo's own cameras and mujoco.Renderer, a tiny run end to end, bad input."""

from __future__ import annotations

import importlib.util
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs.render import rig
from mfsc_jax import config as config_lib
from mfsc_jax import keypoint3d as kp

# one iteration of toy/reach: 2 worlds x 8 steps, 16-row minibatches (22 px: the detector's least)
TINY_RUN = (
  "--num-envs 2 --num-steps 8 --minibatch-size 16 --update-epochs 1 --episode-length 4 "
  "--image-size 24 --crop-size 22 --total-timesteps 16 --kp-num-keypoints 2 --kp-filters 2 "
  "--kp-feature-dim 8"
).split()


# --------------------------------------------------------------------------- losses


def test_losses_match_numpy_statements():
  rng = np.random.default_rng(0)
  b, v, k = 3, 3, 5
  xyz = rng.normal(size=(b, v, k, 3)).astype(np.float32)
  present = np.array([[1, 1, 1], [1, 0, 1], [0, 1, 0]], bool)
  num, den = 0.0, 0.0
  for bi in range(b):
    for i in range(v):
      for j in range(v):
        if present[bi, i] and present[bi, j]:
          num += np.mean((xyz[bi, j] - xyz[bi, i]) ** 2)
          den += 1
  hs = 4
  uv, std, w = rng.uniform(0, 3, (b, k, 2)), rng.uniform(0.5, 2, (b, k)), rng.uniform(size=(b, k))
  img, rec = rng.uniform(size=(2, v, 6, 6, 3)), rng.uniform(size=(2, v, 6, 6, 3))
  got = jax.jit(
    lambda x, p, m, i, r, a, sd, wt: (
      kp.multiview_loss(x, p),
      kp.separation_loss(m),
      kp.reconstruction_loss(r, i),
      kp.gaussian_maps(a, sd, wt, hs),
    )
  )(xyz, present, xyz.mean(1), img, rec, uv.astype(np.float32), std, w)
  np.testing.assert_allclose(got[0], num / den, rtol=1e-5)

  m = xyz.mean(1)
  sep = np.mean(
    [
      1.0 / (1000.0 * np.sum((m[bi, a] - m[bi, c]) ** 2) + 1.0)
      for bi in range(b)
      for a in range(k)
      for c in range(k)
    ]
  )
  np.testing.assert_allclose(got[1], sep, rtol=1e-5)
  np.testing.assert_allclose(got[2], np.mean((rec - img) ** 2), rtol=1e-5)
  want = np.zeros((b, hs, hs, k))
  for bi in range(b):
    for row in range(hs):
      for col in range(hs):
        d2 = (col - uv[bi, :, 0]) ** 2 + (row - uv[bi, :, 1]) ** 2
        want[bi, row, col] = w[bi] * np.exp(-d2 / (2 * std[bi] ** 2))
  np.testing.assert_allclose(got[3], want, rtol=1e-5, atol=1e-7)


def test_multiview_loss_moves_only_the_predicting_view():
  """``x_j - sg(x_i)``: the gradient of the pair (i, j) reaches view j only."""
  xyz = jnp.asarray(np.random.default_rng(1).normal(size=(1, 2, 3, 3)), jnp.float32)
  g = jax.jit(jax.grad(kp.multiview_loss))(xyz)
  diff = np.asarray(xyz[0, 1] - xyz[0, 0])
  # d/dx_1 of mean over (i, j) pairs: pair (0, 1) gives 2 (x_1 - x_0) / (4 * K * 3)
  np.testing.assert_allclose(g[0, 1], 2 * diff / (4 * 9), rtol=1e-5)
  np.testing.assert_allclose(g[0, 0], -2 * diff / (4 * 9), rtol=1e-5)


# --------------------------------------------------------------------------- geometry


SIZE = 128  # render size of the projection tests
PROBE_RADIUS = 0.015


@pytest.fixture(scope="module")
def metaworld_scene():
  """drawer-close's model (metaworld's XML, the one envs.metaworld builds; found without
  importing metaworld) with the rig's cameras and a small red sphere 10 cm above its goal site
  (a world-frame site: its position is the XML's), visible from every view."""
  root = importlib.util.find_spec("metaworld").submodule_search_locations[0]
  spec = mujoco.MjSpec.from_file(os.path.join(root, "assets", "sawyer_xyz", "sawyer_drawer.xml"))
  assert spec.site("goal").parent.name == "world"
  point = np.asarray(spec.site("goal").pos, np.float64) + np.array([0.0, 0.0, 0.1])
  rig.add_cameras(spec, rig.METAWORLD_CAMERAS)
  spec.worldbody.add_geom(
    name="probe",
    type=mujoco.mjtGeom.mjGEOM_SPHERE,
    size=[PROBE_RADIUS, 0, 0],
    pos=list(point),
    rgba=[1, 0, 0, 1],
    contype=0,
    conaffinity=0,
  )
  m = spec.compile()
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  return m, d, point


def test_rig_matrices_are_mujocos_cameras(metaworld_scene):
  m, d, _ = metaworld_scene
  size = SIZE
  intr, extr = rig.camera_matrices(rig.METAWORLD_CAMERAS, size, size)
  for i, cam in enumerate(rig.METAWORLD_CAMERAS):
    cid = m.camera(cam.name).id
    rot = d.cam_xmat[cid].reshape(3, 3)  # columns: camera axes in the world
    np.testing.assert_allclose(extr[i][:3, :3], rot.T, atol=1e-6)
    np.testing.assert_allclose(extr[i][:3, 3], -rot.T @ d.cam_xpos[cid], atol=1e-6)
    f = 0.5 * size / np.tan(np.deg2rad(m.cam_fovy[cid]) / 2)
    np.testing.assert_allclose(intr[i], [[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]])


def test_projection_lands_where_mujoco_renderer_draws_the_point(metaworld_scene):
  """The sphere's pixel centroid in mujoco.Renderer's segmentation (OpenGL's own projection)
  against the rig's matrices, in numpy (rig.project) and in jnp (keypoint3d.project)."""
  m, d, point = metaworld_scene
  size = SIZE
  probe = m.geom("probe").id
  intr, extr = rig.camera_matrices(rig.METAWORLD_CAMERAS, size, size)
  renderer = mujoco.Renderer(m, size, size)
  renderer.enable_segmentation_rendering()
  try:
    for i, cam in enumerate(rig.METAWORLD_CAMERAS):
      renderer.update_scene(d, cam.name)
      seg = renderer.render()[..., 0]
      rows, cols = np.nonzero(seg == probe)
      u, v, depth = rig.project(point, intr[i], extr[i])
      disc = np.pi * (PROBE_RADIUS * intr[i][0, 0] / depth) ** 2  # its area if unoccluded
      assert len(rows) >= 0.7 * disc, f"{cam.name}: the probe is hidden ({len(rows)} px)"
      drawn = np.array([cols.mean() + 0.5, rows.mean() + 0.5])
      np.testing.assert_allclose([u, v], drawn, atol=0.35)
      uv_j, depth_j = kp.project(jnp.asarray(point, jnp.float32), intr[i], extr[i])
      np.testing.assert_allclose(uv_j, [u, v], atol=1e-3)
      assert depth_j == pytest.approx(depth, rel=1e-5) and depth > 0
  finally:
    renderer.close()


def test_ant_tracking_cameras_are_constant_in_the_rig_frame():
  """Ant's cameras follow the torso: with the torso moved in x, y (height and orientation as at
  qpos0), MuJoCo's camera poses minus (torso_x, torso_y, 0) are the rig's extrinsics."""
  from envs.ant import make_ant_xml

  spec = mujoco.MjSpec.from_string(make_ant_xml())
  rig.add_cameras(spec, rig.ANT_CAMERAS)
  m = spec.compile()
  d = mujoco.MjData(m)
  d.qpos[:2] += (1.3, -0.7)  # the free joint's x, y
  mujoco.mj_forward(m, d)
  torso = d.body("torso").xpos
  _, extr = rig.camera_matrices(rig.ANT_CAMERAS, 64, 64)
  for i, cam in enumerate(rig.ANT_CAMERAS):
    cid = m.camera(cam.name).id
    rot = d.cam_xmat[cid].reshape(3, 3)
    np.testing.assert_allclose(extr[i][:3, :3], rot.T, atol=1e-6)
    pos = d.cam_xpos[cid] - np.array([torso[0], torso[1], 0.0])
    np.testing.assert_allclose(extr[i][:3, 3], -rot.T @ pos, atol=1e-6)


def test_unproject_inverts_project():
  rng = np.random.default_rng(2)
  intr, extr = rig.camera_matrices(rig.METAWORLD_CAMERAS, 64, 64)
  pts = jnp.asarray(rng.normal([0.0, 0.6, 0.1], 0.1, size=(7, 3)), jnp.float32)
  round_trip = jax.jit(lambda p, k, e: kp.unproject(*kp.project(p, k, e), k, e))
  for i in range(3):
    np.testing.assert_allclose(round_trip(pts, intr[i], extr[i]), pts, atol=1e-5)


def test_toy_rig_is_exact_for_the_drawn_views():
  """toy/reach's drawing of a point = the pinhole image of (x, y, 0) under rig.TOY_CAMERAS."""
  from envs.toy import ToyReach

  env = ToyReach(num_envs=1, image_size=48)
  pos = np.array([0.3, -0.4])
  img = np.asarray(env.render(jnp.asarray(pos[None]), jnp.full((1, 2), 5.0))[0], np.float64)
  intr, extr = rig.camera_matrices(rig.TOY_CAMERAS, 48, 48)
  rows, cols = np.mgrid[0:48, 0:48]
  for v in range(3):
    w = np.abs(img[v] - np.asarray(env._bg_rgb[v])).sum(-1)
    drawn = [(w * cols).sum() / w.sum() + 0.5, (w * rows).sum() / w.sum() + 0.5]
    np.testing.assert_allclose(rig.project([*pos, 0.0], intr[v], extr[v])[:2], drawn, atol=0.05)


def test_the_decoder_draws_a_keypoint_where_it_projects():
  """A fused keypoint projected into a view lands on the Gaussian map's peak cell."""
  cfg = config_lib.preset("tiny", algo="keypoint3d", env="toy/reach", image_size=64, crop_size=64)
  kcfg = kp.encoder_config(cfg)
  enc = kcfg.make_encoder()
  world = jnp.asarray([[[0.3, -0.4, 0.0]]], jnp.float32)  # (B=1, K=1, 3) on the toy plane
  out = kp.KeypointOutput(
    jnp.zeros((1, 64)),
    world,
    jnp.ones((1, 1)),
    jnp.zeros((1, 3, 1, 3)),
    jnp.ones((1, 3, 1)),
    jnp.ones((1, 3), bool),
  )
  draw = jax.jit(lambda o, off: enc.apply({}, o, off, method=enc.gaussians))
  maps = draw(out, jnp.zeros((1, 3, 2), jnp.int32))
  hs = kp.detector_size(64)
  intr, extr = rig.camera_matrices(rig.TOY_CAMERAS, 64, 64)
  for v in range(3):
    u, vv, _ = rig.project([0.3, -0.4, 0.0], intr[v], extr[v])
    peak = np.unravel_index(np.argmax(np.asarray(maps[0, v, :, :, 0])), (hs, hs))
    cell = np.array([vv, u]) * hs / 64 - 0.5  # cell i's centre at crop pixel (i + 0.5) 64 / hs
    assert np.all(np.abs(np.array(peak) - cell) <= 0.5), (peak, cell)


# --------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
  from experiments import ppo_metaworld

  runs = tmp_path_factory.mktemp("runs")
  argv = ["--env", "toy/reach", "--preset", "tiny", "--algo", "keypoint3d", "--runs-dir"]
  argv += [str(runs), "--name", "kp", "--no-progress", *TINY_RUN]
  assert ppo_metaworld.main(argv) == 0
  return os.path.join(str(runs), "kp")


def test_tiny_run_trains_and_evaluates_with_a_missing_view(tiny_run):
  from mfsc_jax import evaluate as ev
  from mfsc_jax import run_io

  with open(os.path.join(tiny_run, "metrics.csv")) as f:
    head, first = f.readline().strip().split(","), f.readline().strip().split(",")
  row = dict(zip(head, first))
  for k in ("loss_ae", "loss_mv", "loss_sep", "loss_ppo"):
    assert np.isfinite(float(row[k])), (k, row[k])
  config, params, _ = run_io.load_run(tiny_run)
  assert config.algo == "keypoint3d"
  result = ev.evaluate(params, config, conditions="full,missing:view2", episodes=1)
  assert result.conditions == ("full", "missing:view2")
  assert np.all(np.isfinite(result.returns)) and np.all(np.asarray(result.lengths) == 4)


def test_fusion_weights_views_by_confidence_and_drops_missing_ones(tiny_run):
  """The trained encoder's fused keypoints are the confidence-weighted mean of the views
  present; a missing view's pixels do not reach them."""
  from mfsc_jax import run_io

  config, params, _ = run_io.load_run(tiny_run)
  enc = kp.encoder_config(config).make_encoder()
  variables = {"params": jax.tree.map(lambda x: x[0], params["params"]["encoder"])}
  px = jax.random.randint(jax.random.PRNGKey(0), (2, 3, 22, 22, 3), 0, 256).astype(jnp.uint8)
  mask = jnp.asarray([[True, True, True], [True, False, True]])
  apply = jax.jit(lambda v, x, m: enc.apply(v, x, m, jnp.zeros((2, 1))))  # toy: proprio (B, 1)
  out = apply(variables, px, mask)
  w = np.asarray(out.view_confidence) * np.asarray(mask)[..., None]
  want = (w[..., None] * np.asarray(out.view_keypoints)).sum(1) / w.sum(1)[..., None]
  np.testing.assert_allclose(out.keypoints, want, rtol=1e-4, atol=1e-6)
  np.testing.assert_allclose(out.confidence.sum(-1), 1.0, rtol=1e-5)
  out2 = apply(variables, px.at[1, 1].set(0), mask)
  np.testing.assert_allclose(out2.keypoints[1], out.keypoints[1], rtol=1e-6)
  assert not np.allclose(out2.view_keypoints[1, 1], out.view_keypoints[1, 1])
  assert out.fused.shape == (2, 64)


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
  "overrides, message",
  [
    (dict(noisy_view=True), "noisy-view"),
    (dict(crop_size=16, image_size=16), "crop_size >= 22"),
    (dict(env="dmc/cheetah"), "camera matrices"),
    (dict(kp_mean_depth=0.0), "kp_mean_depth"),
  ],
)
def test_bad_config_is_refused_before_compiling(overrides, message):
  cfg = config_lib.preset("tiny", algo="keypoint3d", **overrides)
  with pytest.raises(config_lib.ConfigError, match=message):
    config_lib.validate(cfg)


def test_keypoint_options_need_the_algo():
  cfg = config_lib.preset("tiny", algo="mfsc", kp_num_keypoints=8)
  with pytest.raises(config_lib.ConfigError, match="kp_num_keypoints"):
    config_lib.validate(cfg, explicit=("kp_num_keypoints",))
