"""Physics throughput: MJX-Warp batched Meta-World env vs native metaworld, same run.

Counts env-steps/s (one env-step = 5 physics substeps + kinematics + obs/reward/auto-reset).
Every figure is ``--repeats`` timed runs after a warm-up, reported as median and min-max; no
timed region holds env construction, compilation or a rollout's recording.

* ``mjx``: ``jax.jit(lax.scan(env.step))`` with ``render=False`` over ``--steps`` steps, for each
  ``--num-envs``, under two action sources: ``random`` (uniform in [-1, 1]^4: the arm flails,
  few contacts) and ``contact`` (:func:`contact_policy`, a reach-grasp-carry controller in jnp
  on the state observation, run closed loop inside the scan: the gripper touches and pushes the
  task's object). Contacts per world-step (MJX-Warp's ``nacon``) are reported for both;
* ``native``: metaworld's own env (C MuJoCo + metaworld's Python obs/reward), one process, under
  ``random`` actions and ``scripted``: metaworld's expert for the task, recorded once
  (``benchmarks.conventional.record_rollout``) and replayed open loop, which retraces the
  recording (contacts and all) since the env resets identically;
* ``native_physics``: the same 5 x ``mj_step`` + mocap/ctrl writes on the MjModel, no Python env
  (the floor of what CPU MuJoCo can do per core), random actions;
* ``pool``: the conventional vectorised env (``benchmarks.conventional`` physics mode: N spawn
  worker processes, each stepping ``--envs-per-worker`` native envs), swept over
  ``--workers``, random and scripted actions; ``pool_best``: its best N.

Usage: ``python -m benchmarks.physics [--tasks drawer-close ...] [--num-envs 1024 4096]
[--steps 100] [--workers 1,2,4,8,16] [--out results.json]``. Defaults: GPU 1024 4096 worlds x
100 steps, workers 1..16; CPU 2 8 x 5, workers 1,2. ``--num-envs 0`` skips MJX, ``--workers 0``
the pool.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import time
import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from benchmarks import conventional
from envs.metaworld.env import MetaWorldEnv
from envs.metaworld.tasks import TASKS  # the paper's six (jax + numpy only)

MJX_ACTIONS = ("random", "contact")
NATIVE_ACTIONS = conventional.POLICIES  # random, scripted


def spread(xs) -> dict:
  """{"median", "min", "max", "n"} of a list of numbers."""
  xs = list(xs)
  return {"median": statistics.median(xs), "min": min(xs), "max": max(xs), "n": len(xs)}


def timed_repeats(fn, repeats: int, warmup: int = 1) -> list:
  """Seconds of each of ``repeats`` calls of ``fn()`` after ``warmup`` untimed ones."""
  for _ in range(warmup):
    fn()
  out = []
  for _ in range(repeats):
    t = time.perf_counter()
    fn()
    out.append(time.perf_counter() - t)
  return out


def native_steps_per_s(
  task: str, steps: int, repeats: int = 5, actions: np.ndarray = None, seed: int = 0
) -> dict:
  """One native env (``MetaWorldFactory(task)(0)``, built and reset outside the timer) stepped
  ``steps`` times per repeat with ``actions`` (T, 4) (default uniform random), row ``k % T`` at
  the episode's step k (time-limit resets every 200 steps, inside the timer as in training).

  Returns spread of env-steps/s plus ``ncon_per_step`` over the timed steps."""
  env = conventional.MetaWorldFactory(task, seed, rig=False)(0)
  env.reset()
  if actions is None:
    actions = np.random.default_rng(seed).uniform(-1, 1, (conventional.EPISODE_LENGTH, 4))
  actions = np.clip(np.asarray(actions, np.float32), -1, 1)
  T = actions.shape[0]
  state = {"t": 0, "ncon": 0, "n": 0}

  def run():
    for _ in range(steps):
      env.step(actions[state["t"] % T])
      state["t"] += 1
      state["ncon"] += env.data.ncon
      state["n"] += 1
      if state["t"] >= conventional.EPISODE_LENGTH:
        env.reset()
        state["t"] = 0

  with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    run()  # warm-up
    state["ncon"] = state["n"] = 0
    ts = timed_repeats(run, repeats, warmup=0)
  out = spread(steps / t for t in ts)
  out["ncon_per_step"] = state["ncon"] / max(state["n"], 1)
  return out


def native_physics_steps_per_s(task: str, steps: int, repeats: int = 5) -> dict:
  """5 x ``mj_step`` + ``mj_forward`` per env-step on the native env's MjModel, random
  mocap/ctrl writes, no Python env: spread of env-steps/s."""
  env = conventional.MetaWorldFactory(task, rig=False)(0)
  env.reset()
  m, d = env.model, env.data
  acts = np.random.default_rng(0).uniform(-1, 1, (steps, 4))
  lo, hi = env.mocap_low, env.mocap_high

  def run():
    for k in range(steps):
      a = acts[k]
      d.mocap_pos[0] = np.clip(d.mocap_pos[0] + 0.01 * a[:3], lo, hi)
      d.mocap_quat[0] = (1, 0, 1, 0)
      d.ctrl[:] = (a[3], -a[3])
      for _ in range(5):
        mujoco.mj_step(m, d)
      mujoco.mj_forward(m, d)

  return spread(steps / t for t in timed_repeats(run, repeats))


def contact_policy(obs_state: jax.Array) -> jax.Array:
  """A reach-grasp-carry controller on metaworld's 39-d state observation (B, 39) -> (B, 4).

  Reads the hand (obs[:, 0:3]), the first object (obs[:, 4:7]) and the goal (obs[:, 36:39]):
  moves above the object (2 cm in x-y), descends to it with the gripper open, then closes the
  gripper and moves the hand toward the goal, so the fingers stay on the object. The mocap
  action is 10 x the position error, clipped to [-1, 1] (1 = 1 cm per env step)."""
  hand, obj, goal = obs_state[:, 0:3], obs_state[:, 4:7], obs_state[:, 36:39]
  far_xy = jnp.linalg.norm(hand[:, :2] - obj[:, :2], axis=-1) > 0.02
  high = hand[:, 2] - obj[:, 2] > 0.03
  above = jnp.concatenate([obj[:, :2], hand[:, 2:3]], axis=-1)
  target = jnp.where(far_xy[:, None], above, jnp.where(high[:, None], obj, goal))
  grip = jnp.where(far_xy | high, -1.0, 1.0)
  return jnp.concatenate([jnp.clip(10.0 * (target - hand), -1, 1), grip[:, None]], axis=-1)


def mjx_steps_per_s(
  task: str,
  num_envs: int,
  steps: int,
  repeats: int = 5,
  actions: str = "random",
  solver_iterations=None,
) -> dict:
  """MJX-Warp env of ``num_envs`` worlds, ``render=False``: a jitted scan of ``steps`` env
  steps, timed ``repeats`` times after the compile call, each call continuing from the last
  state. ``actions``: "random" or "contact" (:func:`contact_policy`, closed loop).

  Returns spread of env-steps/s, ``contacts_per_world_step`` (MJX-Warp ``nacon`` summed over
  the timed steps / (worlds x steps)), build and compile+first seconds and the buffers."""
  if actions not in MJX_ACTIONS:
    raise ValueError(f"unknown MJX actions {actions!r} (choose from {', '.join(MJX_ACTIONS)})")
  kw = (
    {}
    if solver_iterations is None
    else dict(solver_iterations=solver_iterations, ls_iterations=solver_iterations)
  )
  t0 = time.perf_counter()
  env = MetaWorldEnv(task, num_envs, render=False, **kw)
  build_s = time.perf_counter() - t0

  def nacon(s):
    n = getattr(s.data._impl, "nacon", None)
    return jnp.zeros((), jnp.float32) if n is None else jnp.sum(n).astype(jnp.float32)

  @jax.jit
  def run(state, key):
    def body(s, k):
      if actions == "random":
        a = jax.random.uniform(k, (num_envs, 4), minval=-1.0, maxval=1.0)
      else:
        a = contact_policy(s.obs["state"])
      s = env.step(s, a)
      return s, nacon(s)

    s, n = jax.lax.scan(body, state, jax.random.split(key, steps))
    return s, jnp.sum(n)

  state = jax.jit(env.reset)(jax.random.PRNGKey(0))
  t0 = time.perf_counter()
  state, _ = jax.block_until_ready(run(state, jax.random.PRNGKey(1)))
  compile_s = time.perf_counter() - t0
  ts, con = [], []
  for r in range(repeats):
    t0 = time.perf_counter()
    state, n = jax.block_until_ready(run(state, jax.random.PRNGKey(2 + r)))
    ts.append(time.perf_counter() - t0)
    con.append(float(n))
  out = spread(num_envs * steps / t for t in ts)
  out.update(
    actions=actions,
    contacts_per_world_step=sum(con) / (repeats * steps * num_envs),
    compile_plus_first_s=compile_s,
    build_s=build_s,
    naconmax=env.contacts_per_world * num_envs,
    njmax=env.njmax,
  )
  return out


def pool_sweep(
  task: str,
  workers,
  envs_per_worker: int,
  steps: int,
  repeats: int,
  warmup: int,
  policies=NATIVE_ACTIONS,
  rollout=None,
) -> dict:
  """The conventional vectorised env in physics mode (``benchmarks.conventional.sweep``):
  for each N of ``workers``, N spawn workers x ``envs_per_worker`` native envs, built before
  the timer starts; ``repeats`` timed runs of ``steps`` vec-steps after ``warmup``."""
  return conventional.sweep(
    task,
    workers,
    envs_per_worker=envs_per_worker,
    mode="physics",
    steps=steps,
    repeats=repeats,
    warmup=warmup,
    policies=policies,
    rollout=rollout,
  )


def _int_list(s: str):
  return [int(x) for x in s.split(",") if x.strip() and int(x) > 0]


def main(argv=None):
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  gpu = jax.default_backend() == "gpu"
  p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
  p.add_argument("--num-envs", nargs="+", type=int, default=[1024, 4096] if gpu else [2, 8])
  p.add_argument("--steps", type=int, default=100 if gpu else 5, help="MJX scan length (timed)")
  p.add_argument("--repeats", type=int, default=5, help="timed repeats of every figure")
  p.add_argument("--native-steps", type=int, default=500, help="native env-steps per repeat")
  p.add_argument(
    "--workers",
    type=_int_list,
    default=[1, 2, 4, 8, 16] if gpu else [1, 2],
    help="pool sweep: comma list of N (0: no pool)",
  )
  p.add_argument("--envs-per-worker", type=int, default=4)
  p.add_argument("--pool-steps", type=int, default=100, help="pool vec-steps per repeat")
  p.add_argument("--pool-warmup", type=int, default=10)
  p.add_argument("--actions", default="random,scripted", help="native/pool: random and/or scripted")
  p.add_argument("--mjx-actions", default="random,contact", help="MJX: random and/or contact")
  p.add_argument("--solver-iterations", type=int, default=None)
  p.add_argument("--out", default=None, help="write results as JSON")
  a = p.parse_args(argv)
  native_actions = [x for x in a.actions.split(",") if x]
  mjx_actions = [x for x in a.mjx_actions.split(",") if x]
  bad = [x for x in native_actions if x not in NATIVE_ACTIONS] + [
    x for x in mjx_actions if x not in MJX_ACTIONS
  ]
  if bad:
    p.error(f"unknown --actions/--mjx-actions {', '.join(bad)}")
  if min(a.repeats, a.steps, a.native_steps, a.envs_per_worker, a.pool_steps) < 1:
    p.error("--repeats, --steps, --native-steps, --envs-per-worker, --pool-steps must be >= 1")
  num_envs = [n for n in a.num_envs if n > 0]

  dev = jax.devices()[0]
  device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
  print(f"device {device}; host {platform.node()} cores {os.cpu_count()}; jax {jax.__version__}")
  results = dict(
    tool="benchmarks.physics",
    device=device,
    host_device=conventional._device(),
    cores=os.cpu_count(),
    date=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
    commit=conventional._commit(),
    steps=a.steps,
    repeats=a.repeats,
    native_steps=a.native_steps,
    tasks={},
  )

  def save():  # after every measurement: a run cut short by a time limit keeps what it measured
    if a.out:
      with open(a.out, "w") as f:
        json.dump(results, f, indent=1, default=str)

  for task in a.tasks:
    r = results["tasks"][task] = {"native": {}, "mjx": {}}
    rec = None
    if "scripted" in native_actions:
      B = max(a.workers or [1]) * a.envs_per_worker
      rec = conventional.record_rollout(task, B, conventional.EPISODE_LENGTH, "scripted")
      r["scripted_rollout"] = {
        "envs": rec.num_envs,
        "steps": rec.steps,
        "ncon_mean": float(rec.ncon.mean()),
        "success_mean": float(rec.success.mean()),
      }
    for pol in native_actions:
      acts = rec.actions[:, 0] if pol == "scripted" else None
      r["native"][pol] = native_steps_per_s(task, a.native_steps, a.repeats, acts)
    r["native_physics"] = native_physics_steps_per_s(task, a.native_steps, a.repeats)
    save()
    if a.workers:
      sw = pool_sweep(
        task,
        a.workers,
        a.envs_per_worker,
        a.pool_steps,
        a.repeats,
        a.pool_warmup,
        native_actions,
        rec,
      )
      r["pool_sweep"] = sw
      r["pool_best"] = sw["best"]
      save()
    nat = " ".join(
      f"native[{k}] {v['median']:.0f}/s ({v['min']:.0f}-{v['max']:.0f}, "
      f"{v['ncon_per_step']:.1f} contacts)"
      for k, v in r["native"].items()
    )
    pool = " ".join(
      f"pool[{k}] {b['env_steps_per_s']:.0f}/s N={b['workers']}"
      for k, b in r.get("pool_best", {}).items()
    )
    print(f"{task:16s} {nat} native_physics {r['native_physics']['median']:.0f}/s {pool}")
    for n in num_envs:
      r["mjx"][str(n)] = {}
      for act in mjx_actions:
        m = mjx_steps_per_s(task, n, a.steps, a.repeats, act, a.solver_iterations)
        r["mjx"][str(n)][act] = m
        save()
        print(
          f"{'':16s} mjx B={n:5d} {act:8s} {m['median']:10.1f}/s ({m['min']:.1f}-{m['max']:.1f})"
          f"  contacts/world-step {m['contacts_per_world_step']:.2f}"
          f"  (compile+first {m['compile_plus_first_s']:.0f}s)",
          flush=True,
        )
  save()
  return results


if __name__ == "__main__":
  main()
