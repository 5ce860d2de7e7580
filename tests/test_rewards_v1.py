"""envs.metaworld.rewards_v1: Meta-World v1's hammer / box-close rewards on metaworld v3's models.

* Hand-made states: the numpy and jax rewards against numbers worked out by hand from v1's
  compute_reward (metaworld ffe2cd37, ``sawyer_xyz/v1/sawyer_hammer.py`` /
  ``sawyer_box_close.py``), one case per branch.
* The v3 model facts the mapping relies on (resting / seated heights, the screw-head point, the
  handle bar), measured on native envs.
* jax (float32, from ``rewards.native_data_view`` and from ``mjx.put_data``) == numpy (float64)
  along native episodes of the scripted expert, a lifting expert (box-close), expert mixed with
  random actions, and zero actions; the experts earn far more v1 reward than zero actions.
* experiments.v1_reward_env: the vec env's reward is v1's, its success v3's.
* (slow) the jax reward on the MJX-Warp env's own state, with consts from its episode dict.

Tolerances: jax vs numpy ``|d| <= 1e-3 + 1e-5 |numpy|`` on rewards of up to ~2e3 (1000 x a
float32 distance), 1e-5 m on distances; branch flags (picked, success) exactly equal.
"""

from __future__ import annotations

import copy
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from metaworld.policies.policy import move
from mujoco import mjx

import envs
from envs.metaworld import rewards as R
from envs.metaworld import rewards_v1 as V
from envs.metaworld.native import make_native, native_consts, scripted_policy
from experiments.state_ppo import NativeVecEnv
from experiments.v1_reward_env import V1RewardVecEnv
from mfsc_jax import config as config_lib

REW_ATOL, REW_RTOL = 1e-3, 1e-5
DIST_ATOL = 1e-5
STEPS = 150

# --------------------------------------------------------------------------------------------
# hand-made states


def _core(backend, task, q, a3, consts, picked):
  action = np.array([0.0, 0.0, 0.0, a3])
  if backend == "np":
    return V.reward_from_quantities_np(task, q, action, consts, picked)
  r, info, p = V.reward_from_quantities_jax(task, q, action, consts, picked)
  return float(r), {k: float(v) for k, v in info.items()}, bool(p)


# v1's own numbers where they exist: hammerHeight 0.02, heightTarget 0.11, goal (0.24, 0.74, 0.11)
HAMMER_C = dict(
  goal=np.array([0.24, 0.74, 0.11]),
  rest_z=0.02,
  height_target=0.11,
  max_dist=0.5,
  init_tcp=np.array([0.0, 0.6, 0.2]),
)
BONUS_005 = 1000 * (math.exp(-(0.05**2) / 0.01) + math.exp(-(0.05**2) / 0.001))  # e^-.25 + e^-2.5

