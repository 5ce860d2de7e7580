"""Meta-World v1 rewards of hammer and box-close, transcribed onto metaworld v3's models.

The paper's Meta-World runs used v1 envs (Keypoint3D: ``metaworld.envs.mujoco.sawyer_xyz.v1``);
metaworld 3.0.0 ships only v3 (v2's rewards, other models). This module restates v1's
``compute_reward`` and success of two tasks and evaluates them on v3's simulation, so that state
PPO can be checked with v1's reward shaping (docs/REPRODUCTION.md, step 1).

Source read: github.com/Farama-Foundation/Metaworld (was rlworkgroup/metaworld), commit ffe2cd37
(2021-03-09), ``metaworld/envs/mujoco/sawyer_xyz/v1/sawyer_hammer.py``,
``.../v1/sawyer_box_close.py`` and their models ``metaworld/envs/assets_v1/sawyer_xyz/
sawyer_hammer.xml``, ``sawyer_box.xml``. The two ``compute_reward`` are unchanged (formatting
only) from 031b329a (2020-08-28, when ``v1/`` was created) to the parent of f1a106bf (2024-05,
v1 removed). Keypoint3D's requirements pin github.com/buoyancy99/metaworld@unsup-3d-keypoints
(f1269f7, 2020-12-21): its two files equal ffe2cd37's but for a step-counter line, its two XMLs
are identical, and it logs v1's ``info["success"]`` (the definitions below) as its success.

Units: metres; rewards are unitless with v1's scale (roughly -1 before the grasp, up to ~1e3
once the object is lifted and near the goal; not v3's [0, 10]). Actions: (4,), ``action[3]`` the
gripper command; v1 read the raw ``actions[-1]``, here it is clipped to [-1, 1] first (what
SB3 and our envs send anyway).

Hammer (v1). Quantities: ``f`` finger midpoint (mean of sites rightEndEffector/leftEndEffector),
``h`` hammer body origin (handle centre), ``e`` head centre, ``s`` screw-head point, ``g`` goal.
Per episode: ``h0z`` resting height of ``h``, ``hT = h0z + 0.09``, ``s0`` = ``s`` at reset,
``(x0, y0)`` hammer start, ``D = |(x0, y0, hT) - s0| + hT + |s0_y - g_y|``::

    r = |h - f|;  dh = |s - e|;  ds = |s_y - g_y|
    reach  = -r + [r < 0.05] * max(a3, 0) / 50
    picked <- picked or h_z >= hT - 0.01              (sticky until reset)
    drop   = h_z < h0z + 0.005 and dh > 0.02 and r > 0.02
    pick   = 100 hT if picked and not drop
             else 100 min(hT, h_z) if r < 0.1 and h_z > h0z + 0.005 else 0
    t      = dh + ds
    hammer = max(0, 1000 (D - dh - ds) + 1000 (exp(-t^2 / 0.01) + exp(-t^2 / 0.001)))
             if picked and r < 0.1 and not drop else 0
    reward = reach + pick + hammer;   v1 success (info["success"]) = ds <= 0.05

Box-close (v1). ``o`` lid handle, ``f`` as above, ``f0`` = ``f`` after the hand reset, ``g``
goal = where the handle is when the lid is closed. Per episode: ``o0z`` resting height of ``o``,
``hT = o0z + 0.12``, ``(x0, y0)`` lid start, ``D = |(x0, y0, hT) - g| + hT``::

    p = |o - g|;  r = |o - f|;  rxy = |o_xy - f_xy|
    reach  = -r if rxy < 0.05 else -rxy - 2 |f_z - f0_z|
    reach  = -r + max(a3, 0) / 50 if r < 0.05
    picked, drop, pick: as hammer with o, o0z, hT and p in place of h, h0z, hT and dh
    place  = max(0, 1000 (D - p) + 1000 (exp(-p^2 / 0.01) + exp(-p^2 / 0.001)))
             if picked and r < 0.1 and not drop else 0
    reward = reach + pick + place;    v1 success (info["success"]) = p <= 0.08

Mapping of v1's quantities onto v3's models (v1 -> here):

hammer
  * ``f``: the same two sites exist in v3 (= v3's ``tcp_center``). Exact.
  * ``h``: v1 ``get_body_com('hammer')`` = body origin = centre of the 0.2 m handle; v3 body
    ``hammer`` origin = centre of the HammerHandle capsule (half-length 0.14). Same role.
  * ``e``: v1 geom ``hammerHead`` (box, half-depth 0.04 along y, at +0.12 m on the handle axis) ->
    v3 geom ``HammerHead`` (head centre, +0.16 m). Approximation: v3's striking cylinders reach
    0.072 m ahead of the head centre (v1's face: 0.04), so at the strike ``dh`` is ~0.077-0.085
    (v1 ~0.04-0.05) and the two exp bonuses peak lower (~500 here vs ~1000 in v1).
  * ``s``: v1 site ``screwHead`` rides on the sliding screw (head's outer face). v3's site
    ``nailHead`` is fixed on the box, 5 mm in front of the nail body's origin at NailSlideJoint
    = 0; here it is carried along the joint: ``s = site nailHead + (0, q, 0)`` (slide axis = world
    +y, the box is not rotated) = ``xpos[nail_link] + (0, -0.005, 0)``. Approximation: the v3 head
    disc's outer face is 4 mm further out. ``s0 = (0.24, 0.635, 0.11)`` (v1: (0.24, 0.65, 0.11)).
  * ``g``: v1 site ``goal`` (box + (0, -0.11, 0.06), box at (0.24, 0.85, 0.05)) and v3 site
    ``goal`` (box + (0, -0.11, 0.11), box at (0.24, 0.85, 0)) are both (0.24, 0.74, 0.11). Exact.
    ``ds`` starts at 0.105 (v1: 0.09) and can fall to 0.005 (joint range 0.1); v1 success
    ``ds <= 0.05`` is NailSlideJoint >= 0.055 here (v1: screw pushed >= 0.04; v3's own success:
    > 0.09).
  * ``h0z``: v1 read it at reset with the hammer resting on the table: 0.02 (handle radius). v3
    resets the hammer to z = 0 (inside the table; it pops up); its resting height is measured
    once: :data:`HAMMER_REST_Z` (0.0284; v3's hammer rests tilted ~3 deg on its head).
  * ``(x0, y0)``: the hammer free joint's reset xy (v3 ``hammer_init_pos`` = rand_vec), as v1.

box-close
  * ``o``: v1 geom ``handle`` (the 0.1 m bar, cover + (0, 0, 0.09)) -> the centre of v3's handle
    bar, the capsule at top_link + (0, 0, 0.082) (:data:`BOX_BAR_OFFSET`). Not
    ``BoxHandleGeom``: that mesh geom's frame is its centroid (bar and posts, 0.052 above
    top_link), and not v3's obs[4:7] (top_link origin, the lid plate).
  * ``g``: v1 ``_target_pos`` = (gx, gy, 0.133), 0.133 = the handle height with the cover seated
    on the box (v1 XML: cover at 0.043 on the box at z 0, handle +0.09). v3's ``target_pos`` =
    (gx, gy, 0.133) is compared with top_link, whose seated height is 0.0757; here
    ``g = (gx, gy, BOX_BAR_SEATED_Z)``, the bar's height with the lid seated on the box at
    (gx, gy): 0.0757 + 0.082 = 0.158 (measured). Same meaning as v1 (handle of the closed lid).
  * ``o0z``: v1 read the handle height at reset before moving the cover: 0.133 in an env's first
    episode (cover still on the box), ~0.11 (cover on the table) in later ones. Here the bar's
    height with the lid resting on the table, :data:`BOX_BAR_REST_Z` = 0.016 + 0.082 = 0.098
    (measured; v3 drops the lid from 0.08 m above the table at reset, see below).
  * ``f0``: v3's ``init_tcp`` (finger midpoint after the hand reset), as v1's ``init_fingerCOM``.
  * ``(x0, y0)``: the lid free joint's reset xy (v3 ``obj_init_pos`` = rand_vec[:2]); the bar is
    straight above it in both versions.

Not reward: v1's hammer and cover had rotational inertia 1e5 (they could not tilt); v3's rotate
freely (hence v3's orientation factors). Start/goal ranges differ (v3 hammer y 0.4-0.5, v1
0.5-0.6; v3 lid y 0.5-0.55 / box y 0.7-0.8, v1 0.55-0.6 / 0.85-0.95). v3's box-close reset drops
the lid from 0.08 m above the table (v1 set it down at rest): while it falls past the fingers
(~10 steps) its bar is lifted and within 0.1 m of them, so v1's pick term pays ~17 per step
(~120 per episode whatever the policy does). v3's scripted box-close expert carries the lid
with the bar at ~0.16-0.18, below ``hT - 0.01`` = 0.208, so under v1's shaping it never starts the
place term (v1's ``pickCompleted``); it must lift the bar 0.11 m above its rest, as in v1.

metaworld 3.0.0's own ``reward_function_version="v1"`` is not v1: ``pickCompleted`` is
recomputed every step (v1: sticky), hammer's screw point is the fixed ``nailHead`` site (``ds``
constant 0.105), hammer's ``maxHammerDist`` uses the hammer start for the screw start and
``hammerHeight`` = 0 (hammer at z = 0 at reset), box-close compares top_link with the 0.133
target and takes ``objHeight`` from ``BoxHandleGeom`` before the lid falls (0.147, so "picked"
needs top_link 0.24 m above rest).

API (``task``: "hammer-v3" / "box-close-v3", or the short names)::

    ids = resolve_ids(task, mj_model)                             # static V1Ids
    c   = episode_consts(task, target_pos, obj_init_pos, init_tcp)   # v3 episode consts -> v1's
    r, info, picked = reward_np(task, mj_data, action, c, picked)    # numpy, native MjData
    r, info, picked = reward_jax(task, ids, d, action, c, picked)    # jax, one world's data
    # the same from v1's positions (quantities_np / quantities_jax keys):
    reward_from_quantities_np(task, q, action, c, picked), reward_from_quantities_jax(...)
    tracker = NativeV1Reward(task); tracker.reset(env); r, info = tracker.step(env, action)

``picked`` (v1's ``pickCompleted``) is the per-episode state: False at reset, passed back in.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp
import mujoco
import numpy as np

TASKS = ("hammer-v3", "box-close-v3")

# hammer
HAMMER_LIFT = 0.09  # v1 liftThresh
HAMMER_REST_Z = 0.0284  # hammer body origin z at rest on the table (measured, tests)
HAMMER_SUCCESS_DIST = 0.05  # v1: screwDist <= 0.05
# the screw-head point at NailSlideJoint = 0 (site nailHead; v3's reset_model keeps the box at
# (0.24, 0.85, 0)); resolve_ids derives the moving point from the model, the tests compare
HAMMER_NAIL_HEAD_INIT = (0.24, 0.635, 0.11)
# box-close
BOX_LIFT = 0.12  # v1 liftThresh
BOX_BAR_OFFSET = 0.082  # handle bar capsule centre above top_link (sawyer_xyz box top model)
# top_link z with the lid at rest on the table / seated on the box (measured, tests): the lid's
# boxtop mesh collides, its underside ~0.016 below top_link, resting on the table or on the box
# walls' top (z 0.06)
BOX_LID_REST_Z = 0.016
BOX_LID_SEATED_Z = 0.0757
BOX_BAR_REST_Z = BOX_LID_REST_Z + BOX_BAR_OFFSET
BOX_BAR_SEATED_Z = BOX_LID_SEATED_Z + BOX_BAR_OFFSET
BOX_SUCCESS_DIST = 0.08  # v1: placingDist <= 0.08

INFO_KEYS = (
  "success_v1",
  "picked",
  "reach_dist",
  "reach_rew",
  "pick_rew",
  "goal_rew",
  "goal_dist",
  "head_dist",
)


def full_name(task: str) -> str:
  t = task if task.endswith("-v3") else task + "-v3"
  if t not in TASKS:
    raise ValueError(f"no v1 reward for {task!r}; known: {TASKS}")
  return t


# --------------------------------------------------------------------------------------------
# ids and per-episode constants


@dataclasses.dataclass(frozen=True)
class V1Ids:
  """Static ids (python ints) and offsets the jax reward reads.

  ``obj_body``: hammer ``hammer`` / box-close ``top_link``; ``head_geom``: hammer ``HammerHead``;
  ``nail_body``: hammer ``nail_link``; ``nail_offset``: (3,) metres, screw-head point minus
  ``xpos[nail_link]`` (world frame); ``bar_geom``: box-close handle bar capsule.
  """

  task: str
  right_ee: int
  left_ee: int
  obj_body: int
  head_geom: int = -1
  nail_body: int = -1
  nail_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
  bar_geom: int = -1


def _id(m, objtype, name: str) -> int:
  i = mujoco.mj_name2id(m, objtype, name)
  if i < 0:
    raise KeyError(f"{objtype.name} {name!r} not in model")
  return int(i)


def bar_geom_id(m) -> int:
  """The unnamed capsule of body ``top_link`` at (0, 0, BOX_BAR_OFFSET): the handle bar."""
  body = _id(m, mujoco.mjtObj.mjOBJ_BODY, "top_link")
  hits = [
    g
    for g in range(m.ngeom)
    if m.geom_bodyid[g] == body
    and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
    and np.allclose(m.geom_pos[g], (0.0, 0.0, BOX_BAR_OFFSET))
  ]
  if len(hits) != 1:
    raise KeyError(f"expected one handle-bar capsule on top_link, found {hits}")
  return hits[0]


def resolve_ids(task: str, mj_model) -> V1Ids:
  """Ids of ``task``'s v1 quantities in a compiled v3 ``mujoco.MjModel``."""
  task = full_name(task)
  m = mj_model
  B, S, G = mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_GEOM
  common = dict(
    task=task, right_ee=_id(m, S, "rightEndEffector"), left_ee=_id(m, S, "leftEndEffector")
  )
  if task == "hammer-v3":
    nail = _id(m, B, "nail_link")
    d = mujoco.MjData(m)  # qpos0: NailSlideJoint = 0, box at its reset position
    mujoco.mj_kinematics(m, d)
    offset = d.site_xpos[_id(m, S, "nailHead")] - d.xpos[nail]
    return V1Ids(
      **common,
      obj_body=_id(m, B, "hammer"),
      head_geom=_id(m, G, "HammerHead"),
      nail_body=nail,
      nail_offset=tuple(float(x) for x in offset),
    )
  return V1Ids(**common, obj_body=_id(m, B, "top_link"), bar_geom=bar_geom_id(m))


