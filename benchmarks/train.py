"""Training throughput: env steps/s of the presets, with a physics / render / learner split.

For each preset, each piece jitted and timed separately (compile excluded, median of repeats;
``<piece>_first_s`` is its first call, compile included, for planning a fresh machine's time):
  physics   T env steps of the world batch, rendering off (env built with render=False)
  render    T env steps with rendering (physics + render)
  collect   the rollout: env + render + each seed's policy (what training actually runs)
  learn     GAE + epochs of minibatch updates on a fixed rollout (the learner alone)
  fused     train_chunk: rollout + learner in one XLA program (iters_per_chunk iterations)
and the conventional pipeline: native metaworld (C MuJoCo) + mujoco.Renderer in CPU worker
processes, the same jitted policy acting every step and the same jitted learner per iteration.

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
import json
import multiprocessing as mp
import os
import platform
import statistics
import sys
import time
from typing import Any, Dict, List, Tuple

import jax
import jax.numpy as jnp
import numpy as np

import envs
from benchmarks import profile_summary
from experiments.common import env_options, parse_set
from mfsc_jax import config as config_lib
from mfsc_jax import distributed, ppo
from mfsc_jax import learner as learner_lib
from mfsc_jax import rollout as rollout_lib
from mfsc_jax.config import ConfigError

NATIVE_CAMERAS = ("corner", "corner2", "topview")  # cameras of metaworld's own XML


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


def _timeit(fn, repeats: int) -> Tuple[float, float]:
  """(median seconds of ``repeats`` warm calls, seconds of the first call: compile + one run)."""
  first, ts = timed_calls(fn, repeats)
  return statistics.median(ts), first


def _time_fused(trainer, ts, cfg, repeats: int) -> Tuple[float, float]:
  """(seconds per training iteration of ``train_chunk``: rollout + learner in one program,
  chained from ``ts``, which is donated; seconds of the first chunk: compile + one chunk)."""
  state = {"ts": ts}

  def fused():
    state["ts"], m = trainer.train_chunk(state["ts"])
    return m

  median, first = _timeit(fused, repeats)
  return median / cfg.iters_per_chunk, first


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

  def record(piece: str, timing: Tuple[float, float]):
    seconds, first = timing
    out[f"{piece}_s"] = seconds
    out[f"{piece}_sps"] = steps / seconds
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
    out["baseline"] = bench_baseline(cfg, trainer, args)
    save()
  for piece in ("learn", "fused"):
    if f"{piece}_s" in out and "learn_tflop_per_iteration" in out:
      out[f"{piece}_tflops"] = out["learn_tflop_per_iteration"] / out[f"{piece}_s"]
  save()
  return out


# --------------------------------------------------------------------------- baseline


def _worker(conn, task: str, n: int, image_size: int, episode_length: int, seed: int, cameras):
  os.environ.setdefault("MUJOCO_GL", "egl")
  # imported here, not at the top: mujoco picks its GL backend from MUJOCO_GL on import, and the
  # learner-only steps of ops/gpu_campaign.sh run this module where mujoco is not installed yet
  import mujoco

  from envs.metaworld.native import make_native

  envs_ = [make_native(task, seed=seed, task_index=(seed + i) % 50) for i in range(n)]
  rend = mujoco.Renderer(envs_[0].model, image_size, image_size)
  steps = np.zeros(n, np.int64)
  grip = np.zeros(n, np.float32)

  def pixels(e):
    views = []
    for c in cameras:
      rend.update_scene(e.data, camera=c)
      views.append(rend.render())
    return np.stack(views)

  def obs():
    return np.stack([pixels(e) for e in envs_]), grip[:, None].copy()

  for e in envs_:
    e.reset()
  conn.send(obs())
  while True:
    msg = conn.recv()
    if msg is None:
      break
    rew = np.zeros(n, np.float32)
    done = np.zeros(n, np.float32)
    succ = np.zeros(n, np.float32)
    for i, e in enumerate(envs_):
      a = np.clip(msg[i], -1, 1)
      _, r, _, _, info = e.step(a)
      rew[i], succ[i] = r, float(info.get("success", 0.0))
      grip[i] = a[3]
      steps[i] += 1
      if steps[i] >= episode_length:  # time limit (treated as terminal, as the paper)
        e.reset()
        steps[i], grip[i], done[i] = 0, 0.0, 1.0
    p, pr = obs()
    conn.send((p, pr, rew, done, succ))
  conn.close()


def bench_baseline(cfg, trainer, args) -> Dict[str, Any]:
  """Native metaworld + mujoco.Renderer in worker processes feeding the same learner."""
  S, E, T = cfg.num_seeds, cfg.num_envs, cfg.num_steps
  B = S * E
  workers = max(1, min(args.baseline_workers, B))
  per = [B // workers + (1 if i < B % workers else 0) for i in range(workers)]
  task = cfg.env.split("/", 1)[1] + "-v3"
  ctx = mp.get_context("spawn")
  procs, conns = [], []
  for w, n in enumerate(per):
    a, b = ctx.Pipe()
    p = ctx.Process(
      target=_worker,
      args=(b, task, n, cfg.image_size, cfg.episode_length or 200, w * 1000, NATIVE_CAMERAS),
      daemon=True,
    )
    p.start()
    procs.append(p)
    conns.append(a)
  try:
    first = [c.recv() for c in conns]
    pix = np.concatenate([f[0] for f in first])
    prop = np.concatenate([f[1] for f in first])
    ts = trainer.init(jax.random.PRNGKey(0))

    def seeds(x):
      return jnp.asarray(x).reshape((S, E) + x.shape[1:])

    def iteration(ts, pix, prop):
      keys = ts.key
      buf = {k: [] for k in ("pixels", "proprio", "action", "log_prob", "value", "reward", "done")}
      norm = ts.norm
      t_env = 0.0
      for _ in range(T):
        keys, k_act = jax.vmap(lambda k: tuple(jax.random.split(k)))(keys)
        a, lp, v = trainer.act(ts.params, seeds(pix), seeds(prop), k_act)
        a_np = np.asarray(a).reshape(B, -1)
        t0 = time.perf_counter()
        off = 0
        for c, n in zip(conns, per):
          c.send(a_np[off : off + n])
          off += n
        res = [c.recv() for c in conns]
        t_env += time.perf_counter() - t0
        buf["pixels"].append(seeds(pix))
        buf["proprio"].append(seeds(prop))
        pix = np.concatenate([r[0] for r in res])
        prop = np.concatenate([r[1] for r in res])
        rew = seeds(np.concatenate([r[2] for r in res]))
        done = seeds(np.concatenate([r[3] for r in res]))
        norm, nrew = trainer.normalise(norm, rew, done)
        for k, x in (
          ("action", a),
          ("log_prob", lp),
          ("value", v),
          ("reward", nrew),
          ("done", done),
        ):
          buf[k].append(x)
      st = {k: jnp.stack(v, axis=1) for k, v in buf.items()}  # (S, T, E, ...)
      traj = rollout_lib.Transition(truncation=jnp.zeros_like(st["done"]), **st)
      zeros = jnp.zeros((S,), jnp.float32)
      ro = rollout_lib.Rollout(
        traj=traj,
        last_pixels=seeds(pix),
        last_proprio=seeds(prop),
        stats={k: zeros for k in rollout_lib.EPISODE_SUMS},
      )
      ts = ts.replace(norm=norm, key=keys)
      t0 = time.perf_counter()
      ts, m = trainer.learn(ts, ro)
      jax.block_until_ready(ts)
      t_learn = time.perf_counter() - t0
      return ts, pix, prop, t_env, t_learn

    ts, pix, prop, _, _ = iteration(ts, pix, prop)  # compile / warm up
    times = []
    for _ in range(args.repeats):
      t0 = time.perf_counter()
      ts, pix, prop, t_env, t_learn = iteration(ts, pix, prop)
      times.append((time.perf_counter() - t0, t_env, t_learn))
    total, t_env, t_learn = (statistics.median(x) for x in zip(*times))
    steps = B * T
    return {
      "workers": workers,
      "cameras": list(NATIVE_CAMERAS),
      "mujoco_gl": os.environ.get("MUJOCO_GL", "egl"),
      "iteration_s": total,
      "env_render_s": t_env,
      "learn_s": t_learn,
      "policy_and_host_s": total - t_env - t_learn,
      "sps": steps / total,
      "env_render_sps": steps / t_env,
    }
  finally:
    for c in conns:
      try:
        c.send(None)
      except Exception:
        pass
    for p in procs:
      p.join(timeout=10)
      if p.is_alive():
        p.terminate()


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
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument("--no-baseline", dest="baseline", action="store_false")
  p.add_argument("--baseline-workers", type=int, default=os.cpu_count() or 1)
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
  except ConfigError as e:
    p.error(str(e))
  results: Dict[str, Any] = {
    "device": str(jax.devices()[0]),
    "backend": jax.default_backend(),
    "host": platform.node(),
    "cpus": os.cpu_count(),
    "argv": sys.argv,
    "presets": [],
  }

  def save():  # after every measurement: a run cut short by a time limit keeps what it measured
    if args.out:
      with open(args.out, "w") as f:
        json.dump(results, f, indent=1, default=str)

  for name in [x for x in args.presets.split(",") if x]:
    r: Dict[str, Any] = {}
    results["presets"].append(r)
    bench_preset(name, args, out=r, save=save)
    show = {
      k: (round(v, 4) if isinstance(v, float) else v)
      for k, v in r.items()
      if k.endswith(("_s", "_sps", "_tflops", "_gflop")) or k == "baseline"
    }
    print(name, json.dumps(show, default=str), flush=True)
    save()
  return 0


if __name__ == "__main__":
  sys.exit(main())
