"""Training throughput: env steps/s of the presets, with a physics / render / learner split.

For each preset, each piece jitted and timed separately (compile excluded; ``--repeats`` warm
calls, ``<piece>_s`` their median and ``<piece>_s_spread`` / ``<piece>_sps_spread`` median and
min-max; ``<piece>_first_s`` is its first call, compile included, for planning a fresh machine's
time):
  physics   T env steps of the world batch, rendering off (env built with render=False)
  render    T env steps with rendering (physics + render)
  collect   the rollout: env + render + each seed's policy (what training actually runs)
  learn     GAE + epochs of minibatch updates on a fixed rollout (the learner alone)
  fused     train_chunk: rollout + learner in one XLA program (iters_per_chunk iterations)
and the conventional pipeline (``bench_baseline``): a vectorised env of N worker processes
(``benchmarks.conventional``: native metaworld, C MuJoCo, + one mujoco.Renderer each, the rig's
views at the preset's image size), the same jitted policy acting every step and the same jitted
learner per iteration, swept over ``--baseline-workers`` (e.g. 1,2,4,8,16).

  python -m benchmarks.train --env metaworld/drawer-close --presets paper,fast --out bench.json
  python -m benchmarks.train --env toy/reach --presets tiny --tiny --out /tmp/b.json   # CPU

``--set devices=N`` (0 = all) times only the fused loop, data-parallel over N devices (the
scaling run of mfsc_jax/distributed.py); run it for N = 1, 2, 4, 8 for parallel efficiency.
``--tiny`` shrinks every preset's rollout/batch (2 worlds, 4 steps, minibatch 4, 1 epoch;
image sizes kept) so the whole thing runs on a CPU; steps/s are then only a smoke test.
All steps/s count env steps of all worlds (seeds x envs).
Each preset also records the learner's arithmetic: ``update_gflop``, XLA's count of one
minibatch update's loss + gradient (the cost analysis of its HLO, lowered for the CPU), and
from it ``learn_tflop_per_iteration`` and the rate the timed pieces reach (``learn_tflops``,
``fused_tflops``: learner FLOPs over that piece's seconds).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from typing import Any, Dict, List, Tuple

import jax
import jax.numpy as jnp
import numpy as np

import envs
from benchmarks import conventional, profile_summary  # conventional imports mujoco in workers
from experiments.common import env_options, parse_set
from mfsc_jax import config as config_lib
from mfsc_jax import distributed, ppo
from mfsc_jax import learner as learner_lib
from mfsc_jax import rollout as rollout_lib
from mfsc_jax.config import ConfigError


def _commit() -> str:
  """The checkout's short commit hash, or "unknown"."""
  try:
    here = os.path.dirname(os.path.abspath(__file__))
    return subprocess.check_output(
      ["git", "rev-parse", "--short", "HEAD"], cwd=here, text=True, stderr=subprocess.DEVNULL
    ).strip()
  except Exception:  # noqa: BLE001
    return "unknown"


def timed_calls(fn, repeats: int) -> Tuple[float, List[float]]:
  """(seconds of the first call: compile + one run, seconds of each of ``repeats`` warm calls);
  every call waits for its results (``jax.block_until_ready``)."""
  t0 = time.perf_counter()
  jax.block_until_ready(fn())  # compile + warm up
  first = time.perf_counter() - t0
  ts = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    ts.append(time.perf_counter() - t0)
  return first, ts


def _timeit(fn, repeats: int) -> Tuple[float, float, List[float]]:
  """(median seconds of ``repeats`` warm calls, seconds of the first call: compile + one run,
  seconds of each warm call)."""
  first, ts = timed_calls(fn, repeats)
  return statistics.median(ts), first, ts


def _time_fused(trainer, ts, cfg, repeats: int) -> Tuple[float, float, List[float]]:
  """(seconds per training iteration of ``train_chunk``: rollout + learner in one program,
  chained from ``ts``, which is donated; seconds of the first chunk: compile + one chunk;
  seconds per iteration of each warm chunk)."""
  state = {"ts": ts}

  def fused():
    state["ts"], m = trainer.train_chunk(state["ts"])
    return m

  median, first, times = _timeit(fused, repeats)
  n = cfg.iters_per_chunk
  return median / n, first, [t / n for t in times]


