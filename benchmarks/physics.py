"""Physics throughput: MJX-Warp batched Meta-World env vs native metaworld, same run.

Counts env-steps/s (one env-step = 5 physics substeps + kinematics + obs/reward/auto-reset):

* ``mjx``: ``jax.jit(lax.scan(env.step))`` with ``render=False`` over ``--steps`` steps, after a
  warm-up call (compile), for each ``--num-envs``;
* ``native``: metaworld's own env (C MuJoCo + metaworld's Python obs/reward), one process;
* ``native_physics``: the same 5 x ``mj_step`` + mocap/ctrl writes on the MjModel, no Python
  env (the floor of what CPU MuJoCo can do per core);
* ``pool``: ``--pool`` processes (default: all cores) each stepping its own native metaworld env.

Usage: ``python -m benchmarks.physics [--tasks drawer-close ...] [--num-envs 1024 4096]
[--steps 100] [--out results.json]``. Defaults: GPU 1024 4096 worlds x 100 steps; CPU 2 8 x 5.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import time

import jax
import mujoco
import numpy as np

from envs.metaworld.env import MetaWorldEnv
from envs.metaworld.native import make_native  # metaworld 3.0.0 + mujoco 3.17 patch
from envs.metaworld.tasks import TASKS  # the paper's six (jax + numpy only)


def _native_env(task: str, seed: int = 0):
  env = make_native(task + "-v3", seed=seed, task_index=seed % 50)
  env.reset()
  return env


def native_steps_per_s(task: str, steps: int, seed: int = 0) -> float:
  env = _native_env(task, seed)
  rng = np.random.default_rng(seed)
  acts = rng.uniform(-1, 1, (steps, 4)).astype(np.float32)
  t = time.perf_counter()
  n = 0
  for k in range(steps):
    if env.curr_path_length >= env.max_path_length:
      env.reset()
    env.step(acts[k])
    n += 1
  return n / (time.perf_counter() - t)


def native_physics_steps_per_s(task: str, steps: int) -> float:
  env = _native_env(task)
  m, d = env.model, env.data
  rng = np.random.default_rng(0)
  acts = rng.uniform(-1, 1, (steps, 4))
  lo, hi = env.mocap_low, env.mocap_high
  t = time.perf_counter()
  for k in range(steps):
    a = acts[k]
    d.mocap_pos[0] = np.clip(d.mocap_pos[0] + 0.01 * a[:3], lo, hi)
    d.mocap_quat[0] = (1, 0, 1, 0)
    d.ctrl[:] = (a[3], -a[3])
    for _ in range(5):
      mujoco.mj_step(m, d)
    mujoco.mj_forward(m, d)
  return steps / (time.perf_counter() - t)


def _pool_worker(args):
  task, steps, seed = args
  return native_steps_per_s(task, steps, seed)


def pool_steps_per_s(task: str, steps: int, procs: int) -> float:
  ctx = mp.get_context("spawn")
  with ctx.Pool(procs) as pool:
    pool.map(_pool_worker, [(task, 10, i) for i in range(procs)])  # warm (imports, model load)
    t = time.perf_counter()
    pool.map(_pool_worker, [(task, steps, i) for i in range(procs)])
    dt = time.perf_counter() - t
  return procs * steps / dt


def mjx_steps_per_s(task: str, num_envs: int, steps: int, solver_iterations=None) -> dict:
  kw = (
    {}
    if solver_iterations is None
    else dict(solver_iterations=solver_iterations, ls_iterations=solver_iterations)
  )
  t0 = time.perf_counter()
  env = MetaWorldEnv(task, num_envs, render=False, **kw)
  build_s = time.perf_counter() - t0

  @jax.jit
  def run(state, key):
    def body(s, k):
      a = jax.random.uniform(k, (num_envs, 4), minval=-1.0, maxval=1.0)
      s = env.step(s, a)
      return s, s.reward.mean()

    return jax.lax.scan(body, state, jax.random.split(key, steps))

  state = jax.jit(env.reset)(jax.random.PRNGKey(0))
  t0 = time.perf_counter()
  state, _ = jax.block_until_ready(run(state, jax.random.PRNGKey(1)))
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  state, _ = jax.block_until_ready(run(state, jax.random.PRNGKey(2)))
  dt = time.perf_counter() - t0
  nacon = np.asarray(state.data._impl.nacon).max() if hasattr(state.data._impl, "nacon") else -1
  return dict(
    steps_per_s=num_envs * steps / dt,
    seconds=dt,
    compile_plus_first_s=compile_s,
    build_s=build_s,
    nacon_last=int(nacon),
    naconmax=env.contacts_per_world * num_envs,
    njmax=env.njmax,
  )


def main(argv=None):
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  gpu = jax.default_backend() == "gpu"
  p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
  p.add_argument("--num-envs", nargs="+", type=int, default=[1024, 4096] if gpu else [2, 8])
  p.add_argument("--steps", type=int, default=100 if gpu else 5, help="scan length (timed)")
  p.add_argument("--native-steps", type=int, default=2000)
  p.add_argument("--pool", type=int, default=os.cpu_count(), help="processes (0: skip)")
  p.add_argument("--solver-iterations", type=int, default=None)
  p.add_argument("--out", default=None, help="write results as JSON")
  a = p.parse_args(argv)

  dev = jax.devices()[0]
  device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
  print(f"device {device}; host {platform.node()} cores {os.cpu_count()}; jax {jax.__version__}")
  results = dict(device=device, cores=os.cpu_count(), steps=a.steps, tasks={})
  for task in a.tasks:
    r = {}
    r["native"] = native_steps_per_s(task, a.native_steps)
    r["native_physics"] = native_physics_steps_per_s(task, a.native_steps)
    r["pool"] = pool_steps_per_s(task, a.native_steps, a.pool) if a.pool else None
    r["mjx"] = {}
    for n in a.num_envs:
      r["mjx"][n] = mjx_steps_per_s(task, n, a.steps, a.solver_iterations)
    results["tasks"][task] = r
    pool = f"{r['pool']:.0f}" if r["pool"] else "-"
    print(
      f"{task:16s} native {r['native']:8.0f}/s  native_physics {r['native_physics']:8.0f}/s  "
      f"pool({a.pool}) {pool}/s"
    )
    for n, m in r["mjx"].items():
      ratio_pool = f"{m['steps_per_s'] / r['pool']:.3g}" if r["pool"] else "-"
      x_native = m["steps_per_s"] / r["native"]
      print(
        f"{'':16s} mjx B={n:5d} {m['steps_per_s']:10.1f}/s  x native {x_native:.3g}"
        f"  x pool {ratio_pool}  (compile+first {m['compile_plus_first_s']:.0f}s, "
        f"nacon {m['nacon_last']}/{m['naconmax']})",
        flush=True,
      )
    if a.out:  # after every task: a run cut short by a time limit keeps what it measured
      with open(a.out, "w") as f:
        json.dump(results, f, indent=1)
  return results


if __name__ == "__main__":
  main()