# (name, finger, hammer, head, screw, a3, picked in) -> (reward, picked out, success, pick, goal)
HAMMER_CASES = [
  # hand 0.18 above the hammer on the table: reach = -0.18; "dropped"; nothing else
  (
    "far",
    (0, 0.6, 0.2),
    (0, 0.6, 0.02),
    (0.12, 0.6, 0.02),
    (0.24, 0.65, 0.11),
    1.0,
    False,
    -0.18,
    False,
    False,
    0.0,
    0.0,
  ),
  # reach 0.01 < 0.05: -0.01 + max(1, 0)/50; lifted to 0.07 > 0.025 with reach < 0.1: 100 * 0.07
  (
    "grasp",
    (0, 0.6, 0.06),
    (0, 0.6, 0.07),
    (0.12, 0.6, 0.07),
    (0.24, 0.65, 0.11),
    1.0,
    False,
    -0.01 + 0.02 + 7.0,
    False,
    False,
    7.0,
    0.0,
  ),
  # the gripper command is clipped to 1 (3 -> 1/50) and negative commands give no bonus
  (
    "grasp-clip",
    (0, 0.6, 0.06),
    (0, 0.6, 0.07),
    (0.12, 0.6, 0.07),
    (0.24, 0.65, 0.11),
    3.0,
    False,
    -0.01 + 0.02 + 7.0,
    False,
    False,
    7.0,
    0.0,
  ),
  (
    "grasp-open",
    (0, 0.6, 0.06),
    (0, 0.6, 0.07),
    (0.12, 0.6, 0.07),
    (0.24, 0.65, 0.11),
    -1.0,
    False,
    -0.01 + 7.0,
    False,
    False,
    7.0,
    0.0,
  ),
  # z 0.12 >= 0.11 - 0.01 -> picked: pick 100 * 0.11; hammerDist |(.02,.02,-.01)| = 0.03,
  # screwDist 0.02: 1000 (0.5 - 0.05) + bonus(0.05); reach -0.03 + 0.5/50; success 0.02 <= 0.05
  (
    "strike",
    (0.1, 0.7, 0.09),
    (0.1, 0.7, 0.12),
    (0.22, 0.7, 0.12),
    (0.24, 0.72, 0.11),
    0.5,
    False,
    -0.03 + 0.01 + 11.0 + 450.0 + BONUS_005,
    True,
    True,
    11.0,
    450.0 + BONUS_005,
  ),
  # picked earlier (sticky), hammer lowered to 0.05 but held (reach 0.08 < 0.1): pick 11,
  # hammerDist 0.2 + screwDist 0.1 = 0.3: 1000 (0.5 - 0.3) + 1000 (e^-9 + e^-90)
  (
    "sticky",
    (0.12, 0.44, 0.13),
    (0.12, 0.44, 0.05),
    (0.24, 0.44, 0.11),
    (0.24, 0.64, 0.11),
    1.0,
    True,
    -0.08 + 11.0 + 200.0 + 1000 * (math.exp(-9) + math.exp(-90)),
    True,
    False,
    11.0,
    200.0 + 1000 * (math.exp(-9) + math.exp(-90)),
  ),
  # picked earlier, now on the table away from hand and screw: dropped -> no pick / hammer
  # reward, the flag stays set
  (
    "dropped",
    (0, 0.5, 0.17),
    (0, 0.5, 0.02),
    (0.12, 0.5, 0.02),
    (0.24, 0.65, 0.11),
    1.0,
    True,
    -0.15,
    True,
    False,
    0.0,
    0.0,
  ),
  # held but 0.9 from the goal: 1000 (0.5 - 0.9) + ~0 < 0 -> 0
  (
    "negative",
    (0.0, 0.64, 0.18),
    (0.0, 0.64, 0.12),
    (-0.56, 0.64, 0.11),
    (0.24, 0.64, 0.11),
    0.0,
    True,
    -0.06 + 11.0,
    True,
    False,
    11.0,
    0.0,
  ),
]


@pytest.mark.parametrize("backend", ["np", "jax"])
@pytest.mark.parametrize("case", HAMMER_CASES, ids=[c[0] for c in HAMMER_CASES])
def test_hammer_hand_made(backend, case):
  _, f, h, e, s, a3, p_in, want, p_out, succ, pick, goal = case
  q = {
    "finger": np.array(f, float),
    "obj": np.array(h, float),
    "head": np.array(e, float),
    "screw": np.array(s, float),
  }
  r, info, p = _core(backend, "hammer-v3", q, a3, HAMMER_C, p_in)
  tol = 1e-9 if backend == "np" else 1e-4
  np.testing.assert_allclose(r, want, rtol=tol, atol=tol)
  np.testing.assert_allclose(info["pick_rew"], pick, rtol=tol, atol=tol)
  np.testing.assert_allclose(info["goal_rew"], goal, rtol=tol, atol=tol)
  assert p == p_out and info["picked"] == float(p_out)
  assert info["success_v1"] == float(succ)


# v1's box-close numbers: goal z 0.133, objHeight 0.11 (lid on the table), heightTarget 0.23;
# init fingers at z 0.15
BOX_C = dict(
  goal=np.array([0.0, 0.9, 0.133]),
  rest_z=0.11,
  height_target=0.23,
  max_dist=0.6,
  init_tcp=np.array([0.0, 0.6, 0.15]),
)