def xla_flops(fn, *args) -> float:
  """XLA's FLOP count of ``jax.jit(fn)(*args)``, from the cost analysis of its HLO lowered for
  the CPU backend from the shapes and dtypes of ``args`` (arrays or ShapeDtypeStructs), whatever
  the default device: GPU plugins do not offer cost analysis before compiling (jax 0.10:
  ``Lowered.cost_analysis`` is None there), and the count of the same HLO does not depend on
  the device. Raises RuntimeError when XLA gives none."""
  cpu = jax.sharding.SingleDeviceSharding(jax.devices("cpu")[0])
  specs = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=cpu), args)
  cost = jax.jit(fn).lower(*specs).cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  if not cost or "flops" not in cost:
    raise RuntimeError(f"XLA gave no cost analysis ({cost!r})")
  return float(cost["flops"])


def update_flops(trainer) -> float:
  """FLOPs of one minibatch update's loss and gradient (``jax.grad(loss_terms)`` on a
  ``(minibatch_size, V, H, H, C)`` batch), by :func:`xla_flops`.

  Counted outside the training scan because XLA's cost analysis counts a loop body once, not
  once per trip. The optimizer step and the minibatch gather are left out (elementwise)."""
  cfg, env = trainer.config, trainer.env
  spec = env.observation_spec()
  mb, A = cfg.minibatch_size, env.action_size
  arg = jax.ShapeDtypeStruct
  seed_state = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
  one_seed = lambda t: jax.tree.map(lambda x: arg(x.shape[1:], x.dtype), t)
  pix = arg((mb,) + spec["pixels"][0][1:], spec["pixels"][1])
  prop = arg((mb,) + spec["proprio"][0][1:], spec["proprio"][1])
  vec = lambda *s: arg((mb,) + s, jnp.float32)
  # next_pixels at full size: loss_terms reads them only when L_dyn is on, else they drop out
  batch = learner_lib.Batch(
    pixels=pix,
    next_pixels=pix,
    proprio=prop,
    next_proprio=prop,
    action=vec(A),
    log_prob=vec(),
    value=vec(),
    advantage=vec(),
    target=vec(),
    reward=vec(),
    done=vec(),
  )
  return xla_flops(
    jax.grad(trainer.loss_terms, has_aux=True),
    one_seed(seed_state.params),
    one_seed(seed_state.target_params),
    batch,
    arg((2,), jnp.uint32),
  )


def _spread(xs: List[float]) -> Dict[str, float]:
  """{"median", "min", "max", "n"} of ``xs``."""
  return {"median": statistics.median(xs), "min": min(xs), "max": max(xs), "n": len(xs)}


PIECES = ("physics", "render", "collect", "learn", "fused", "baseline")


def _profile_fused(trainer, ts, log_dir: str, top: int = 25):
  """One ``train_chunk`` under jax.profiler (after a warm-up one; ``ts`` is donated, so the
  chained state comes back). Returns (state, text, first_s): the per-thread busy time and top ops
  of benchmarks.profile_summary, also written to ``log_dir/summary.txt`` (every op with its call
  count to ``log_dir/ops.csv``), and the seconds of the warm-up chunk (the fused loop's first
  call: compile + one chunk)."""
  t0 = time.perf_counter()
  ts, m = trainer.train_chunk(ts)  # compiled and warm before the trace
  jax.block_until_ready(m)
  first_s = time.perf_counter() - t0
  with jax.profiler.trace(log_dir, create_perfetto_trace=True):
    ts, m = trainer.train_chunk(ts)
    jax.block_until_ready(m)
  summary = profile_summary.summarise(
    profile_summary.load_events(profile_summary.find_trace(log_dir))
  )
  text = profile_summary.report(summary, top)
  with open(os.path.join(log_dir, "summary.txt"), "w") as f:
    f.write(text + "\n")
  with open(os.path.join(log_dir, "ops.csv"), "w") as f:
    f.write(profile_summary.ops_csv(summary))
  return ts, text, first_s


