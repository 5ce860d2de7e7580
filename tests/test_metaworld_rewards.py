"""Parity of envs.metaworld.rewards (JAX, float32) with native metaworld 3.0.0 (CPU, float64).

For each task: native episodes (scripted expert, and expert mixed with uniform random actions);
at every visited post-step state the JAX observation / reward / info are computed from the
native ``MjData`` (copied into a ``DataView``) and the consts metaworld stored at reset, and
compared with what ``env.step`` returned.

Tolerances (the JAX side runs in float32, metaworld in float64, so errors are float32 rounding
of O(1) quantities; observed maxima are ~6e-7 for obs and ~2e-5 relative for reward):
* obs: ``|jax - native| <= 1e-5 + 1e-5 * |native|``
* reward and float info entries: ``|jax - native| <= 1e-4 + 1e-3 * |native|``
* success (and other 0/1 info entries): exactly equal.
The previous-frame half of the JAX obs is chained from the JAX obs of the previous step.
"""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from metaworld.utils import reward_utils as mw
from mujoco import mjx
from scipy.spatial.transform import Rotation

from envs.metaworld import reward_utils as ru
from envs.metaworld import rewards as R
from envs.metaworld.native import (
  TASKS,
  make_native,
  native_consts,
  scripted_policy,
  task_rand_vecs,
)

OBS_ATOL, OBS_RTOL = 1e-5, 1e-5
REW_ATOL, REW_RTOL = 1e-4, 1e-3
BOOL_KEYS = ("success",)

# (task_index, steps, random-action probability); episode 0 is the pure expert (reaches success).
EPISODES = ((0, 150, 0.0), (7, 150, 0.5))


def _step_fn(task, ids):
  def f(dv, prev18, goal, action, consts):
    obs = R.observation(task, ids, dv, prev18, goal)
    rew, info = R.reward(task, ids, dv, obs, action, consts)
    return obs, rew, info

  return jax.jit(f)


@pytest.fixture(scope="module")
def compiled():
  """One jitted obs+reward function per task, compiled once per session."""
  cache = {}

  def get(task, env):
    if task not in cache:
      ids = R.resolve_ids(task, env.model)
      cache[task] = (ids, _step_fn(task, ids))
    return cache[task]

  return get


def test_tasks_match_native_helper():
  assert R.TASKS == TASKS


@pytest.mark.parametrize("task", TASKS)
def test_parity(task, compiled):
  rng = np.random.default_rng(1234)
  n_success = 0
  worst = {"obs": 0.0, "reward": 0.0}
  for ep, (task_index, steps, p_random) in enumerate(EPISODES):
    env = make_native(task, seed=0, task_index=task_index)
    ids, f = compiled(task, env)
    lo, hi = R.obs_bounds(task)
    np.testing.assert_allclose(lo, env.sawyer_observation_space.low)
    np.testing.assert_allclose(hi, env.sawyer_observation_space.high)
    policy = scripted_policy(task)
    obs, _ = env.reset()
    consts = native_consts(task, env)
    dv = R.native_data_view(env.data)
    prev = R.current_obs(task, ids, dv)
    obs0 = R.observation(task, ids, dv, prev, consts["target_pos"], clip=False)
    np.testing.assert_allclose(np.asarray(obs0), obs, atol=OBS_ATOL, rtol=OBS_RTOL)
    for t in range(steps):
      if rng.uniform() < p_random:
        action = rng.uniform(-1, 1, 4).astype(np.float32)
      else:
        action = policy.get_action(obs)
      obs, rew, _, _, info = env.step(action)
      dv = R.native_data_view(env.data)
      o, r, ji = f(dv, prev, consts["target_pos"], action, consts)
      prev = o[:18]
      o = np.asarray(o)
      where = f"{task} ep{ep} t{t}"
      np.testing.assert_allclose(o, obs, atol=OBS_ATOL, rtol=OBS_RTOL, err_msg=where)
      np.testing.assert_allclose(float(r), rew, atol=REW_ATOL, rtol=REW_RTOL, err_msg=where)
      worst["obs"] = max(worst["obs"], float(np.abs(o - obs).max()))
      worst["reward"] = max(worst["reward"], abs(float(r) - rew) / max(1.0, abs(rew)))
      for k in R.INFO_KEYS:
        want = float(info[k])
        got = float(ji[k])
        if k in BOOL_KEYS or isinstance(info[k], (bool, np.bool_)):
          assert got == want, f"{where} info[{k}] {got} != {want}"
        else:
          np.testing.assert_allclose(
            got, want, atol=REW_ATOL, rtol=REW_RTOL, err_msg=f"{where} {k}"
          )
      n_success += int(info["success"])
      if task == "push-wall-v3":  # the contact-force helper behind grasp_success
        assert bool(R.touching_object(ids, dv, ids.main_geom)) == bool(env.touching_main_object), (
          where
        )
  assert n_success > 0, f"{task}: the expert never succeeded, success branches untested"
  print(f"{task}: max |obs err| {worst['obs']:.2e}, max rel reward err {worst['reward']:.2e}")


