"""envs.metaworld on MJX-Warp (CPU): options, determinism, parity with native MuJoCo/metaworld,
scripted experts, auto-reset, pixels. Few worlds, few steps (Warp CPU is slow; the full scripted
success check is benchmarks/scripted_success.py, run on GPU).

Tolerances (float32 MJX-Warp vs float64 C MuJoCo, same model):
* reset observation vs native metaworld env.reset(): 2e-3 (robot state is metaworld's own
  settle, computed natively once; objects placed by the jax port of reset_model);
* first 3 steps vs native metaworld (same actions): obs 5e-3, reward 0.05 (v2 rewards in [0, 10]);
* 50 identical random actions vs native mj_step on the same MjModel: hand 5e-3 m, object dofs 1e-2.
"""

import copy

import numpy as np
import pytest

jax = pytest.importorskip("jax")
pytest.importorskip("mujoco.mjx")
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402

import envs  # noqa: E402
from envs.metaworld import native  # noqa: E402
from envs.metaworld import tasks as mw_tasks  # noqa: E402
from envs.render.renderer import BatchRenderer  # noqa: E402
from tests.test_render import _baseline  # noqa: E402

B = 2


def _env(task, **kw):
  kw.setdefault("render", False)
  env = envs.make(f"metaworld/{task}", num_envs=B, **kw)
  return env, jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="module")
def drawer():
  return _env("drawer-close", episode_length=500)


@pytest.fixture(scope="module")
def window():
  return _env("window-open", episode_length=500)


@pytest.fixture(scope="module")
def pix():
  return _env("drawer-close", render=True, image_size=64, episode_length=3)


def test_registry_and_bad_options():
  for t in mw_tasks.TASKS:
    assert f"metaworld/{t}" in envs.registered()
  bad = [
    dict(image_size=100),
    dict(views=("view9",)),
    dict(views=()),
    dict(task_sampling="x"),
    dict(episode_length=0),
    dict(num_envs=0),
    dict(solver_iterations=0),
  ]
  for kw in bad:
    kw = {"num_envs": 1, **kw}
    with pytest.raises(ValueError):
      envs.make("metaworld/drawer-close", **kw)
  with pytest.raises(ValueError):
    mw_tasks.spec("door-open")


def test_uniform_sampling_rejects_like_metaworld():
  keys = jax.random.split(jax.random.PRNGKey(0), 64)
  for t, thr in (("box-close", 0.25), ("push-wall", 0.15)):
    rv = np.asarray(jax.vmap(lambda k: mw_tasks.sample_uniform(t, k))(keys))
    s = mw_tasks.spec(t)
    assert np.all(rv >= np.array(s.rand_low) - 1e-6) and np.all(rv <= np.array(s.rand_high) + 1e-6)
    assert np.all(np.linalg.norm(rv[:, :2] - rv[:, 3:5], axis=1) >= thr)


def test_mt1_vectors_match_metaworld():
  for t in ("drawer-close", "window-open"):
    np.testing.assert_allclose(mw_tasks.mt1_rand_vecs(t, 0), native.task_rand_vecs(t + "-v3", 0))


def test_determinism(drawer):
  env, reset, step = drawer
  s1, s2 = reset(jax.random.PRNGKey(3)), reset(jax.random.PRNGKey(3))
  np.testing.assert_array_equal(s1.obs["state"], s2.obs["state"])
  a = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (B, 4)), jnp.float32)
  for _ in range(3):
    s1, s2 = step(s1, a), step(s2, a)
  np.testing.assert_array_equal(s1.obs["state"], s2.obs["state"])
  np.testing.assert_array_equal(s1.reward, s2.reward)
  s3 = reset(jax.random.PRNGKey(4))
  s3_again = reset(jax.random.PRNGKey(3))
  assert not np.array_equal(s3.info["episode"]["rand_vec"], s3_again.info["episode"]["rand_vec"])


def test_reset_per_world_keys(drawer):
  """reset((B, 2) keys) == reset(key) for the keys reset(key) splits; worlds follow their keys
  (ppo's "two seeds in one program equal each seed alone" relies on it)."""
  env, reset, step = drawer
  assert env.reset_accepts_world_keys
  key = jax.random.PRNGKey(3)
  keys = jax.random.split(key, B)
  s1, s2 = reset(key), reset(keys)  # one new (small) compile: the (B, 2) key variant
  jax.tree.map(np.testing.assert_array_equal, s1, s2)
  sw = reset(keys[::-1])  # same shape: no compile
  assert not np.array_equal(s2.obs["state"][0], s2.obs["state"][1])
  for a, b in ((s2.obs, sw.obs), (s2.info, sw.info), (s2.data.qpos, sw.data.qpos)):
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(x, np.asarray(y)[::-1]), a, b)
  with pytest.raises(ValueError, match="per-world"):
    env.reset(jax.random.split(key, B + 1))


