"""Command line, run directory, logging and checkpoints shared by the PPO experiments.

An experiment module (``experiments/ppo_metaworld.py``, ``ppo_ant.py``) only describes its env
family and defaults in an :class:`Experiment` and calls :func:`main`. The config machinery is
generic: :func:`add_config_flags`, :func:`config_flags` and :func:`parse_set` work for any frozen
config dataclass whose fields are declared with :func:`mfsc_jax.fields.field`, and
:class:`Parser` is argparse with one-line errors.

Order of work: parse -> resolve the config (preset, then per-field flags / ``--set``) ->
validate (config, env name, views) -> print the resolved config -> build the env, save the
config -> compile and train. Any input error prints one ``error:`` line naming the valid
choices and exits with status 2, without a traceback.

Run directory ``runs/<name>/``: ``config.json``, ``metrics.csv`` (one row per iteration and
seed), ``tb/`` (TensorBoard events), ``checkpoints/`` (orbax; every ``checkpoint_every``
iterations, at the end, and on Ctrl-C). ``--resume runs/<name>`` continues a run from its newest
intact checkpoint (``--resume-step N``: that one) with its saved config (only host-loop fields
may be changed); newer steps, damaged or not, are moved to ``checkpoints.skipped/``. A name
whose run stopped before its first checkpoint can be started again. Signals: see
``experiments/interrupts.py``.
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
import shutil
import sys
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import jax
import numpy as np
from jax.experimental import multihost_utils
from tensorboardX import SummaryWriter
from tqdm import tqdm

import envs  # jax + registry; env families are imported lazily by envs.registered()
from envs import noisy_view
from experiments import interrupts
from mfsc_jax import checkpoint as ckpt_lib
from mfsc_jax import config as config_lib
from mfsc_jax import distributed, fields, ppo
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
  task_family: str = ""  # envs' family of this entry point's tasks ("metaworld", "ant")

  def family(self) -> str:
    return self.task_family or env_family(self.env_prefix + self.default_task)

  def tasks(self) -> List[str]:
    """This entry point's --task names (the registered envs of its family)."""
    return sorted(
      n[len(self.env_prefix) :]
      for n in envs.registered()
      if n.startswith(self.env_prefix) and env_family(n) == self.family()
    )


def env_family(name: str) -> str:
  """``"metaworld/drawer-close"`` -> ``"metaworld"``, ``"ant-nocolor"`` -> ``"ant"``."""
  return name.split("/")[0].split("-")[0]


# --------------------------------------------------------------------------- parsing


class Parser(argparse.ArgumentParser):
  """argparse with one-line errors (``prog: error: ...``, exit status 2): the usage is printed
  only for --help. ``epilog_fn`` (a callable) adds text computed only when help is shown."""

  def __init__(self, *a, epilog_fn: Optional[Callable[[], str]] = None, **kw):
    super().__init__(*a, **kw)
    self.epilog_fn = epilog_fn

  def format_help(self) -> str:
    text = super().format_help()
    return text + ("\n" + self.epilog_fn() + "\n" if self.epilog_fn else "")

  def error(self, message: str):
    self.exit(2, f"{self.prog}: error: {message} (--help for usage)\n")


def add_config_flags(
  parser: argparse.ArgumentParser,
  cls,
  defaults: Optional[Dict[str, Any]] = None,
  presets: Optional[Dict[str, Dict[str, Any]]] = None,
  title: str = "config fields",
) -> None:
  """A ``--field-name VALUE`` flag (dest ``field__<name>``, default None) for every field of the
  frozen dataclass ``cls`` made with :func:`mfsc_jax.fields.field`; its help is the field's doc,
  unit, valid values and default (``defaults[name]`` where given, e.g. the entry point's
  default preset) plus the presets that set another value. Flags the parser has already are
  left to it."""
  group = parser.add_argument_group(title)
  defaults = defaults or {}
  for f in dataclasses.fields(cls):
    flag = "--" + f.name.replace("_", "-")
    if flag in parser._option_string_actions:
      continue
    default = defaults.get(f.name, f.default)
    text = fields.describe(cls, f, default)
    other = [
      f"{name} {fields.format_value(values[f.name])}"
      for name, values in (presets or {}).items()
      if f.name in values and values[f.name] != default
    ]
    if other:
      text = text[:-1] + f"; --preset {', '.join(other)})"
    group.add_argument(
      flag,
      dest=f"field__{f.name}",
      default=None,
      metavar=fields.type_name(cls, f),
      help=text.replace("%", "%%"),
    )