# (name, finger, handle, a3, picked in) -> (reward, picked out, success, pick, place)
BOX_CASES = [
  # xy reach 0.1 >= 0.05: reach = -0.1 - 2 |0.2 - 0.15|; handle on the table: nothing else
  ("far", (0.1, 0.6, 0.2), (0, 0.6, 0.11), 1.0, False, -0.2, False, False, 0.0, 0.0),
  # xy reach 0.03 < 0.05: reach = -|(0.03, 0, 0.08)|; not lifted (0.11 <= 0.115)
  (
    "above",
    (0.03, 0.6, 0.19),
    (0, 0.6, 0.11),
    1.0,
    False,
    -math.sqrt(0.0073),
    False,
    False,
    0.0,
    0.0,
  ),
  # lifted to 0.2 (> 0.115, reach 0.06 < 0.1, not yet 0.22): pick 100 * 0.2; xy reach 0.06:
  # reach = -0.06 - 2 |0.2 - 0.15|
  ("lifting", (0.06, 0.6, 0.2), (0, 0.6, 0.2), 1.0, False, -0.16 + 20.0, False, False, 20.0, 0.0),
  # 0.225 >= 0.23 - 0.01 -> picked: pick 23; placingDist |(0, -0.2, 0.092)|; reach -0.04 + 0/50
  (
    "picked",
    (0, 0.7, 0.185),
    (0, 0.7, 0.225),
    0.0,
    False,
    -0.04
    + 23.0
    + 1000 * (0.6 - math.sqrt(0.048464))
    + 1000 * (math.exp(-0.048464 / 0.01) + math.exp(-0.048464 / 0.001)),
    True,
    False,
    23.0,
    1000 * (0.6 - math.sqrt(0.048464))
    + 1000 * (math.exp(-0.048464 / 0.01) + math.exp(-0.048464 / 0.001)),
  ),
  # picked earlier, lowered to 0.05 from the goal: 1000 (0.6 - 0.05) + bonus(0.05); pick 23;
  # reach -0.03 + 1/50; success 0.05 <= 0.08
  (
    "placing",
    (0, 0.9, 0.153),
    (0, 0.9, 0.183),
    1.0,
    True,
    -0.03 + 0.02 + 23.0 + 550.0 + BONUS_005,
    True,
    True,
    23.0,
    550.0 + BONUS_005,
  ),
  # picked earlier, back on the table, hand 0.19 away: dropped; the flag stays
  ("dropped", (0, 0.6, 0.3), (0, 0.6, 0.11), 1.0, True, -0.19, True, False, 0.0, 0.0),
]


@pytest.mark.parametrize("backend", ["np", "jax"])
@pytest.mark.parametrize("case", BOX_CASES, ids=[c[0] for c in BOX_CASES])
def test_box_close_hand_made(backend, case):
  _, f, o, a3, p_in, want, p_out, succ, pick, place = case
  q = {"finger": np.array(f, float), "obj": np.array(o, float)}
  r, info, p = _core(backend, "box-close-v3", q, a3, BOX_C, p_in)
  tol = 1e-9 if backend == "np" else 1e-4
  np.testing.assert_allclose(r, want, rtol=tol, atol=tol)
  np.testing.assert_allclose(info["pick_rew"], pick, rtol=tol, atol=tol)
  np.testing.assert_allclose(info["goal_rew"], place, rtol=tol, atol=tol)
  assert p == p_out and info["success_v1"] == float(succ)


def test_episode_consts_hand_made():
  # hammer from (0, 0.45): |(0, 0.45, 0.1184) - (0.24, 0.635, 0.11)| + 0.1184 + |0.635 - 0.74|
  c = V.episode_consts(
    "hammer", np.array([0.24, 0.74, 0.11]), np.array([0.0, 0.45, 0.0]), np.zeros(3)
  )
  assert c["height_target"] == pytest.approx(0.0284 + 0.09)
  want = math.sqrt(0.24**2 + 0.185**2 + 0.0084**2) + 0.1184 + 0.105
  assert float(c["max_dist"]) == pytest.approx(want, abs=1e-12)
  # box-close lid from (0, 0.5), v3 target (0.05, 0.75, 0.133): goal (0.05, 0.75, 0.1577),
  # heightTarget 0.098 + 0.12, max = |(0, 0.5, 0.218) - goal| + 0.218
  c = V.episode_consts(
    "box-close",
    np.array([0.05, 0.75, 0.133]),
    np.array([0.0, 0.5, 0.02]),
    np.array([0.0, 0.6, 0.15]),
  )
  np.testing.assert_allclose(c["goal"], [0.05, 0.75, 0.1577], atol=1e-12)
  assert float(c["height_target"]) == pytest.approx(0.218)
  want = math.sqrt(0.05**2 + 0.25**2 + 0.0603**2) + 0.218
  assert float(c["max_dist"]) == pytest.approx(want, abs=1e-12)
  cj = V.episode_consts(
    "box-close",
    jnp.array([0.05, 0.75, 0.133]),
    jnp.array([0.0, 0.5, 0.02]),
    jnp.array([0.0, 0.6, 0.15]),
    xp=jnp,
  )
  for k in c:
    np.testing.assert_allclose(np.asarray(cj[k]), c[k], atol=1e-6, err_msg=k)
  with pytest.raises(ValueError):
    V.full_name("drawer-close")