def episode_consts(task: str, target_pos, obj_init_pos, init_tcp, xp=np) -> dict[str, Any]:
  """v1's per-episode constants from v3's (``envs.metaworld.rewards.episode_consts`` keys).

  Args:
    target_pos: (3,) v3 goal (hammer: site ``goal``; box-close: rand_vec[3:6]).
    obj_init_pos: (3,) the object's free-joint reset position (hammer / lid rand_vec xy).
    init_tcp: (3,) finger midpoint after the hand reset.
    xp: ``np`` or ``jnp``.
  Returns (metres): ``goal`` (3,) v1's goal point, ``rest_z`` / ``height_target`` scalars (v1
  ``hammerHeight``/``objHeight`` and ``heightTarget``), ``max_dist`` (v1 ``maxHammerDist`` /
  ``maxPlacingDist``), ``init_tcp`` (3,).
  """
  task = full_name(task)
  target = xp.asarray(target_pos)
  start = xp.asarray(obj_init_pos)
  if task == "hammer-v3":
    rest = HAMMER_REST_Z
    ht = rest + HAMMER_LIFT
    goal = target
    screw0 = xp.asarray(HAMMER_NAIL_HEAD_INIT, dtype=target.dtype)
    lifted = xp.stack([start[0], start[1], xp.asarray(ht, start.dtype)])
    max_dist = xp.linalg.norm(lifted - screw0) + ht + xp.abs(screw0[1] - goal[1])
  else:
    rest = BOX_BAR_REST_Z
    ht = rest + BOX_LIFT
    goal = xp.stack([target[0], target[1], xp.asarray(BOX_BAR_SEATED_Z, target.dtype)])
    lifted = xp.stack([start[0], start[1], xp.asarray(ht, start.dtype)])
    max_dist = xp.linalg.norm(lifted - goal) + ht
  dt = target.dtype
  return {
    "goal": goal,
    "rest_z": xp.asarray(rest, dt),
    "height_target": xp.asarray(ht, dt),
    "max_dist": xp.asarray(max_dist, dt),
    "init_tcp": xp.asarray(init_tcp, dt),
  }


