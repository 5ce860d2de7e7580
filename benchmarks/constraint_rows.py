"""Tail of the constraint-row count (``nefc``) under non-expert actions: native vs MJX-Warp.

Why: MJX-Warp drops constraint rows past ``njmax`` (and prints "nefc overflow"), which changes
the physics. ``njmax`` was first sized from scripted experts; training policies go where experts
never do. This measures how many rows worlds ask for under three action distributions:

- ``random``: N(0, 1) per step, clipped to +-1 (the initial policy's std-1 Gaussian);
- ``drifting``: a per-episode mean ~ U(-1, 1)^4 plus N(0, 0.5) noise;
- ``pushing``: a per-episode mean of magnitude U(0.5, 1) and random sign plus N(0, 0.1) noise:
  the hand keeps pressing one way (into the table, the object, its mocap bounds).

Native metaworld (C MuJoCo) records every physics substep; MJX-Warp (one batched env, one
compiled scan per episode) the last substep of each control step (its ``max_nefc`` metric),
and which of MJX-Warp's dropping overflow flags each world raised in any substep (its
``max_dropped`` bits, counted per (control step, world) sample by flag name).
Each prints one JSON line: maximum, 99.9th percentile, and how many samples exceed 96 / 160 /
the env's ``njmax``.

    python -m benchmarks.constraint_rows --task drawer-close --policy pushing \
        --native-episodes 600 --warp-worlds 16 --warp-episodes 6
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import core
from envs.metaworld.env import MetaWorldEnv
from envs.metaworld.native import make_native

POLICIES = ("random", "drifting", "pushing")


def episode_actions(policy: str, rng, worlds: int, steps: int) -> np.ndarray:
  """(steps, worlds, 4) float32 actions in [-1, 1] for one episode of each world."""
  if policy == "random":
    mean, std = np.zeros((worlds, 4)), 1.0
  elif policy == "drifting":
    mean, std = rng.uniform(-1.0, 1.0, (worlds, 4)), 0.5
  elif policy == "pushing":
    mean = rng.choice([-1.0, 1.0], (worlds, 4)) * rng.uniform(0.5, 1.0, (worlds, 4))
    std = 0.1
  else:
    raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
  a = mean[None] + std * rng.standard_normal((steps, worlds, 4))
  return np.clip(a, -1.0, 1.0).astype(np.float32)


def summary(hist: np.ndarray, njmax: int | None, **extra) -> dict:
  """Statistics of a histogram of row counts (index = nefc)."""
  total = int(hist.sum())
  nz = np.nonzero(hist)[0]
  out = dict(
    extra,
    samples=total,
    max=int(nz.max()) if nz.size else 0,
    p999=int(np.searchsorted(np.cumsum(hist), 0.999 * total)),
    over96=int(hist[97:].sum()),
    over160=int(hist[161:].sum()),
  )
  if njmax is not None:
    out.update(njmax=njmax, over_njmax=int(hist[njmax + 1 :].sum()))
  return out


def run_native(task: str, policy: str, episodes: int, steps: int, seed: int) -> dict:
  rng = np.random.default_rng(seed)
  hist = np.zeros(4096, np.int64)
  t0 = time.perf_counter()
  for ep in range(episodes):
    env = make_native(task + "-v3", seed=0, task_index=ep % 50)
    rows = []

    def substeps(ctrl, n_frames, env=env, rows=rows):  # gymnasium's mj_step(nstep=n), one by one
      env.data.ctrl[:] = ctrl
      for _ in range(n_frames):
        mujoco.mj_step(env.model, env.data)
        rows.append(env.data.nefc)

    env._step_mujoco_simulation = substeps
    env.reset()
    rows.clear()  # the reset's settling steps are not the policy's
    for a in episode_actions(policy, rng, 1, steps)[:, 0]:
      env.step(a)
    np.add.at(hist, np.minimum(rows, hist.size - 1), 1)
  return summary(
    hist,
    None,
    backend="native (every substep)",
    task=task,
    policy=policy,
    episodes=episodes,
    seconds=round(time.perf_counter() - t0),
  )


def run_warp(task: str, policy: str, worlds: int, episodes: int, steps: int, seed: int) -> dict:
  env = MetaWorldEnv(task, worlds, render=False, episode_length=steps)

  @jax.jit
  def episode(s, actions):
    """One episode of (steps, worlds, 4) actions -> (state, (steps, worlds) rows per step)."""

    def body(s, a):
      s = env.step(s, a)  # this step's physics, before the episode-end reset
      return s, (s.metrics["max_nefc"], s.metrics["max_dropped"])

    return jax.lax.scan(body, s, actions)

  rng = np.random.default_rng(seed)
  s = jax.jit(env.reset)(jax.random.PRNGKey(seed))
  hist = np.zeros(4096, np.int64)
  dropped: dict = {}  # flag name -> (control step, world) samples that raised it
  t0 = time.perf_counter()
  for ep in range(episodes):
    s, (rows, bits) = episode(s, jnp.asarray(episode_actions(policy, rng, worlds, steps)))
    np.add.at(hist, np.minimum(np.asarray(rows).astype(np.int64), hist.size - 1), 1)
    for value, count in zip(*np.unique(np.asarray(bits).astype(np.int64), return_counts=True)):
      for name in core.overflow_names(value):
        dropped[name] = dropped.get(name, 0) + int(count)
    print(
      f"  warp episode {ep + 1}/{episodes}: max so far {int(np.nonzero(hist)[0].max())}, "
      f"dropping flags {dropped or 'none'}",
      flush=True,
    )
  return summary(
    hist,
    env.njmax,
    dropped=dropped,
    backend=f"mjx-warp ({jax.devices()[0].platform}, last substep; flags: every substep)",
    task=task,
    policy=policy,
    worlds=worlds,
    episodes=episodes,
    seconds=round(time.perf_counter() - t0),
  )


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--task", default="drawer-close")
  p.add_argument("--policy", choices=POLICIES, default="pushing")
  p.add_argument("--steps", type=int, default=500, help="control steps per episode")
  p.add_argument("--native-episodes", type=int, default=100, help="0 skips native")
  p.add_argument("--warp-worlds", type=int, default=16)
  p.add_argument("--warp-episodes", type=int, default=2, help="0 skips MJX-Warp")
  p.add_argument("--seed", type=int, default=0)
  a = p.parse_args(argv)
  if a.native_episodes:
    print(json.dumps(run_native(a.task, a.policy, a.native_episodes, a.steps, a.seed)), flush=True)
  if a.warp_episodes:
    print(
      json.dumps(run_warp(a.task, a.policy, a.warp_worlds, a.warp_episodes, a.steps, a.seed)),
      flush=True,
    )


if __name__ == "__main__":
  main()