def bench_preset(name: str, args, out: Dict[str, Any], save=lambda: None) -> Dict[str, Any]:
  """Times ``args.pieces`` of preset ``name`` into ``out`` (returned); ``save()`` is called
  after every measurement, so a run stopped by a time limit keeps what it measured."""
  over: Dict[str, Any] = {"env": args.env, "num_seeds": args.seeds, "algo": args.algo}
  if args.tiny:
    over.update(
      num_envs=2,
      num_steps=4,
      minibatch_size=4,
      update_epochs=1,
      iters_per_chunk=1,
      total_timesteps=8,
    )
  over.update(parse_set(args.set))
  cfg = config_lib.preset(name, **over)
  config_lib.validate(cfg)
  K = getattr(args, "baseline_steps", 0)
  if "baseline" in args.pieces and args.baseline and cfg.env.startswith("metaworld/"):
    if K > cfg.num_steps or (0 < K < cfg.num_steps and "learn" not in args.pieces):
      raise ConfigError(
        f"--baseline-steps {K}: at most num_steps={cfg.num_steps}, and below it the "
        "iteration is composed with the learn piece (add learn to --pieces)"
      )
  opts = env_options(cfg)
  S, E, T = cfg.num_seeds, cfg.num_envs, cfg.num_steps
  steps = S * E * T
  out.update(
    {
      "preset": name,
      "config": cfg.to_dict(),
      "world_batch": S * E,
      "rollout_steps": T,
      "steps_per_iteration": steps,
    }
  )
  key = jax.random.PRNGKey(0)

  def record(piece: str, timing: Tuple[float, float, List[float]]):
    seconds, first, times = timing
    out[f"{piece}_s"] = seconds
    out[f"{piece}_sps"] = steps / seconds
    # every warm call: median and min-max of seconds and of env-steps/s
    out[f"{piece}_s_spread"] = _spread(times)
    out[f"{piece}_sps_spread"] = _spread([steps / t for t in times])
    # compile included: what a first call on a machine costs (kept if the profile took it)
    out.setdefault(f"{piece}_first_s", first)
    save()

  if cfg.devices != 1:
    # data parallel (--set devices=N, N=0: all): only the fused loop, whose env is one device's
    # share of the worlds; the split pieces below are single-device programs
    env = envs.make(
      cfg.env, **env_options(cfg, num_envs=distributed.local_worlds(cfg.world_batch, cfg.devices))
    )
    trainer = ppo.make_train(cfg, env)
    out["devices"] = cfg.world_batch // env.num_envs
    record("fused", _time_fused(trainer, trainer.init(key), cfg, args.repeats))
    return out

  def env_loop(env):
    A = env.action_size

    @jax.jit
    def run(state, k):
      def body(s, kk):
        a = jax.random.uniform(kk, (env.num_envs, A), minval=-1, maxval=1)
        s = env.step(s, a)
        return s, s.reward

      return jax.lax.scan(body, state, jax.random.split(k, T))

    state = jax.jit(env.reset)(key)
    return lambda: run(state, key)

  pieces = args.pieces
  if "physics" in pieces:
    try:
      phys_env = envs.make(cfg.env, **opts, render=False)
      record("physics", _timeit(env_loop(phys_env), args.repeats))
      del phys_env
    except TypeError as e:
      out["physics_s"] = None
      out["physics_note"] = f"env has no render=False option: {e}"
  env = envs.make(cfg.env, **opts)
  if "render" in pieces:
    record("render", _timeit(env_loop(env), args.repeats))

  trainer = ppo.make_train(cfg, env)
  try:  # the FLOP count is bookkeeping: its failure must not cost the timings
    flops = update_flops(trainer)
    updates = S * cfg.update_epochs * cfg.num_minibatches  # per iteration, all seeds
    out.update(
      update_gflop=flops / 1e9,
      updates_per_iteration=updates,
      learn_tflop_per_iteration=flops * updates / 1e12,
    )
  except Exception as e:  # noqa: BLE001
    out["update_flops_error"] = f"{type(e).__name__}: {e}"
    print(f"{name}: no FLOP count ({out['update_flops_error']})", flush=True)
  ts = trainer.init(key)
  if "collect" in pieces:
    record("collect", _timeit(lambda: trainer.collect(ts), args.repeats))
  if "learn" in pieces:
    ts2, ro = trainer.collect(ts)
    record("learn", _timeit(lambda: trainer.learn(ts2, ro), args.repeats))
    del ts2, ro
  if out.get("physics_s") and "render_s" in out:
    out["render_only_s"] = out["render_s"] - out["physics_s"]
  if "render_s" in out and "collect_s" in out:
    out["policy_s"] = out["collect_s"] - out["render_s"]
  if args.profile:
    # before the fused timing, which donates ts
    log_dir = os.path.join(args.profile, name)
    ts, text, out["fused_first_s"] = _profile_fused(trainer, ts, log_dir)
    print(text, flush=True)
    out["profile"] = log_dir
  if "fused" in pieces:
    record("fused", _time_fused(trainer, ts, cfg, args.repeats))
  if "baseline" in pieces and args.baseline and cfg.env.startswith("metaworld/"):

    def keep(partial):
      out["baseline"] = partial
      save()

    keep(bench_baseline(cfg, trainer, args, learn_s=out.get("learn_s"), keep=keep))
  for piece in ("learn", "fused"):
    if f"{piece}_s" in out and "learn_tflop_per_iteration" in out:
      out[f"{piece}_tflops"] = out["learn_tflop_per_iteration"] / out[f"{piece}_s"]
  save()
  return out