# --------------------------------------------------------------------------------------------
# numpy: native MjData, v1's branches as written


def quantities_np(task: str, data) -> dict[str, np.ndarray]:
  """v1's positions (3,) from a native v3 ``mujoco.MjData`` (after mj_forward / a step).

  Keys: ``finger`` (fingerCOM), ``obj`` (hammer handle centre / lid handle bar), hammer also
  ``head`` (hammerHeadPos) and ``screw`` (screwHead point).
  """
  task = full_name(task)
  finger = (data.site("rightEndEffector").xpos + data.site("leftEndEffector").xpos) / 2.0
  if task == "hammer-v3":
    q = float(data.joint("NailSlideJoint").qpos[0])
    return {
      "finger": finger,
      "obj": data.body("hammer").xpos.copy(),
      "head": data.geom("HammerHead").xpos.copy(),
      "screw": data.site("nailHead").xpos + np.array([0.0, q, 0.0]),
    }
  top = data.body("top_link")
  bar = top.xpos + top.xmat.reshape(3, 3) @ np.array([0.0, 0.0, BOX_BAR_OFFSET])
  return {"finger": finger, "obj": bar}


def _v1_pick(obj_z, rest_z, ht, reach_dist, goal_dist, picked):
  """v1's pickCompletionCriteria / objDropped / orig_pickReward (shared by both tasks)."""
  if obj_z >= ht - 0.01:
    picked = True
  dropped = obj_z < rest_z + 0.005 and goal_dist > 0.02 and reach_dist > 0.02
  if picked and not dropped:
    pick = 100.0 * ht
  elif reach_dist < 0.1 and obj_z > rest_z + 0.005:
    pick = 100.0 * min(ht, obj_z)
  else:
    pick = 0.0
  return picked, dropped, pick


