"""Command line, run directory, logging and checkpoints shared by the PPO experiments.

An experiment module (``experiments/ppo_metaworld.py``, later ``ppo_ant.py``) only describes
its env family and defaults in an :class:`Experiment` and calls :func:`main`.

Order of work: parse -> resolve the config (preset, then per-field flags / ``--set``) ->
validate (config, env name, views) -> print and save the resolved config -> only then import
the training code, build the env and compile. Any input error prints one ``error:`` line
naming the valid choices and exits with status 2, without a traceback.

Run directory ``runs/<name>/``: ``config.json``, ``metrics.csv`` (one row per iteration and
seed), ``tb/`` (TensorBoard events), ``checkpoints/`` (orbax; every ``checkpoint_every``
iterations, at the end, and on Ctrl-C). ``--resume runs/<name>`` continues a run from its
latest checkpoint with its saved config (only host-loop fields may be changed).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import hashlib
import json
import math
import os
import signal
import sys
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import jax
import numpy as np
from tensorboardX import SummaryWriter
from tqdm import tqdm

import envs  # jax + registry; env families are imported lazily by envs.registered()
from envs import noisy_view
from mfsc_jax import checkpoint as ckpt_lib
from mfsc_jax import config as config_lib
from mfsc_jax import distributed, ppo
from mfsc_jax.config import ConfigError, TrainConfig
from mfsc_jax.run_io import load_run_config

RESUME_MUTABLE = ("total_timesteps", "checkpoint_every", "keep_checkpoints", "devices")


@dataclasses.dataclass(frozen=True)
class Experiment:
  """What differs between experiment entry points."""

  prog: str  # e.g. "python -m experiments.ppo_metaworld"
  env_prefix: str  # "metaworld/": --task X means env "metaworld/X"
  default_task: str
  default_preset: str = "fast"
  description: str = ""
  defaults: Tuple[Tuple[str, Any], ...] = ()  # per-experiment config defaults over presets
  extra_env_prefixes: Tuple[str, ...] = ("toy/",)  # --env may also name these (CPU demos)


# --------------------------------------------------------------------------- parsing


def _parse_value(field: dataclasses.Field, text: str):
  t = str(field.type)
  if field.name == "devices" and text.strip().lower() == "all":
    return 0
  optional = t.startswith("Optional[")
  if optional and text.strip().lower() in ("none", "null", ""):
    return None
  inner = t[len("Optional[") : -1] if optional else t
  try:
    if inner == "bool":
      low = text.strip().lower()
      if low in ("1", "true", "yes", "on"):
        return True
      if low in ("0", "false", "no", "off"):
        return False
      raise ValueError
    if inner == "int":
      v = float(text)
      if v != int(v):
        raise ValueError
      return int(v)
    if inner == "float":
      return float(text)
    if inner.startswith("Tuple[str"):
      return tuple(s.strip() for s in text.split(",") if s.strip())
    return text
  except ValueError:
    raise ConfigError(f"bad value {text!r} for {field.name} (expected {t})") from None


def build_parser(exp: Experiment) -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(
    prog=exp.prog,
    description=exp.description,
    formatter_class=argparse.RawDescriptionHelpFormatter,
    epilog="Every TrainConfig field also has a flag (--num-envs 64) and --set field=value.",
  )
  p.add_argument(
    "--task",
    default=None,
    help=f"task name, env '{exp.env_prefix}<task>' (default {exp.default_task})",
  )
  p.add_argument("--env", default=None, help="full env name instead of --task (e.g. toy/reach)")
  p.add_argument("--algo", default=None, choices=config_lib.ALGOS)
  p.add_argument("--preset", default=exp.default_preset, choices=tuple(config_lib.PRESETS))
  p.add_argument("--seeds", type=int, default=None, help="agents trained in one program")
  p.add_argument("--no-bisim", action="store_true", help="w/o Bis: drop L_fus (mfsc only)")
  p.add_argument("--no-mlr", action="store_true", help="w/o MLR: drop L_rec (mfsc only)")
  p.add_argument(
    "--no-dyn",
    action="store_true",
    help="do not train the dynamics ensemble (the released code's behaviour: L_fus "
    "then uses the ensemble at its init; benchmarks/RESULTS.md, L_dyn with small "
    "nets)",
  )
  p.add_argument("--momentum-target", action="store_true", help="EMA target encoder (mfsc only)")
  p.add_argument(
    "--noisy-view",
    action="store_true",
    help="train with a 4th view of moving natural images (envs/noisy_view.py)",
  )
  p.add_argument(
    "--set",
    action="append",
    default=[],
    metavar="FIELD=VALUE",
    help="override any config field (repeatable)",
  )
  p.add_argument("--name", default=None, help="run name (runs/<name>)")
  p.add_argument("--runs-dir", default="runs")
  p.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue runs/<name>")
  p.add_argument("--dry-run", action="store_true", help="resolve, validate, print; no training")
  p.add_argument(
    "--compile-cache",
    default=os.environ.get("MFSC_COMPILE_CACHE", ""),
    help="JAX persistent compilation cache directory ('' = off)",
  )
  p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
  p.add_argument(
    "--coordinator",
    default=None,
    metavar="HOST:PORT",
    help="several hosts: jax.distributed coordinator (process 0's address)",
  )
  p.add_argument("--num-processes", type=int, default=None, help="several hosts: processes")
  p.add_argument("--process-id", type=int, default=None, help="several hosts: this process")
  for f in dataclasses.fields(TrainConfig):
    flag = "--" + f.name.replace("_", "-")
    if flag in p._option_string_actions:  # --env, --algo, --momentum-target above
      continue
    p.add_argument(
      flag,
      dest=f"field__{f.name}",
      default=None,
      metavar=str(f.type).upper().replace("OPTIONAL[", "").replace("]", "").split("[")[0],
      help=f"config field {f.name}",
    )
  return p


def parse_set(items: Sequence[str]) -> Dict[str, Any]:
  """``--set FIELD=VALUE`` items -> {field: parsed value}; ConfigError names the valid fields."""
  fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
  out: Dict[str, Any] = {}
  for item in items:
    if "=" not in item:
      raise ConfigError(f"--set expects FIELD=VALUE, got {item!r}")
    name, text = item.split("=", 1)
    name = name.strip().replace("-", "_")
    if name not in fields:
      raise ConfigError(f"unknown config field {name!r}; valid fields: {', '.join(fields)}")
    out[name] = _parse_value(fields[name], text)
  return out


def resolve_config(exp: Experiment, args) -> Tuple[TrainConfig, Tuple[str, ...]]:
  """Preset + experiment defaults + flags; returns the config and the explicitly set fields."""
  fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
  values: Dict[str, Any] = dict(config_lib.PRESETS[args.preset])
  values.update(dict(exp.defaults))
  explicit: Dict[str, Any] = parse_set(args.set)
  for name, f in fields.items():
    text = getattr(args, f"field__{name}", None)
    if text is not None:
      explicit[name] = _parse_value(f, text)
  if args.algo is not None:
    explicit["algo"] = args.algo
  if args.seeds is not None:
    explicit["num_seeds"] = args.seeds
  if args.no_bisim:
    explicit["bisim"] = False
  if args.no_mlr:
    explicit["mlr"] = False
  if args.no_dyn:
    explicit["dyn"] = False
  if args.momentum_target:
    explicit["momentum_target"] = True
  if args.noisy_view:
    explicit["noisy_view"] = True
  if args.env is not None and args.task is not None:
    raise ConfigError("give either --task or --env, not both")
  if args.env is not None:
    explicit["env"] = args.env
  elif args.task is not None:
    explicit["env"] = exp.env_prefix + args.task
  if "env" not in values:  # presets may name an env (tiny: toy/reach)
    values["env"] = exp.env_prefix + exp.default_task
  values.update(explicit)
  if isinstance(values.get("views"), list):
    values["views"] = tuple(values["views"])
  return TrainConfig(**values), tuple(explicit)


env_options = config_lib.env_options  # one definition, shared with mfsc_jax.run_io


def check_env(exp: Experiment, cfg: TrainConfig) -> None:
  """Validates the env name against the registry (imports ``envs``, not the env itself)."""
  known = envs.registered()
  if cfg.env in known:
    return
  prefixes = (exp.env_prefix,) + exp.extra_env_prefixes
  tasks = sorted(n[len(exp.env_prefix) :] for n in known if n.startswith(exp.env_prefix))
  others = sorted(n for n in known if n.startswith(exp.extra_env_prefixes))
  if cfg.env.startswith(exp.env_prefix):
    raise ConfigError(
      f"unknown task {cfg.env[len(exp.env_prefix) :]!r}; valid tasks: "
      f"{', '.join(tasks) if tasks else '(none registered)'}"
      + (f" (or --env {', '.join(others)})" if others else "")
    )
  raise ConfigError(
    f"unknown env {cfg.env!r}; valid envs: "
    f"{', '.join(n for n in known if n.startswith(prefixes)) or '(none registered)'}"
  )


# --------------------------------------------------------------------------- tables


def markdown_rows(rows: Sequence[Dict[str, Any]], columns: Sequence[str]) -> List[str]:
  """``rows`` (dicts) as a markdown table of ``columns``; floats to 4 decimals."""
  lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
  for r in rows:
    lines.append(
      "| "
      + " | ".join(f"{r[c]:.4f}" if isinstance(r[c], float) else str(r[c]) for c in columns)
      + " |"
    )
  return lines


def report_rows(
  rows: Sequence[Dict[str, Any]], columns: Sequence[str], out_dir: Optional[str], filename: str
) -> None:
  """Prints :func:`markdown_rows`; with ``out_dir``, also writes the rows as CSV
  ``out_dir/filename`` (the directory made if missing) and says where."""
  print("\n".join(markdown_rows(rows, columns)))
  if out_dir:
    path = write_rows_csv(rows, columns, os.path.join(out_dir, filename))
    print(f"wrote {path}")


def write_rows_csv(rows: Sequence[Dict[str, Any]], columns: Sequence[str], path: str) -> str:
  """``rows`` as CSV at ``path`` (its directory made if missing), whole: written to a temporary
  file and moved into place, so an interruption leaves the previous file. Returns ``path``."""
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path + ".tmp", "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(columns))
    w.writeheader()
    w.writerows(rows)
  os.replace(path + ".tmp", path)
  return path


# --------------------------------------------------------------------------- logging


class MetricsLog:
  """metrics.csv (one row per iteration and seed) + TensorBoard (seed means, per-seed returns)."""

  def __init__(self, run_dir: str, num_seeds: int):
    os.makedirs(run_dir, exist_ok=True)
    self.path = os.path.join(run_dir, "metrics.csv")
    self.num_seeds = num_seeds
    self._fields: Optional[List[str]] = None
    if os.path.exists(self.path):
      with open(self.path) as f:
        header = f.readline().strip()
      self._fields = header.split(",") if header else None
    self.tb = SummaryWriter(os.path.join(run_dir, "tb"))

  def truncate_after(self, iteration: int) -> None:
    """Drops rows past ``iteration`` (logged after the checkpoint a run resumes from)."""
    if not os.path.exists(self.path):
      return
    with open(self.path, newline="") as f:
      rows = list(csv.reader(f))
    if not rows:
      return
    i = rows[0].index("iteration") if "iteration" in rows[0] else 0
    kept = [rows[0]] + [r for r in rows[1:] if r and int(r[i]) <= iteration]
    if len(kept) != len(rows):
      with open(self.path, "w", newline="") as f:
        csv.writer(f).writerows(kept)

  def write(
    self, iteration: int, env_steps: int, sps: float, wall: float, metrics: Dict[str, Any]
  ) -> None:
    keys = sorted(metrics)
    if self._fields is None:
      self._fields = ["iteration", "env_steps", "seed", "sps", "wall_time"] + keys
      with open(self.path, "w", newline="") as f:
        csv.writer(f).writerow(self._fields)
    with open(self.path, "a", newline="") as f:
      w = csv.writer(f)
      for s in range(self.num_seeds):
        row = {
          "iteration": iteration,
          "env_steps": env_steps,
          "seed": s,
          "sps": f"{sps:.1f}",
          "wall_time": f"{wall:.2f}",
        }
        row.update({k: f"{float(metrics[k][s]):.6g}" for k in keys})
        w.writerow([row.get(k, "") for k in self._fields])
    for k in keys:
      v = np.asarray(metrics[k], np.float64)
      if np.all(np.isnan(v)):
        continue
      self.tb.add_scalar(f"mean/{k}", float(np.nanmean(v)), env_steps)
    for k in ("episode_return", "success_rate"):
      if k in metrics:
        for s in range(self.num_seeds):
          v = float(metrics[k][s])
          if not math.isnan(v):
            self.tb.add_scalar(f"seed{s}/{k}", v, env_steps)
    self.tb.add_scalar("perf/sps", sps, env_steps)

  def close(self):
    self.tb.flush()
    self.tb.close()


# --------------------------------------------------------------------------- main


def _error(prog: str, msg: str) -> int:
  print(f"{prog}: error: {msg}", file=sys.stderr)
  return 2


def _load_run_config(run_dir: str) -> TrainConfig:
  if not os.path.exists(os.path.join(run_dir, "config.json")):
    raise ConfigError(f"--resume {run_dir}: no config.json there (not a run directory)")
  return load_run_config(run_dir)[0]


def main(exp: Experiment, argv: Optional[Sequence[str]] = None) -> int:
  parser = build_parser(exp)
  args = parser.parse_args(argv)  # argparse: bad choices -> usage + error, exit 2
  if args.coordinator is not None:  # before anything else touches a JAX backend
    if args.num_processes is None or args.process_id is None:
      return _error(exp.prog, "--coordinator needs --num-processes and --process-id")
    distributed.initialize(args.coordinator, args.num_processes, args.process_id)
  try:
    cfg, explicit = resolve_config(exp, args)
    if args.resume:
      run_dir = args.resume.rstrip("/")
      saved = _load_run_config(run_dir)
      bad = [
        k
        for k in explicit
        if k not in RESUME_MUTABLE and getattr(saved, k) != getattr(cfg, k) and k != "env"
      ]
      if bad or ("env" in explicit and cfg.env != saved.env):
        raise ConfigError(
          f"--resume keeps the run's config; only {', '.join(RESUME_MUTABLE)} "
          f"may change (got {', '.join(bad or ['env'])})"
        )
      cfg = saved.replace(**{k: getattr(cfg, k) for k in explicit if k in RESUME_MUTABLE})
    config_lib.validate(cfg, explicit=explicit)
    check_env(exp, cfg)
    if args.resume is None:
      name = args.name or "{}-{}-{}-{}".format(
        cfg.env.replace("/", "_"),
        cfg.algo,
        args.preset,
        datetime.datetime.now().strftime("%Y%m%d-%H%M%S"),
      )
      run_dir = os.path.join(args.runs_dir, name)
      if os.path.exists(os.path.join(run_dir, "config.json")) and not args.dry_run:
        raise ConfigError(f"run directory {run_dir} exists; use --resume {run_dir} or --name")
  except ConfigError as e:
    return _error(exp.prog, str(e))
  cfg_dict = cfg.to_dict()
  print(json.dumps({"run_dir": run_dir, "config": cfg_dict}, indent=1, default=list))
  n_iter = -(-cfg.num_iterations // cfg.iters_per_chunk) * cfg.iters_per_chunk
  print(
    f"{n_iter} iterations x {cfg.batch_size} env steps per seed x {cfg.num_seeds} seeds "
    f"({cfg.num_minibatches} minibatches of {cfg.minibatch_size}, "
    f"{cfg.update_epochs} epochs)",
    flush=True,
  )
  if args.dry_run:
    return 0
  try:
    return _run(exp, args, cfg, run_dir, n_iter, resume=args.resume is not None)
  except ConfigError as e:
    return _error(exp.prog, str(e))


def _run(exp: Experiment, args, cfg: TrainConfig, run_dir: str, n_iter: int, resume: bool) -> int:
  if args.compile_cache:
    jax.config.update("jax_compilation_cache_dir", args.compile_cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

  try:  # one device's env: its share of the world batch (mfsc_jax/distributed.py)
    env = envs.make(
      cfg.env, **env_options(cfg, num_envs=distributed.local_worlds(cfg.world_batch, cfg.devices))
    )
  except (TypeError, ValueError) as e:
    raise ConfigError(f"cannot build env {cfg.env!r} with {env_options(cfg)}: {e}") from None
  primary = jax.process_index() == 0  # several processes: only process 0 writes the run dir
  env = noisy_view.wrap(env, cfg.noisy_view)  # env.views gains "noise" (saved in config.json)
  # The run directory is created only once the env could be built from the config.
  os.makedirs(run_dir, exist_ok=True)
  if not resume and primary:
    with open(os.path.join(run_dir, "config.json"), "w") as f:
      json.dump(
        {
          "config": cfg.to_dict(),
          "env_options": env_options(cfg),
          "env_views": list(env.views),
          "argv": sys.argv,
          "preset": args.preset,
        },
        f,
        indent=1,
        default=list,
      )
  trainer = ppo.make_train(cfg, env)
  key = jax.random.PRNGKey(cfg.seed)
  ckpt = ckpt_lib.Checkpointer(os.path.join(run_dir, "checkpoints"), cfg.keep_checkpoints)
  host = {"wall_time": 0.0}
  if resume:
    if ckpt.latest_step() is None:
      raise ConfigError(f"--resume {run_dir}: no checkpoint in {run_dir}/checkpoints")
    state, host = ckpt.restore(
      jax.eval_shape(trainer.init, key), scratch=envs.is_scratch_leaf, added=envs.is_added_leaf
    )
    print(f"resumed from iteration {int(state.iteration)}", flush=True)
  else:
    state = trainer.init(key)
  log = MetricsLog(
    run_dir if primary else os.path.join(run_dir, f"process{jax.process_index()}"), cfg.num_seeds
  )
  if resume:
    log.truncate_after(int(state.iteration))

  interrupted = {"flag": False}

  def on_sigint(signum, frame):
    if interrupted["flag"]:
      raise KeyboardInterrupt
    interrupted["flag"] = True
    print(
      "\ninterrupt: finishing the current chunk, then saving a checkpoint "
      "(Ctrl-C again to abort without saving)",
      file=sys.stderr,
      flush=True,
    )

  old_handler = signal.signal(signal.SIGINT, on_sigint)
  steps_per_iter = cfg.batch_size  # per seed
  it = int(state.iteration)
  bar = None
  if not args.no_progress and primary:
    bar = tqdm(
      total=n_iter * steps_per_iter,
      initial=it * steps_per_iter,
      unit="step",
      unit_scale=True,
      desc="env steps/seed",
      dynamic_ncols=True,
    )

  def save(iteration):
    ckpt.save(
      iteration,
      state,
      host={"wall_time": wall0 + time.time() - t_start, "env_steps": iteration * steps_per_iter},
    )

  wall0, t_start = float(host.get("wall_time", 0.0)), time.time()
  last_ckpt = it
  code = 0
  try:
    while it < n_iter and not interrupted["flag"]:
      t0 = time.time()
      state, metrics = trainer.train_chunk(state)
      metrics = jax.tree.map(np.asarray, metrics)  # blocks until the chunk is done
      dt = time.time() - t0
      n = cfg.iters_per_chunk
      sps = n * steps_per_iter * cfg.num_seeds / dt
      for i in range(n):
        it += 1
        log.write(
          it,
          it * steps_per_iter,
          sps,
          wall0 + time.time() - t_start,
          {k: v[i] for k, v in metrics.items()},
        )
      if bar is not None:
        ret = (
          np.nanmean(metrics["episode_return"])
          if np.any(~np.isnan(metrics["episode_return"]))
          else float("nan")
        )
        succ = metrics.get("success_rate")
        post = {
          "sps": f"{sps:,.0f}",
          "ret": f"{ret:.2f}",
          "kl": f"{np.mean(metrics['approx_kl']):.3f}",
        }
        if succ is not None and np.any(~np.isnan(succ)):
          post["succ"] = f"{np.nanmean(succ):.2f}"
        bar.set_postfix(post, refresh=False)
        bar.update(n * steps_per_iter)
      if cfg.checkpoint_every and it - last_ckpt >= cfg.checkpoint_every:
        save(it)
        last_ckpt = it
    save(it)
    if interrupted["flag"] and it < n_iter:
      print(
        f"saved checkpoint at iteration {it} in {run_dir}/checkpoints; "
        f"continue with --resume {run_dir}",
        file=sys.stderr,
      )
      code = 130
  finally:
    signal.signal(signal.SIGINT, old_handler)
    if bar is not None:
      bar.close()
    log.close()
    ckpt.close()
  if jax.process_count() > 1:  # processes must agree (replicated learner state)
    digest = hashlib.sha256(
      b"".join(np.asarray(x).tobytes() for x in jax.tree.leaves(state.params))
    ).hexdigest()
    print(f"process {jax.process_index()}: params sha256 {digest}", flush=True)
  return code
