"""Meta-World v3 observation, reward and success as pure JAX functions of simulation data.

A port of metaworld 3.0.0 (``sawyer_xyz_env.py`` and ``envs/sawyer_<task>_v3.py``, the default
``reward_function_version="v2"``) for the six MFSC tasks in :data:`TASKS`. Everything here
reads ONE world's data ``d`` and is jit/vmap-safe (no Python branches on data).

``d`` may be an ``mjx.Data`` (JAX or Warp impl: ``xpos (nbody,3)``, ``xmat/geom_xmat (n,3,3)``)
, a native ``mujoco.MjData`` (eager only; its ``*xmat`` are ``(n,9)``, handled by reshaping the
row) or a :class:`DataView` (a jit-able pytree made from MjData with :func:`native_data_view`).
Fields read: ``xpos, xquat, site_xpos, geom_xpos, geom_xmat, qpos`` (+ contacts, see
:func:`touching_object`).

API::

    ids    = resolve_ids(task, mj_model)                       # static, hashable TaskIds
    curr18 = current_obs(task, ids, d)                         # (18,) frame without history/goal
    obs    = observation(task, ids, d, prev_obs18, goal)       # float32 (39,), clipped
    consts = episode_consts(task, ids, d, target_pos, obj_init_pos)   # dict of float32 arrays
    r, info = reward(task, ids, d, obs, action, consts)        # float32 scalar, dict of scalars

Metaworld facts this relies on (checked in the installed 3.0.0 / gymnasium 1.4 sources):

* ``get_body_com(name)`` is gymnasium's ``data.body(name).xpos`` (body frame origin, NOT
  ``xipos``); ``tcp_center`` = mean of sites ``rightEndEffector``/``leftEndEffector``;
  hand = ``xpos[hand]``; gripper = ``clip(|xpos[rightclaw] - xpos[leftclaw]| / 0.1, 0, 1)``.
* ``step``: mocap + ctrl, 5 ``mj_step``, ``mj_rnePostConstraint``, re-place goal site,
  ``mj_forward``, ``obs = clip(_get_obs())``, ``evaluate_state(obs, action)`` with the RAW action
  (all reward terms clip ``action[3]`` into [0,1] / [-1,1] themselves, so a pre-clipped action
  gives the same value). Rewards read positions partly from the clipped ``obs`` and partly from
  ``d`` (tcp, pads, window handle, hammer nail joint); this port does the same.
* ``_prev_obs`` holds the UNCLIPPED previous 18; since the clip bounds of both halves are the
  same, passing the clipped ``obs[:18]`` of the previous step is equivalent. After ``reset``,
  metaworld sets ``prev = obs[:18]`` (frame repeated) and does NOT clip the reset observation
  (use ``clip=False`` for bit-equality; values are inside the bounds anyway).
* Goal in obs = ``_target_pos`` (MT1: ``partially_observable=False``), clipped to the task's
  ``goal_space``; rewards use the unclipped ``consts["target_pos"]``.

float32: all arithmetic is done in the dtype of the inputs (float32 unless jax x64 is on);
observation/reward outputs are float32.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax.numpy as jnp
import mujoco
import numpy as np

from envs.metaworld import reward_utils as ru
from envs.metaworld import tasks as _tasks

TASKS = tuple(_tasks.spec(t).mw_name for t in _tasks.TASKS)  # metaworld's names ("...-v3")

HAND_LOW = np.array([-0.525, 0.348, -0.0525])
HAND_HIGH = np.array([0.525, 1.025, 0.7])
# goal_space of each task (MT1 obs clips the goal to it); asserted against native in the tests.
_GOAL_SPACE = {
  "box-close-v3": ((-0.1, 0.7, 0.133), (0.1, 0.8, 0.133)),
  "drawer-close-v3": ((-0.5, 0.40, 0.05), (0.5, 1.0, 0.5)),
  "hammer-v3": ((0.2399, 0.7399, 0.109), (0.2401, 0.7401, 0.111)),
  "peg-unplug-side-v3": ((-0.25 + 0.194, 0.6, -0.001 + 0.131), (-0.15 + 0.194, 0.8, 0.001 + 0.131)),
  "push-wall-v3": ((-0.05, 0.85, 0.01), (0.05, 0.9, 0.02)),
  "window-open-v3": ((-0.5, 0.40, 0.05), (0.5, 1.0, 0.5)),
}

INFO_KEYS = (
  "success",
  "near_object",
  "grasp_success",
  "grasp_reward",
  "in_place_reward",
  "obj_to_target",
  "unscaled_reward",
)


# --------------------------------------------------------------------------------------------
# ids


@dataclasses.dataclass(frozen=True)
class TaskIds:
  """Static MuJoCo ids a task needs (python ints; -1 = not used by this task)."""

  task: str
  hand: int  # body "hand" (obs[0:3])
  rightclaw: int  # body "rightclaw" (gripper distance)
  leftclaw: int  # body "leftclaw"
  leftpad: int  # body "leftpad" (caging reward pads, xpos)
  rightpad: int  # body "rightpad"
  right_ee: int  # site "rightEndEffector" (tcp_center)
  left_ee: int  # site "leftEndEffector"
  leftpad_geom: int  # geom "leftpad_geom" (touching_object)
  rightpad_geom: int  # geom "rightpad_geom"
  main_geom: int = (
    -1
  )  # the object geom of touching_main_object (objGeom / BoxHandleGeom / HammerHandle)
  obj_body: int = -1  # box-close top_link, drawer drawer_link, hammer hammer
  obj2_body: int = -1  # hammer nail_link
  quat_body: int = -1  # peg-unplug-side plug1 (obs quat)
  obj_site: int = -1  # peg-unplug-side pegEnd, window-open handleOpenStart
  obj_geom: int = -1  # push-wall objGeom (obs pos + quat)
  goal_site: int = -1  # site "goal" (hammer: _target_pos is its xpos after the hand reset)
  qpos_adr: int = (
    -1
  )  # hammer NailSlideJoint qpos address (success); drawer goal_slidey; window window_slide


def _id(m, objtype, name: str, required: bool = True) -> int:
  i = mujoco.mj_name2id(m, objtype, name)
  if i < 0 and required:
    raise KeyError(f"{objtype.name} {name!r} not in model")
  return int(i)


def resolve_ids(task: str, mj_model) -> TaskIds:
  """Look up every id ``task`` needs in ``mj_model`` (a compiled ``mujoco.MjModel``)."""
  _check_task(task)
  B, S, G, J = (
    mujoco.mjtObj.mjOBJ_BODY,
    mujoco.mjtObj.mjOBJ_SITE,
    mujoco.mjtObj.mjOBJ_GEOM,
    mujoco.mjtObj.mjOBJ_JOINT,
  )
  m = mj_model
  common = dict(
    task=task,
    hand=_id(m, B, "hand"),
    rightclaw=_id(m, B, "rightclaw"),
    leftclaw=_id(m, B, "leftclaw"),
    leftpad=_id(m, B, "leftpad"),
    rightpad=_id(m, B, "rightpad"),
    right_ee=_id(m, S, "rightEndEffector"),
    left_ee=_id(m, S, "leftEndEffector"),
    leftpad_geom=_id(m, G, "leftpad_geom"),
    rightpad_geom=_id(m, G, "rightpad_geom"),
    goal_site=_id(m, S, "goal", required=False),
  )
  if task == "box-close-v3":
    extra = dict(obj_body=_id(m, B, "top_link"), main_geom=_id(m, G, "BoxHandleGeom"))
  elif task == "drawer-close-v3":
    j = _id(m, J, "goal_slidey")
    extra = dict(
      obj_body=_id(m, B, "drawer_link"),
      main_geom=_id(m, G, "objGeom", required=False),
      qpos_adr=int(m.jnt_qposadr[j]),
    )
  elif task == "hammer-v3":
    j = _id(m, J, "NailSlideJoint")
    extra = dict(
      obj_body=_id(m, B, "hammer"),
      obj2_body=_id(m, B, "nail_link"),
      main_geom=_id(m, G, "HammerHandle"),
      qpos_adr=int(m.jnt_qposadr[j]),
    )
  elif task == "peg-unplug-side-v3":
    extra = dict(
      obj_site=_id(m, S, "pegEnd"),
      quat_body=_id(m, B, "plug1"),
      main_geom=_id(m, G, "objGeom", required=False),
    )
  elif task == "push-wall-v3":
    g = _id(m, G, "objGeom")
    extra = dict(obj_geom=g, main_geom=g)
  else:  # window-open-v3
    j = _id(m, J, "window_slide")
    extra = dict(
      obj_site=_id(m, S, "handleOpenStart"),
      main_geom=_id(m, G, "objGeom", required=False),
      qpos_adr=int(m.jnt_qposadr[j]),
    )
  return TaskIds(**common, **extra)


def _check_task(task: str) -> None:
  if task not in TASKS:
    raise ValueError(f"unknown task {task!r}; known: {TASKS}")


# --------------------------------------------------------------------------------------------
# data access


class DataView(NamedTuple):
  """A jit-able pytree with the fields of one world's data that this module reads.

  Contacts are flattened to a fixed number of slots: ``contact_geom (N,2)`` int32,
  ``contact_force (N,)`` = ``efc_force[efc_address]`` (the normal force row), ``contact_valid
  (N,)`` bool.
  """

  xpos: Any
  xquat: Any
  site_xpos: Any
  geom_xpos: Any
  geom_xmat: Any
  qpos: Any
  contact_geom: Any
  contact_force: Any
  contact_valid: Any


def native_data_view(d, max_contacts: int = 64, dtype=np.float64) -> DataView:
  """Copy the fields read here out of a native ``mujoco.MjData`` (numpy, fixed shapes)."""
  ncon = int(d.ncon)
  if ncon > max_contacts:
    raise ValueError(f"ncon={ncon} > max_contacts={max_contacts}")
  geom = np.full((max_contacts, 2), -1, np.int32)
  force = np.zeros(max_contacts, dtype)
  valid = np.zeros(max_contacts, bool)
  if ncon:
    c = d.contact
    geom[:ncon] = np.stack([c.geom1, c.geom2], axis=-1)
    adr = np.asarray(c.efc_address)
    ok = adr >= 0
    valid[:ncon] = ok
    force[:ncon] = np.where(ok, np.asarray(d.efc_force)[np.maximum(adr, 0)], 0.0)
  return DataView(
    xpos=np.array(d.xpos, dtype),
    xquat=np.array(d.xquat, dtype),
    site_xpos=np.array(d.site_xpos, dtype),
    geom_xpos=np.array(d.geom_xpos, dtype),
    geom_xmat=np.array(d.geom_xmat, dtype).reshape(-1, 3, 3),
    qpos=np.array(d.qpos, dtype),
    contact_geom=geom,
    contact_force=force,
    contact_valid=valid,
  )


def _row(a, i):
  return jnp.asarray(a[i])


def _xpos(d, i):
  return _row(d.xpos, i)


def _xquat(d, i):
  return _row(d.xquat, i)


def _site(d, i):
  return _row(d.site_xpos, i)


def _geom_xmat(d, i):
  return jnp.reshape(jnp.asarray(d.geom_xmat[i]), (3, 3))


def tcp_center(ids: TaskIds, d):
  """Midpoint of the ``rightEndEffector`` / ``leftEndEffector`` sites (metaworld tcp_center)."""
  return (_site(d, ids.right_ee) + _site(d, ids.left_ee)) / 2.0


def gripper_distance(ids: TaskIds, d):
  """obs[3]: ``clip(|xpos[rightclaw] - xpos[leftclaw]| / 0.1, 0, 1)``."""
  dist = jnp.linalg.norm(_xpos(d, ids.rightclaw) - _xpos(d, ids.leftclaw))
  return jnp.clip(dist / 0.1, 0.0, 1.0)


def quat_from_matrix_xyzw(mat):
  """``scipy.spatial.transform.Rotation.from_matrix(mat).as_quat()`` (x, y, z, w, non-canonical).

  Same branch choice as scipy (argmax of diag / trace, first on ties) and normalisation, so
  the sign matches. scipy first re-orthogonalises matrices that are not orthogonal to 1e-12
  (SVD); MuJoCo's xmat are orthogonal to rounding, so that step is omitted.
  """
  m = jnp.asarray(mat)
  tr = m[0, 0] + m[1, 1] + m[2, 2]
  q0 = jnp.stack([1 - tr + 2 * m[0, 0], m[1, 0] + m[0, 1], m[2, 0] + m[0, 2], m[2, 1] - m[1, 2]])
  q1 = jnp.stack([m[1, 0] + m[0, 1], 1 - tr + 2 * m[1, 1], m[2, 1] + m[1, 2], m[0, 2] - m[2, 0]])
  q2 = jnp.stack([m[2, 0] + m[0, 2], m[2, 1] + m[1, 2], 1 - tr + 2 * m[2, 2], m[1, 0] - m[0, 1]])
  q3 = jnp.stack([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1], 1 + tr])
  choice = jnp.argmax(jnp.stack([m[0, 0], m[1, 1], m[2, 2], tr]))
  q = jnp.stack([q0, q1, q2, q3])[choice]
  return q / jnp.linalg.norm(q)


# --------------------------------------------------------------------------------------------
# observation


def _objects(task: str, ids: TaskIds, d):
  """(positions, quaternions) lists of _get_pos_objects / _get_quat_objects."""
  if task == "box-close-v3":
    return [_xpos(d, ids.obj_body)], [_xquat(d, ids.obj_body)]
  if task == "drawer-close-v3":
    pos = _xpos(d, ids.obj_body) + jnp.array([0.0, -0.16, 0.05])
    return [pos], [jnp.zeros(4, pos.dtype)]
  if task == "hammer-v3":
    return (
      [_xpos(d, ids.obj_body), _xpos(d, ids.obj2_body)],
      [_xquat(d, ids.obj_body), _xquat(d, ids.obj2_body)],
    )
  if task == "peg-unplug-side-v3":
    return [_site(d, ids.obj_site)], [_xquat(d, ids.quat_body)]
  if task == "push-wall-v3":
    return [_row(d.geom_xpos, ids.obj_geom)], [quat_from_matrix_xyzw(_geom_xmat(d, ids.obj_geom))]
  # window-open-v3
  pos = _site(d, ids.obj_site)
  return [pos], [jnp.zeros(4, pos.dtype)]


def current_obs(task: str, ids: TaskIds, d):
  """The 18 current-frame numbers (``_get_curr_obs_combined_no_goal``), unclipped."""
  _check_task(task)
  hand = _xpos(d, ids.hand)
  grip = gripper_distance(ids, d)
  pos, quat = _objects(task, ids, d)
  parts = [hand, grip[None]]
  for p, q in zip(pos, quat):
    parts += [p, q]
  flat = jnp.concatenate([jnp.asarray(x, hand.dtype) for x in parts])
  return jnp.concatenate([flat, jnp.zeros(18 - flat.shape[0], hand.dtype)])


def obs_bounds(task: str) -> tuple[np.ndarray, np.ndarray]:
  """(low, high) float64 (39,) of metaworld's ``sawyer_observation_space`` for MT1 (goal
  visible)."""
  _check_task(task)
  glo, ghi = _GOAL_SPACE[task]
  inf = np.full(14, np.inf)
  low = np.concatenate([HAND_LOW, [-1.0], -inf, HAND_LOW, [-1.0], -inf, glo])
  high = np.concatenate([HAND_HIGH, [1.0], inf, HAND_HIGH, [1.0], inf, ghi])
  return low, high


def observation(task: str, ids: TaskIds, d, prev_obs18, goal, clip: bool = True):
  """metaworld ``_get_obs`` (+ the clip in ``step``): float32 (39,).

  ``[hand(3), gripper(1), obj block(14), prev_obs18(18), goal(3)]``; ``goal`` = target_pos
  (pass zeros for the partially observable ML setting and it stays zero).
  """
  curr = current_obs(task, ids, d)
  obs = jnp.concatenate([curr, jnp.asarray(prev_obs18, curr.dtype), jnp.asarray(goal, curr.dtype)])
  if clip:
    low, high = obs_bounds(task)
    obs = jnp.clip(obs, jnp.asarray(low, obs.dtype), jnp.asarray(high, obs.dtype))
  return obs.astype(jnp.float32)


# --------------------------------------------------------------------------------------------
# episode constants

CONSTS_DOC = {
  "box-close-v3": (
    "obj_init_pos = (rand_vec[0], rand_vec[1], 0.02) (the lid's free-joint target, set by "
    "_set_obj_xyz); target_pos = rand_vec[3:6]; init_tcp = tcp after the hand reset (before "
    "the box is moved and the 5 extra mj_steps)."
  ),
  "drawer-close-v3": (
    "target_pos = rand_vec + (0, -0.16, 0.09); obj_init_pos = xpos[drawer_link] + "
    "(0, -0.16, 0.05) after the drawer is pulled out to qpos=-0.15 (computed from d if None); "
    "init_tcp = tcp after the hand reset."
  ),
  "hammer-v3": (
    "obj_init_pos = rand_vec (hammer free-joint xyz; NOT its body xpos); target_pos = "
    "site_xpos['goal'] after the hand reset with body 'box' at (0.24, 0.85, 0) (computed "
    "from d if None); init_tcp = tcp after the hand reset."
  ),
  "peg-unplug-side-v3": (
    "target_pos = rand_vec + (0.044 + 0.15, 0, 0.131); obj_init_pos = site_xpos['pegEnd'] "
    "after the plug is placed at rand_vec + (0.044, 0, 0.131) (computed from d if None); "
    "init_tcp = tcp after the hand reset."
  ),
  "push-wall-v3": (
    "obj_init_pos = (rand_vec[0], rand_vec[1], z0), target_pos = (rand_vec[3], rand_vec[4], "
    "z0), z0 = geom_xpos['objGeom'][2] after the hand reset (the puck's resting height, "
    "read BEFORE the puck is moved); init_tcp = tcp after the hand reset."
  ),
  "window-open-v3": (
    "obj_init_pos = rand_vec (window body pos); target_pos = rand_vec + (0.2, 0, 0); "
    "window_handle_pos_init = site_xpos['handleOpenStart'] with the window at rand_vec and "
    "window_slide = 0 (computed from d if None); init_tcp = tcp after the hand reset."
  ),
}


def episode_consts(
  task: str,
  ids: TaskIds,
  d,
  target_pos=None,
  obj_init_pos=None,
  *,
  init_tcp=None,
  window_handle_pos_init=None,
  init_left_pad=None,
  init_right_pad=None,
  dtype=jnp.float32,
) -> dict:
  """Per-episode constants the v2 reward reads (what metaworld stores in ``reset_model``).

  Keys (all ``(3,)`` arrays of ``dtype``): ``target_pos``, ``obj_init_pos``, ``init_tcp``,
  ``init_left_pad``, ``init_right_pad`` (+ ``window_handle_pos_init`` for window-open).
  What each task stores is in :data:`CONSTS_DOC`. Arguments left ``None`` are read from ``d``
  where metaworld reads them from the data (``init_tcp`` = :func:`tcp_center`,
  drawer/peg ``obj_init_pos``, hammer ``target_pos``, window ``window_handle_pos_init``,
  pads = ``xpos`` of leftpad/rightpad); ``d`` should then be the data right after placement
  (+ settle). ``init_tcp`` is metaworld's tcp right after the hand-reset loop (50 x 5
  ``mj_step`` with the mocap at ``hand_init_pos``), before the task placement: read from
  post-placement data it differs by < 1e-4 (box-close, which runs 5 more ``mj_step`` after
  placing the box: 4e-4), so pass it explicitly if you have it. The v1-only constants
  (``maxDist``, ``maxPullDist``, ``heightTarget``, ``maxPlacingDist`` ...) are not needed.
  ``init_left_pad``/``init_right_pad`` are stored by metaworld at env construction
  and are not used by any v2 reward here; they are kept for completeness.
  """
  _check_task(task)

  def arr(x):
    return jnp.asarray(x, dtype)

  if obj_init_pos is None:
    if task == "drawer-close-v3":
      obj_init_pos = _objects(task, ids, d)[0][0]
    elif task == "peg-unplug-side-v3":
      obj_init_pos = _site(d, ids.obj_site)
    else:
      raise ValueError(f"{task}: obj_init_pos must be given ({CONSTS_DOC[task]})")
  if target_pos is None:
    if task == "hammer-v3":
      target_pos = _site(d, ids.goal_site)
    else:
      raise ValueError(f"{task}: target_pos must be given ({CONSTS_DOC[task]})")
  c = {
    "target_pos": arr(target_pos),
    "obj_init_pos": arr(obj_init_pos),
    "init_tcp": arr(tcp_center(ids, d) if init_tcp is None else init_tcp),
    "init_left_pad": arr(_xpos(d, ids.leftpad) if init_left_pad is None else init_left_pad),
    "init_right_pad": arr(_xpos(d, ids.rightpad) if init_right_pad is None else init_right_pad),
  }
  if task == "window-open-v3":
    if window_handle_pos_init is None:
      window_handle_pos_init = _site(d, ids.obj_site)
    c["window_handle_pos_init"] = arr(window_handle_pos_init)
  return c


def consts_keys(task: str) -> tuple[str, ...]:
  base = ("target_pos", "obj_init_pos", "init_tcp", "init_left_pad", "init_right_pad")
  return base + (("window_handle_pos_init",) if task == "window-open-v3" else ())


# --------------------------------------------------------------------------------------------
# shared reward pieces


def _norm(x):
  return jnp.linalg.norm(x)


def gripper_caging_reward(
  ids: TaskIds,
  d,
  consts,
  action,
  obj_pos,
  obj_radius: float,
  pad_success_thresh: float,
  object_reach_radius: float,
  xz_thresh: float,
  desired_gripper_effort: float = 1.0,
  high_density: bool = False,
  medium_density: bool = False,
):
  """``SawyerXYZEnv._gripper_caging_reward`` (plain, ``high_density`` or ``medium_density``)."""
  if high_density and medium_density:
    raise ValueError("Can only be either high_density or medium_density")
  obj_init = consts["obj_init_pos"]
  init_tcp = consts["init_tcp"]
  left_pad = _xpos(d, ids.leftpad)
  right_pad = _xpos(d, ids.rightpad)
  pad_y = jnp.stack([left_pad[1], right_pad[1]])
  pad_to_obj = jnp.abs(pad_y - obj_pos[1])
  pad_to_objinit = jnp.abs(pad_y - obj_init[1])
  lr_margin = jnp.abs(pad_to_objinit - pad_success_thresh)
  caging_lr = [
    ru.tolerance(
      pad_to_obj[i],
      bounds=(obj_radius, pad_success_thresh),
      margin=lr_margin[i],
      sigmoid="long_tail",
    )
    for i in range(2)
  ]
  caging_y = ru.hamacher_product(caging_lr[0], caging_lr[1])

  tcp = tcp_center(ids, d)
  xz = jnp.array([0, 2])
  xz_margin = _norm(obj_init[xz] - init_tcp[xz]) - xz_thresh
  caging_xz = ru.tolerance(
    _norm(tcp[xz] - obj_pos[xz]), bounds=(0, xz_thresh), margin=xz_margin, sigmoid="long_tail"
  )
  gripper_closed = (
    jnp.minimum(jnp.maximum(0.0, action[-1]), desired_gripper_effort) / desired_gripper_effort
  )
  caging = ru.hamacher_product(caging_y, caging_xz)
  gripping = jnp.where(caging > 0.97, gripper_closed, 0.0)
  caging_and_gripping = ru.hamacher_product(caging, gripping)
  if high_density:
    caging_and_gripping = (caging_and_gripping + caging) / 2.0
  if medium_density:
    tcp_to_obj = _norm(obj_pos - tcp)
    tcp_to_obj_init = _norm(obj_init - init_tcp)
    reach_margin = jnp.abs(tcp_to_obj_init - object_reach_radius)
    reach = ru.tolerance(
      tcp_to_obj, bounds=(0, object_reach_radius), margin=reach_margin, sigmoid="long_tail"
    )
    caging_and_gripping = (caging_and_gripping + reach) / 2.0
  return caging_and_gripping


def touching_from_contacts(contact_geom, contact_force, contact_valid, ids: TaskIds, geom_id: int):
  """``touching_object(geom_id)`` from flat contact arrays: both pads' summed normal force > 0.

  ``contact_geom (N,2)``, ``contact_force (N,)`` = efc_force at each contact's efc_address,
  ``contact_valid (N,)`` (slot holds a contact of THIS world with efc rows).
  """
  g = jnp.asarray(contact_geom)
  f = jnp.asarray(contact_force)
  valid = jnp.asarray(contact_valid)
  has_obj = (g[:, 0] == geom_id) | (g[:, 1] == geom_id)

  def pad_force(pad):
    sel = valid & has_obj & ((g[:, 0] == pad) | (g[:, 1] == pad))
    return jnp.sum(jnp.where(sel, f, 0.0))

  return (pad_force(ids.leftpad_geom) > 0) & (pad_force(ids.rightpad_geom) > 0)


def touching_object(ids: TaskIds, d, geom_id: int):
  """metaworld ``touching_object`` read from ``d``'s contacts.

  Works for :class:`DataView` (``native_data_view``), native MjData (eager), MJX-JAX data
  (``d.contact.geom``, ``d.contact.efc_address`` (-1 = no rows), ``d.efc_force``) and
  single-world MJX-Warp data (:func:`touching_object_warp`). For batched Warp data under
  ``vmap`` the contact pool is not per world: call :func:`touching_object_warp` at batch
  level and pass its per-world result to :func:`reward` as ``touching=``. If reading contacts
  fails, :func:`reward` falls back to :func:`touching_approx` (documented there).
  """
  if isinstance(d, DataView):
    return touching_from_contacts(d.contact_geom, d.contact_force, d.contact_valid, ids, geom_id)
  impl = getattr(d, "_impl", None)
  if impl is not None and hasattr(impl, "contact__geom"):
    return touching_object_warp(ids, d, geom_id)
  c = d.contact
  geom = getattr(c, "geom", None)
  if geom is None or np.ndim(geom) != 2:
    geom = jnp.stack([jnp.asarray(c.geom1), jnp.asarray(c.geom2)], axis=-1)
  adr = jnp.asarray(c.efc_address)
  if adr.ndim > 1:  # Warp-style (ncon, rows) address table: normal row first
    adr = adr[:, 0]
  valid = adr >= 0
  force = jnp.where(valid, jnp.asarray(d.efc_force)[jnp.maximum(adr, 0)], 0.0)
  return touching_from_contacts(geom, force, valid, ids, geom_id)


def touching_object_warp(ids: TaskIds, d, geom_id: int):
  """``touching_object`` for MJX-Warp data, read from its contact pool.

  Warp keeps the contacts of ALL worlds in one pool (``_impl.contact__geom (naconmax, 2)``,
  ``contact__efc_address (naconmax, 6)`` (normal row first, -1 = none), ``contact__worldid``,
  ``nacon`` = used slots) and ``_impl.efc__force`` as ``(njmax,)`` for one world
  (``mjx.put_data``) or ``(nworld, njmax)`` for a batch. Returns a bool scalar for one world,
  ``(nworld,)`` bool for a batch. Call it at batch level (outside ``vmap``) for batched data
  and pass the per-world result to :func:`reward` as ``touching=``.
  """
  im = d._impl
  geom = jnp.asarray(im.contact__geom)
  adr = jnp.asarray(im.contact__efc_address)
  adr = adr[:, 0] if adr.ndim > 1 else adr
  nacon = jnp.reshape(jnp.asarray(im.nacon), (-1,))[0]
  slot = jnp.arange(geom.shape[0])
  valid = (slot < nacon) & (adr >= 0)
  efc_force = jnp.asarray(im.efc__force)
  safe = jnp.maximum(adr, 0)
  if efc_force.ndim == 1:
    force = jnp.where(valid, efc_force[safe], 0.0)
    return touching_from_contacts(geom, force, valid, ids, geom_id)
  nworld = efc_force.shape[0]
  world = jnp.clip(jnp.asarray(im.contact__worldid), 0, nworld - 1)
  force = jnp.where(valid, efc_force[world, safe], 0.0)
  has_obj = (geom[:, 0] == geom_id) | (geom[:, 1] == geom_id)

  def pad_force(pad):
    sel = valid & has_obj & ((geom[:, 0] == pad) | (geom[:, 1] == pad))
    return jnp.zeros(nworld, force.dtype).at[world].add(jnp.where(sel, force, 0.0))

  return (pad_force(ids.leftpad_geom) > 0) & (pad_force(ids.rightpad_geom) > 0)


def touching_approx(ids: TaskIds, d, obj_pos, obj_radius: float = 0.02, tol: float = 0.012):
  """Geometric stand-in for ``touching_object`` when contact forces are not readable:
  both pad bodies within ``obj_radius + tol`` of the object in y and the tcp within
  ``obj_radius + tol`` of it in x-z. Only feeds push-wall's ``info["grasp_success"]``.
  """
  lim = obj_radius + tol
  ly = jnp.abs(_xpos(d, ids.leftpad)[1] - obj_pos[1])
  ry = jnp.abs(_xpos(d, ids.rightpad)[1] - obj_pos[1])
  tcp = tcp_center(ids, d)
  xz = jnp.array([0, 2])
  return (ly < lim) & (ry < lim) & (_norm(tcp[xz] - obj_pos[xz]) < lim)


def _touching(ids, d, geom_id, obj_pos, touching):
  if touching is not None:
    return jnp.asarray(touching, bool)
  try:
    return touching_object(ids, d, geom_id)
  except (AttributeError, TypeError, IndexError):
    return touching_approx(ids, d, obj_pos)


# --------------------------------------------------------------------------------------------
# per-task rewards (v2). Each returns (reward, info) with info values as arrays.


def _f(x, dtype):
  return jnp.asarray(x).astype(dtype)


def _box_close(ids, d, obs, action, c, touching):
  dt = obs.dtype
  target = c["target_pos"]
  a3 = jnp.clip(action[3], -1.0, 1.0)
  reward_grab = jnp.clip((a3 + 1.0) / 2.0, 0.0, 1.0)
  ideal = jnp.array([0.707, 0.0, 0.0, 0.707], dt)
  reward_quat = jnp.maximum(1.0 - _norm(obs[7:11] - ideal) / 0.2, 0.0)

  hand = obs[:3]
  lid = obs[4:7] + jnp.array([0.0, 0.0, 0.02], dt)
  threshold = 0.02
  radius = _norm(hand[:2] - lid[:2])
  above = radius > threshold
  floor = jnp.where(above, 0.04 * jnp.log(jnp.where(above, radius - threshold, 1.0)) + 0.4, 0.0)
  above_floor = jnp.where(
    hand[2] >= floor,
    1.0,
    ru.tolerance(floor - hand[2], bounds=(0.0, 0.01), margin=floor / 2.0, sigmoid="long_tail"),
  )
  in_place = ru.tolerance(_norm(hand - lid), bounds=(0, 0.02), margin=0.5, sigmoid="long_tail")
  ready_to_lift = ru.hamacher_product(above_floor, in_place)
  pos_error = target - lid
  error_scale = jnp.array([1.0, 1.0, 3.0], dt)
  lifted = 0.2 * (lid[2] > 0.04).astype(dt) + 0.8 * ru.tolerance(
    _norm(pos_error * error_scale), bounds=(0, 0.05), margin=0.25, sigmoid="long_tail"
  )
  reward = 2.0 * ru.hamacher_product(reward_grab, ready_to_lift) + 8.0 * lifted
  success = _norm(obs[4:7] - target) < 0.08
  reward = jnp.where(success, 10.0, reward) * reward_quat
  info = dict(
    success=success,
    near_object=ready_to_lift,
    grasp_success=reward_grab >= 0.5,
    grasp_reward=reward_grab,
    in_place_reward=lifted,
    obj_to_target=0.0,
    unscaled_reward=reward,
  )
  return reward, info


_TARGET_RADIUS = 0.05  # SawyerXYZEnv.TARGET_RADIUS (drawer-close's _TARGET_RADIUS=0.04 is unused)


def _drawer_close(ids, d, obs, action, c, touching):
  obj = obs[4:7]
  tcp = tcp_center(ids, d)
  target = c["target_pos"]
  target_to_obj = _norm(obj - target)
  target_to_obj_init = _norm(c["obj_init_pos"] - target)
  in_place = ru.tolerance(
    target_to_obj,
    bounds=(0, _TARGET_RADIUS),
    margin=jnp.abs(target_to_obj_init - _TARGET_RADIUS),
    sigmoid="long_tail",
  )
  handle_reach_radius = 0.005
  tcp_to_obj = _norm(obj - tcp)
  tcp_to_obj_init = _norm(c["obj_init_pos"] - c["init_tcp"])
  reach = ru.tolerance(
    tcp_to_obj,
    bounds=(0, handle_reach_radius),
    margin=jnp.abs(tcp_to_obj_init - handle_reach_radius),
    sigmoid="gaussian",
  )
  gripper_closed = jnp.minimum(jnp.maximum(0.0, action[-1]), 1.0)
  reach = ru.hamacher_product(reach, gripper_closed)
  success = target_to_obj <= _TARGET_RADIUS + 0.015
  reward = 10.0 * jnp.where(success, 1.0, ru.hamacher_product(reach, in_place))
  info = dict(
    success=success,
    near_object=tcp_to_obj <= 0.01,
    grasp_success=1.0,
    grasp_reward=reach,
    in_place_reward=in_place,
    obj_to_target=target_to_obj,
    unscaled_reward=reward,
  )
  return reward, info


HAMMER_HANDLE_LENGTH = 0.14


def _hammer(ids, d, obs, action, c, touching):
  dt = obs.dtype
  hand = obs[:3]
  hammer = obs[4:7]
  hammer_head = hammer + jnp.array([0.16, 0.06, 0.0], dt)
  near_x = jnp.abs(hammer[0] - hand[0]) < HAMMER_HANDLE_LENGTH / 2.0
  hammer_threshed = hammer.at[0].set(jnp.where(near_x, hand[0], hammer[0]))
  ideal = jnp.array([1.0, 0.0, 0.0, 0.0], dt)
  reward_quat = jnp.maximum(1.0 - _norm(obs[7:11] - ideal) / 0.4, 0.0)
  reward_grab = gripper_caging_reward(
    ids,
    d,
    c,
    action,
    hammer_threshed,
    object_reach_radius=0.01,
    obj_radius=0.015,
    pad_success_thresh=0.02,
    xz_thresh=0.01,
    high_density=True,
  )
  pos_error = c["target_pos"] - hammer_head
  reward_in_place = 0.1 * (hammer_head[2] > 0.02).astype(dt) + 0.9 * ru.tolerance(
    _norm(pos_error), bounds=(0, 0.02), margin=0.2, sigmoid="long_tail"
  )
  reward = (2.0 * reward_grab + 6.0 * reward_in_place) * reward_quat
  success = jnp.asarray(d.qpos[ids.qpos_adr]) > 0.09
  reward = jnp.where(success & (reward > 5.0), 10.0, reward)
  info = dict(
    success=success,
    near_object=reward_quat,  # metaworld reports reward_quat as "near_object" here
    grasp_success=reward_grab >= 0.5,
    grasp_reward=reward_grab,
    in_place_reward=reward_in_place,
    obj_to_target=0.0,
    unscaled_reward=reward,
  )
  return reward, info


def _peg_unplug_side(ids, d, obs, action, c, touching):
  tcp = tcp_center(ids, d)
  obj = obs[4:7]
  tcp_opened = obs[3]
  target = c["target_pos"]
  tcp_to_obj = _norm(obj - tcp)
  obj_to_target = _norm(obj - target)
  object_grasped = gripper_caging_reward(
    ids,
    d,
    c,
    action,
    obj,
    object_reach_radius=0.01,
    obj_radius=0.025,
    pad_success_thresh=0.05,
    xz_thresh=0.005,
    desired_gripper_effort=0.8,
    high_density=True,
  )
  in_place_margin = _norm(c["obj_init_pos"] - target)
  in_place = ru.tolerance(
    obj_to_target, bounds=(0, 0.05), margin=in_place_margin, sigmoid="long_tail"
  )
  grasp_success = (tcp_opened > 0.5) & (obj[0] - c["obj_init_pos"][0] > 0.015)
  reward = 2.0 * object_grasped
  reward = jnp.where(
    grasp_success & (tcp_to_obj < 0.035), 1.0 + 2.0 * object_grasped + 5.0 * in_place, reward
  )
  reward = jnp.where(obj_to_target <= 0.05, 10.0, reward)
  info = dict(
    success=obj_to_target <= 0.07,
    near_object=tcp_to_obj <= 0.03,
    grasp_success=grasp_success,
    grasp_reward=object_grasped,
    in_place_reward=in_place,
    obj_to_target=obj_to_target,
    unscaled_reward=reward,
  )
  return reward, info


def _push_wall(ids, d, obs, action, c, touching):
  dt = obs.dtype
  target_radius = 0.05
  tcp = tcp_center(ids, d)
  obj = obs[4:7]
  tcp_opened = obs[3]
  midpoint = jnp.stack([jnp.asarray(-0.05, dt), jnp.asarray(0.77, dt), obj[2]])
  target = c["target_pos"]
  obj_init = c["obj_init_pos"]
  tcp_to_obj = _norm(obj - tcp)
  scaling = jnp.array([3.0, 1.0, 1.0], dt)
  obj_to_midpoint = _norm((obj - midpoint) * scaling)
  obj_to_midpoint_init = _norm((obj_init - midpoint) * scaling)
  obj_to_target = _norm(obj - target)
  obj_to_target_init = _norm(obj_init - target)
  in_place_part1 = ru.tolerance(
    obj_to_midpoint, bounds=(0, target_radius), margin=obj_to_midpoint_init, sigmoid="long_tail"
  )
  in_place_part2 = ru.tolerance(
    obj_to_target, bounds=(0, target_radius), margin=obj_to_target_init, sigmoid="long_tail"
  )
  object_grasped = gripper_caging_reward(
    ids,
    d,
    c,
    action,
    obj,
    object_reach_radius=0.01,
    obj_radius=0.015,
    pad_success_thresh=0.05,
    xz_thresh=0.005,
    high_density=True,
  )
  near_open = (tcp_to_obj < 0.02) & (tcp_opened > 0)
  reward = jnp.where(
    near_open,
    jnp.where(
      obj[1] > 0.75,
      2.0 * object_grasped + 1.0 + 4.0 + 3.0 * in_place_part2,
      2.0 * object_grasped + 1.0 + 4.0 * in_place_part1,
    ),
    2.0 * object_grasped,
  )
  reward = jnp.where(obj_to_target < target_radius, 10.0, reward)
  touch = _touching(ids, d, ids.main_geom, obj, touching)
  grasp_success = touch & (tcp_opened > 0) & (obj[2] - 0.02 > obj_init[2])
  info = dict(
    success=obj_to_target <= 0.07,
    near_object=tcp_to_obj <= 0.03,
    grasp_success=grasp_success,
    grasp_reward=object_grasped,
    in_place_reward=in_place_part2,
    obj_to_target=obj_to_target,
    unscaled_reward=reward,
  )
  return reward, info


def _window_open(ids, d, obs, action, c, touching):
  dt = obs.dtype
  obj = _site(d, ids.obj_site).astype(dt)  # metaworld reads _get_pos_objects() from data here
  tcp = tcp_center(ids, d).astype(dt)
  target = c["target_pos"]
  target_to_obj = jnp.abs(obj[0] - target[0])
  target_to_obj_init = jnp.abs(c["obj_init_pos"][0] - target[0])
  in_place = ru.tolerance(
    target_to_obj,
    bounds=(0, _TARGET_RADIUS),
    margin=jnp.abs(target_to_obj_init - _TARGET_RADIUS),
    sigmoid="long_tail",
  )
  handle_radius = 0.02
  tcp_to_obj = _norm(obj - tcp)
  tcp_to_obj_init = _norm(c["window_handle_pos_init"] - c["init_tcp"])
  reach = ru.tolerance(
    tcp_to_obj,
    bounds=(0, handle_radius),
    margin=jnp.abs(tcp_to_obj_init - handle_radius),
    sigmoid="long_tail",
  )
  reward = 10.0 * ru.hamacher_product(reach, in_place)
  info = dict(
    success=target_to_obj <= _TARGET_RADIUS,
    near_object=tcp_to_obj <= 0.05,
    grasp_success=1.0,
    grasp_reward=reach,
    in_place_reward=in_place,
    obj_to_target=target_to_obj,
    unscaled_reward=reward,
  )
  return reward, info


_REWARDS: dict[str, Callable] = {
  "box-close-v3": _box_close,
  "drawer-close-v3": _drawer_close,
  "hammer-v3": _hammer,
  "peg-unplug-side-v3": _peg_unplug_side,
  "push-wall-v3": _push_wall,
  "window-open-v3": _window_open,
}


def reward(task: str, ids: TaskIds, d, obs, action, consts, touching=None):
  """metaworld v3 ``evaluate_state(obs, action)`` (reward_function_version "v2").

  ``obs``: the clipped (39,) observation of this step (:func:`observation`); ``action``: (4,);
  ``consts``: :func:`episode_consts`. ``touching`` (push-wall only, info["grasp_success"]):
  a bool to use instead of reading contacts from ``d`` (see :func:`touching_object`).
  Returns ``(reward float32 scalar, info)`` where ``info`` has :data:`INFO_KEYS`, float32
  scalars (``success`` etc. as 0./1.).
  """
  _check_task(task)
  obs = jnp.asarray(obs)
  if not jnp.issubdtype(obs.dtype, jnp.floating):
    obs = obs.astype(jnp.float32)
  dt = obs.dtype
  action = jnp.asarray(action).astype(dt)
  c = {k: jnp.asarray(v).astype(dt) for k, v in consts.items()}
  r, info = _REWARDS[task](ids, d, obs, action, c, touching)
  info = {k: _f(info[k], jnp.float32) for k in INFO_KEYS}
  return _f(r, jnp.float32), info


def success(task: str, ids: TaskIds, d, obs, action, consts):
  """``info["success"]`` alone (float32 0/1)."""
  return reward(task, ids, d, obs, action, consts, touching=False)[1]["success"]