def _v1_goal_rew(max_dist, dist, picked, reach_dist, dropped):
  """v1's hammerReward / placeReward (hammer: ``dist`` = hammerDist + screwDist)."""
  if picked and reach_dist < 0.1 and not dropped:
    return max(
      1000.0 * (max_dist - dist)
      + 1000.0 * (np.exp(-(dist**2) / 0.01) + np.exp(-(dist**2) / 0.001)),
      0.0,
    )
  return 0.0


def reward_np(task: str, data, action, consts, picked: bool):
  """v1 reward of one native v3 state: ``(reward float, info dict of floats, picked bool)``.

  ``data``: ``mujoco.MjData`` after the step; ``action``: (4,) the step's action; ``consts``:
  :func:`episode_consts` (numpy); ``picked``: v1's ``pickCompleted`` before this step.
  """
  return reward_from_quantities_np(task, quantities_np(task, data), action, consts, picked)


def reward_from_quantities_np(task: str, q, action, consts, picked: bool):
  """:func:`reward_np` from v1's positions ``q`` (:func:`quantities_np` keys, (3,) metres)."""
  task = full_name(task)
  q = {k: np.asarray(v, np.float64) for k, v in q.items()}
  a3 = float(np.clip(np.asarray(action, np.float64)[-1], -1.0, 1.0))
  c = {k: np.asarray(v, np.float64) for k, v in consts.items()}
  f, o = q["finger"], q["obj"]
  reach_dist = float(np.linalg.norm(o - f))
  if task == "hammer-v3":
    head_dist = float(np.linalg.norm(q["screw"] - q["head"]))
    goal_dist = float(abs(q["screw"][1] - c["goal"][1]))  # screwDist
    reach = -reach_dist
    if reach_dist < 0.05:
      reach = -reach_dist + max(a3, 0.0) / 50.0
    picked, dropped, pick = _v1_pick(
      o[2], float(c["rest_z"]), float(c["height_target"]), reach_dist, head_dist, picked
    )
    # hammerRew = placeRew's formula with dist = hammerDist + screwDist
    goal_rew = _v1_goal_rew(
      float(c["max_dist"]), head_dist + goal_dist, picked, reach_dist, dropped
    )
    success = goal_dist <= HAMMER_SUCCESS_DIST
  else:
    head_dist = 0.0
    goal_dist = float(np.linalg.norm(o - c["goal"]))  # placingDist
    reach_xy = float(np.linalg.norm(o[:2] - f[:2]))
    z_rew = float(abs(f[2] - c["init_tcp"][2]))
    reach = -reach_dist if reach_xy < 0.05 else -reach_xy - 2.0 * z_rew
    if reach_dist < 0.05:
      reach = -reach_dist + max(a3, 0.0) / 50.0
    picked, dropped, pick = _v1_pick(
      o[2], float(c["rest_z"]), float(c["height_target"]), reach_dist, goal_dist, picked
    )
    goal_rew = _v1_goal_rew(float(c["max_dist"]), goal_dist, picked, reach_dist, dropped)
    success = goal_dist <= BOX_SUCCESS_DIST
  reward = reach + pick + goal_rew
  info = {
    "success_v1": float(success),
    "picked": float(picked),
    "reach_dist": reach_dist,
    "reach_rew": reach,
    "pick_rew": pick,
    "goal_rew": goal_rew,
    "goal_dist": goal_dist,
    "head_dist": head_dist,
  }
  return float(reward), info, bool(picked)


