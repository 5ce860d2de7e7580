"""Native (CPU, C MuJoCo) Meta-World v3 envs on mujoco 3.17, for parity tests and task export.

``from envs.metaworld.native import make_native, scripted_policy, task_rand_vecs``

metaworld 3.0.0 was written against mujoco 3.3, where a weld equality's ``eq_data`` row had
11 numbers. In mujoco 3.17 ``mjNEQDATA`` is 12 and ``SawyerMocapBase.reset_mocap_welds``
(called from every env's ``__init__``) fails with
``ValueError: could not broadcast input array from shape (11,) into shape (12,)``.
:func:`patch_metaworld` (applied on import of this module) replaces it with a version that
writes :data:`WELD_EQ_DATA`, the 12-wide row.

Weld ``eq_data`` layout in mujoco 3.17 (from ``include/mujoco/mjmodel.h`` ``mjNEQDATA 12``, the
weld rows in MJX ``_src/constraint.py:_efc_equality_weld`` and MuJoCo-Warp
``constraint.py`` / ``set_const.py``)::

    [0:3]   anchor       - anchor point in body2's frame (MJCF ``anchor``)
    [3:6]   relpose pos  - the same point in body1's frame (MJCF ``relpose[:3]``)
    [6:10]  relpose quat - relative orientation body1->body2, (w, x, y, z)
    [10]    torquescale  - scale of the rotational residual/Jacobian rows
    [11]    NEW: "compute relpose from qpos0" flag. The compiler sets it to 1 when the MJCF
            weld gives no ``relpose``; ``mj_setConst`` / MuJoCo-Warp ``set_const_0`` then
            overwrite [3:10] with the relative pose at qpos0 whenever it is != 0.

metaworld's original 11 numbers are ``[0,0,0, 0,0,0, -1,0,0,0, 5]`` (zero anchor, zero offset,
quaternion -1 = identity rotation, torquescale 5). We append ``0`` for slot 11 so that the explicit
relpose is kept (a later ``mj_setConst`` would otherwise replace it with the qpos0 pose, which is
what the XML-compiled default row holds: ``[..., 1.0, 1.0]``).

Other mujoco 3.17 facts that matter for parity (checked in the installed sources):
* gymnasium's ``MujocoEnv.get_body_com(name)`` returns ``data.body(name).xpos`` (the body FRAME
  origin, not ``xipos``) -- metaworld's ``get_body_com`` calls are ``xpos``.
* Task data: ``pickle.loads(task.data)`` is a dict with keys ``rand_vec`` (float64 ndarray),
  ``env_cls``, ``partially_observable`` (False for MT1) plus the ML1 kwargs.
"""

from __future__ import annotations

import pickle
from typing import Any

import metaworld
import metaworld.policies as _policies
import mujoco
import numpy as np
from metaworld.sawyer_xyz_env import SawyerMocapBase

from envs.metaworld.rewards import TASKS  # noqa: F401 (re-exported: the six MFSC tasks, one list)

#: The weld ``eq_data`` row metaworld intends, widened to mujoco 3.17's 12 slots (see module doc).
WELD_EQ_DATA = np.array(
  [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0, 0.0], dtype=np.float64
)


def weld_eq_data(width: int) -> np.ndarray:
  """The metaworld weld row for an ``eq_data`` of ``width`` columns (11: old mujoco, 12: 3.17)."""
  if width < 11:
    raise ValueError(f"unexpected eq_data width {width}")
  n = min(width, WELD_EQ_DATA.size)
  row = np.zeros(width)
  row[:n] = WELD_EQ_DATA[:n]
  return row


def _reset_mocap_welds(self) -> None:
  """Replacement for ``SawyerMocapBase.reset_mocap_welds`` that writes the full-width row."""
  m = self.model
  if m.nmocap > 0 and m.eq_data is not None:
    row = weld_eq_data(m.eq_data.shape[1])
    for i in range(m.eq_data.shape[0]):
      if m.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
        m.eq_data[i] = row


def patch_metaworld() -> None:
  """Monkeypatch metaworld 3.0.0 for mujoco >= 3.x with 12-wide eq_data (idempotent)."""
  SawyerMocapBase.reset_mocap_welds = _reset_mocap_welds


patch_metaworld()


def benchmark(task: str, seed: int = 0) -> metaworld.MT1:
  """``metaworld.MT1(task, seed)`` (builds 1 env and resets it 50x to draw the task vectors)."""
  return metaworld.MT1(task, seed=seed)


_MT1_CACHE: dict[tuple[str, int], metaworld.MT1] = {}


def _mt1(task: str, seed: int) -> metaworld.MT1:
  key = (task, seed)
  if key not in _MT1_CACHE:
    _MT1_CACHE[key] = benchmark(task, seed)
  return _MT1_CACHE[key]


def make_native(task: str, seed: int = 0, task_index: int = 0):
  """A native metaworld v3 env (goal visible, MT1 style) with MT1 task ``task_index`` set.

  The env is the raw ``SawyerXYZEnv`` subclass (no gymnasium wrappers, so
  ``env.unwrapped is env``); call ``env.reset()`` before stepping. ``reward_function_version``
  is the v3 default ("v2"). ``max_path_length`` is 500 (``step`` raises past it).
  """
  mt1 = _mt1(task, seed)
  env = mt1.train_classes[task]()
  env.set_task(mt1.train_tasks[task_index])
  env.seed(seed)
  return env


def task_rand_vecs(task: str, seed: int = 0) -> np.ndarray:
  """The 50 MT1 task vectors, float64 ``(50, k)``: ``pickle.loads(t.data)["rand_vec"]``.

  k per task: box-close 6 (obj xyz, goal xyz), push-wall 6 (obj xyz, goal xyz),
  drawer-close 3, hammer 3, peg-unplug-side 3 (box pos), window-open 3 (window pos).
  """
  mt1 = _mt1(task, seed)
  return np.stack(
    [np.asarray(pickle.loads(t.data)["rand_vec"], np.float64) for t in mt1.train_tasks]
  )


def task_data(task: str, seed: int = 0, task_index: int = 0) -> dict[str, Any]:
  """The decoded task dict (keys: rand_vec, env_cls, partially_observable, ...)."""
  return pickle.loads(_mt1(task, seed).train_tasks[task_index].data)


def scripted_policy(task: str):
  """metaworld's scripted expert for ``task``: ``policy.get_action(obs) -> float32 (4,)``."""
  return _policies.ENV_POLICY_MAP[task]()


def native_consts(task: str, env) -> dict[str, np.ndarray]:
  """Per-episode constants as metaworld stores them after ``env.reset()`` (float64 arrays).

  Keys follow ``envs.metaworld.rewards.episode_consts``; read right after ``reset``.
  """
  u = env.unwrapped
  c = {
    "target_pos": np.array(u._target_pos, np.float64),
    "obj_init_pos": np.array(u.obj_init_pos, np.float64),
    "init_tcp": np.array(u.init_tcp, np.float64),
    "init_left_pad": np.array(u.init_left_pad, np.float64),
    "init_right_pad": np.array(u.init_right_pad, np.float64),
  }
  if task == "window-open-v3":
    c["window_handle_pos_init"] = np.array(u.window_handle_pos_init, np.float64)
  return c