def config_flags(args, cls) -> Dict[str, Any]:
  """``{field: value}`` of the config flags given (see :func:`add_config_flags`)."""
  out = {}
  for f in dataclasses.fields(cls):
    text = getattr(args, f"field__{f.name}", None)
    if text is not None:
      out[f.name] = fields.parse(cls, f, text)
  return out


def parse_set(items: Sequence[str], cls=TrainConfig) -> Dict[str, Any]:
  """``--set FIELD=VALUE`` items -> {field: parsed value}; ConfigError names the valid fields."""
  by_name = {f.name: f for f in dataclasses.fields(cls)}
  out: Dict[str, Any] = {}
  for item in items:
    if "=" not in item:
      raise ConfigError(f"--set expects FIELD=VALUE, got {item!r}")
    name, text = item.split("=", 1)
    name = name.strip().replace("-", "_")
    if name not in by_name:
      raise ConfigError(f"unknown config field {name!r}; valid fields: {', '.join(by_name)}")
    out[name] = fields.parse(cls, by_name[name], text)
  return out


def preset_values(exp: Experiment, preset: str) -> Dict[str, Any]:
  """The config values of ``preset`` with ``exp``'s defaults over it (no flags)."""
  values: Dict[str, Any] = dict(config_lib.PRESETS[preset])
  values.update(dict(exp.defaults))
  values.setdefault("env", exp.env_prefix + exp.default_task)
  return values


def _tasks_epilog(exp: Experiment) -> Callable[[], str]:
  def text() -> str:
    others = sorted(n for n in envs.registered() if n.startswith(exp.extra_env_prefixes))
    line = f"tasks (--task, default {exp.default_task}): {', '.join(exp.tasks())}"
    if others:
      line += f"\nother envs (--env, CPU demos): {', '.join(others)}"
    return line

  return text


def add_run_flags(p: argparse.ArgumentParser, unit: str) -> None:
  """The run directory, resume, dry-run, compile-cache and progress flags every entry point has.

  ``unit`` names what a checkpoint is numbered by (``iteration`` for PPO, ``chunk`` for SAC).
  """
  p.add_argument("--name", default=None, help="run name: the run directory is <runs-dir>/<name>")
  p.add_argument("--runs-dir", default="runs", help="where run directories go (default runs)")
  p.add_argument(
    "--resume",
    default=None,
    metavar="RUN_DIR",
    help="continue a run from its newest intact checkpoint, with its saved config",
  )
  p.add_argument(
    "--resume-step",
    type=int,
    default=None,
    metavar="N",
    help=f"with --resume: continue from the checkpoint of {unit} N",
  )
  p.add_argument("--dry-run", action="store_true", help="resolve, validate, print; no training")
  p.add_argument(
    "--compile-cache",
    default=os.environ.get("MFSC_COMPILE_CACHE", ""),
    help="JAX persistent compilation cache directory ('' = off)",
  )
  p.add_argument(
    "--no-progress", action="store_true", help="no tqdm bar: one line per chunk instead"
  )


def build_parser(exp: Experiment) -> argparse.ArgumentParser:
  p = Parser(
    prog=exp.prog,
    usage="%(prog)s [--task TASK | --env ENV] [--algo ALGO] [--preset PRESET] [options]\n"
    "       [--<config-field> VALUE ...]   (every option and config field below)",
    description=exp.description,
    formatter_class=argparse.RawDescriptionHelpFormatter,
    epilog_fn=_tasks_epilog(exp),
  )
  p.add_argument(
    "--task",
    default=None,
    help=f"task name, env '{exp.env_prefix}<task>' (default {exp.default_task}; list below)",
  )
  p.add_argument("--env", default=None, help="full env name instead of --task (e.g. toy/reach)")
  p.add_argument("--algo", default=None, choices=config_lib.ALGOS, help="algorithm (default mfsc)")
  p.add_argument(
    "--preset",
    default=exp.default_preset,
    choices=tuple(config_lib.PRESETS),
    help=f"starting values of the config (default {exp.default_preset}; tiny: a CPU demo on "
    "toy/reach; mfsc_jax/config.py describes each)",
  )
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
  add_run_flags(p, unit="iteration")
  p.add_argument(
    "--coordinator",
    default=None,
    metavar="HOST:PORT",
    help="several hosts: jax.distributed coordinator (process 0's address)",
  )
  p.add_argument("--num-processes", type=int, default=None, help="several hosts: processes")
  p.add_argument("--process-id", type=int, default=None, help="several hosts: this process")
  add_config_flags(
    p,
    TrainConfig,
    preset_values(exp, exp.default_preset),
    presets={k: preset_values(exp, k) for k in config_lib.PRESETS if k != exp.default_preset},
    title=f"config fields (defaults: --preset {exp.default_preset}; also --set field=value)",
  )
  return p


