"""envs.ant on CPU (MJX Warp CPU device): contract, rewards vs numpy, cameras, colours, resets.

Two worlds, small images; module-scoped envs and jitted functions so each compiles once.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs import ant as ant_mod

B, H = 2, 48


@pytest.fixture(scope="module")
def env():
  return envs.make("ant", num_envs=B, image_size=H)


@pytest.fixture(scope="module")
def fns(env):
  forward = jax.jit(lambda d: jax.vmap(mjx.forward, in_axes=(None, 0))(env.mx, d))
  return {
    "reset": jax.jit(env.reset),
    "step": jax.jit(env.step),
    "render": jax.jit(lambda d: env.render(d)[1]),
    "forward": forward,
  }


@pytest.fixture(scope="module")
def rollout(env, fns):
  """A few steps of uniform random actions from one reset: list of (state, action)."""
  s = fns["reset"](jax.random.PRNGKey(0))
  key = jax.random.PRNGKey(1)
  out = [(s, None)]
  for _ in range(4):
    key, k = jax.random.split(key)
    a = jax.random.uniform(k, (B, env.action_size), minval=-1.0, maxval=1.0)
    s = fns["step"](s, a)
    out.append((s, a))
  return out


def _np(tree):
  return jax.tree.map(np.asarray, tree)


def test_bad_options_name_valid_choices():
  with pytest.raises(ValueError, match="valid options"):
    envs.make("ant", num_worlds=2)
  with pytest.raises(ValueError, match="colored"):
    envs.make("ant-nocolor", colored=True)
  with pytest.raises(ValueError, match="top"):
    envs.make("ant", views=("top", "bottom"))
  with pytest.raises(ValueError, match="image_size"):
    envs.make("ant", image_size=0)
  with pytest.raises(ValueError, match="colored"):
    envs.make("ant", colored="no")
  assert {"ant", "ant-nocolor"} <= set(envs.registered())


def test_shapes_and_spec(env, rollout):
  s, _ = rollout[-1]
  spec = env.observation_spec()
  for k, (shape, dtype) in spec.items():
    assert s.obs[k].shape == shape and s.obs[k].dtype == dtype, k
  assert s.obs["pixels"].shape == (B, 3, H, H, 6)
  assert s.obs["proprio"].shape == (B, 0)
  assert env.action_size == 8 and env.views == ("top", "side", "front")
  assert env.frame_stack == 2 and env.episode_length == 1000
  assert env.mj_model.opt.timestep * env.substeps == pytest.approx(0.0165)
  for k in ("truncation", "termination", "steps", "key"):
    assert k in s.info and s.info[k].shape[0] == B
  for k in (
    "alive",
    "progress",
    "electricity",
    "stall_torque",
    "joints_at_limit",
    "x_position",
    "speed",
  ):
    assert s.metrics[k].shape == (B,) and s.metrics[k].dtype == jnp.float32
  assert np.all(np.isfinite(np.asarray(s.obs["state"])))


def test_determinism(env, fns, rollout):
  s0, _ = rollout[0]
  again = _np(fns["reset"](jax.random.PRNGKey(0)))
  np.testing.assert_array_equal(again.obs["pixels"], np.asarray(s0.obs["pixels"]))
  np.testing.assert_array_equal(again.data.qpos, np.asarray(s0.data.qpos))
  # per-world keys give the same worlds whatever their batch neighbours
  keys = jax.random.split(jax.random.PRNGKey(0), B)
  k_state = _np(fns["reset"](keys))
  assert not np.allclose(k_state.data.qpos[0, 7:], k_state.data.qpos[1, 7:])
  # one key is split into exactly these per-world keys, so the trainer may seed worlds itself
  assert env.reset_accepts_world_keys
  np.testing.assert_array_equal(k_state.data.qpos, again.data.qpos)
  s1, a1 = rollout[1]
  rerun = _np(fns["step"](s0, a1))
  np.testing.assert_array_equal(rerun.data.qpos, np.asarray(s1.data.qpos))
  np.testing.assert_array_equal(rerun.reward, np.asarray(s1.reward))
  np.testing.assert_array_equal(rerun.obs["pixels"], np.asarray(s1.obs["pixels"]))


def test_env_interface_success_is_always_zero(env, rollout):
  """envs.Env: info["success"] is present; Ant has no success criterion, so it is 0."""
  import envs

  assert isinstance(env, envs.Env) and not env.has_success
  for state, _ in rollout:
    np.testing.assert_array_equal(np.asarray(state.info["success"]), 0.0)


def _numpy_terms(m, qpos_prev, qpos, qvel, a):
  """Independent statement of PyBullet's Ant reward from the same data."""
  dt = 0.0165
  target = np.array([1000.0, 0.0])
  pot = lambda q: -np.linalg.norm(target[None] - q[:, :2], axis=1) / dt
  lo, hi = m.jnt_range[1:, 0], m.jnt_range[1:, 1]
  rel = 2 * (qpos[:, 7:] - (lo + hi) / 2) / (hi - lo)
  return {
    "alive": np.where(qpos[:, 2] > 0.26, 1.0, -1.0),
    "progress": pot(qpos) - pot(qpos_prev),
    "electricity": -2.0 * np.mean(np.abs(a * 0.1 * qvel[:, 6:]), axis=1),
    "stall_torque": -0.1 * np.mean(a**2, axis=1),
    "joints_at_limit": -0.1 * np.sum(np.abs(rel) > 0.99, axis=1),
  }