@pytest.mark.parametrize("task", TASKS)
def test_episode_consts_from_data(task):
  """episode_consts with its defaults read from the post-reset data vs metaworld's attributes."""
  env = make_native(task, seed=0, task_index=3)
  env.reset()
  ids = R.resolve_ids(task, env.model)
  native = native_consts(task, env)
  given = {}
  if task not in ("drawer-close-v3", "peg-unplug-side-v3"):
    given["obj_init_pos"] = native["obj_init_pos"]
  if task != "hammer-v3":
    given["target_pos"] = native["target_pos"]
  c = R.episode_consts(task, ids, env.data, **given)
  assert set(c) == set(R.consts_keys(task)) == set(native)
  for k in ("target_pos", "obj_init_pos", "window_handle_pos_init"):
    if k in c:
      np.testing.assert_allclose(np.asarray(c[k]), native[k], atol=1e-5, err_msg=k)
  # init_tcp is taken by metaworld after the hand-reset loop; from post-reset data it differs
  # by the last substep's motion (box-close: 5 extra mj_steps).
  np.testing.assert_allclose(np.asarray(c["init_tcp"]), native["init_tcp"], atol=5e-3)


def test_task_rand_vecs_match_consts():
  vecs = task_rand_vecs("window-open-v3")
  assert vecs.shape == (50, 3) and len(np.unique(vecs, axis=0)) == 50
  env = make_native("window-open-v3", seed=0, task_index=5)
  env.reset()
  np.testing.assert_allclose(env.obj_init_pos, vecs[5])
  assert task_rand_vecs("box-close-v3").shape == (50, 6)


def test_vmap_batch(compiled):
  task = "push-wall-v3"
  env = make_native(task, seed=0, task_index=0)
  ids, _ = compiled(task, env)
  obs, _ = env.reset()
  consts = native_consts(task, env)
  views, obs_list, acts = [], [], []
  pol = scripted_policy(task)
  for _ in range(4):
    a = pol.get_action(obs)
    obs, *_ = env.step(a)
    views.append(R.native_data_view(env.data))
    obs_list.append(obs)
    acts.append(a)
  batch = jax.tree_util.tree_map(lambda *x: np.stack(x), *views)
  fn = jax.jit(
    jax.vmap(
      lambda dv, o, a: R.reward(task, ids, dv, o, a, consts)[0],
    )
  )
  r = fn(batch, jnp.asarray(np.stack(obs_list), jnp.float32), jnp.asarray(np.stack(acts)))
  assert r.shape == (4,) and bool(jnp.all(jnp.isfinite(r)))