def resolve_config(exp: Experiment, args) -> Tuple[TrainConfig, Tuple[str, ...]]:
  """Preset + experiment defaults + flags; returns the config and the explicitly set fields."""
  values = preset_values(exp, args.preset)
  explicit: Dict[str, Any] = parse_set(args.set)
  explicit.update(config_flags(args, TrainConfig))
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
  values.update(explicit)
  if isinstance(values.get("views"), list):
    values["views"] = tuple(values["views"])
  return TrainConfig(**values), tuple(explicit)


env_options = config_lib.env_options  # one definition, shared with mfsc_jax.run_io


def check_env(exp: Experiment, cfg: TrainConfig, task: Optional[str] = None) -> None:
  """Validates the env name (and ``task``, the --task given) against the registry: a task must
  be one of this entry point's (imports ``envs``, not the env itself)."""
  known = envs.registered()
  tasks = exp.tasks()
  others = sorted(n for n in known if n.startswith(exp.extra_env_prefixes))
  if (task is None and cfg.env in known) or (task is not None and task in tasks):
    return
  if task is not None or cfg.env.startswith(exp.env_prefix):
    name = task if task is not None else cfg.env[len(exp.env_prefix) :]
    raise ConfigError(
      f"unknown task {name!r}; valid tasks: {', '.join(tasks) if tasks else '(none registered)'}"
      + (f" (or --env {', '.join(others)})" if others else "")
    )
  raise ConfigError(f"unknown env {cfg.env!r}; valid envs: {', '.join(known)}")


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


def check_resume_steps(run_dir: str, resume_step: Optional[int]) -> None:
  """ConfigError unless ``run_dir`` has a checkpoint (and step ``resume_step``, when given)."""
  steps = _steps(run_dir)
  if resume_step is not None and resume_step not in steps:
    raise ConfigError(
      f"--resume-step {resume_step}: no such checkpoint in {run_dir}/checkpoints "
      f"(steps: {', '.join(map(str, steps)) or 'none'})"
    )
  if not steps:
    raise ConfigError(
      f"--resume {run_dir}: no checkpoint there (the run stopped before its first); "
      f"start it afresh: --name {os.path.basename(run_dir)} --runs-dir "
      f"{os.path.dirname(run_dir) or '.'} with its flags"
    )


def new_run_dir(args, cfg) -> str:
  """``--runs-dir/--name``, the name defaulting to ``<env>-<algo>-<preset>-<date>``."""
  name = args.name or "{}-{}-{}-{}".format(
    cfg.env.replace("/", "_"),
    cfg.algo,
    args.preset,
    datetime.datetime.now().strftime("%Y%m%d-%H%M%S"),
  )
  return os.path.join(args.runs_dir, name)


def restore_for_resume(
  ckpt, target, run_dir: str, resume_step: Optional[int], unit: str, primary: bool = True
):
  """The newest intact checkpoint (or ``resume_step``) restored onto ``target`` (an
  ``eval_shape`` of the train state): ``(state, host, newer)``. Steps newer than it (damaged,
  or written after it) are the resumed run's to write again: the primary process moves them
  aside and says so in one line (``unit``: what a step counts). ConfigError where none restores."""
  try:
    state, host, step, skipped = ckpt.restore_newest(
      target, step=resume_step, scratch=envs.is_scratch_leaf, added=envs.is_added_leaf
    )
  except (FileNotFoundError, ValueError) as e:  # damaged, or another config's checkpoint
    ckpt.close()
    raise ConfigError(f"--resume {run_dir}: {e}") from None
  newer = [s for s in ckpt.all_steps() if s > step]
  if newer and primary:
    aside = ckpt.set_aside(newer)
    print(
      f"resume: skipped {'; '.join(skipped) or ', '.join(f'step {s}' for s in newer)} "
      f"(moved to {aside}); resuming from {unit} {step}",
      file=sys.stderr,
      flush=True,
    )
  return state, host, newer


def _error(prog: str, msg: str) -> int:
  print(f"{prog}: error: {msg}", file=sys.stderr)
  return 2


def _load_run_config(run_dir: str) -> TrainConfig:
  if not os.path.exists(os.path.join(run_dir, "config.json")):
    raise ConfigError(f"--resume {run_dir}: no config.json there (not a run directory)")
  try:
    return load_run_config(run_dir)[0]
  except (ValueError, KeyError, TypeError) as e:
    raise ConfigError(f"--resume {run_dir}: config.json is unreadable ({e})") from None