def native_episode_consts(task: str, env) -> dict[str, np.ndarray]:
  """:func:`episode_consts` from a native metaworld v3 env right after ``env.reset()``."""
  task = full_name(task)
  u = env.unwrapped
  start = u.hammer_init_pos if task == "hammer-v3" else u.obj_init_pos
  return episode_consts(
    task,
    np.asarray(u._target_pos, np.float64),
    np.asarray(start, np.float64),
    np.asarray(u.init_tcp, np.float64),
  )


class NativeV1Reward:
  """v1 reward of one native v3 env along its episodes (holds ``consts`` and ``picked``).

  ``reset(env)`` after ``env.reset()``; ``step(env, action) -> (reward, info)`` after
  ``env.step(action)`` (reads ``env.data``).
  """

  def __init__(self, task: str):
    self.task = full_name(task)
    self.consts: dict[str, np.ndarray] = {}
    self.picked = False

  def reset(self, env) -> None:
    self.consts = native_episode_consts(self.task, env)
    self.picked = False

  def step(self, env, action) -> tuple[float, dict[str, float]]:
    r, info, self.picked = reward_np(
      self.task, env.unwrapped.data, action, self.consts, self.picked
    )
    return r, info


# --------------------------------------------------------------------------------------------
# jax: one world's data (mjx.Data, or envs.metaworld.rewards.DataView), no python branches


