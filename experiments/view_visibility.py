"""What each camera sees of the task: object and gripper pixels per view along scripted episodes.

  python -m experiments.view_visibility --task peg-unplug-side --episodes 5 --size 64

A missing-view eval says which view a policy cannot do without; this says what each view shows.
metaworld's own scripted expert acts in the native env (C MuJoCo, ``envs.metaworld.native``);
after every step its state (joint positions and velocities, mocap pose, the body ``reset_model``
moved) is copied into the project's model of the task (``envs.metaworld.model.build_mj_model``,
which adds the paper's cameras) and ``mujoco.Renderer`` draws each view's geom segmentation at
``size`` x ``size`` pixels (the training renders' size before the crop), with no sites drawn, as
the batch renderer draws none (``envs/render/renderer.py``).

Per view, over all steps of all episodes (MT1 task vectors 0 .. episodes-1):
  object_px    mean fraction of the image covered by the task's object (the bodies with joints
               outside the robot: peg-unplug-side's plug, window-open's sliding pane, ...)
  gripper_px   mean fraction covered by the gripper (the subtree of metaworld's ``hand`` body)
  object_seen  fraction of steps with at least one object pixel
  gripper_seen fraction of steps with at least one gripper pixel
  object_travel  mean over episodes of the path, in pixels, of the object's pixel centroid
               across the image (steps where it is seen; a view that looks along the direction
               the object moves shows little of that motion)
  object_shift   mean over episodes of the distance, in pixels, between the object's first and
               last seen centroids (the net image motion of what the task moves)

Prints a markdown table; ``--out DIR`` also writes view_visibility.csv.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Dict, List, Optional

import numpy as np

COLUMNS = (
  "task",
  "view",
  "episodes",
  "steps",
  "success",
  "object_px",
  "gripper_px",
  "object_seen",
  "gripper_seen",
  "object_travel",
  "object_shift",
)


def _subtree(m, root: int) -> set:
  """Body ids of ``root`` and everything below it."""
  from envs.metaworld.model import in_subtree

  return {b for b in range(m.nbody) if in_subtree(m, b, root)}


def _robot_root(m) -> int:
  """The world's child whose subtree holds the ``hand`` body (the Sawyer arm)."""
  b = m.body("hand").id
  while int(m.body_parentid[b]) != 0:
    b = int(m.body_parentid[b])
  return b


def body_sets(m) -> Dict[str, set]:
  """``{"object": body ids, "gripper": body ids}`` of a Meta-World model.

  object: the subtrees of the bodies that have a joint and are not part of the robot (what
  the task moves); gripper: the subtree of ``hand``."""
  robot = _subtree(m, _robot_root(m))
  jointed = [b for b in range(1, m.nbody) if m.body_jntnum[b] > 0 and b not in robot]
  obj = set()
  for b in jointed:
    obj |= _subtree(m, b)
  return {"object": obj, "gripper": _subtree(m, m.body("hand").id)}


def copy_state(native_env, m, d, moved_body: Optional[str]) -> None:
  """The native env's physics state into ``(m, d)`` of the same task, then ``mj_forward``."""
  import mujoco

  nm, nd = native_env.model, native_env.data
  if moved_body is not None:
    m.body_pos[m.body(moved_body).id] = nm.body_pos[nm.body(moved_body).id]
  d.qpos[:] = nd.qpos
  d.qvel[:] = nd.qvel
  d.mocap_pos[:] = nd.mocap_pos
  d.mocap_quat[:] = nd.mocap_quat
  mujoco.mj_forward(m, d)