def _steps(run_dir: str) -> List[int]:
  """The checkpoint steps on disk (whole or not), from the directory listing."""
  d = os.path.join(run_dir, "checkpoints")
  return sorted(int(n) for n in os.listdir(d) if n.isdigit()) if os.path.isdir(d) else []


def _has_checkpoint(run_dir: str) -> bool:
  return bool(_steps(run_dir))


CPU_WARNING = (
  "warning: JAX found no GPU, training on CPU: expect ~{speed} env steps/s for {what}; {pointer}"
)


def cpu_warning(cfg: TrainConfig) -> Optional[str]:
  """One line for a run on the CPU backend: the speed to expect (docs/NOTEBOOK.md's CPU runs
  on 2 cores: toy/reach 85 (mfsc) - 400 (ppo), Meta-World with the tiny preset's nets 16) and
  the quick CPU configuration; None on an accelerator."""
  if jax.default_backend() != "cpu":
    return None
  if cfg.env.startswith("toy/"):
    return CPU_WARNING.format(
      speed="100-400", what=f"{cfg.env} at small sizes", pointer="--preset tiny keeps it small"
    )
  return CPU_WARNING.format(
    speed="16 (or less)",
    what=f"{cfg.env} from pixels even with the tiny preset's nets (days per million)",
    pointer="for a quick CPU run use --env toy/reach --preset tiny",
  )


def main(exp: Experiment, argv: Optional[Sequence[str]] = None) -> int:
  own = interrupts.current() is None  # an entry point's __main__ installs it before jax
  intr = interrupts.install()
  try:
    return _main(exp, argv, intr)
  finally:
    if own:
      interrupts.release()


def _main(exp: Experiment, argv, intr: interrupts.Interrupts) -> int:
  parser = build_parser(exp)
  args = parser.parse_args(argv)  # bad flags / choices: one error line, exit 2
  intr.ensure_handlers()
  if args.coordinator is not None:  # before anything else touches a JAX backend
    if args.num_processes is None or args.process_id is None:
      return _error(exp.prog, "--coordinator needs --num-processes and --process-id")
    distributed.initialize(args.coordinator, args.num_processes, args.process_id)
  fresh_restart = False
  try:
    if args.resume_step is not None and not args.resume:
      raise ConfigError("--resume-step needs --resume RUN_DIR")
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
      check_resume_steps(run_dir, args.resume_step)
    config_lib.validate(cfg, explicit=explicit)
    check_env(exp, cfg, task=None if args.resume else args.task)
    if args.resume is None:
      run_dir = new_run_dir(args, cfg)
      if os.path.exists(os.path.join(run_dir, "config.json")) and not args.dry_run:
        if _has_checkpoint(run_dir):
          raise ConfigError(
            f"run directory {run_dir} exists with checkpoints; continue it with --resume "
            f"{run_dir}, or give another --name"
          )
        fresh_restart = True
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
  warning = cpu_warning(cfg)
  if warning:
    print(warning, file=sys.stderr, flush=True)
  if fresh_restart:
    print(
      f"{run_dir} has no checkpoint (an earlier start stopped before its first): starting it "
      "afresh",
      file=sys.stderr,
      flush=True,
    )
  try:
    return _run(
      exp,
      args,
      cfg,
      run_dir,
      n_iter,
      resume=args.resume is not None,
      intr=intr,
      fresh_restart=fresh_restart,
    )
  except ConfigError as e:
    return _error(exp.prog, str(e))


def _clear_run_dir(run_dir: str) -> None:
  """What a start that stopped before its first checkpoint left: config, metrics, events."""
  for name in ("config.json", "metrics.csv"):
    path = os.path.join(run_dir, name)
    if os.path.exists(path):
      os.remove(path)
  for name in ("tb", "checkpoints"):
    path = os.path.join(run_dir, name)
    if os.path.isdir(path):
      shutil.rmtree(path)


