"""The MuJoCo model of a Meta-World task, built at run time from the installed metaworld XML.

``build(task, ...)`` -> :class:`TaskModel`: the compiled ``MjModel`` (metaworld's XML + the
paper's render cameras, every change made here in code and listed in docs/METAWORLD.md), its
MJX-Warp model, and the robot state after metaworld's reset hand settle, computed ONCE natively
(C MuJoCo) instead of 2 x 250 physics steps per reset.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from metaworld.env_dict import ALL_V3_ENVIRONMENTS
from mujoco import mjx

from envs.metaworld import tasks as _tasks
from envs.render.rig import METAWORLD_CAMERAS, add_cameras

#: metaworld's weld ``eq_data`` (SawyerMocapBase.reset_mocap_welds), widened to 12 columns:
#: zero anchor/offset, identity relpose, torquescale 5, slot 11 = 0 (keep the explicit relpose).
WELD_EQ_DATA = (0, 0, 0, 0, 0, 0, -1, 0, 0, 0, 5, 0)

#: metaworld: 50 Newton iterations (scene/basic_scene.xml). Our default, chosen by measurement
#: (docs/METAWORLD.md "Solver iterations").
DEFAULT_SOLVER_ITERATIONS = 10
DEFAULT_LS_ITERATIONS = 10


def xml_path(task: str) -> str:
  """The task's XML, found from its metaworld v3 env class (``model_name`` property)."""
  s = _tasks.spec(task)
  cls = ALL_V3_ENVIRONMENTS[s.mw_name]
  path = cls.model_name.fget(None)  # the property only joins paths
  if os.path.basename(path) != s.xml:
    raise RuntimeError(f"{s.mw_name}: metaworld uses {path}, tasks.py says {s.xml}")
  return path


def _add_cameras(spec: mujoco.MjSpec) -> None:
  add_cameras(spec, METAWORLD_CAMERAS)


def build_mj_model(
  task: str,
  solver_iterations: int = DEFAULT_SOLVER_ITERATIONS,
  ls_iterations: int = DEFAULT_LS_ITERATIONS,
  cameras: bool = True,
) -> mujoco.MjModel:
  """metaworld's XML via MjSpec + render cameras + the model changes of docs/METAWORLD.md."""
  spec = mujoco.MjSpec.from_file(xml_path(task))
  if cameras:
    _add_cameras(spec)
  spec.option.iterations = int(solver_iterations)
  spec.option.ls_iterations = int(ls_iterations)
  m = spec.compile()
  for i in range(m.neq):
    if m.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
      m.eq_data[i] = 0.0
      m.eq_data[i, :11] = WELD_EQ_DATA[:11]
  return m


def settle(m: mujoco.MjModel, task: str) -> tuple[mujoco.MjData, np.ndarray]:
  """-> (data, init_tcp). metaworld's final reset settle, natively: ``mj_resetData``, then
  ``_reset_hand`` (50 x
  (mocap at hand_init_pos, quat [1,0,1,0], ctrl [-1,1], 5 mj_step)), then the task's extra
  steps (box-close: 5). Uses the model as compiled (moved bodies at their XML positions)."""
  s = _tasks.spec(task)
  d = mujoco.MjData(m)
  mujoco.mj_resetData(m, d)
  for _ in range(50):
    d.mocap_pos[0] = s.hand_init_pos
    d.mocap_quat[0] = (1.0, 0.0, 1.0, 0.0)
    d.ctrl[:] = (-1.0, 1.0)
    for _ in range(5):
      mujoco.mj_step(m, d)
  # metaworld reads init_tcp right after the loop: site_xpos of the last mj_step's forward.
  tcp = (d.site("rightEndEffector").xpos + d.site("leftEndEffector").xpos) / 2
  for _ in range(s.extra_settle_steps):
    mujoco.mj_step(m, d)
  mujoco.mj_forward(m, d)
  return d, tcp.copy()


def _quat2mat(q):
  w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
  r = jnp.stack(
    [
      1 - 2 * (y * y + z * z),
      2 * (x * y - z * w),
      2 * (x * z + y * w),
      2 * (x * y + z * w),
      1 - 2 * (x * x + z * z),
      2 * (y * z - x * w),
      2 * (x * z - y * w),
      2 * (y * z + x * w),
      1 - 2 * (x * x + y * y),
    ],
    -1,
  )
  return r.reshape(q.shape[:-1] + (3, 3))