# --------------------------------------------------------------------------------------------
# v3 model facts behind the mapping


def _settle(env, steps=60):
  for _ in range(steps):
    env.step(np.zeros(4, np.float32))


@pytest.mark.parametrize("task_index", [0, 11])
def test_hammer_model_facts(task_index):
  env = make_native("hammer-v3", seed=0, task_index=task_index)
  env.reset()
  ids = V.resolve_ids("hammer", env.model)
  d = env.data
  np.testing.assert_allclose(d.site("nailHead").xpos, V.HAMMER_NAIL_HEAD_INIT, atol=1e-9)
  np.testing.assert_allclose(
    d.xpos[ids.nail_body] + ids.nail_offset, V.HAMMER_NAIL_HEAD_INIT, atol=1e-9
  )
  np.testing.assert_allclose(env._target_pos, [0.24, 0.74, 0.11], atol=1e-9)  # = v1's goal
  c = V.native_episode_consts("hammer", env)
  np.testing.assert_allclose(c["goal"], env._target_pos)
  _settle(env)
  assert d.body("hammer").xpos[2] == pytest.approx(V.HAMMER_REST_Z, abs=2e-4)
  # pushing the nail in moves the v1 screw point with it, in +y
  qadr = env.model.jnt_qposadr[env.model.joint("NailSlideJoint").id]
  d.qpos[qadr] = 0.06
  mujoco.mj_kinematics(env.model, d)
  q = V.quantities_np("hammer", d)
  np.testing.assert_allclose(q["screw"], np.add(V.HAMMER_NAIL_HEAD_INIT, [0, 0.06, 0]), atol=1e-9)
  np.testing.assert_allclose(d.xpos[ids.nail_body] + ids.nail_offset, q["screw"], atol=1e-9)


@pytest.mark.parametrize("task_index", [0, 11])
def test_box_close_model_facts(task_index):
  env = make_native("box-close-v3", seed=0, task_index=task_index)
  env.reset()
  m, d = env.model, env.data
  ids = V.resolve_ids("box-close", m)
  _settle(env)
  bar = V.quantities_np("box-close", d)["obj"]
  np.testing.assert_allclose(d.geom_xpos[ids.bar_geom], bar, atol=1e-9)
  assert bar[2] == pytest.approx(V.BOX_BAR_REST_Z, abs=5e-4)
  # the lid set down on the box at the goal: the bar settles at BOX_BAR_SEATED_Z
  target = np.asarray(env._target_pos)
  j = m.body("boxbodytop").jntadr[0]
  adr = m.jnt_qposadr[j]
  d.qpos[adr : adr + 3] = [target[0], target[1], V.BOX_LID_SEATED_Z + 0.002 - 0.075]
  d.qpos[adr + 3 : adr + 7] = [math.sqrt(0.5), 0, 0, math.sqrt(0.5)]
  d.qvel[m.jnt_dofadr[j] : m.jnt_dofadr[j] + 6] = 0
  mujoco.mj_forward(m, d)
  for _ in range(400):
    mujoco.mj_step(m, d)
  bar = V.quantities_np("box-close", d)["obj"]
  np.testing.assert_allclose(bar[:2], target[:2], atol=2e-3)
  assert bar[2] == pytest.approx(V.BOX_BAR_SEATED_Z, abs=2e-3)
  c = V.native_episode_consts("box-close", env)
  np.testing.assert_allclose(c["goal"], [target[0], target[1], V.BOX_BAR_SEATED_Z])