def _row(a, i):
  return jnp.asarray(a[i])


def quantities_jax(task: str, ids: V1Ids, d) -> dict[str, Any]:
  """:func:`quantities_np` from ``d.site_xpos``, ``d.xpos``, ``d.geom_xpos`` (one world)."""
  finger = (_row(d.site_xpos, ids.right_ee) + _row(d.site_xpos, ids.left_ee)) / 2.0
  if task == "hammer-v3":
    screw = _row(d.xpos, ids.nail_body) + jnp.asarray(ids.nail_offset, finger.dtype)
    return {
      "finger": finger,
      "obj": _row(d.xpos, ids.obj_body),
      "head": _row(d.geom_xpos, ids.head_geom),
      "screw": screw,
    }
  return {"finger": finger, "obj": _row(d.geom_xpos, ids.bar_geom)}


def reward_jax(task: str, ids: V1Ids, d, action, consts, picked):
  """:func:`reward_np` in jax (jit/vmap-safe): ``(reward f32, info of f32 scalars, picked bool)``.

  ``consts``: :func:`episode_consts` (any array type); ``picked``: bool scalar, v1's
  ``pickCompleted`` before this step (False at an episode's first step).
  """
  task = full_name(task)
  return reward_from_quantities_jax(task, quantities_jax(task, ids, d), action, consts, picked)