@dataclasses.dataclass
class TaskModel:
  """Host-side model of one task (built once per env)."""

  task: str
  mj_model: mujoco.MjModel
  mx: mjx.Model
  settled_qpos: np.ndarray  # (nq,) float64, after the settle
  settled_qvel: np.ndarray  # (nv,)
  settled_ctrl: np.ndarray  # (nu,)
  consts: dict  # numbers placement() reads
  moved_body_id: Optional[int]  # body whose pos changes per episode, or None
  static_geoms: np.ndarray  # geom ids MuJoCo-Warp poses only at make_data
  n_robot_dof: int = 9

  def model_in_axes(self):
    """vmap in_axes of the per-world model (body_pos batched) or None (shared model)."""
    if self.moved_body_id is None:
      return None
    axes = jax.tree.map(lambda _: None, self.mx)
    return axes.tree_replace({"body_pos": 0})

  def batched_model(self, body_pos: jax.Array) -> mjx.Model:
    """The Warp model with the moved body at ``body_pos`` (B, 3) per world."""
    if self.moved_body_id is None:
      return self.mx
    base = jnp.asarray(self.mj_model.body_pos, jnp.float32)
    bp = jnp.broadcast_to(base, (body_pos.shape[0],) + base.shape)
    return self.mx.tree_replace({"body_pos": bp.at[:, self.moved_body_id].set(body_pos)})

  def refresh_static_geoms(self, d: mjx.Data) -> mjx.Data:
    """Re-poses world-static geoms from body poses (ONE world's data).

    MuJoCo-Warp computes geom_xpos/xmat of geoms on world-welded bodies only in make_data
    (smooth.py ``_geom_local_to_global``); a per-world ``body_pos`` of such a body (drawer
    casing, window frame, box) must be pushed into the geoms by hand, for collisions and
    rendering. Body poses (xpos/xmat) themselves are recomputed by kinematics every step.
    """
    g = self.static_geoms
    if g.size == 0:
      return d
    m = self.mj_model
    gb = m.geom_bodyid[g]
    gpos = jnp.asarray(m.geom_pos[g], jnp.float32)
    gmat = _quat2mat(jnp.asarray(m.geom_quat[g], jnp.float32))
    xp, xm = d.xpos[gb], d.xmat[gb]
    return d.replace(
      geom_xpos=d.geom_xpos.at[g].set(xp + jnp.einsum("gij,gj->gi", xm, gpos)),
      geom_xmat=d.geom_xmat.at[g].set(jnp.einsum("gij,gjk->gik", xm, gmat)),
    )


def build(
  task: str,
  solver_iterations: int = DEFAULT_SOLVER_ITERATIONS,
  ls_iterations: int = DEFAULT_LS_ITERATIONS,
  cameras: bool = True,
) -> TaskModel:
  s = _tasks.spec(task)
  m = build_mj_model(task, solver_iterations, ls_iterations, cameras)
  d, init_tcp = settle(m, task)
  consts = {"init_tcp": init_tcp}
  if s.name == "box-close":
    consts["box_height"] = float(d.body("boxbody").xpos[2])
  if s.name == "push-wall":
    consts["puck_geom_z"] = float(d.geom("objGeom").xpos[2])
  if s.name == "hammer":
    consts["hammer_goal"] = np.array(d.site("goal").xpos)
  moved = None if s.moved_body is None else m.body(s.moved_body).id
  static = np.array([], np.int64)
  if moved is not None:
    # static geoms of the moved body's subtree (root of a world-welded subtree).
    sub = [b for b in range(m.nbody) if in_subtree(m, b, moved)]
    static = np.array(
      [
        g
        for g in range(m.ngeom)
        if m.geom_bodyid[g] in sub and m.body_weldid[m.geom_bodyid[g]] == 0
      ],
      np.int64,
    )
  mx = mjx.put_model(m, impl="warp")
  return TaskModel(
    task=s.name,
    mj_model=m,
    mx=mx,
    settled_qpos=d.qpos.copy(),
    settled_qvel=d.qvel.copy(),
    settled_ctrl=d.ctrl.copy(),
    consts=consts,
    moved_body_id=moved,
    static_geoms=static,
  )


def in_subtree(m: mujoco.MjModel, b: int, root: int) -> bool:
  """True if body ``b`` is ``root`` or below it (every body is below the world, 0)."""
  while b > 0:
    if b == root:
      return True
    b = m.body_parentid[b]
  return root == 0
