"""The six DeepMind Control Suite tasks: their MuJoCo Playground ports and pixel-benchmark settings.

Each :class:`Task` names the Playground environment that provides the model, the reset
distribution and the reward (``mujoco_playground.dm_control_suite``), the action repeat of the
pixel benchmarks (PlaNet / DrQ / CURL: 8 cartpole, 4 cheetah / reacher / ball_in_cup, 2 finger /
walker) and the MJX-Warp buffer sizes per world.
"""

from __future__ import annotations

import dataclasses
from typing import Dict

import mujoco
import numpy as np


@dataclasses.dataclass(frozen=True)
class Task:
  """One DMC task.

  Attributes:
    name: registry name after ``dmc/`` (``"cheetah-run"``).
    playground: ``mujoco_playground.dm_control_suite`` environment name.
    domain, task: dm_control's ``suite.load(domain, task)`` names (the tests' reference).
    action_repeat: control steps per env step in the pixel benchmarks.
    contacts_per_world: MJX-Warp contact slots per world (``naconmax = B x this``).
    njmax: MJX-Warp constraint rows per world.
    collision_free_start: dm_control resamples the start until it has no contact (finger,
      ball_in_cup); Playground's ports do not (see :func:`collision_free_starts`).
  """

  name: str
  playground: str
  domain: str
  task: str
  action_repeat: int
  contacts_per_world: int
  njmax: int
  collision_free_start: bool = False


TASKS: Dict[str, Task] = {
  t.name: t
  for t in (
    Task("cartpole-swingup", "CartpoleSwingup", "cartpole", "swingup", 8, 0, 2),
    Task("cheetah-run", "CheetahRun", "cheetah", "run", 4, 48, 100),
    Task("finger-spin", "FingerSpin", "finger", "spin", 2, 16, 50, collision_free_start=True),
    Task("walker-walk", "WalkerWalk", "walker", "walk", 2, 32, 100),
    # Playground's config gives reacher no constraint rows (njmax 0), which would let the wrist
    # pass its +-160 degree limit; one row per limited joint keeps dm_control's limit
    Task("reacher-easy", "ReacherEasy", "reacher", "easy", 4, 0, 2),
    Task("ball_in_cup-catch", "BallInCup", "ball_in_cup", "catch", 4, 16, 25, True),
  )
}


def task(name: str) -> Task:
  """The :class:`Task` called ``name``; a one-line ValueError listing the tasks otherwise."""
  if name not in TASKS:
    raise ValueError(f"unknown DMC task {name!r}; tasks: {', '.join(TASKS)}")
  return TASKS[name]


def load_playground(t: Task, num_envs: int, contacts_per_world: int, njmax: int):
  """The Playground env of ``t`` on MJX-Warp, its contact pool sized for ``num_envs`` worlds
  (Warp's pool is shared by the worlds of a batch, so ``naconmax`` is the batch total)."""
  from mujoco_playground import dm_control_suite

  overrides = {"impl": "warp", "naconmax": int(contacts_per_world) * int(num_envs)}
  overrides["njmax"] = int(njmax)
  if t.playground == "ReacherEasy":
    return _reacher_easy(dm_control_suite, overrides)
  return dm_control_suite.load(t.playground, config_overrides=overrides)


def _reacher_easy(dm_control_suite, overrides):
  """Playground 0.2.0's ``ReacherEasy``, built with a working MjSpec call.

  Its ``reacher._make_model`` picks ``spec.body`` over the removed ``spec.find_body`` by
  comparing version strings (``mujoco.__version__ >= "3.3.0"``), which is False for "3.17.0",
  so the port fails to construct with mujoco 3.17. This builds the same model (target geom
  radius 0.05, the easy task's) with ``spec.body`` and passes it to the port's class.
  """
  from mujoco_playground._src.dm_control_suite import reacher

  original = reacher._make_model

  def make_model(xml_path, target_size, assets):
    spec = mujoco.MjSpec.from_string(xml_path.read_text(), assets)
    spec.body("target").first_geom().size[0] = target_size
    return spec.compile()

  reacher._make_model = make_model
  try:
    return dm_control_suite.load("ReacherEasy", config_overrides=overrides)
  finally:
    reacher._make_model = original


def collision_free_starts(t: Task, m: mujoco.MjModel, n: int, seed: int = 0) -> np.ndarray:
  """``n`` start configurations qpos (n, nq) float32 drawn as dm_control's ``initialize_episode``
  draws them, rejecting every draw with a contact (``ncon > 0`` after ``mj_forward``).

  finger-spin: limited hinges uniform in their range, the unlimited spinner hinge uniform in
  [-pi, pi] (``randomizers.randomize_limited_and_rotational_joints``). ball_in_cup-catch: ball
  x ~ U(-0.2, 0.2), z ~ U(0.2, 0.5), the cup at rest. Sampled natively once per env (a table
  the env indexes per world and episode), because a per-world rejection loop would need a
  contact query inside the compiled reset.
  """
  rng = np.random.default_rng(seed)
  d = mujoco.MjData(m)
  out = np.zeros((n, m.nq), np.float32)
  got, tries = 0, 0
  while got < n:
    tries += 1
    if tries > 1000 * n:
      raise RuntimeError(f"{t.name}: no collision-free start found in {tries} draws")
    d.qpos[:] = m.qpos0
    d.qvel[:] = 0
    if t.domain == "finger":
      for j in range(m.njnt):
        lo, hi = m.jnt_range[j]
        limited = bool(m.jnt_limited[j])
        d.qpos[m.jnt_qposadr[j]] = rng.uniform(lo, hi) if limited else rng.uniform(-np.pi, np.pi)
    elif t.domain == "ball_in_cup":
      d.qpos[m.jnt_qposadr[m.joint("ball_x").id]] = rng.uniform(-0.2, 0.2)
      d.qpos[m.jnt_qposadr[m.joint("ball_z").id]] = rng.uniform(0.2, 0.5)
    else:
      raise ValueError(f"{t.name} has no collision-free start rule")
    mujoco.mj_forward(m, d)
    if d.ncon == 0:
      out[got] = d.qpos
      got += 1
  return out