# --------------------------------------------------------------------------------------------
# native episodes: numpy reference, jax parity, expert vs zero


class LiftingBoxClosePolicy:
  """metaworld's box-close expert, but carrying the lid at hand z 0.27 (bar ~0.28, above v1's
  heightTarget 0.218) until it is over the box, then lowering it (v3's expert carries it at 0.15,
  below v1's pick height, so v1's place term never starts)."""

  def __init__(self):
    self.base = scripted_policy("box-close-v3")

  def get_action(self, obs):
    a = self.base.get_action(obs).copy()
    hand, lid, box = obs[:3], obs[4:7] + np.array([0, 0, 0.02]), obs[-3:-1]
    if lid[2] > 0.06 and np.linalg.norm(hand[:2] - lid[:2]) < 0.02:  # carrying
      far = np.linalg.norm(hand[:2] - box) > 0.02
      if not far:
        to = np.array([*box, 0.15])
      elif hand[2] > 0.25:
        to = np.array([*box, 0.27])
      else:
        to = np.array([*hand[:2], 0.27])
      a[:3] = move(hand, to, p=25.0)
      a[3] = 1.0
    return a


EPISODES = {  # (policy, task index, random-action probability)
  "hammer-v3": (("expert", 0, 0.0), ("expert", 7, 0.3), ("zero", 0, 0.0)),
  "box-close-v3": (("expert", 0, 0.0), ("lift", 0, 0.0), ("lift", 7, 0.2), ("zero", 0, 0.0)),
}
PUT_DATA_STEPS = (5, 60, 120)


@pytest.fixture(scope="module")
def rollouts():
  """task -> list of episodes, each a dict: name, consts, steps = [(DataView, action, reward,
  info, picked)], put = [(MjData copy, action, reward, info, picked before)]."""
  rng = np.random.default_rng(7)
  out = {}
  for task, eps in EPISODES.items():
    out[task] = []
    for name, ti, p_rand in eps:
      env = make_native(task, seed=0, task_index=ti)
      obs, _ = env.reset()
      tracker = V.NativeV1Reward(task)
      tracker.reset(env)
      pol = LiftingBoxClosePolicy() if name == "lift" else scripted_policy(task)
      steps, put = [], []
      for t in range(STEPS):
        if name == "zero":
          a = np.zeros(4, np.float32)
        elif rng.uniform() < p_rand:
          a = rng.uniform(-1, 1, 4).astype(np.float32)
        else:
          a = pol.get_action(obs)
        before = tracker.picked
        obs, _, _, _, info3 = env.step(a)
        r, info = tracker.step(env, a)
        info["success_v3"] = float(info3["success"])
        steps.append((R.native_data_view(env.data), a, r, info, tracker.picked))
        if t in PUT_DATA_STEPS:
          put.append((copy.copy(env.data), a, r, info, before))
      out[task].append(
        dict(
          name=f"{name}{ti}",
          consts=tracker.consts,
          model=env.model,
          v3_consts=native_consts(task, env),
          steps=steps,
          put=put,
        )
      )
  return out


@pytest.fixture(scope="module")
def jitted():
  cache = {}

  def get(task, model):
    if task not in cache:
      ids = V.resolve_ids(task, model)
      cache[task] = jax.jit(lambda d, a, c, p: V.reward_jax(task, ids, d, a, c, p))
    return cache[task]

  return get


def _close(got, want, where):
  np.testing.assert_allclose(float(got), want, atol=REW_ATOL, rtol=REW_RTOL, err_msg=where)


