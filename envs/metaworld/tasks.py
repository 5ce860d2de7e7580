"""Per-task facts of the six MFSC Meta-World tasks (metaworld v3 classes) and their reset placement.

Everything here is read from (or checked against) the installed metaworld 3.0.0 sources:
``metaworld/envs/sawyer_<task>_v3.py`` (``__init__``: hand/mocap limits, ``hand_init_pos``,
``_random_reset_space``; ``reset_model``: placement) and ``metaworld/__init__.py``
(``_make_tasks``: the 50 MT1 task vectors).

``placement`` is the jax port of each ``reset_model`` after the hand settle: it maps one world's
task vector ``rand_vec`` to joint positions/velocities of the objects, the position of the one
world-fixed body metaworld moves (``model.body(...).pos = ...``), the goal ``target_pos`` and
metaworld's ``obj_init_pos``. Differences from metaworld are listed in docs/METAWORLD.md.
"""

from __future__ import annotations

import dataclasses
import functools
import pickle
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

#: The tasks of the paper, by our short name.
TASKS = ("box-close", "drawer-close", "hammer", "peg-unplug-side", "push-wall", "window-open")


@dataclasses.dataclass(frozen=True)
class TaskSpec:
  """Static facts of one task.

  Attributes:
    name: short name ("drawer-close"); ``mw_name`` is metaworld's ("drawer-close-v3").
    xml: file name under ``metaworld/assets/sawyer_xyz``.
    hand_init_pos: mocap target of the reset settle.
    mocap_low, mocap_high: clip box of the mocap position (= metaworld hand_low/high).
    rand_low, rand_high: ``_random_reset_space`` (uniform task sampling).
    min_xy_dist: rejection threshold of ``reset_model``'s while loop on
      ``|rand_vec[:2] - rand_vec[3:5]|`` (None: no rejection).
    moved_body: world-fixed body whose ``pos`` reset_model overwrites (None: none).
    extra_settle_steps: physics steps reset_model runs after the settle (box-close: 5).
    njmax: MJX-Warp's constraint rows per world, sized from measured peaks (docs/METAWORLD.md);
      the env sizes the contact pool from it.
  """

  name: str
  xml: str
  hand_init_pos: tuple
  rand_low: tuple
  rand_high: tuple
  min_xy_dist: Optional[float] = None
  moved_body: Optional[str] = None
  extra_settle_steps: int = 0
  mocap_low: tuple = (-0.5, 0.40, 0.05)
  mocap_high: tuple = (0.5, 1.0, 0.5)
  njmax: int = 256

  @property
  def mw_name(self) -> str:
    return self.name + "-v3"


SPECS = {
  "drawer-close": TaskSpec(
    "drawer-close",
    "sawyer_drawer.xml",
    (0.0, 0.6, 0.2),
    (-0.1, 0.9, 0.0),
    (0.1, 0.9, 0.0),
    moved_body="drawer",
    njmax=256,
  ),
  "window-open": TaskSpec(
    "window-open",
    "sawyer_window_horizontal.xml",
    (0.0, 0.4, 0.2),
    (-0.1, 0.7, 0.16),
    (0.1, 0.9, 0.16),
    moved_body="window",
    njmax=256,
  ),
  "box-close": TaskSpec(
    "box-close",
    "sawyer_box.xml",
    (0.0, 0.6, 0.2),
    (-0.05, 0.5, 0.02, -0.1, 0.7, 0.133),
    (0.05, 0.55, 0.02, 0.1, 0.8, 0.133),
    min_xy_dist=0.25,
    moved_body="boxbody",
    extra_settle_steps=5,
    njmax=768,
  ),
  "hammer": TaskSpec(
    "hammer",
    "sawyer_hammer.xml",
    (0.0, 0.4, 0.2),
    (-0.1, 0.4, 0.0),
    (0.1, 0.5, 0.0),
    njmax=400,
  ),
  "peg-unplug-side": TaskSpec(
    "peg-unplug-side",
    "sawyer_peg_unplug_side.xml",
    (0.0, 0.6, 0.2),
    (-0.25, 0.6, -0.001),
    (-0.15, 0.8, 0.001),
    moved_body="box",
    njmax=384,
  ),
  "push-wall": TaskSpec(
    "push-wall",
    "sawyer_push_wall_v3.xml",
    (0.0, 0.6, 0.2),
    (-0.05, 0.6, 0.015, -0.05, 0.85, 0.01),
    (0.05, 0.65, 0.015, 0.05, 0.9, 0.02),
    min_xy_dist=0.15,
    njmax=320,
  ),
}


def spec(task: str) -> TaskSpec:
  """The :class:`TaskSpec` of ``task`` (short name, "-v3" suffix accepted)."""
  name = task[:-3] if task.endswith("-v3") else task
  if name not in SPECS:
    raise ValueError(f"unknown Meta-World task {task!r}; valid: {', '.join(TASKS)}")
  return SPECS[name]