def reward_from_quantities_jax(task: str, q, action, consts, picked):
  """:func:`reward_jax` from v1's positions ``q`` (:func:`quantities_jax` keys, (3,) arrays)."""
  task = full_name(task)
  q = {k: jnp.asarray(v) for k, v in q.items()}
  f, o = q["finger"], q["obj"]
  dt = f.dtype
  c = {k: jnp.asarray(v).astype(dt) for k, v in consts.items()}
  a3 = jnp.clip(jnp.asarray(action).astype(dt)[-1], -1.0, 1.0)
  rest, ht = c["rest_z"], c["height_target"]
  reach_dist = jnp.linalg.norm(o - f)
  if task == "hammer-v3":
    head_dist = jnp.linalg.norm(q["screw"] - q["head"])
    goal_dist = jnp.abs(q["screw"][1] - c["goal"][1])
    reach = -reach_dist
    drop_dist = head_dist
    total = head_dist + goal_dist
    linear = c["max_dist"] - head_dist - goal_dist
    success = goal_dist <= HAMMER_SUCCESS_DIST
  else:
    head_dist = jnp.zeros((), dt)
    goal_dist = jnp.linalg.norm(o - c["goal"])
    reach_xy = jnp.linalg.norm(o[:2] - f[:2])
    z_rew = jnp.abs(f[2] - c["init_tcp"][2])
    reach = jnp.where(reach_xy < 0.05, -reach_dist, -reach_xy - 2.0 * z_rew)
    drop_dist = goal_dist
    total = goal_dist
    linear = c["max_dist"] - goal_dist
    success = goal_dist <= BOX_SUCCESS_DIST
  reach = jnp.where(reach_dist < 0.05, -reach_dist + jnp.maximum(a3, 0.0) / 50.0, reach)
  picked = jnp.logical_or(jnp.asarray(picked, bool), o[2] >= ht - 0.01)
  dropped = (o[2] < rest + 0.005) & (drop_dist > 0.02) & (reach_dist > 0.02)
  pick = jnp.where(
    picked & ~dropped,
    100.0 * ht,
    jnp.where((reach_dist < 0.1) & (o[2] > rest + 0.005), 100.0 * jnp.minimum(ht, o[2]), 0.0),
  )
  bonus = 1000.0 * (jnp.exp(-(total**2) / 0.01) + jnp.exp(-(total**2) / 0.001))
  goal_rew = jnp.where(
    picked & (reach_dist < 0.1) & ~dropped, jnp.maximum(1000.0 * linear + bonus, 0.0), 0.0
  )
  reward = reach + pick + goal_rew
  f32 = lambda x: jnp.asarray(x).astype(jnp.float32)
  info = {
    "success_v1": f32(success),
    "picked": f32(picked),
    "reach_dist": f32(reach_dist),
    "reach_rew": f32(reach),
    "pick_rew": f32(pick),
    "goal_rew": f32(goal_rew),
    "goal_dist": f32(goal_dist),
    "head_dist": f32(head_dist),
  }
  return f32(reward), info, picked