@pytest.mark.parametrize("task", list(EPISODES))
def test_jax_matches_numpy_on_native_episodes(task, rollouts, jitted):
  seen_picked = seen_success = False
  for ep in rollouts[task]:
    f = jitted(task, ep["model"])
    c3 = ep["v3_consts"]
    cj = V.episode_consts(task, c3["target_pos"], c3["obj_init_pos"], c3["init_tcp"], xp=jnp)
    for k, v in ep["consts"].items():  # consts from v3's stored episode consts == from the env
      np.testing.assert_allclose(np.asarray(cj[k]), v, atol=1e-6, err_msg=k)
    picked = jnp.asarray(False)
    for t, (dv, a, r, info, p_np) in enumerate(ep["steps"]):
      rj, ij, picked = f(dv, a, cj, picked)
      where = f"{task} {ep['name']} t{t}"
      _close(rj, r, where)
      for k in ("reach_rew", "pick_rew", "goal_rew"):
        _close(ij[k], info[k], f"{where} {k}")
      for k in ("reach_dist", "goal_dist", "head_dist"):
        np.testing.assert_allclose(float(ij[k]), info[k], atol=DIST_ATOL, err_msg=f"{where} {k}")
      assert bool(picked) == p_np, where
      assert float(ij["success_v1"]) == info["success_v1"], where
      seen_picked |= p_np
      seen_success |= bool(info["success_v1"])
  assert seen_picked and seen_success, f"{task}: v1's pick / success branches never reached"


@pytest.mark.parametrize("task", list(EPISODES))
def test_jax_on_mjx_put_data(task, rollouts):
  impl = "warp"
  try:  # MJX's own jax implementation where warp-lang is not installed
    import warp  # noqa: F401
  except ImportError:
    impl = "jax"
  ep = next(e for e in rollouts[task] if e["put"] and e["name"] != "zero0")
  ids = V.resolve_ids(task, ep["model"])
  for data, a, r, info, before in ep["put"]:
    dx = mjx.put_data(ep["model"], data, impl=impl)
    rj, ij, _ = V.reward_jax(task, ids, dx, a, ep["consts"], before)
    _close(rj, r, f"{task} {impl}")
    assert float(ij["picked"]) == info["picked"] and float(ij["success_v1"]) == info["success_v1"]


@pytest.mark.parametrize("task", list(EPISODES))
def test_expert_earns_more_v1_reward_than_zero_actions(task, rollouts):
  ret = {ep["name"]: sum(s[2] for s in ep["steps"]) for ep in rollouts[task]}
  succ = {ep["name"]: max(s[3]["success_v1"] for s in ep["steps"]) for ep in rollouts[task]}
  zero = ret.pop("zero0")
  assert succ.pop("zero0") == 0.0
  # zero actions: reach (~ -0.1 per step) plus, box-close, a pick term while v3's reset drops the
  # lid past the hand (~120 in all)
  assert zero < 200.0
  best = max(ret.values())
  assert best > 100 * max(zero, 1.0), (task, ret, zero)
  assert ret["expert0"] > zero + 1000.0, (task, ret, zero)
  assert max(succ.values()) == 1.0, succ
  print(task, {k: round(v) for k, v in ret.items()}, "zero", round(zero, 1))


# --------------------------------------------------------------------------------------------
# experiments.v1_reward_env


def test_v1_reward_vec_env():
  with pytest.raises(ValueError):
    V1RewardVecEnv("drawer-close", 1)
  task, L = "hammer-v3", 6
  venv = V1RewardVecEnv("hammer", 1, seed=3, episode_length=L)
  ref = NativeVecEnv("hammer", 1, seed=3, episode_length=L)  # same seed: same task draws
  obs = venv.reset()
  obs_ref = ref.reset()
  np.testing.assert_array_equal(obs, obs_ref)
  tracker = V.NativeV1Reward(task)
  tracker.reset(ref.envs[0])
  pol = scripted_policy(task)
  for t in range(L + 3):  # one auto-reset in between
    a = pol.get_action(obs[0]).astype(np.float64)[None]  # NativeVecEnv steps in float64
    raw = ref.envs[0]
    o_ref, r3_ref, _, _, info_ref = raw.step(a[0])
    r1_ref, i1_ref = tracker.step(raw, a[0])
    obs, r, done, success = venv.step(a)
    ref.steps[0] += 1
    if ref.steps[0] >= L:
      o_ref = ref._reset_slot(0)
      tracker.reset(raw)
    np.testing.assert_allclose(r[0], r1_ref, rtol=1e-12, err_msg=str(t))
    np.testing.assert_allclose(venv.v3_reward[0], r3_ref, rtol=1e-12)
    assert success[0] == float(info_ref["success"])
    assert venv.v1_success[0] == i1_ref["success_v1"]
    assert done[0] == float(t == L - 1)
    np.testing.assert_allclose(obs[0], o_ref)
  assert venv.envs[0].tracker.picked == tracker.picked
  assert r[0] != venv.v3_reward[0]