def measure(task: str, episodes: int, steps: int, size: int, seed: int = 0) -> List[dict]:
  """One row per view (the columns of :data:`COLUMNS`) for ``task``."""
  import mujoco

  from envs.metaworld import native
  from envs.metaworld import tasks as tasks_lib
  from envs.metaworld.env import VIEWS
  from envs.metaworld.model import build_mj_model

  spec = tasks_lib.spec(task)
  m = build_mj_model(task)
  d = mujoco.MjData(m)
  sets = body_sets(m)
  geom_in = {
    k: np.array([int(m.geom_bodyid[g]) in ids for g in range(m.ngeom)] + [False])
    for k, ids in sets.items()
  }
  ren = mujoco.Renderer(m, size, size)
  ren.enable_segmentation_rendering()
  opt = mujoco.MjvOption()
  opt.sitegroup[:] = 0
  keys = ("object_px", "gripper_px", "object_seen", "gripper_seen")
  sums = {v: dict.fromkeys(keys, 0.0) for v in VIEWS}
  travel = dict.fromkeys(VIEWS, 0.0)
  shift = dict.fromkeys(VIEWS, 0.0)
  pix_r, pix_c = np.mgrid[0:size, 0:size]
  n_steps, successes = 0, 0
  for ep in range(episodes):
    env = native.make_native(spec.mw_name, seed=seed, task_index=ep)
    policy = native.scripted_policy(spec.mw_name)
    obs, _ = env.reset()
    success = False
    first = dict.fromkeys(VIEWS)  # the object's first and latest pixel centroids per view
    last = dict.fromkeys(VIEWS)
    for _ in range(steps):
      obs, _, _, _, info = env.step(policy.get_action(obs))
      success = success or bool(info["success"])
      copy_state(env, m, d, spec.moved_body)
      for v in VIEWS:
        ren.update_scene(d, camera=v, scene_option=opt)
        seg = ren.render()
        gid = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
        masks = {k: in_k[gid] for k, in_k in geom_in.items()}  # gid -1: the trailing False
        for k, mask in masks.items():
          frac = float(mask.mean())
          sums[v][f"{k}_px"] += frac
          sums[v][f"{k}_seen"] += int(frac > 0)
        mask = masks["object"]
        if mask.any():
          c = np.array([pix_r[mask].mean(), pix_c[mask].mean()])
          if last[v] is not None:
            travel[v] += float(np.linalg.norm(c - last[v]))
          else:
            first[v] = c
          last[v] = c
      n_steps += 1
    successes += int(success)
    for v in VIEWS:
      if first[v] is not None:
        shift[v] += float(np.linalg.norm(last[v] - first[v]))
    env.close()
  ren.close()
  return [
    {
      "task": task,
      "view": v,
      "episodes": episodes,
      "steps": n_steps,
      "success": successes / episodes,
      **{k: s / n_steps for k, s in sums[v].items()},
      "object_travel": travel[v] / episodes,
      "object_shift": shift[v] / episodes,
    }
    for v in VIEWS
  ]


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(
    prog="python -m experiments.view_visibility",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  p.add_argument("--task", action="append", required=True, help="a Meta-World task (repeatable)")
  p.add_argument("--episodes", type=int, default=5, help="MT1 task vectors 0 .. N-1")
  p.add_argument("--steps", type=int, default=200, help="scripted steps per episode")
  p.add_argument("--size", type=int, default=64, help="render height = width, pixels")
  p.add_argument("--out", default=None, help="directory for view_visibility.csv")
  return p


def main(argv: Optional[List[str]] = None) -> int:
  p = build_parser()
  a = p.parse_args(argv)
  from envs.metaworld.tasks import TASKS

  bad = [t for t in a.task if t not in TASKS]
  if bad:
    p.exit(2, f"error: unknown task {bad[0]!r}; choose from {', '.join(TASKS)}\n")
  limits = (("episodes", a.episodes, 1, 50), ("steps", a.steps, 1, 500), ("size", a.size, 8, 1024))
  for name, v, lo, hi in limits:
    if not lo <= v <= hi:
      p.exit(2, f"error: --{name} {v} is out of range ({lo}..{hi})\n")
  from experiments import common

  rows = []
  for t in a.task:
    task_rows = measure(t, a.episodes, a.steps, a.size)
    print("\n".join(common.markdown_rows(task_rows, COLUMNS)), flush=True)
    rows += task_rows
  if a.out:
    print(
      f"wrote {common.write_rows_csv(rows, COLUMNS, os.path.join(a.out, 'view_visibility.csv'))}"
    )
  return 0


if __name__ == "__main__":
  sys.exit(main())