def test_reward_utils_match_metaworld():
  rng = np.random.default_rng(0)
  xs = rng.uniform(-1.0, 2.0, 64)
  for sig in ru.SIGMOIDS:
    for margin in (0.0, 0.3):
      for x in xs[:16]:
        want = mw.tolerance(float(x), bounds=(0.1, 0.4), margin=margin, sigmoid=sig)
        got = float(ru.tolerance(jnp.float32(x), bounds=(0.1, 0.4), margin=margin, sigmoid=sig))
        np.testing.assert_allclose(got, want, atol=1e-6, err_msg=f"{sig} m={margin} x={x}")
    # traced margin (0 and >0) under jit
    f = jax.jit(lambda x, m, s=sig: ru.tolerance(x, bounds=(0.1, 0.4), margin=m, sigmoid=s))
    for margin in (0.0, 0.3):
      got = np.asarray(f(jnp.asarray(xs, jnp.float32), jnp.float32(margin)))
      want = mw.tolerance(xs, bounds=(0.1, 0.4), margin=margin, sigmoid=sig)
      np.testing.assert_allclose(got, want, atol=1e-6, err_msg=f"jit {sig} m={margin}")
  for sig in ("cosine", "linear", "quadratic"):
    for x in xs[:8]:
      want = mw.inverse_tolerance(float(x), bounds=(0.1, 0.4), margin=0.5, sigmoid=sig)
      got = float(ru.inverse_tolerance(jnp.float32(x), bounds=(0.1, 0.4), margin=0.5, sigmoid=sig))
      np.testing.assert_allclose(got, want, atol=1e-6)
  for a, b in [(0.0, 0.0), (0.3, 0.7), (1.0, 0.2), (0.0, 0.5)]:
    np.testing.assert_allclose(
      float(ru.hamacher_product(a, b)), mw.hamacher_product(a, b), atol=1e-7
    )
  zero, one = np.array([0.0, 0.0, 0.0]), np.array([1.0, -2.0, 0.5])
  for curr in rng.uniform(-2.5, 1.5, (16, 3)):
    np.testing.assert_allclose(
      float(ru.rect_prism_tolerance(curr, zero, one)),
      mw.rect_prism_tolerance(curr, zero, one),
      atol=1e-6,
    )
  np.testing.assert_allclose(
    float(ru.rect_prism_tolerance(np.array([0.5, -1.0, 0.25]), zero, one)),
    mw.rect_prism_tolerance(np.array([0.5, -1.0, 0.25]), zero, one),
    atol=1e-6,
  )


def test_quat_from_matrix_matches_scipy():
  rots = Rotation.random(200, random_state=0)
  mats = rots.as_matrix()
  want = Rotation.from_matrix(mats).as_quat()
  got = np.asarray(jax.vmap(R.quat_from_matrix_xyzw)(jnp.asarray(mats, jnp.float32)))
  np.testing.assert_allclose(got, want, atol=1e-6)


def test_touching_warp_pool_synthetic():
  """touching_object_warp on a fake 2-world Warp contact pool (layout of mjx-warp 3.17)."""
  env = make_native("push-wall-v3", seed=0, task_index=0)
  ids = R.resolve_ids("push-wall-v3", env.model)
  L, Rg, Ob = ids.leftpad_geom, ids.rightpad_geom, ids.main_geom
  geom = np.array([[Ob, L], [Rg, Ob], [Ob, L], [Ob, 0], [Rg, Ob], [0, 0]], np.int32)
  adr = np.full((6, 6), -1, np.int32)
  adr[:5, 0] = [0, 4, 0, 4, 8]
  world = np.array([0, 0, 1, 1, 1, 0], np.int32)
  force = np.zeros((2, 16), np.float32)
  force[0, [0, 4]] = [3.0, 2.0]  # world 0: both pads pushing -> touching
  force[1, [0, 4, 8]] = [1.0, 5.0, 0.0]  # world 1: right pad contact has zero force
  d = SimpleNamespace(
    _impl=SimpleNamespace(
      contact__geom=geom,
      contact__efc_address=adr,
      contact__worldid=world,
      nacon=np.array([5]),
      efc__force=force,
    )
  )
  got = np.asarray(R.touching_object_warp(ids, d, Ob))
  np.testing.assert_array_equal(got, [True, False])


def test_touching_warp_single_world():
  """MJX-Warp data from mjx.put_data (one world) vs metaworld's touching_main_object."""
  pytest.importorskip("warp")

  task = "push-wall-v3"
  env = make_native(task, seed=0, task_index=0)
  ids = R.resolve_ids(task, env.model)
  obs, _ = env.reset()
  pol = scripted_policy(task)
  seen = set()
  for t in range(100):
    obs, *_ = env.step(pol.get_action(obs))
    if t in (20, 90):
      dx = mjx.put_data(env.model, env.data, impl="warp")
      got = bool(R.touching_object(ids, dx, ids.main_geom))
      assert got == bool(env.touching_main_object), t
      seen.add(got)
  assert seen == {False, True}
