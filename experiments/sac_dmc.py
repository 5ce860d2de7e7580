"""MFSC-SAC and DrQ-style SAC on the DeepMind Control Suite from pixels.

  python -m experiments.sac_dmc --task cheetah-run --algo mfsc --seeds 4
  python -m experiments.sac_dmc --task cheetah-run --algo sac --seeds 4      # the baseline
  python -m experiments.sac_dmc --env toy/reach --preset tiny --algo mfsc    # CPU demo
  python -m experiments.sac_dmc --resume runs/<name>
  python -m experiments.plot curves runs/<name> runs/<other> --out figures/

A step is one env step (agent decision; the env repeats the action inside it). Every config
field of ``mfsc_jax.sac_config.SACConfig`` has a flag (``--updates-per-step 8``) and
``--set field=value``; the update-to-data ratio (updates per transition, per seed) is printed
and logged (``utd``).

Run directory ``runs/<name>/`` as ``experiments.ppo_metaworld``'s: ``config.json``,
``metrics.csv`` (one row per chunk and seed), ``tb/``, ``checkpoints/`` (the whole train
state, replay ring included: every ``checkpoint_every`` chunks, at the end, and on Ctrl-C).
``--resume`` continues from the latest checkpoint with the saved config (only
total_timesteps, checkpoint_every, keep_checkpoints may change).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import signal
import sys
import time
from typing import Any, Dict, Optional, Sequence, Tuple

import jax
import numpy as np
from tqdm import tqdm

import envs
from experiments import common
from mfsc_jax import checkpoint as ckpt_lib
from mfsc_jax import sac_config
from mfsc_jax.config import ConfigError
from mfsc_jax.sac_config import SACConfig

PROG = "python -m experiments.sac_dmc"
EXPERIMENT = common.Experiment(
  prog=PROG,
  env_prefix="dmc/",
  default_task="cheetah-run",
  default_preset="paper",
  description=__doc__,
)
_FIELDS = {f.name: f for f in dataclasses.fields(SACConfig)}


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(
    prog=PROG,
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
    epilog="Every SACConfig field also has a flag (--num-envs 16) and --set field=value.",
  )
  p.add_argument("--task", default=None, help="task, env 'dmc/<task>' (default cheetah-run)")
  p.add_argument("--env", default=None, help="full env name instead of --task (toy/reach)")
  p.add_argument("--algo", default=None, choices=sac_config.ALGOS)
  p.add_argument("--preset", default="paper", choices=tuple(sac_config.PRESETS))
  p.add_argument("--seeds", type=int, default=None, help="agents trained in one program")
  p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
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
  docs = sac_config.field_docs()
  for name, f in _FIELDS.items():
    flag = "--" + name.replace("_", "-")
    if flag in p._option_string_actions:  # --env, --algo above
      continue
    p.add_argument(flag, dest=f"field__{name}", default=None, metavar=str(f.type).upper(),
                   help=docs.get(name, f"config field {name}"))  # fmt: skip
  return p


def resolve_config(args) -> Tuple[SACConfig, Tuple[str, ...]]:
  """Preset + flags -> (config, the fields set explicitly)."""
  explicit: Dict[str, Any] = {}
  for item in args.set:
    if "=" not in item:
      raise ConfigError(f"--set expects FIELD=VALUE, got {item!r}")
    name, text = item.split("=", 1)
    name = name.strip().replace("-", "_")
    if name not in _FIELDS:
      raise ConfigError(f"unknown config field {name!r}; valid fields: {', '.join(_FIELDS)}")
    explicit[name] = common._parse_value(_FIELDS[name], text)
  for name, f in _FIELDS.items():
    text = getattr(args, f"field__{name}", None)
    if text is not None:
      explicit[name] = common._parse_value(f, text)
  if args.algo is not None:
    explicit["algo"] = args.algo
  if args.seeds is not None:
    explicit["num_seeds"] = args.seeds
  if args.env is not None and args.task is not None:
    raise ConfigError("give either --task or --env, not both")
  if args.env is not None:
    explicit["env"] = args.env
  elif args.task is not None:
    explicit["env"] = EXPERIMENT.env_prefix + args.task
  values = {**sac_config.PRESETS[args.preset], **explicit}
  return SACConfig(**values), tuple(explicit)


def describe(cfg: SACConfig) -> str:
  return (
    f"{cfg.num_chunks} chunks x {cfg.steps_per_chunk} env steps per seed "
    f"({cfg.num_envs} worlds x {cfg.chunk_steps} steps) x {cfg.num_seeds} seeds; "
    f"{cfg.updates_per_chunk} updates of {cfg.batch_size} per chunk: "
    f"update-to-data ratio {cfg.utd:g}"
  )


def main(argv: Optional[Sequence[str]] = None) -> int:
  args = build_parser().parse_args(argv)  # argparse: bad choices -> usage + error, exit 2
  try:
    cfg, explicit = resolve_config(args)
    if args.resume:
      run_dir = args.resume.rstrip("/")
      saved = sac_config.load_run_config(run_dir)
      bad = [
        k
        for k in explicit
        if k not in sac_config.RESUME_MUTABLE and getattr(saved, k) != getattr(cfg, k)
      ]
      if bad:
        raise ConfigError(
          f"--resume keeps the run's config; only {', '.join(sac_config.RESUME_MUTABLE)} "
          f"may change (got {', '.join(bad)})"
        )
      cfg = saved.replace(
        **{k: getattr(cfg, k) for k in explicit if k in sac_config.RESUME_MUTABLE}
      )
    sac_config.validate(cfg, explicit)
    common.check_env(EXPERIMENT, cfg)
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
    return common._error(PROG, str(e))
  print(json.dumps({"run_dir": run_dir, "config": cfg.to_dict()}, indent=1, default=list))
  print(describe(cfg), flush=True)
  if args.dry_run:
    return 0
  try:
    return _run(args, cfg, run_dir, resume=args.resume is not None)
  except ConfigError as e:
    return common._error(PROG, str(e))


def _run(args, cfg: SACConfig, run_dir: str, resume: bool) -> int:
  if args.compile_cache:
    jax.config.update("jax_compilation_cache_dir", args.compile_cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  from mfsc_jax import sac  # the training code only after the config is valid

  try:
    env = envs.make(cfg.env, **sac_config.env_options(cfg))
    trainer = sac.make_train(cfg, env)
  except (TypeError, ValueError) as e:
    opts = sac_config.env_options(cfg)
    raise ConfigError(f"cannot train on env {cfg.env!r} with {opts}: {e}") from None
  os.makedirs(run_dir, exist_ok=True)
  if not resume:
    sac_config.save_run_config(run_dir, cfg, env.views, sys.argv, args.preset)
  key = jax.random.PRNGKey(cfg.seed)
  ckpt = ckpt_lib.Checkpointer(os.path.join(run_dir, "checkpoints"), cfg.keep_checkpoints)
  host: Dict[str, Any] = {"wall_time": 0.0}
  if resume:
    if ckpt.latest_step() is None:
      raise ConfigError(f"--resume {run_dir}: no checkpoint in {run_dir}/checkpoints")
    state, host = ckpt.restore(
      jax.eval_shape(trainer.init, key), scratch=envs.is_scratch_leaf, added=envs.is_added_leaf
    )
    print(f"resumed from chunk {int(state.chunk)}", flush=True)
  else:
    state = trainer.init(key)
  log = common.MetricsLog(run_dir, cfg.num_seeds)
  chunk = int(state.chunk)
  if resume:
    log.truncate_after(chunk)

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
  per_chunk = cfg.steps_per_chunk
  bar = None
  if not args.no_progress:
    bar = tqdm(
      total=cfg.num_chunks * per_chunk,
      initial=chunk * per_chunk,
      unit="step",
      unit_scale=True,
      desc="env steps/seed",
      dynamic_ncols=True,
    )
  wall0, t_start = float(host.get("wall_time", 0.0)), time.time()

  def save(c):
    wall = wall0 + time.time() - t_start
    ckpt.save(c, state, host={"wall_time": wall, "env_steps": c * per_chunk})

  last_ckpt, code = chunk, 0
  try:
    while chunk < cfg.num_chunks and not interrupted["flag"]:
      t0 = time.time()
      state, metrics = trainer.train_chunk(state)
      metrics = jax.tree.map(np.asarray, metrics)  # blocks until the chunk is done
      dt = time.time() - t0
      chunk += 1
      sps = per_chunk * cfg.num_seeds / dt
      metrics["updates_per_s"] = np.full((cfg.num_seeds,), cfg.updates_per_chunk / dt)
      log.write(chunk, chunk * per_chunk, sps, wall0 + time.time() - t_start, metrics)
      if bar is not None:
        ret = metrics["episode_return"]
        post = {"sps": f"{sps:,.0f}", "utd": f"{cfg.utd:g}"}
        if np.any(~np.isnan(ret)):
          post["ret"] = f"{np.nanmean(ret):.1f}"
        if np.any(~np.isnan(metrics["alpha"])):
          post["alpha"] = f"{np.nanmean(metrics['alpha']):.3f}"
        bar.set_postfix(post, refresh=False)
        bar.update(per_chunk)
      if cfg.checkpoint_every and chunk - last_ckpt >= cfg.checkpoint_every:
        save(chunk)
        last_ckpt = chunk
    save(chunk)
    if interrupted["flag"] and chunk < cfg.num_chunks:
      print(
        f"saved checkpoint at chunk {chunk} in {run_dir}/checkpoints; "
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
  return code


if __name__ == "__main__":
  sys.exit(main())