# --------------------------------------------------------------------------------------------
# the MJX-Warp env's own state (slow: one MJX-Warp compile per task)


def test_config_names_the_envs_that_have_a_v1_reward():
  assert set(config_lib.V1_REWARD_ENVS) == {"metaworld/" + t.removesuffix("-v3") for t in V.TASKS}
  cfg = config_lib.preset("reproduction", env="metaworld/hammer", reward_version="v1")
  assert config_lib.env_options(cfg)["reward_version"] == "v1"
  assert "reward_version" not in config_lib.env_options(config_lib.preset("reproduction"))


MJX_STEPS = {"hammer": 60, "box-close": 120}  # the experts pass v1's pick height by then
AFTER_RESET = 4  # steps of the next episode, after the auto-reset


@pytest.mark.slow
@pytest.mark.parametrize("task", ["hammer", "box-close"])
def test_mjx_env_pays_v1_reward(task):
  """The MJX env with ``reward_version="v1"`` pays v1's reward: its reward (and the same
  function applied from outside to its batched state, consts from its episode dict) == numpy on
  a native MjData posed at the same qpos (and the moved box body); ``v1_picked`` is sticky and
  starts over with the next episode."""
  pytest.importorskip("warp")

  B, L = 2, MJX_STEPS[task]
  with pytest.raises(ValueError, match="v1"):
    envs.make("metaworld/drawer-close", num_envs=1, render=False, reward_version="v1")
  env = envs.make(
    f"metaworld/{task}", num_envs=B, render=False, episode_length=L, reward_version="v1"
  )
  reset, step = jax.jit(env.reset), jax.jit(env.step)
  mw = V.full_name(task)
  ids = V.resolve_ids(mw, env.mj_model)
  consts_of = jax.vmap(
    lambda c: V.episode_consts(mw, c["target_pos"], c["obj_init_pos"], c["init_tcp"], xp=jnp)
  )
  rew = jax.jit(jax.vmap(lambda d, a, c, p: V.reward_jax(mw, ids, d, a, c, p)))
  state = reset(jax.random.PRNGKey(0))
  assert "v3_reward" in state.metrics and not bool(jnp.any(state.info["episode"]["v1_picked"]))
  pol = scripted_policy(mw) if task == "hammer" else LiftingBoxClosePolicy()
  m = copy.copy(env.mj_model)
  d = mujoco.MjData(m)
  moved = env.model.moved_body_id
  seen_picked = False
  for t in range(L + AFTER_RESET):
    episode = state.info["episode"]
    c1, picked = consts_of(episode["consts"]), episode["v1_picked"]
    a = jnp.asarray(np.stack([pol.get_action(np.asarray(o)) for o in state.obs["state"]]))
    state = step(state, a)
    if t == L - 1:  # the step that ended the episode: its data is the next episode's reset
      assert not bool(jnp.any(state.info["episode"]["v1_picked"])) and seen_picked
      continue
    r, _, picked_new = rew(state.data, jnp.clip(a, -1, 1), c1, picked)
    np.testing.assert_allclose(np.asarray(state.reward), np.asarray(r), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(state.info["episode"]["v1_picked"]), picked_new)
    assert not np.allclose(np.asarray(state.metrics["v3_reward"]), np.asarray(r))
    for b in range(B):
      d.qpos[:] = np.asarray(state.data.qpos[b])
      if moved is not None:
        m.body_pos[moved] = np.asarray(state.info["episode"]["body_pos"][b])
      mujoco.mj_kinematics(m, d)
      cb = {k: np.asarray(v[b], np.float64) for k, v in c1.items()}
      want, _, p_np = V.reward_np(mw, d, np.asarray(a[b]), cb, bool(picked[b]))
      np.testing.assert_allclose(float(r[b]), want, atol=5e-3, rtol=1e-4, err_msg=f"t{t} b{b}")
      assert bool(picked_new[b]) == p_np
    seen_picked |= bool(jnp.any(picked_new))
  assert seen_picked, f"{task}: the MJX episode never reached v1's pick height"