def _task_index(env, rv):
  table = mw_tasks.mt1_rand_vecs(env.task, 0)
  i = int(np.argmin(np.abs(table - np.asarray(rv)[None]).sum(1)))
  assert np.abs(table[i] - rv).max() < 1e-5
  return i


@pytest.mark.parametrize("which", ["drawer", "window"])
def test_reset_and_first_steps_match_native_metaworld(which, request):
  env, reset, step = request.getfixturevalue(which)
  s = reset(jax.random.PRNGKey(0))
  rng = np.random.default_rng(1)
  for w in range(B):
    idx = _task_index(env, s.info["episode"]["rand_vec"][w])
    nenv = native.make_native(env.spec.mw_name, seed=0, task_index=idx)
    nobs, _ = nenv.reset()
    np.testing.assert_allclose(np.asarray(s.obs["state"][w]), nobs, atol=2e-3)
  ss = s
  for k in range(3):
    a = rng.uniform(-1, 1, (B, 4)).astype(np.float32)
    ss = step(ss, jnp.asarray(a))
    if k == 0:
      natives = []
      for w in range(B):
        idx = _task_index(env, s.info["episode"]["rand_vec"][w])
        nenv = native.make_native(env.spec.mw_name, seed=0, task_index=idx)
        nenv.reset()
        natives.append(nenv)
    for w in range(B):
      nobs, nr, _, _, ninfo = natives[w].step(a[w])
      np.testing.assert_allclose(np.asarray(ss.obs["state"][w]), nobs, atol=5e-3)
      assert abs(float(ss.reward[w]) - nr) < 0.05, (k, w, float(ss.reward[w]), nr)
      assert float(ss.info["success"][w]) == float(ninfo["success"])


@pytest.mark.parametrize("task", ["box-close", "hammer", "peg-unplug-side", "push-wall"])
def test_reset_and_first_step_other_tasks(task):
  """Reset obs and the first step vs native metaworld for the remaining tasks.

  box-close: the lid's settled quaternion differs by ~1.4e-3 (metaworld settles the lid with
  the box already moved; we settle once with the box at its XML pose). peg-unplug-side:
  metaworld leaves the plug's angular velocity from the settle (up to ~50 rad/s after the plug
  is teleported into the socket); we zero it, so the plug quaternion (obs[7:11]) differs after
  the first step.
  """
  env, reset, step = _env(task, episode_length=500)
  s = reset(jax.random.PRNGKey(0))
  a = np.random.default_rng(1).uniform(-1, 1, (B, 4)).astype(np.float32)
  s1 = step(s, jnp.asarray(a))
  keep = np.ones(39, bool)
  if task == "peg-unplug-side":
    keep[7:11] = False
  for w in range(B):
    nenv = native.make_native(
      env.spec.mw_name, seed=0, task_index=_task_index(env, s.info["episode"]["rand_vec"][w])
    )
    nobs, _ = nenv.reset()
    np.testing.assert_allclose(np.asarray(s.obs["state"][w]), nobs, atol=2e-3)
    nobs1, nr, _, _, ninfo = nenv.step(a[w])
    np.testing.assert_allclose(np.asarray(s1.obs["state"][w])[keep], nobs1[keep], atol=5e-3)
    assert abs(float(s1.reward[w]) - nr) < 0.05
    assert float(s1.info["success"][w]) == float(ninfo["success"])