# --------------------------------------------------------------------------- baseline


def _parse_workers(text) -> List[int]:
  """ "1,2,4" (or an int) -> [1, 2, 4]; ValueError on a count < 1."""
  ws = [int(x) for x in str(text).split(",") if x.strip()]
  if not ws or min(ws) < 1:
    raise ValueError(f"--baseline-workers: counts >= 1, comma separated (got {text!r})")
  return ws


def bench_baseline(
  cfg, trainer, args, learn_s=None, factory=None, keep=lambda partial: None
) -> Dict[str, Any]:
  """The conventional pipeline feeding the same learner, for each N of ``args.baseline_workers``.

  A vectorised env of N spawn worker processes (``benchmarks.conventional.VecEnv``, full mode:
  native metaworld v3 + one ``mujoco.Renderer`` per worker) with the fused loop's observations:
  the rig's views (view1-3, ``cfg.image_size``², shadows and reflections off, as the batch
  renderer draws them) and the gripper's ctrl as proprio. Each vec-step: the jitted policy acts
  on the device (``trainer.act``), the actions go to the workers, their pixels come back through
  shared memory, are copied and sent to the device, and the reward is normalised
  (``trainer.normalise``), as the fused loop's rollout does.

  Timed per N, after construction (spawn, imports, env building, GL contexts) and one untimed
  warm-up segment (the first N's also compiles ``act``): ``args.repeats`` segments of
  ``args.baseline_steps`` vec-steps (0: ``cfg.num_steps``). A segment of the full rollout
  length is a whole iteration: the learner (``trainer.learn``) then runs on the collected
  rollout inside the timer. A shorter segment gives the collection rate alone, and the
  iteration is composed as ``num_steps`` x the per-vec-step seconds + ``learn_s`` (the learn
  piece's median, same learner and process): ``"iteration": "composed"``. ``factory``: the
  workers' env builder (``VecEnv`` ``factory``; default native metaworld for ``cfg.env``).
  ``keep(result)`` is called with the result so far after every N, so a run stopped by a time
  limit keeps the rows it measured.

  Returns {"workers": [...], "rows": [per N: spreads of seconds per vec-step (total, env,
  policy), env-steps/s, iteration seconds, the workers' render/step ms], "best": the N of the
  highest median env-steps/s, ...}."""
  S, E, T = cfg.num_seeds, cfg.num_envs, cfg.num_steps
  B = S * E
  K = int(getattr(args, "baseline_steps", 0) or T)
  if K > T:
    raise ValueError(f"--baseline-steps {K} > num_steps {T}")
  full = K == T
  if not full and learn_s is None:
    raise ValueError("--baseline-steps < num_steps composes the iteration: time the learn piece")
  workers = [n for n in _parse_workers(args.baseline_workers) if n <= B]
  skipped = [n for n in _parse_workers(args.baseline_workers) if n > B]
  task = cfg.env.split("/", 1)[1]
  episode_length = cfg.episode_length or conventional.EPISODE_LENGTH
  ts0 = trainer.init(jax.random.PRNGKey(0))

  def seeds(x):
    return jnp.asarray(x).reshape((S, E) + x.shape[1:])

  def segment(venv, ts, pix, prop, steps):
    """``steps`` vec-steps of collection (+ the learner for a whole rollout); returns the
    state, the last observation and seconds (total, env, policy, learn)."""
    t_start = time.perf_counter()
    keys, norm = ts.key, ts.norm
    buf = {k: [] for k in ("pixels", "proprio", "action", "log_prob", "value", "reward", "done")}
    t_env = t_pol = 0.0
    for _ in range(steps):
      t0 = time.perf_counter()
      keys, k_act = jax.vmap(lambda k: tuple(jax.random.split(k)))(keys)
      a, lp, v = trainer.act(ts.params, seeds(pix), seeds(prop), k_act)
      a_np = np.asarray(a).reshape(B, -1)
      t1 = time.perf_counter()
      res = venv.step(a_np)
      t2 = time.perf_counter()
      t_pol += t1 - t0
      t_env += t2 - t1
      buf["pixels"].append(seeds(pix))
      buf["proprio"].append(seeds(prop))
      pix, prop = res.pixels, res.proprio
      done = seeds(res.done)
      norm, nrew = trainer.normalise(norm, seeds(res.reward), done)
      for k, x in (("action", a), ("log_prob", lp), ("value", v), ("reward", nrew), ("done", done)):
        buf[k].append(x)
    ts = ts.replace(norm=norm, key=keys)
    t_learn = 0.0
    if steps == T:
      st = {k: jnp.stack(v, axis=1) for k, v in buf.items()}  # (S, T, E, ...)
      traj = rollout_lib.Transition(truncation=jnp.zeros_like(st["done"]), **st)
      zeros = jnp.zeros((S,), jnp.float32)
      ro = rollout_lib.Rollout(
        traj=traj,
        last_pixels=seeds(pix),
        last_proprio=seeds(prop),
        stats={k: zeros for k in rollout_lib.EPISODE_SUMS},
      )
      t0 = time.perf_counter()
      ts, _ = trainer.learn(ts, ro)
      jax.block_until_ready(ts)
      t_learn = time.perf_counter() - t0
    else:
      jax.block_until_ready(norm)
    return ts, pix, prop, (time.perf_counter() - t_start, t_env, t_pol, t_learn)

  rows = []
  for n in workers:
    t0 = time.monotonic()
    venv = conventional.VecEnv(
      B,
      n,
      mode="full",
      image_size=cfg.image_size,
      cameras="rig",
      task=task,
      factory=factory,
      episode_length=episode_length,
      copy=True,  # the block is rewritten by the next step; the rollout keeps every frame
    )
    construct_s = time.monotonic() - t0
    try:
      pix, prop = venv.reset()
      ts = ts0
      ts, pix, prop, _ = segment(venv, ts, pix, prop, K)  # warm-up (and compile, first N)
      venv.worker_stats(reset=True)
      t_first = time.monotonic()
      reps = []
      for _ in range(args.repeats):
        ts, pix, prop, sec = segment(venv, ts, pix, prop, K)
        ws = venv.worker_stats(reset=True)
        w_ms = lambda k: max(1e3 * s[k] / max(s["n"], 1) for s in ws)  # noqa: B023
        reps.append(sec + (w_ms("render"), w_ms("step"), w_ms("cpu")))
      built = max(i["built_at"] for i in venv.info)
      gl = sorted({i.get("gl_renderer") or "" for i in venv.info} - {""})
    finally:
      venv.close()
    total, env_s, pol_s, learn_rep, render_ms, step_ms, cpu_ms = map(list, zip(*reps))
    per_step = [(t - lt) / K for t, lt in zip(total, learn_rep)]  # collection, learner out
    iteration = list(total) if full else [T * p + learn_s for p in per_step]
    sp = _spread
    row = {
      "workers": n,
      "num_envs": B,
      "envs_per_worker": venv.sizes,
      "construct_s": construct_s,
      "built_before_timing": built <= t_first,
      "gl_renderer": gl,
      "segment_steps": K,
      "vec_step_s": sp(per_step),  # policy + env + host copies per vec-step
      "env_s_per_vec_step": sp([t / K for t in env_s]),
      "policy_s_per_vec_step": sp([t / K for t in pol_s]),
      "learn_s": sp(learn_rep) if full else None,
      "iteration": "measured" if full else "composed",
      "iteration_s": sp(iteration),
      "sps": sp([B * T / t for t in iteration]),
      "collect_sps": sp([B / p for p in per_step]),
      "env_render_sps": sp([B * K / t for t in env_s]),
      "worker_render_ms": sp(render_ms),
      "worker_step_ms": sp(step_ms),
      "worker_cpu_ms": sp(cpu_ms),
      "repeats": len(reps),
    }
    rows.append(row)
    print(
      f"  baseline N={n:3d}: {row['sps']['median']:.1f} env-steps/s "
      f"({row['sps']['min']:.1f}-{row['sps']['max']:.1f}, iteration {row['iteration']}), "
      f"collect {row['collect_sps']['median']:.1f}/s, env+render "
      f"{row['env_render_sps']['median']:.1f}/s; build {construct_s:.1f} s",
      flush=True,
    )
    keep(_baseline_result(cfg, workers, skipped, rows, learn_s))
  return _baseline_result(cfg, workers, skipped, rows, learn_s)