def test_reward_terms_match_numpy(env, rollout):
  m = env.mj_model
  for (prev, _), (cur, a) in zip(rollout[:-1], rollout[1:]):
    prev, cur, a = _np(prev), _np(cur), np.asarray(a, np.float64)
    assert not cur.done.any()  # data below is the post-step data (no auto-reset happened)
    q0, q, v = (np.asarray(x, np.float64) for x in (prev.data.qpos, cur.data.qpos, cur.data.qvel))
    # the torso's free-joint position is its world position
    np.testing.assert_allclose(q[:, :3], cur.data.xpos[:, env.torso_id], atol=1e-5)
    ref = _numpy_terms(m, q0, q, v, np.clip(a, -1, 1))
    for k, r in ref.items():
      np.testing.assert_allclose(cur.metrics[k], r, rtol=1e-4, atol=1e-4, err_msg=k)
    np.testing.assert_allclose(cur.reward, sum(ref.values()), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(cur.metrics["x_position"], q[:, 0], atol=1e-6)
    np.testing.assert_allclose(cur.metrics["speed"], np.linalg.norm(v[:, :2], axis=1), rtol=1e-5)


def _ant_mask(img):
  """Pixels of the coloured limbs: saturated colours (floor and sky are grey/black)."""
  img = img.astype(np.int32)
  return (img.max(-1) - img.min(-1)) > 60


def test_cameras_follow_torso(env, fns, rollout):
  s0, _ = rollout[0]
  d0 = s0.data
  shift = jnp.array([5.0, 1.5, 0.0])
  moved = d0.replace(qpos=d0.qpos.at[:, :3].add(shift))
  moved = fns["forward"](moved)
  img0 = np.asarray(fns["render"](fns["forward"](d0)))
  img1 = np.asarray(fns["render"](moved))
  # camera positions keep a constant (x, y) offset from the torso
  cam_off0 = np.asarray(d0.cam_xpos[:, :, :2] - d0.xpos[:, env.torso_id, None, :2])
  cam_off1 = np.asarray(moved.cam_xpos[:, :, :2] - moved.xpos[:, env.torso_id, None, :2])
  np.testing.assert_allclose(cam_off0, cam_off1, atol=1e-4)
  for b in range(B):
    for v, name in enumerate(env.views):
      m0, m1 = _ant_mask(img0[b, v]), _ant_mask(img1[b, v])
      assert m0.sum() > 20, (b, name)
      iou = (m0 & m1).sum() / (m0 | m1).sum()
      assert iou > 0.9, (b, name, iou)
    # top view: the ant (limbs) is centred in the image
    ys, xs = np.nonzero(_ant_mask(img1[b, 0]))
    assert abs(ys.mean() - (H - 1) / 2) < 0.1 * H and abs(xs.mean() - (H - 1) / 2) < 0.1 * H
  # the floor moved under the ant: the checker shows the motion
  assert np.abs(img0[:, 0].astype(int) - img1[:, 0]).mean() > 5


def test_frame_stack_newest_last(env, fns, rollout):
  s0, _ = rollout[0]
  p0 = np.asarray(s0.obs["pixels"])
  np.testing.assert_array_equal(p0[..., :3], p0[..., 3:])  # reset: the first frame twice
  for (prev, _), (cur, _) in zip(rollout[:-1], rollout[1:]):
    pp, pc = np.asarray(prev.obs["pixels"]), np.asarray(cur.obs["pixels"])
    np.testing.assert_array_equal(pc[..., :3], pp[..., 3:])
    np.testing.assert_array_equal(pc[..., 3:], np.asarray(fns["render"](cur.data)))
  assert not np.array_equal(pc[..., :3], pc[..., 3:])


def test_termination_truncation_and_auto_reset(env, fns, rollout):
  s, _ = rollout[2]
  qpos = np.array(s.data.qpos)
  qpos[0, :3] = (qpos[0, 0], qpos[0, 1], 0.25)
  qpos[0, 3:7] = (0.0, 1.0, 0.0, 0.0)  # world 0: upside down, torso on the floor
  steps = np.array(s.info["steps"])
  steps[1] = env.episode_length - 1  # world 1: last step of its episode
  data = fns["forward"](s.data.replace(qpos=jnp.asarray(qpos), qvel=jnp.zeros_like(s.data.qvel)))
  s = s.replace(data=data, info={**s.info, "steps": jnp.asarray(steps)})
  out = _np(fns["step"](s, jnp.zeros((B, env.action_size))))
  np.testing.assert_array_equal(out.done, [1.0, 1.0])
  np.testing.assert_array_equal(out.info["termination"], [1.0, 0.0])
  np.testing.assert_array_equal(out.info["truncation"], [0.0, 1.0])
  np.testing.assert_array_equal(out.metrics["alive"], [-1.0, 1.0])
  np.testing.assert_array_equal(out.info["steps"], [0, 0])
  # both worlds restarted: standing pose at the origin, first frame repeated in the stack
  np.testing.assert_allclose(out.data.qpos[:, :3], [[0, 0, 0.55]] * 2, atol=1e-6)
  np.testing.assert_allclose(out.data.qvel, 0.0)
  lo, hi = np.array(ant_mod._INIT_JOINTS) - 0.1, np.array(ant_mod._INIT_JOINTS) + 0.1
  assert np.all((out.data.qpos[:, 7:] >= lo - 1e-6) & (out.data.qpos[:, 7:] <= hi + 1e-6))
  np.testing.assert_array_equal(out.obs["pixels"][..., :3], out.obs["pixels"][..., 3:])
  # and they go on normally
  nxt = _np(fns["step"](jax.tree.map(jnp.asarray, out), jnp.zeros((B, env.action_size))))
  np.testing.assert_array_equal(nxt.done, [0.0, 0.0])
  np.testing.assert_array_equal(nxt.info["steps"], [1, 1])


def _body_geoms(m):
  return [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0]


def test_colours(env):
  m = env.mj_model
  # coloured: links that touch (same body, or parent/child bodies) differ in colour
  geoms = _body_geoms(m)
  for g in geoms:
    for h in geoms:
      bg, bh = m.geom_bodyid[g], m.geom_bodyid[h]
      touching = bg == bh or m.body_parentid[bg] == bh or m.body_parentid[bh] == bg
      # leg_i bodies sit at the torso's origin: their aux capsule touches the torso sphere
      if g < h and touching:
        assert not np.allclose(m.geom_rgba[g], m.geom_rgba[h]), (m.geom(g).name, m.geom(h).name)
  nc = envs.make("ant-nocolor", num_envs=B, image_size=H)
  mn = nc.mj_model
  rgba = mn.geom_rgba[_body_geoms(mn)]
  np.testing.assert_allclose(rgba, np.tile([0.8, 0.6, 0.4, 1.0], (len(rgba), 1)), atol=1e-6)
  assert len(rgba) == 13
  # rendered: one hue on the ant (R > G > B everywhere on its saturated pixels)
  img = np.asarray(jax.jit(nc.reset)(jax.random.PRNGKey(0)).obs["pixels"][..., 3:]).astype(int)
  mask = _ant_mask(img)
  assert mask.sum() > 50
  r, g, b_ = img[..., 0][mask], img[..., 1][mask], img[..., 2][mask]
  assert np.all(r >= g) and np.all(g >= b_)


def test_state_only_mode():
  e = envs.make("ant", num_envs=B, image_size=16, render=False, frame_stack=1)
  s = jax.jit(e.reset)(jax.random.PRNGKey(3))
  s = jax.jit(e.step)(s, jnp.full((B, 8), 0.5))
  assert e.renderer is None
  assert s.obs["pixels"].shape == (B, 3, 16, 16, 3) and not np.asarray(s.obs["pixels"]).any()
  st = np.asarray(s.obs["state"])
  assert st.shape == (B, 28) and np.all(np.isfinite(st))
  np.testing.assert_allclose(st[:, 2], 1.0, atol=0.02)  # cos(angle to target), facing +x