def test_physics_parity_vs_native_mujoco(drawer):
  """50 identical random actions, MJX-Warp vs C MuJoCo on the same MjModel (same options)."""
  env, reset, step = drawer
  s = reset(jax.random.PRNGKey(5))
  m = env.mj_model
  rng = np.random.default_rng(2)
  acts = rng.uniform(-1, 1, (50, B, 4)).astype(np.float32)
  natives = []
  for w in range(B):
    mm = copy.copy(m)
    bid = env.model.moved_body_id
    mm.body_pos[bid] = np.asarray(s.info["episode"]["body_pos"][w])
    d = mujoco.MjData(mm)
    d.qpos[:] = np.asarray(s.data.qpos[w])
    d.qvel[:] = np.asarray(s.data.qvel[w])
    d.mocap_pos[:] = np.asarray(s.data.mocap_pos[w])
    d.mocap_quat[:] = np.asarray(s.data.mocap_quat[w])
    d.ctrl[:] = np.asarray(s.data.ctrl[w])
    mujoco.mj_forward(mm, d)
    natives.append((mm, d))
  hand = m.body("hand").id
  for k in range(50):
    s = step(s, jnp.asarray(acts[k]))
    for w, (mm, d) in enumerate(natives):
      a = acts[k, w]
      d.mocap_pos[0] = np.clip(
        d.mocap_pos[0] + 0.01 * a[:3], env.spec.mocap_low, env.spec.mocap_high
      )
      d.mocap_quat[0] = (1, 0, 1, 0)
      d.ctrl[:] = (a[3], -a[3])
      for _ in range(5):
        mujoco.mj_step(mm, d)
      mujoco.mj_kinematics(mm, d)
  for w, (_, d) in enumerate(natives):
    np.testing.assert_allclose(np.asarray(s.data.xpos[w, hand]), d.xpos[hand], atol=5e-3)
    np.testing.assert_allclose(np.asarray(s.data.qpos[w, 9:]), d.qpos[9:], atol=1e-2)


def _run_scripted(env, reset, step, max_steps):
  pol = native.scripted_policy(env.spec.mw_name)
  s = reset(jax.random.PRNGKey(11))
  ok = np.zeros(B, bool)
  for _ in range(max_steps):
    o = np.asarray(s.obs["state"], np.float64)
    a = np.stack([pol.get_action(o[i]) for i in range(B)]).astype(np.float32)
    s = step(s, jnp.asarray(a))
    ok |= np.asarray(s.info["success"]) > 0
    if ok.all():
      break
  return ok


def test_scripted_drawer_close(drawer):
  assert _run_scripted(*drawer, max_steps=110).all()


def test_scripted_window_open(window):
  assert _run_scripted(*window, max_steps=120).all()


def test_overflow_flags_are_mujoco_warps_own():
  # envs.core writes MJX-Warp's overflow bits out (it imports no warp): they must be the enum's,
  # and every flag but the iteration caps and EPA's horizon must be named as a buffer flag
  from mujoco.mjx.third_party.mujoco_warp import OverflowType

  from envs import core

  assert core.ITERATION_CAPS == OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS
  assert core.EPA_HORIZON == OverflowType.EPA_HORIZON
  buffers = {int(f.value): f.name for f in OverflowType if f.value & core.DROPPING_OVERFLOWS}
  assert core.OVERFLOW_NAMES == buffers


def test_dropped_rows_and_contacts_are_reported_per_control_step():
  # njmax 16 and a contact pool of 1 contact per world: the hand pressed into the table asks for
  # more of both (MJX-Warp drops the rest); lifted, it asks for fewer. max_dropped comes from
  # MJX-Warp's own overflow bitmask over all substeps (max_nefc and max_pool_use see the last
  # substep only), cleared at each control step.
  env, reset, step = _env("drawer-close", njmax=16, contacts_per_world=1)
  s = reset(jax.random.PRNGKey(0))
  assert np.all(np.asarray(s.metrics["max_dropped"]) == 0)
  seen, pool_seen = [], []
  for a in [[0.0, 0.0, -1.0, 0.0]] * 25 + [[0.0, 0.0, 1.0, 0.0]] * 25:
    s = step(s, jnp.tile(jnp.array([a]), (B, 1)))
    m = {k: np.asarray(v) for k, v in s.metrics.items()}
    dropped = m["max_dropped"].astype(int)
    # the last substep's overflow: NEFC, bit 0 of the buffer flags the metric holds
    assert np.all(dropped[m["max_nefc"] > 16] & 1 == 1), m
    assert not np.any(dropped & (512 | 1024 | 256))  # iteration caps and EPA: not buffer flags
    # the pool is one for all worlds: past it, MJX-Warp flags BROADPHASE or NARROWPHASE in each
    assert np.all(m["max_pool_use"] == m["max_pool_use"][0])
    if m["max_pool_use"][0] > 1:
      assert np.all(dropped & (4 | 8)), m
    assert np.all(m["max_epa_horizon"] == 0)  # this short press raises none
    seen.append(dropped)
    pool_seen.append(m["max_pool_use"][0])
  assert np.stack(seen[:25]).any() and max(pool_seen[:25]) > 1  # pressing down overflowed
  # lifted clear of the table: nothing dropped in the last control step, though earlier steps
  # dropped rows and the solver's iteration cap (not a drop) may have been hit meanwhile
  assert np.all(seen[-1] == 0) and np.all(np.asarray(s.metrics["max_nefc"]) <= 16)
  assert pool_seen[-1] <= 1