def _baseline_result(cfg, workers, skipped, rows, learn_s) -> Dict[str, Any]:
  best = max(rows, key=lambda r: r["sps"]["median"]) if rows else None
  return {
    "pipeline": "benchmarks.conventional.VecEnv (full) + trainer.act / normalise / learn",
    "cameras": list(conventional.RIG_CAMERAS),
    "image_size": cfg.image_size,
    "gl_effects": False,
    "mujoco_gl": conventional.default_mujoco_gl(),
    "learn_s_piece": learn_s,
    "workers": workers,
    "workers_skipped": skipped,
    "rows": rows,
    "best": None
    if best is None
    else {
      "workers": best["workers"],
      "sps": best["sps"]["median"],
      "iteration_s": best["iteration_s"]["median"],
    },
    # the best N's figures at the top level, as the tables read them
    "sps": None if best is None else best["sps"]["median"],
    "iteration_s": None if best is None else best["iteration_s"]["median"],
  }


def main(argv=None) -> int:
  p = argparse.ArgumentParser(
    prog="python -m benchmarks.train",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  p.add_argument("--env", default="metaworld/drawer-close")
  p.add_argument("--presets", default="paper,fast")
  p.add_argument("--algo", default="mfsc", choices=config_lib.ALGOS)
  p.add_argument("--seeds", type=int, default=1)
  p.add_argument("--tiny", action="store_true", help="shrink every preset (CPU smoke run)")
  p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
  p.add_argument("--repeats", type=int, default=5, help="timed calls of every piece")
  p.add_argument("--no-baseline", dest="baseline", action="store_false")
  p.add_argument(
    "--baseline-workers",
    default=str(os.cpu_count() or 1),
    help="conventional pipeline: comma list of worker counts N (a sweep), each <= the worlds",
  )
  p.add_argument(
    "--baseline-steps",
    type=int,
    default=0,
    help="vec-steps per timed repeat of the conventional pipeline (0: the whole rollout, "
    "learner included; fewer: collection alone, iteration composed with the learn piece)",
  )
  p.add_argument(
    "--pieces",
    default=",".join(PIECES),
    help=f"comma list of what to time, from {','.join(PIECES)}",
  )
  p.add_argument(
    "--profile",
    default=None,
    metavar="DIR",
    help="also trace one fused chunk with jax.profiler into DIR/<preset> and print "
    "its busiest ops (benchmarks.profile_summary)",
  )
  p.add_argument("--out", default=None, help="write results JSON here")
  args = p.parse_args(argv)
  args.pieces = tuple(x for x in args.pieces.split(",") if x)
  bad = sorted(set(args.pieces) - set(PIECES))
  if bad:
    p.error(f"--pieces: unknown {', '.join(bad)} (choose from {', '.join(PIECES)})")
  try:
    parse_set(args.set)  # bad --set: one error line before any compile
    _parse_workers(args.baseline_workers)
  except (ConfigError, ValueError) as e:
    p.error(str(e))
  if args.repeats < 1 or args.baseline_steps < 0:
    p.error("--repeats must be >= 1 and --baseline-steps >= 0")
  results: Dict[str, Any] = {
    "device": str(jax.devices()[0]),
    "backend": jax.default_backend(),
    "host": platform.node(),
    "cpus": os.cpu_count(),
    "argv": sys.argv,
    "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
    "commit": _commit(),
    "repeats": args.repeats,
    "presets": [],
  }

  def save():  # after every measurement: a run cut short by a time limit keeps what it measured
    if args.out:
      with open(args.out, "w") as f:
        json.dump(results, f, indent=1, default=str)

  for name in [x for x in args.presets.split(",") if x]:
    r: Dict[str, Any] = {}
    results["presets"].append(r)
    try:
      bench_preset(name, args, out=r, save=save)
    except ConfigError as e:
      p.error(str(e))
    show = {
      k: (round(v, 4) if isinstance(v, float) else v)
      for k, v in r.items()
      if k.endswith(("_s", "_sps", "_tflops", "_gflop"))
    }
    if r.get("baseline"):
      show["baseline_best"] = r["baseline"]["best"]
    print(name, json.dumps(show, default=str), flush=True)
    save()
  return 0


if __name__ == "__main__":
  sys.exit(main())