def _run(
  exp: Experiment,
  args,
  cfg: TrainConfig,
  run_dir: str,
  n_iter: int,
  resume: bool,
  intr: interrupts.Interrupts,
  fresh_restart: bool = False,
) -> int:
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
  intr.ensure_handlers()  # after the env family's imports
  njmax = getattr(env, "njmax", None)  # constraint rows per world; the kept run is checked on it
  primary = jax.process_index() == 0  # several processes: only process 0 writes the run dir
  env = noisy_view.wrap(env, cfg.noisy_view)  # env.views gains "noise" (saved in config.json)
  # The run directory is created only once the env could be built from the config.
  if not resume and primary:
    if fresh_restart:
      _clear_run_dir(run_dir)
    created = not os.path.exists(run_dir)
    os.makedirs(run_dir, exist_ok=True)
    # Stopped before the first checkpoint: the directory goes again, the name stays free.
    intr.on_exit_now.append(
      (lambda: shutil.rmtree(run_dir, ignore_errors=True))
      if created
      else (lambda: _clear_run_dir(run_dir))
    )
    with open(os.path.join(run_dir, "config.json"), "w") as f:
      json.dump(
        {
          "config": cfg.to_dict(),
          "env_options": env_options(cfg),
          "env_views": list(env.views),
          "env_njmax": njmax,
          "env_contacts_per_world": getattr(env, "contacts_per_world", None),
          "argv": sys.argv,
          "preset": args.preset,
        },
        f,
        indent=1,
        default=list,
      )
  os.makedirs(run_dir, exist_ok=True)
  trainer = ppo.make_train(cfg, env)
  key = jax.random.PRNGKey(cfg.seed)
  ckpt = ckpt_lib.Checkpointer(os.path.join(run_dir, "checkpoints"), cfg.keep_checkpoints)
  host = {"wall_time": 0.0}
  if resume:
    state, host, newer = restore_for_resume(
      ckpt, jax.eval_shape(trainer.init, key), run_dir, args.resume_step, "iteration", primary
    )
    if newer and jax.process_count() > 1:  # every process sees the steps the primary moved
      multihost_utils.sync_global_devices("checkpoint steps set aside")
      ckpt.reload()
    print(f"resumed from iteration {int(state.iteration)}", flush=True)
    intr.checkpoint_done(int(state.iteration))
  else:
    state = trainer.init(key)
  log = MetricsLog(
    run_dir if primary else os.path.join(run_dir, f"process{jax.process_index()}"), cfg.num_seeds
  )
  if resume:
    log.truncate_after(int(state.iteration))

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
    intr.enter("checkpoint")
    ckpt.save(
      iteration,
      state,
      host={"wall_time": wall0 + time.time() - t_start, "env_steps": iteration * steps_per_iter},
      wait=False,
    )
    ckpt.wait_written()
    intr.hold("checkpoint")  # tests: orbax's files written, the host file not yet
    ckpt.wait()
    intr.checkpoint_done(iteration)

  wall0, t_start = float(host.get("wall_time", 0.0)), time.time()
  last_ckpt = it
  code = 0
  first = True
  say = (lambda msg: tqdm.write(msg, file=sys.stderr)) if bar is not None else _stderr
  try:
    while it < n_iter and not intr.requested.is_set():
      if first:
        say(
          "compiling the training program, then running its first chunk (once per run; "
          "minutes on CPU)"
        )
        intr.enter("compile")
        intr.hold("compile")
      else:
        intr.enter("chunk", iteration=it + cfg.iters_per_chunk)
      t0 = time.time()
      state, metrics = trainer.train_chunk(state)
      metrics = jax.tree.map(np.asarray, metrics)  # blocks until the chunk is done
      dt = time.time() - t0
      if not first:
        intr.chunk_done()
      intr.enter("host")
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
      post = _postfix(metrics, sps)
      if bar is not None:
        bar.set_postfix(post, refresh=False)
        bar.update(n * steps_per_iter)
      elif primary:
        _stderr(
          f"iteration {it}/{n_iter} ({it * steps_per_iter} env steps per seed, "
          f"{time.time() - t0:.1f} s{' incl. compile' if first else ''}): "
          + ", ".join(f"{k} {v}" for k, v in post.items())
        )
      first = False
      if cfg.checkpoint_every and it - last_ckpt >= cfg.checkpoint_every:
        save(it)
        last_ckpt = it
    if it not in ckpt.all_steps():
      save(it)
    intr.enter("done")
    if intr.requested.is_set() and it < n_iter:
      say(
        f"saved checkpoint at iteration {it} in {run_dir}/checkpoints; "
        f"continue with --resume {run_dir}"
      )
      code = interrupts.EXIT_CODE
  finally:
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


def _stderr(msg: str) -> None:
  print(msg, file=sys.stderr, flush=True)


def _postfix(metrics: Dict[str, Any], sps: float) -> Dict[str, str]:
  """The progress line's numbers: env steps/s, mean return, KL and success of the chunk."""
  ret = metrics["episode_return"]
  post = {
    "sps": f"{sps:,.0f}",
    "ret": f"{np.nanmean(ret):.2f}" if np.any(~np.isnan(ret)) else "nan",
    "kl": f"{np.mean(metrics['approx_kl']):.3f}",
  }
  succ = metrics.get("success_rate")
  if succ is not None and np.any(~np.isnan(succ)):
    post["succ"] = f"{np.nanmean(succ):.2f}"
  return post