def test_pixels_and_auto_reset(pix):
  env, reset, step = pix
  s0 = reset(jax.random.PRNGKey(0))
  px = s0.obs["pixels"]
  assert px.shape == (B, 3, 64, 64, 3) and px.dtype == jnp.uint8
  assert env.observation_spec()["pixels"][0] == px.shape
  np.testing.assert_array_equal(s0.obs["proprio"], -np.ones((B, 1)))
  a = jnp.tile(jnp.array([[1.0, 0.0, -1.0, 1.0]]), (B, 1))
  s1 = step(s0, a)
  s2 = step(s1, a)
  assert float(jnp.abs(s2.obs["pixels"].astype(jnp.int32) - px.astype(jnp.int32)).sum()) > 0
  np.testing.assert_allclose(s2.obs["proprio"], np.ones((B, 1)))
  assert np.all(np.asarray(s2.done) == 0) and np.all(np.asarray(s2.info["steps"]) == 2)
  s3 = step(s2, a)  # episode_length=3: ends and auto-resets
  assert np.all(np.asarray(s3.done) == 1) and np.all(np.asarray(s3.info["truncation"]) == 1)
  assert np.all(np.asarray(s3.info["steps"]) == 0)
  o = np.asarray(s3.obs["state"])
  np.testing.assert_array_equal(o[:, :18], o[:, 18:36])  # a reset observation
  np.testing.assert_allclose(o[:, :3], np.asarray(s0.obs["state"])[:, :3], atol=1e-4)
  np.testing.assert_array_equal(s3.obs["proprio"], -np.ones((B, 1)))
  assert not np.array_equal(np.asarray(s3.info["key"]), np.asarray(s2.info["key"]))
  s4 = step(s3, a)
  assert np.all(np.asarray(s4.done) == 0) and np.all(np.asarray(s4.info["steps"]) == 1)


def test_reset_frame_is_rendered_with_the_cameras_in_place(pix):
  # mjx.make_data leaves cam_xpos / light_xpos at 0 and kinematics does not set them: a reset
  # frame rendered from that looks out of the world origin (one flat colour). The first step
  # barely moves anything, so its frame must look the same.
  _, reset, step = pix
  s0 = reset(jax.random.PRNGKey(3))
  s1 = step(s0, jnp.zeros((B, 4)))
  p0 = np.asarray(s0.obs["pixels"], np.float32)
  p1 = np.asarray(s1.obs["pixels"], np.float32)
  assert p0.std(axis=(2, 3)).min() > 10  # each view shows a scene, not one colour
  assert np.abs(p0 - p1).mean(axis=(0, 2, 3, 4)).max() < 8


def test_pixels_show_each_worlds_placement(pix):
  # Each world's randomised object (here the drawer, placed by the batched model's body_pos) must
  # be drawn where C MuJoCo puts it: geom-id segmentation vs mujoco.Renderer on that world's model.
  env, reset, step = pix
  s = step(reset(jax.random.PRNGKey(1)), jnp.zeros((B, 4)))
  size = env.image_size
  seg_r = BatchRenderer(env.mj_model, env.views, B, size, size, segmentation=True)
  mxb = env.model.batched_model(s.info["episode"]["body_pos"])
  seg = np.asarray(seg_r.render(mxb, s.data, env.model.model_in_axes())[-1])
  bid = env.model.moved_body_id
  for w in range(B):
    agree = {}
    for name, body_pos in (
      ("placed", np.asarray(s.info["episode"]["body_pos"][w])),
      ("xml", env.mj_model.body_pos[bid]),
    ):
      mm = copy.copy(env.mj_model)
      mm.body_pos[bid] = body_pos
      d = mujoco.MjData(mm)
      d.qpos[:] = np.asarray(s.data.qpos[w])
      d.mocap_pos[:] = np.asarray(s.data.mocap_pos[w])
      mujoco.mj_forward(mm, d)
      ref = _baseline(mm, [d], env.views, size, size)[2][0]
      agree[name] = (ref == seg[w]).mean(axis=(1, 2))
    assert agree["placed"].min() > 0.99, agree
    assert agree["xml"].min() < 0.98, agree  # the placement is visible: the check can fail