# ---------------------------------------------------------------------------- MT1 task vectors
def _patch_metaworld() -> None:
  """metaworld 3.0.0 writes an 11-wide weld eq_data row; mujoco 3.17 has 12 columns.

  Same fix as envs/metaworld/native.py (which imports metaworld on import): write metaworld's row
  ``[0,0,0, 0,0,0, -1,0,0,0, 5]`` plus ``0`` in slot 11 (keep the explicit relpose).
  """
  # Imported here, not at the top: the env registry imports this module (task names) and
  # must not import mujoco or metaworld; model.py imports this module (a cycle otherwise).
  import mujoco
  from metaworld.sawyer_xyz_env import SawyerMocapBase

  from envs.metaworld.model import WELD_EQ_DATA

  def reset_mocap_welds(self):
    m = self.model
    if m.nmocap > 0 and m.eq_data is not None:
      for i in range(m.neq):
        if m.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
          m.eq_data[i] = 0.0
          m.eq_data[i, :11] = WELD_EQ_DATA[:11]

  SawyerMocapBase.reset_mocap_welds = reset_mocap_welds


@functools.lru_cache(maxsize=None)
def mt1_rand_vecs(task: str, seed: int = 0) -> np.ndarray:
  """The 50 fixed task vectors of ``metaworld.MT1(<task>-v3, seed)``, float64 ``(50, k)``.

  Runs metaworld's own ``_make_tasks`` (one native env, 50 resets, ~1 s).
  """
  import metaworld  # not at the top: the env registry imports this module

  _patch_metaworld()
  mw = spec(task).mw_name
  mt1 = metaworld.MT1(mw, seed=seed)
  return np.stack(
    [np.asarray(pickle.loads(t.data)["rand_vec"], np.float64) for t in mt1.train_tasks]
  )


def sample_uniform(task: str, key: jax.Array) -> jax.Array:
  """One task vector uniform in ``_random_reset_space``, with metaworld's rejection loop."""
  s = spec(task)
  lo, hi = jnp.asarray(s.rand_low, jnp.float32), jnp.asarray(s.rand_high, jnp.float32)

  def draw(k):
    return jax.random.uniform(k, lo.shape, jnp.float32, lo, hi)

  if s.min_xy_dist is None:
    return draw(key)

  def bad(carry):
    _, rv = carry
    return jnp.linalg.norm(rv[:2] - rv[3:5]) < s.min_xy_dist

  def body(carry):
    k, _ = carry
    k, sub = jax.random.split(k)
    return k, draw(sub)

  k, sub = jax.random.split(key)
  return jax.lax.while_loop(bad, body, (k, draw(sub)))[1]


# ---------------------------------------------------------------------------- placement
def placement(task: str, rv: jax.Array, settled_qpos: jax.Array, consts: dict):
  """jax port of ``reset_model`` after the settle, for ONE world.

  Args:
    rv: the task vector (k,).
    settled_qpos: (nq,) qpos after the hand settle (robot AND objects as they settled).
    consts: static per-model numbers (``model.settled_consts``): "box_height",
      "puck_geom_z", "hammer_goal".

  Returns:
    dict with ``qpos`` (nq,), ``body_pos`` (3,) of ``moved_body`` or None,
    ``target_pos`` (3,), ``obj_init_pos`` (3,) or None when it must be read after forward
    (drawer-close: drawer handle; peg-unplug-side: site pegEnd).
  """
  name = spec(task).name
  q = settled_qpos
  f = lambda *x: jnp.asarray(x, jnp.float32)
  if name == "drawer-close":
    return dict(
      qpos=q.at[9].set(-0.15), body_pos=rv, target_pos=rv + f(0.0, -0.16, 0.09), obj_init_pos=None
    )
  if name == "window-open":
    return dict(
      qpos=q.at[9].set(0.0), body_pos=rv, target_pos=rv + f(0.2, 0.0, 0.0), obj_init_pos=rv
    )
  if name == "box-close":
    obj = jnp.stack([rv[0], rv[1], jnp.float32(0.02)])
    target = rv[3:6]
    body = jnp.stack([target[0], target[1], jnp.float32(consts["box_height"])])
    return dict(qpos=q.at[9:12].set(obj), body_pos=body, target_pos=target, obj_init_pos=obj)
  if name == "hammer":
    return dict(
      qpos=q.at[9:12].set(rv),
      body_pos=None,
      target_pos=jnp.asarray(consts["hammer_goal"], jnp.float32),
      obj_init_pos=rv,
    )
  if name == "peg-unplug-side":
    plug = rv + f(0.044, 0.0, 0.131)
    qpos = q.at[9:12].set(plug).at[12:16].set(f(1.0, 0.0, 0.0, 0.0))
    return dict(qpos=qpos, body_pos=rv, target_pos=plug + f(0.15, 0.0, 0.0), obj_init_pos=None)
  if name == "push-wall":
    z = jnp.float32(consts["puck_geom_z"])
    obj = jnp.stack([rv[0], rv[1], z])
    return dict(
      qpos=q.at[9:12].set(obj),
      body_pos=None,
      target_pos=jnp.stack([rv[3], rv[4], z]),
      obj_init_pos=obj,
    )
  raise ValueError(task)
