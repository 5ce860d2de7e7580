"""The generated results of docs/REPRODUCTION.md, from kept run data alone.

  python -m benchmarks.reproduction                   # rewrite the generated block + figures
  python -m benchmarks.reproduction --check           # exit 1 if the doc's block is stale
  python -m benchmarks.reproduction --runs docs/reproduction/runs \\
      --calibration docs/reproduction/calibration --dmc docs/reproduction/dmc \\
      --doc docs/REPRODUCTION.md --figures docs/reproduction

Only the text between the lines ``<!-- BEGIN GENERATED RESULTS -->`` and
``<!-- END GENERATED RESULTS -->`` of ``--doc`` is replaced (both markers are appended at the end
when the doc has neither); everything outside them stays byte for byte. One PNG per task with
runs goes into ``--figures`` (``<task>.png``). The output has no timestamps: the same runs give
the same block, which is what ``--check`` compares.

Runs: every directory under ``--runs`` (pixel runs, experiments/common.py) or ``--calibration``
(state-PPO runs, experiments/state_ppo.py) holding ``config.json`` + ``metrics.csv``;
``run.json`` (``device`` / ``date`` / ``commit``) and ``eval_sweep.csv``
(experiments/eval_sweep.py) are optional. A missing directory means no runs yet. A run belongs
to a cell (task, arm): the task from ``config.env``, the arm from ``algo`` and the ablation
flags (``ARM_NAMES``). A seed is keyed ``(config.seed, config.first_seed + index)`` for pixel
runs and ``(config.seed,)`` for state-PPO runs; one key twice in a cell is an error.

The protocol's metric, per seed (env steps are per seed; W = 200,000):
  * success@X: sum of success_rate * episodes over the rows with X - W < env_steps <= X,
    divided by the sum of their episodes (rows where no episode ended add nothing; NaN when
    none ended in the window). return@X likewise with episode_return (Ant, scored by return).
  * a seed has reached X when its last row is at env_steps >= X - (num_envs * num_steps);
    otherwise it is incomplete at X and left out of the mean there. A state-PPO calibration
    run with ``stop_at_success`` > 0 whose last window reached it is "stopped" at later X.
  * first L: the first row at env_steps X >= W whose window success is >= L, up to the horizon
    (4M; Ant 5M); a seed past the horizon without it counts as never (+inf in the median).
  * AUC: mean of success@X over X = W, 2W, ..., horizon (no episodes = 0), or of return@X for
    Ant (points without episodes left out), for seeds that reached the horizon.
  * cell: mean over the seeds with a value, Student-t 95% interval (none for one seed).
Claims: MFSC against RAD and PPO on every task, final value and AUC: 32 two-sided Welch t-tests,
Holm's step-down at family-wise alpha = 0.05.

DMC (protocol amendment 4): every SAC run (``learner: "sac"`` in config.json, written by
experiments/sac_dmc.py) under ``--dmc``, a cell per (task, MFSC | SAC), seeds keyed
``(config.seed, index)``. score@1M of a seed: episode-weighted ``episode_return`` over the rows
with 950k < sim_steps <= 1M (simulator steps, action repeat included); incomplete below 1M.
Per cell mean ± sample sd and Student-t 95% interval, against the paper's mean ± 2 sd; MFSC >
SAC on the four paper tasks: 4 Welch t-tests, Holm at alpha = 0.05, a family of their own.

Exit status: 0 written (or --check: up to date), 1 --check found the block stale, 2 bad input
(one line on stderr).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import sys
import warnings
from typing import Dict, List, Optional, Sequence, Tuple, Union

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from scipy import stats

from experiments import calibration as calibration_lib

BEGIN = "<!-- BEGIN GENERATED RESULTS -->"
END = "<!-- END GENERATED RESULTS -->"
WINDOW = 200_000
ALPHA = 0.05
CONFIDENCE = 0.95
FIRST_LEVEL = 0.8
CALIBRATION_LEVELS = (0.5, 0.8)
# state-PPO runs under the calibration directory: ours (experiments.state_ppo) and the protocol's
# independent check, Stable-Baselines3's PPO (experiments.sb3_ppo)
STATE_ALGOS = ("state_ppo", "sb3_ppo")

METAWORLD_TASKS = (
  "box-close",
  "drawer-close",
  "hammer",
  "peg-unplug-side",
  "push-wall",
  "window-open",
)
ANT_TASKS = ("ant", "ant-nocolor")
TASKS = METAWORLD_TASKS + ANT_TASKS
CORE_ARMS = ("MFSC", "RAD", "PPO")
VARIANT_ARMS = ("MFSC w/o Bis", "MFSC w/o MLR", "MFSC w/o SAFM", "MFSC (L_dyn trained)")
ABLATION_TASK = "box-close"
ABLATION_ARMS = ("MFSC",) + VARIANT_ARMS
MISSING_VIEW_TASKS = ("peg-unplug-side", "drawer-close", "window-open")
CONDITIONS = (
  ("full", "full"),
  ("missing:view1", "missing view1"),
  ("missing:view2", "missing view2"),
  ("missing:view3", "missing view3"),
  ("missing:random", "missing random"),
  ("noisy", "noisy view"),
)
# MFSC ablation flags: the headline arm has all at these values (the released code's untrained
# dynamics ensemble, dyn=False); exactly one flag off its value names an ablation arm.
MFSC_DEFAULTS = (("dyn", False), ("bisim", True), ("mlr", True), ("fusion", "attention"))
ARM_NAMES = {
  ("dyn", True): "MFSC (L_dyn trained)",
  ("bisim", False): "MFSC w/o Bis",
  ("mlr", False): "MFSC w/o MLR",
  ("fusion", "mean"): "MFSC w/o SAFM",
}
# fields that change what a run learns besides the arm: a cell pooling runs that differ in one
# of them says so under its table
PIXEL_SHAPE_FIELDS = (
  "num_envs",
  "num_steps",
  "minibatch_size",
  "update_epochs",
  "compute_dtype",
  "standardize_fused",
)
STATE_SHAPE_FIELDS = ("heads", "standardize_fused")

INCOMPLETE = "incomplete"
STOPPED = "stopped"
Value = Union[float, str]  # a number (NaN: no episode in the window), INCOMPLETE or STOPPED


class InputError(Exception):
  """Bad run data: reported as one line, no traceback."""


@dataclasses.dataclass(frozen=True)
class Protocol:
  """What a task is scored on: ``metric`` at ``checkpoints`` (env steps per seed)."""

  horizon: int
  checkpoints: Tuple[int, ...]
  metric: str  # "success_rate" (Meta-World) or "episode_return" (Ant)

  @property
  def name(self) -> str:
    return "success" if self.metric == "success_rate" else "return"

  @property
  def auc_points(self) -> np.ndarray:
    return np.arange(WINDOW, self.horizon + 1, WINDOW)


def protocol(task: str) -> Protocol:
  if task in ANT_TASKS:
    return Protocol(5_000_000, (500_000, 1_000_000, 2_000_000, 5_000_000), "episode_return")
  return Protocol(4_000_000, (500_000, 1_000_000, 2_000_000, 4_000_000), "success_rate")


def steps_label(x: float) -> str:
  """``3997696 -> "4.00M"``; in the first-L median ``"1.23M"``."""
  return f"{x / 1e6:.2f}M"


def horizon_label(x: int) -> str:
  return f"{x / 1e6:g}M"


# --------------------------------------------------------------------------- per seed


@dataclasses.dataclass
class Seed:
  """One seed's logged rows (each array (T,), sorted by env steps, a row per iteration).

  ``env_steps`` cumulative env steps of this seed; ``episodes`` episodes that ended in the
  iteration; ``success_rate`` / ``episode_return`` their mean (NaN where none ended);
  ``iter_steps`` env steps per iteration (num_envs * num_steps); ``stop_at`` the run's
  ``stop_at_success`` (0 = none).
  """

  key: Tuple[int, ...]
  run: str
  env_steps: np.ndarray
  episodes: np.ndarray
  success_rate: np.ndarray
  episode_return: np.ndarray
  iter_steps: int
  stop_at: float = 0.0

  def __post_init__(self):
    self._cum = {}
    for m in ("success_rate", "episode_return"):
      v = getattr(self, m)
      ok = (self.episodes > 0) & np.isfinite(v)
      w = np.where(ok, self.episodes, 0.0)
      self._cum[m] = (
        np.concatenate([[0.0], np.cumsum(w * np.where(ok, v, 0.0))]),
        np.concatenate([[0.0], np.cumsum(w)]),
      )

  @property
  def key_label(self) -> str:
    return ":".join(str(k) for k in self.key)

  @property
  def last(self) -> float:
    return float(self.env_steps[-1])

  def window(self, x: float, metric: str = "success_rate") -> float:
    """Episode-weighted ``metric`` over the rows with ``x - W < env_steps <= x`` (NaN: none)."""
    num, den = self._cum[metric]
    lo = np.searchsorted(self.env_steps, x - WINDOW, side="right")
    hi = np.searchsorted(self.env_steps, x, side="right")
    d = den[hi] - den[lo]
    return float((num[hi] - num[lo]) / d) if d > 0 else math.nan

  def reached(self, x: float) -> bool:
    return self.last >= x - self.iter_steps

  @property
  def stopped(self) -> bool:
    """Ended early by design: its last window reached the run's ``stop_at_success``."""
    return self.stop_at > 0 and self.window(self.last) >= self.stop_at

  def value_at(self, x: float, metric: str) -> Value:
    if self.reached(x):
      return self.window(x, metric)
    return STOPPED if self.stopped else INCOMPLETE

  def first_at(self, level: float, horizon: float) -> Optional[float]:
    """Env steps of the first row at >= W whose window success is >= ``level``, up to
    ``horizon``; inf if the seed ran to the horizon without; None if it is incomplete (a
    calibration run stopped at ``stop_at`` has its crossing at its last row)."""
    rows = self.env_steps[(self.env_steps >= WINDOW) & (self.env_steps <= horizon)]
    for x in rows:
      if self.window(x) >= level:
        return float(x)
    return math.inf if self.reached(horizon) else None

  def auc(self, proto: Protocol) -> Optional[float]:
    """Mean of the windowed metric over W, 2W, ..., horizon; None unless it reached it."""
    if not self.reached(proto.horizon):
      return None
    v = np.array([self.window(x, proto.metric) for x in proto.auc_points])
    if proto.metric == "success_rate":
      return float(np.mean(np.where(np.isnan(v), 0.0, v)))
    return float(np.mean(v[np.isfinite(v)])) if np.isfinite(v).any() else math.nan


# --------------------------------------------------------------------------- runs


@dataclasses.dataclass
class Run:
  path: str  # as shown: "<root name>/<relative path>"
  kind: str  # "pixel" or "state"
  config: Dict
  task: Optional[str]  # None: excluded (see ``excluded``)
  arm: Optional[str]
  excluded: str = ""
  device: str = "?"
  date: str = "?"
  commit: str = "?"
  seeds: List[Seed] = dataclasses.field(default_factory=list)
  evals: Dict[str, List[float]] = dataclasses.field(default_factory=dict)  # condition -> seeds


def find_run_dirs(root: str) -> List[str]:
  """Run directories under ``root`` (sorted; a run's own subdirectories are not searched)."""
  if not os.path.isdir(root):
    return []
  found, seen = [], set()
  for d, subdirs, files in os.walk(root, followlinks=True):
    if os.path.realpath(d) in seen:  # a link back up the tree
      subdirs[:] = []
      continue
    seen.add(os.path.realpath(d))
    subdirs.sort()
    has_cfg, has_metrics = "config.json" in files, "metrics.csv" in files
    if has_cfg != has_metrics:
      raise InputError(
        f"{d}: has {'config.json' if has_cfg else 'metrics.csv'} but no "
        f"{'metrics.csv' if has_cfg else 'config.json'}"
      )
    if has_cfg:
      found.append(d)
      subdirs[:] = []
  return found


def _num(x) -> float:
  try:
    return float(x)
  except (TypeError, ValueError):
    return math.nan


def _int_field(cfg: Dict, key: str, run_dir: str) -> int:
  v = cfg.get(key)
  if v is None:
    return 0
  if isinstance(v, bool) or not isinstance(v, int):
    raise InputError(f"{run_dir}/config.json: {key} is {v!r}, not an integer")
  return v


def read_json(path: str) -> Dict:
  """The JSON object in ``path``; InputError (one line) if unreadable or not an object."""
  try:
    with open(path) as f:
      out = json.load(f)
  except (OSError, ValueError) as e:
    raise InputError(f"{path}: not readable JSON ({e})") from None
  if not isinstance(out, dict):
    raise InputError(f"{path}: not a JSON object")
  return out


def read_metrics(path: str, extra: Sequence[str] = ()) -> Dict[int, Dict[str, np.ndarray]]:
  """``{seed index: {column: (T,)}}`` from a long-layout metrics.csv (a row per iteration and
  seed; a repeated env_steps of one seed, from a resumed run, keeps its last row); ``extra``:
  further columns the file must have (a SAC run's ``sim_steps``)."""
  try:
    with open(path, newline="") as f:
      reader = csv.DictReader(f)
      cols = reader.fieldnames or []
      rows = list(reader)
  except (OSError, csv.Error, UnicodeDecodeError) as e:
    raise InputError(f"{path}: not readable ({e})") from None
  for c in ("env_steps", "episodes", *extra):
    if c not in cols:
      raise InputError(f"{path}: no {c!r} column")
  if not rows:
    raise InputError(f"{path}: no rows")
  per: Dict[int, Dict[float, Dict]] = {}
  for i, r in enumerate(rows):
    step, seed = _num(r.get("env_steps")), _num(r.get("seed", 0))
    if not (math.isfinite(step) and math.isfinite(seed)):
      raise InputError(
        f"{path}: row {i + 2} has env_steps {r.get('env_steps')!r}, seed {r.get('seed')!r}"
      )
    per.setdefault(int(seed), {})[step] = r
  out = {}
  for seed, by_step in sorted(per.items()):
    steps = sorted(by_step)
    out[seed] = {"env_steps": np.array(steps, np.float64)}
    for c in ("episodes", "success_rate", "episode_return", *extra):
      out[seed][c] = np.array([_num(by_step[s].get(c)) for s in steps], np.float64)
    out[seed]["episodes"] = np.where(np.isfinite(out[seed]["episodes"]), out[seed]["episodes"], 0.0)
  return out


def read_eval(path: str) -> Dict[str, List[float]]:
  """``{condition: per-seed success rates}`` of the deterministic rows of an eval_sweep.csv
  (the latest checkpoint where it holds several)."""
  need = ("condition", "mode", "metric", "per_seed", "checkpoint_step")
  try:
    with open(path, newline="") as f:
      reader = csv.DictReader(f)
      cols = reader.fieldnames or []
      rows = list(reader)
  except (OSError, csv.Error, UnicodeDecodeError) as e:
    raise InputError(f"{path}: not readable ({e})") from None
  missing = [c for c in need if c not in cols]
  if missing:
    raise InputError(f"{path}: no {', '.join(repr(c) for c in missing)} column")
  best: Dict[str, Tuple[float, List[float]]] = {}
  for r in rows:
    if r["mode"] != "deterministic" or r["metric"] != "success_rate":
      continue
    vals = [_num(v) for v in r["per_seed"].split(";") if v.strip()]
    step = _num(r["checkpoint_step"])
    step = -math.inf if math.isnan(step) else step
    if r["condition"] not in best or step >= best[r["condition"]][0]:
      best[r["condition"]] = (step, vals)
  return {c: v for c, (_, v) in best.items()}


def task_of(env: str) -> Optional[str]:
  """``"metaworld/box-close" -> "box-close"``, ``"ant"`` / ``"ant/ant-nocolor"`` -> Ant task."""
  if env.startswith("metaworld/"):
    t = env[len("metaworld/") :]
    t = t[:-3] if t.endswith("-v3") else t
    return t if t in METAWORLD_TASKS else None
  t = env.split("/")[-1]
  return t if t in ANT_TASKS else None


def arm_of(cfg: Dict) -> Optional[str]:
  """The arm a run's config belongs to (None: not a protocol algorithm)."""
  algo = cfg.get("algo")
  if algo in STATE_ALGOS:
    who = " (SB3)" if algo == "sb3_ppo" else ""
    reward = " v1 reward" if cfg.get("reward_version", "v3") == "v1" else ""
    return (
      f"state PPO{who} {cfg.get('num_envs')}x{cfg.get('num_steps')}/"
      f"{cfg.get('minibatch_size')}/{cfg.get('epochs')}{reward}"
    )
  if algo == "rad":
    arm = "RAD"
  elif algo == "ppo":
    arm = "PPO"
  elif algo == "mfsc":
    off = [(k, cfg.get(k, d)) for k, d in MFSC_DEFAULTS if cfg.get(k, d) != d]
    if not off:
      arm = "MFSC"
    elif len(off) == 1 and off[0] in ARM_NAMES:
      arm = ARM_NAMES[off[0]]
    else:
      arm = "MFSC (other: " + ", ".join(f"{k}={v}" for k, v in off) + ")"
  else:
    return None
  return arm + " +noisy view" if cfg.get("noisy_view") else arm


def _run_header(run_dir: str, root: str) -> Tuple[str, Dict, Dict, Dict[str, str]]:
  """``(shown path, config.json, its "config", {device, date, commit} from run.json)`` of a
  kept run directory; the path is shown relative to ``root``'s parent."""
  rel = os.path.relpath(run_dir, root)
  name = os.path.basename(os.path.normpath(root))
  shown = name if rel == "." else f"{name}/{rel}".replace(os.sep, "/")
  meta = read_json(os.path.join(run_dir, "config.json"))
  cfg = meta.get("config")
  if not isinstance(cfg, dict):
    raise InputError(f'{run_dir}/config.json: no "config" object')
  info_path = os.path.join(run_dir, "run.json")
  info = read_json(info_path) if os.path.exists(info_path) else {}
  where = {k: str(info.get(k) or "?") for k in ("device", "date", "commit")}
  return shown, meta, cfg, where


def _check_unique_seed_keys(runs) -> None:
  """InputError where one (task, arm, seed key) is in two run directories."""
  owner: Dict[Tuple, str] = {}
  for r in runs:
    for s in r.seeds:
      cell = (r.task, r.arm, s.key)
      if cell in owner:
        raise InputError(
          f"seed key {s.key_label} of {r.task} {r.arm} is in two run "
          f"directories: {owner[cell]} and {r.path}"
        )
      owner[cell] = r.path


def load_run(run_dir: str, root: str, kind: str) -> Run:
  shown, _, cfg, where = _run_header(run_dir, root)
  run = Run(path=shown, kind=kind, config=cfg, task=None, arm=None, **where)
  env = cfg.get("env")
  if not isinstance(env, str):
    raise InputError(f'{run_dir}/config.json: no "env" in its config')
  algo = cfg.get("algo")
  if kind == "state" and algo not in STATE_ALGOS:
    run.excluded = (
      f"algo {algo!r} under the calibration directory ({' or '.join(STATE_ALGOS)} expected)"
    )
  elif kind == "pixel" and algo in STATE_ALGOS:
    run.excluded = f"a {algo} run under the pixel-run directory"
  elif task_of(env) is None:
    run.excluded = f"env {env!r} is not a protocol task"
  elif arm_of(cfg) is None:
    run.excluded = f"algo {algo!r} is not a protocol algorithm"
  elif kind == "state" and task_of(env) not in METAWORLD_TASKS:
    run.excluded = f"state PPO on {env!r}: calibration covers Meta-World tasks only"
  if run.excluded:
    return run
  run.task, run.arm = task_of(env), arm_of(cfg)
  metrics = read_metrics(os.path.join(run_dir, "metrics.csv"))
  iter_steps = (
    int(_num(cfg.get("num_envs")) * _num(cfg.get("num_steps")))
    if all(math.isfinite(_num(cfg.get(k))) for k in ("num_envs", "num_steps"))
    else None
  )
  stop_at = _num(cfg.get("stop_at_success", 0.0))
  stop_at = stop_at if math.isfinite(stop_at) and stop_at > 0 else 0.0
  if kind == "state" and len(metrics) > 1:
    raise InputError(
      f"{run_dir}/metrics.csv: a state_ppo run with {len(metrics)} seeds (one expected)"
    )
  base, first = (_int_field(cfg, k, run_dir) for k in ("seed", "first_seed"))
  for index, cols in metrics.items():
    key = (base,) if kind == "state" else (base, first + index)
    steps = cols["env_steps"]
    it = iter_steps if iter_steps else int(steps[0])
    run.seeds.append(
      Seed(
        key=key,
        run=shown,
        env_steps=steps,
        episodes=cols["episodes"],
        success_rate=cols["success_rate"],
        episode_return=cols["episode_return"],
        iter_steps=it,
        stop_at=stop_at,
      )
    )
  eval_path = os.path.join(run_dir, "eval_sweep.csv")
  if kind == "pixel" and os.path.exists(eval_path):
    run.evals = read_eval(eval_path)
  return run


def load_runs(runs_root: str, calibration_root: str) -> List[Run]:
  """Every run under both roots; raises InputError on bad data or a seed key twice in a cell."""
  runs = [load_run(d, runs_root, "pixel") for d in find_run_dirs(runs_root)]
  runs += [load_run(d, calibration_root, "state") for d in find_run_dirs(calibration_root)]
  _check_unique_seed_keys(runs)
  _check_one_reward_per_cell(runs)
  return runs


def reward_version(run: Run) -> str:
  """The Meta-World reward a run trained on ("v3", or "v1": amendments 3 and 5)."""
  return str(run.config.get("reward_version", "v3"))


def _check_one_reward_per_cell(runs) -> None:
  """InputError where a pixel cell pools runs on different rewards: a task's cells run on one
  reward, v1's where state PPO learns the task only on it (amendment 5)."""
  seen: Dict[Tuple, Tuple[str, str]] = {}
  for r in runs:
    if r.excluded or r.kind != "pixel":
      continue
    cell, v = (r.task, r.arm), reward_version(r)
    if cell in seen and seen[cell][0] != v:
      raise InputError(
        f"{r.task} {r.arm} pools runs on two rewards: {seen[cell][1]} ({seen[cell][0]}) and "
        f"{r.path} ({v})"
      )
    seen.setdefault(cell, (v, r.path))


# --------------------------------------------------------------------------- statistics


def t_interval(
  values: Sequence[float], confidence: float = CONFIDENCE
) -> Tuple[float, float, float]:
  """``(mean, low, high)`` Student-t interval (n - 1 dof; low = high = NaN for n < 2)."""
  v = np.asarray(values, np.float64)
  mean = float(np.mean(v))
  if len(v) < 2:
    return mean, math.nan, math.nan
  half = float(
    stats.t.ppf(0.5 + confidence / 2, len(v) - 1) * np.std(v, ddof=1) / math.sqrt(len(v))
  )
  return mean, mean - half, mean + half


def welch(a: Sequence[float], b: Sequence[float]) -> Tuple[float, bool]:
  """Two-sided Welch t-test p-value, and whether both groups have zero variance (then p is 0
  where the means differ, 1 where they are equal)."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  if np.ptp(a) == 0 and np.ptp(b) == 0:
    return (0.0 if a[0] != b[0] else 1.0), True
  with warnings.catch_warnings():  # one group of equal values: scipy warns, p is still right
    warnings.simplefilter("ignore", RuntimeWarning)
    return float(stats.ttest_ind(a, b, equal_var=False).pvalue), False


def holm(pvalues: Sequence[float], alpha: float = ALPHA) -> Tuple[List[bool], List[float]]:
  """Holm's step-down: per test, whether it is rejected and its threshold alpha / (m - rank)
  (rank 0 = smallest p; ties kept in the given order)."""
  m = len(pvalues)
  order = sorted(range(m), key=lambda i: (pvalues[i], i))
  rejected, thresholds = [False] * m, [0.0] * m
  going = True
  for rank, i in enumerate(order):
    thresholds[i] = alpha / (m - rank)
    going = going and pvalues[i] <= thresholds[i]
    rejected[i] = going
  return rejected, thresholds


def _fmt_value(x: float, metric: str) -> str:
  return f"{x:.2f}" if metric == "success_rate" else f"{x:.1f}"


def summary(values: Sequence[Value], metric: str, stop_at: float = 0.0) -> str:
  """A cell: ``"0.72 [0.51, 0.93] (3 of 4 seeds; 1 incomplete)"`` from per-seed values."""
  nums = [v for v in values if not isinstance(v, str) and math.isfinite(v)]
  counts = [
    (sum(1 for v in values if isinstance(v, str) and v == INCOMPLETE), INCOMPLETE),
    (
      sum(1 for v in values if isinstance(v, str) and v == STOPPED),
      f"stopped (reached {stop_at:g})",
    ),
    (sum(1 for v in values if not isinstance(v, str) and not math.isfinite(v)), "no episodes"),
  ]
  counts = [(n, what) for n, what in counts if n]
  if not values:
    return "not run"
  if not nums:
    if len(counts) == 1:
      return counts[0][1]
    return ", ".join(f"{n} {what}" for n, what in counts)
  mean, lo, hi = t_interval(nums)
  out = _fmt_value(mean, metric)
  if len(nums) > 1:
    out += f" [{_fmt_value(lo, metric)}, {_fmt_value(hi, metric)}]"
  if counts:
    out += (
      f" ({len(nums)} of {len(values)} seeds; "
      + ", ".join(f"{n} {what}" for n, what in counts)
      + ")"
    )
  return out


def first_summary(firsts: Sequence[Optional[float]], horizon: int) -> str:
  """``"3 of 4, median 1.23M (1 incomplete)"``: seeds at the level by the horizon, median
  env steps with never = +inf, over the seeds that got there or ran to the horizon."""
  known = [f for f in firsts if f is not None]
  n_inc = len(firsts) - len(known)
  if not known:
    return INCOMPLETE if firsts else "not run"
  med = float(np.median(known))
  out = f"{sum(1 for f in known if math.isfinite(f))} of {len(known)}, median " + (
    f"> {horizon_label(horizon)}" if math.isinf(med) else steps_label(med)
  )
  return out + (f" ({n_inc} incomplete)" if n_inc else "")


# --------------------------------------------------------------------------- cells


@dataclasses.dataclass
class Cell:
  task: str
  arm: str
  runs: List[Run]

  @property
  def seeds(self) -> List[Seed]:
    return [s for r in self.runs for s in r.seeds]

  @property
  def proto(self) -> Protocol:
    return protocol(self.task)

  @property
  def stop_at(self) -> float:
    return max((s.stop_at for s in self.seeds), default=0.0)

  def values_at(self, x: float) -> List[Value]:
    return [s.value_at(x, self.proto.metric) for s in self.seeds]

  def final(self) -> List[float]:
    """Per-seed value at the horizon, complete seeds only."""
    return [
      v for v in self.values_at(self.proto.horizon) if not isinstance(v, str) and math.isfinite(v)
    ]

  def aucs(self) -> List[float]:
    a = [s.auc(self.proto) for s in self.seeds]
    return [v for v in a if v is not None and math.isfinite(v)]

  def devices(self) -> str:
    return ", ".join(sorted({r.device for r in self.runs}))

  def pooled_differences(self) -> List[str]:
    fields = STATE_SHAPE_FIELDS if self.runs[0].kind == "state" else PIXEL_SHAPE_FIELDS
    out = []
    for f in fields:
      vals = sorted({json.dumps(r.config.get(f)) for r in self.runs})
      if len(vals) > 1:
        out.append(f"{f} ({', '.join(vals)})")
    return out


def _arm_order(arm: str) -> Tuple[int, str]:
  if arm.startswith("state PPO"):
    return 0, arm
  fixed = CORE_ARMS + VARIANT_ARMS
  return (1 + fixed.index(arm), "") if arm in fixed else (1 + len(fixed), arm)


def cells_of(runs: Sequence[Run]) -> Dict[Tuple[str, str], Cell]:
  cells: Dict[Tuple[str, str], Cell] = {}
  for r in runs:
    if not r.excluded:
      cells.setdefault((r.task, r.arm), Cell(r.task, r.arm, [])).runs.append(r)
  return cells


# --------------------------------------------------------------------------- markdown


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> List[str]:
  return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + [
    "| " + " | ".join(r) + " |" for r in rows
  ]


def _task_head(task: str) -> List[str]:
  proto = protocol(task)
  head = ["task", "algo", "seeds", "env steps/seed"] + [
    f"{proto.name}@{horizon_label(x)}" for x in (1_000_000, proto.horizon)
  ]
  if proto.metric == "success_rate":
    head.append(f"first {FIRST_LEVEL:g}")
  return head + ["device"]


def _task_row(task: str, arm: str, cell: Optional[Cell]) -> List[str]:
  proto = protocol(task)
  n_cols = len(_task_head(task))
  if cell is None:
    return [task, arm, "0", "—"] + ["not run"] * (n_cols - 5) + ["—"]
  seeds = cell.seeds
  if not arm.startswith("state PPO") and any(reward_version(r) == "v1" for r in cell.runs):
    arm += " (v1 reward)"
  row = [task, arm, str(len(seeds)), steps_label(min(s.last for s in seeds)) if seeds else "—"]
  for x in (1_000_000, proto.horizon):
    row.append(summary(cell.values_at(x), proto.metric, cell.stop_at))
  if proto.metric == "success_rate":
    levels = CALIBRATION_LEVELS if arm.startswith("state PPO") else (FIRST_LEVEL,)
    parts = {
      lv: first_summary([s.first_at(lv, proto.horizon) for s in seeds], proto.horizon)
      for lv in levels
    }
    row.append(
      parts[FIRST_LEVEL]
      if len(parts) == 1
      else "; ".join(f"{lv:g}: {p}" for lv, p in sorted(parts.items(), reverse=True))
    )
  return row + [cell.devices()]


def _per_seed_table(task: str, cells: Sequence[Cell]) -> List[str]:
  proto = protocol(task)
  head = (
    ["algo", "seed key", "run", "last env steps"]
    + [f"{proto.name}@{horizon_label(x)}" for x in proto.checkpoints]
    + [f"AUC {proto.name}"]
  )
  if proto.metric == "success_rate":
    head.append(f"first {FIRST_LEVEL:g}")
  rows = []
  for cell in cells:
    for run, s in ((r, s) for r in cell.runs for s in r.seeds):
      where = f"`{run.path}`" + (f" ({run.date}, {run.commit})" if run.commit != "?" else "")
      row = [cell.arm, s.key_label, where, f"{int(s.last):,}"]
      for x in proto.checkpoints:
        v = s.value_at(x, proto.metric)
        row.append(
          v
          if isinstance(v, str)
          else "no episodes"
          if math.isnan(v)
          else _fmt_value(v, proto.metric)
        )
      auc = s.auc(proto)
      row.append(INCOMPLETE if auc is None else _fmt_value(auc, proto.metric))
      if proto.metric == "success_rate":
        f = s.first_at(FIRST_LEVEL, proto.horizon)
        row.append(INCOMPLETE if f is None else "never" if math.isinf(f) else f"{int(f):,}")
      rows.append(row)
  return _table(head, rows)


def _figure_link(task: str, figures: str, doc: str) -> str:
  rel = os.path.relpath(os.path.join(figures, f"{task}.png"), os.path.dirname(doc) or ".")
  return f"![{task}]({rel.replace(os.sep, '/')})"


def task_section(
  task: str, cells: Dict[Tuple[str, str], Cell], figures: str, doc: str
) -> List[str]:
  mine = sorted((c for (t, _), c in cells.items() if t == task), key=lambda c: _arm_order(c.arm))
  arms = sorted({c.arm for c in mine} | set(CORE_ARMS), key=_arm_order)
  lines = [f"### {task}", ""]
  lines += _table(_task_head(task), [_task_row(task, a, cells.get((task, a))) for a in arms])
  notes = [
    f"{c.arm} pools runs that differ in {'; '.join(c.pooled_differences())}."
    for c in mine
    if c.pooled_differences()
  ]
  if notes:
    lines += [""] + notes
  if mine:
    lines += [
      "",
      _figure_link(task, figures, doc),
      "",
      "<details><summary>per-seed values</summary>",
      "",
    ]
    lines += _per_seed_table(task, mine)
    lines += ["", "</details>"]
  return lines + [""]


@dataclasses.dataclass
class Claim:
  task: str
  other: str
  metric: str  # "final" or "AUC"
  mfsc: List[float]
  rest: List[float]
  p: float = 1.0
  degenerate: bool = False
  runnable: bool = False
  threshold: float = 0.0
  verdict: str = "not run"


def claim_tests(cells: Dict[Tuple[str, str], Cell]) -> List[Claim]:
  """The 32 tests of the family, p-values, Holm thresholds and verdicts."""
  claims = []
  for task in TASKS:
    for other in ("RAD", "PPO"):
      for metric in ("final", "AUC"):
        vals = []
        for arm in ("MFSC", other):
          cell = cells.get((task, arm))
          vals.append([] if cell is None else cell.final() if metric == "final" else cell.aucs())
        c = Claim(task, other, metric, vals[0], vals[1])
        if len(c.mfsc) >= 2 and len(c.rest) >= 2:
          c.runnable = True
          c.p, c.degenerate = welch(c.mfsc, c.rest)
        claims.append(c)
  rejected, thresholds = holm([c.p for c in claims])
  for c, rej, thr in zip(claims, rejected, thresholds):
    c.threshold = thr
    if not c.runnable:
      c.verdict = "not run"
    elif rej and np.mean(c.mfsc) > np.mean(c.rest):
      c.verdict = "holds"
    elif rej and np.mean(c.mfsc) < np.mean(c.rest):
      c.verdict = "reversed"
    else:
      c.verdict = "undecided"
  return claims


def claims_section(cells: Dict[Tuple[str, str], Cell]) -> List[str]:
  claims = claim_tests(cells)
  rows = []
  for c in claims:
    proto = protocol(c.task)
    what = (
      f"{proto.name}@{horizon_label(proto.horizon)}" if c.metric == "final" else f"AUC {proto.name}"
    )
    side = [
      summary(v, proto.metric) + f" (n={len(v)})" if v else "no complete seeds"
      for v in (c.mfsc, c.rest)
    ]
    diff = (
      _fmt_value(float(np.mean(c.mfsc) - np.mean(c.rest)), proto.metric)
      if c.mfsc and c.rest
      else "—"
    )
    if diff[0] not in "-—":
      diff = "+" + diff
    p = f"{c.p:.3g}" + ("*" if c.degenerate else "")
    rows.append(
      [
        c.task,
        f"MFSC > {c.other}",
        what,
        side[0],
        side[1],
        diff,
        p,
        f"{c.threshold:.4g}",
        c.verdict,
      ]
    )
  lines = [
    "### Claims",
    "",
    f"Two-sided Welch t-tests on the complete seeds' values, {len(claims)} tests in one "
    f"family, Holm's step-down at family-wise alpha = {ALPHA:g}; a test with fewer than "
    "2 complete seeds in either arm is not run (p = 1). holds / reversed: rejected with "
    "MFSC's mean above / below the other's.",
    "",
  ]
  return lines + _claim_table(claims, rows, "other") + [""]


def _claim_table(claims, rows: List[List[str]], other: str) -> List[str]:
  """The claims' table, with the zero-variance footnote where any test is degenerate."""
  lines = _table(
    ["task", "claim", "metric", "MFSC", other, "difference", "p", "Holm threshold", "verdict"],
    rows,
  )
  if any(c.degenerate for c in claims):
    lines += [
      "",
      "\\* both arms' per-seed values have zero variance: p = 0 where the means "
      "differ, 1 where they are equal (no t statistic).",
    ]
  return lines


def missing_view_section(cells: Dict[Tuple[str, str], Cell]) -> List[str]:
  rows = []
  for task in MISSING_VIEW_TASKS:
    for arm in CORE_ARMS:
      cell = cells.get((task, arm))
      row = [task, arm]
      for cond, _ in CONDITIONS:
        vals = [v for r in (cell.runs if cell else []) for v in r.evals.get(cond, [])]
        vals = [v for v in vals if math.isfinite(v)]
        row.append(summary(vals, "success_rate") + f" (n={len(vals)})" if vals else "not run")
      rows.append(row)
  lines = [
    "### Missing views",
    "",
    "Success rate of the deterministic policy (each run's eval_sweep.csv, latest "
    "checkpoint; a cell's runs pooled), mean [Student-t 95%] over seeds.",
    "",
  ]
  return lines + _table(["task", "algo"] + [name for _, name in CONDITIONS], rows) + [""]


def ablation_section(cells: Dict[Tuple[str, str], Cell]) -> List[str]:
  lines = [f"### Ablations ({ABLATION_TASK})", ""]
  lines += _table(
    _task_head(ABLATION_TASK),
    [_task_row(ABLATION_TASK, a, cells.get((ABLATION_TASK, a))) for a in ABLATION_ARMS],
  )
  return lines + [""]


def calibration_section(decision: Dict) -> List[str]:
  """The calibration's verdict per (shape, task) and the recipe, from
  ``experiments.calibration.decide`` of the kept calibration runs."""
  word = {True: "learns", False: "fails", None: "undecided"}
  shapes = calibration_lib.COST_ORDER
  rows = [
    [task] + [word[decision["pairs"][(sh, task)]] for sh in shapes]
    for task in calibration_lib.TASKS
  ]
  recipe = decision["recipe"]
  said = (
    f"**Recipe: {recipe}** ({decision['why']})."
    if recipe
    else f"**Recipe: not chosen yet** ({decision['why']}): matrix runs at the `reproduction` "
    "preset's shape are provisional (amendment 2)."
  )
  todo = decision["needed"]
  return (
    [
      "### Calibration (state PPO)",
      "",
      "A (shape, task) pair learns when 2 seeds reach a 200k-window success of 0.5 within "
      "4M env steps and fails when 2 end at 4M without (protocol, step 1).",
      "",
    ]
    + _table(["task", *shapes], rows)
    + ["", said + (f" Runs still needed: {', '.join(todo)}." if todo else ""), ""]
  )


# --------------------------------------------------------------------------- DMC (SAC)

# protocol amendment 4: the paper's SAC-based table on the DeepMind Control Suite from pixels
DMC_TASKS = (
  "cartpole-swingup",
  "cheetah-run",
  "finger-spin",
  "walker-walk",
  "reacher-easy",
  "ball_in_cup-catch",
)
DMC_PAPER_TASKS = DMC_TASKS[:4]
DMC_ARMS = ("MFSC", "SAC")
DMC_BUDGET = 1_000_000  # simulator (control) steps per seed, action repeat included
DMC_WINDOW = 50_000  # score@1M: the episodes that ended in (budget - window, budget]
# the paper's Table "dmc:results" at 1M steps, mean and sd over 4 seeds: MFSC, its SAC column
# (pixel SAC without augmentation) and DrQ-v2 (augmentation, the nearer kin of our `sac`)
DMC_PAPER = {
  "cartpole-swingup": {"MFSC": (832, 29), "SAC": (717, 134), "DrQ-v2": (865, 15)},
  "cheetah-run": {"MFSC": (679, 33), "SAC": (19, 14), "DrQ-v2": (710, 52)},
  "finger-spin": {"MFSC": (977, 7), "SAC": (289, 104), "DrQ-v2": (860, 104)},
  "walker-walk": {"MFSC": (909, 40), "SAC": (41, 17), "DrQ-v2": (770, 371)},
}
# the paper columns a cell is held against (the target: within mean +- 2 sd)
DMC_REFERENCES = {"MFSC": ("MFSC",), "SAC": ("SAC", "DrQ-v2")}
# MFSC-SAC's loss switches: the protocol's cell has all three on (the paper's SAC table)
DMC_MFSC_FLAGS = ("bisim", "mlr", "dyn")


@dataclasses.dataclass
class DMCSeed:
  """One seed of a SAC run: its rows (each (T,), sorted by simulator steps, a row per chunk).

  ``sim_steps`` cumulative simulator steps of this seed (``metrics.csv``'s ``sim_steps``);
  ``episodes`` training episodes that ended in the chunk; ``episode_return`` their mean
  undiscounted return (NaN where none ended).
  """

  key: Tuple[int, ...]
  run: str
  sim_steps: np.ndarray
  episodes: np.ndarray
  episode_return: np.ndarray

  @property
  def key_label(self) -> str:
    return ":".join(str(k) for k in self.key)

  @property
  def last(self) -> float:
    return float(self.sim_steps[-1])

  def score(self, budget: int = DMC_BUDGET, window: int = DMC_WINDOW) -> Value:
    """score@budget: episode-weighted ``episode_return`` over the rows with ``budget - window <
    sim_steps <= budget``; INCOMPLETE when the seed's last row is below ``budget``; NaN when no
    episode ended in the window."""
    if self.last < budget:
      return INCOMPLETE
    x, n, r = self.sim_steps, self.episodes, self.episode_return
    rows = (x > budget - window) & (x <= budget) & (n > 0) & np.isfinite(r)
    den = float(np.sum(n[rows]))
    return float(np.sum(n[rows] * r[rows]) / den) if den > 0 else math.nan


@dataclasses.dataclass
class DMCRun:
  path: str  # as shown: "<root name>/<relative path>"
  config: Dict
  task: Optional[str]
  arm: Optional[str]
  excluded: str = ""
  device: str = "?"
  date: str = "?"
  commit: str = "?"
  seeds: List[DMCSeed] = dataclasses.field(default_factory=list)

  @property
  def worlds(self) -> str:
    """Worlds per seed stepping together (``num_envs``)."""
    return str(self.config.get("num_envs", "?"))

  @property
  def utd(self) -> str:
    """Gradient updates per collected transition (``updates_per_step / num_envs``)."""
    u, e = _num(self.config.get("updates_per_step")), _num(self.config.get("num_envs"))
    return f"{u / e:g}" if math.isfinite(u) and math.isfinite(e) and e > 0 else "?"


def dmc_arm_of(cfg: Dict) -> Tuple[Optional[str], str]:
  """``(arm, why excluded)`` of a SAC run's config."""
  algo = cfg.get("algo")
  if algo == "sac":
    return "SAC", ""
  if algo != "mfsc":
    return None, f"algo {algo!r} is not mfsc or sac"
  off = [k for k in DMC_MFSC_FLAGS if cfg.get(k, True) is not True]
  if off:
    return None, f"an MFSC ablation ({', '.join(f'{k}=false' for k in off)}): no DMC cell"
  return "MFSC", ""


def load_dmc_run(run_dir: str, root: str) -> DMCRun:
  shown, meta, cfg, where = _run_header(run_dir, root)
  run = DMCRun(path=shown, config=cfg, task=None, arm=None, **where)
  env = cfg.get("env")
  task = env[len("dmc/") :] if isinstance(env, str) and env.startswith("dmc/") else None
  arm, why = dmc_arm_of(cfg)
  if meta.get("learner") != "sac":
    run.excluded = "not a SAC run (experiments.sac_dmc writes learner: sac)"
  elif task not in DMC_TASKS:
    run.excluded = f"env {env!r} is not a DMC protocol task"
  elif arm is None:
    run.excluded = why
  if run.excluded:
    return run
  run.task, run.arm = task, arm
  metrics = read_metrics(os.path.join(run_dir, "metrics.csv"), extra=("sim_steps",))
  base = _int_field(cfg, "seed", run_dir)
  for index, cols in metrics.items():
    run.seeds.append(
      DMCSeed(
        key=(base, index),
        run=shown,
        sim_steps=_sim_steps(cols, run_dir),
        episodes=cols["episodes"],
        episode_return=cols["episode_return"],
      )
    )
  return run


def _sim_steps(cols: Dict[str, np.ndarray], run_dir: str) -> np.ndarray:
  """Exact simulator steps of a seed's rows: ``env_steps`` (an integer column) times the action
  repeat that its ``sim_steps`` column (written to 6 significant digits, kept to 4) gives."""
  env, sim = cols["env_steps"], cols["sim_steps"]
  repeat = round(sim[0] / env[0]) if env[0] > 0 and np.isfinite(sim[0]) else 0
  if repeat < 1 or not np.allclose(sim, env * repeat, rtol=1e-3):
    raise InputError(f"{run_dir}/metrics.csv: sim_steps is not env_steps x one action repeat")
  return env * repeat


def load_dmc_runs(root: str) -> List[DMCRun]:
  """Every SAC run under ``root``; InputError on bad data or a seed key twice in a cell."""
  runs = [load_dmc_run(d, root) for d in find_run_dirs(root)]
  _check_unique_seed_keys(runs)
  return runs


def dmc_cells(runs: Sequence[DMCRun]) -> Dict[Tuple[str, str], List[DMCRun]]:
  cells: Dict[Tuple[str, str], List[DMCRun]] = {}
  for r in runs:
    if not r.excluded:
      cells.setdefault((r.task, r.arm), []).append(r)
  return cells


def dmc_scores(runs: Sequence[DMCRun]) -> Tuple[List[float], int, int]:
  """``(complete seeds' scores, incomplete seeds, complete seeds without an episode)``."""
  vals = [s.score() for r in runs for s in r.seeds]
  nums = [v for v in vals if not isinstance(v, str) and math.isfinite(v)]
  incomplete = sum(1 for v in vals if isinstance(v, str))
  return nums, incomplete, len(vals) - len(nums) - incomplete


def _pm(mean: float, sd: float) -> str:
  return f"{mean:.1f} ± {sd:.1f}" if math.isfinite(sd) else f"{mean:.1f}"


def dmc_within(mean: float, ref: Tuple[float, float]) -> bool:
  """Whether ``mean`` lies within the paper's ``mean ± 2 sd`` (closed interval)."""
  return ref[0] - 2 * ref[1] <= mean <= ref[0] + 2 * ref[1]


def _dmc_row(task: str, arm: str, runs: Sequence[DMCRun]) -> List[str]:
  paper = DMC_PAPER.get(task, {})
  refs = [(name, paper[name]) for name in DMC_REFERENCES[arm] if name in paper]
  label = (lambda name: f" ({name})") if len(refs) > 1 else (lambda name: "")
  shown_refs = "; ".join(f"{m} ± {s}{label(name)}" for name, (m, s) in refs)
  if not runs:
    return [task, arm, "0", "—", "not run", "not run", shown_refs or "—", "—", "—", "—", "—"]
  nums, incomplete, empty = dmc_scores(runs)
  seeds = [s for r in runs for s in r.seeds]
  row = [task, arm, str(len(seeds)), steps_label(min(s.last for s in seeds))]
  notes = [(incomplete, INCOMPLETE), (empty, "no episodes")]
  note = ", ".join(f"{n} {what}" for n, what in notes if n)
  if nums:
    v = np.asarray(nums, np.float64)
    sd = float(np.std(v, ddof=1)) if len(v) > 1 else math.nan
    mean, lo, hi = t_interval(v)
    row.append(_pm(mean, sd) + (f" ({len(v)} of {len(seeds)} seeds; {note})" if note else ""))
    row.append(f"[{lo:.1f}, {hi:.1f}]" if len(v) > 1 else "—")
    within = "; ".join(
      ("yes" if dmc_within(mean, ref) else "no") + label(name) for name, ref in refs
    )
  else:
    row += [note or "no episodes", "—"]
    within = "—"
  row += [shown_refs or "—", within or "—"]
  for attr in ("utd", "worlds"):
    row.append("; ".join(sorted({getattr(r, attr) for r in runs})))
  return row + [", ".join(sorted({r.device for r in runs}))]


def dmc_claims(cells: Dict[Tuple[str, str], List[DMCRun]]) -> List[Claim]:
  """The DMC family: MFSC > SAC on score@1M per paper task, Welch + Holm over the 4."""
  claims = []
  for task in DMC_PAPER_TASKS:
    vals = [dmc_scores(cells.get((task, arm), []))[0] for arm in DMC_ARMS]
    c = Claim(task, "SAC", "final", vals[0], vals[1])
    if len(c.mfsc) >= 2 and len(c.rest) >= 2:
      c.runnable = True
      c.p, c.degenerate = welch(c.mfsc, c.rest)
    claims.append(c)
  rejected, thresholds = holm([c.p for c in claims])
  for c, rej, thr in zip(claims, rejected, thresholds):
    c.threshold = thr
    mfsc_higher = bool(c.mfsc and c.rest and np.mean(c.mfsc) > np.mean(c.rest))
    if not c.runnable:
      c.verdict = "not run"
    elif rej and mfsc_higher:
      c.verdict = "holds"
    elif rej and np.mean(c.mfsc) < np.mean(c.rest):
      c.verdict = "reversed"
    else:
      c.verdict = "undecided"
  return claims


def dmc_section(runs: Sequence[DMCRun]) -> List[str]:
  """The DMC table, its per-seed values and the MFSC > SAC tests (protocol amendment 4)."""
  placed = [r for r in runs if not r.excluded]
  cells = dmc_cells(runs)
  budget = horizon_label(DMC_BUDGET)
  lines = [
    "### DMC (pixel SAC)",
    "",
    f"From {len(placed)} kept SAC run{'' if len(placed) == 1 else 's'}. score@{budget}: the "
    "mean return of the training episodes logged in each seed's rows (chunks) at "
    f"({horizon_label(DMC_BUDGET - DMC_WINDOW)}, {budget}] simulator steps (action repeat "
    "included), weighted by episodes; mean ± sample sd and the "
    "Student-t 95% interval over the complete seeds. within: the mean lies in the paper's "
    "mean ± 2 sd. UTD: gradient updates per collected transition; worlds: per seed.",
    "",
  ]
  head = [
    "task",
    "algo",
    "seeds",
    "sim steps/seed",
    f"score@{budget}",
    "95% interval",
    "paper",
    "within paper ± 2 sd",
    "UTD",
    "worlds",
    "device",
  ]
  rows = [_dmc_row(t, a, cells.get((t, a), [])) for t in DMC_TASKS for a in DMC_ARMS]
  lines += _table(head, rows)
  if placed:
    seed_rows = []
    for task in DMC_TASKS:
      for arm in DMC_ARMS:
        for r in cells.get((task, arm), []):
          where = f"`{r.path}`" + (f" ({r.date}, {r.commit})" if r.commit != "?" else "")
          for s in r.seeds:
            v = s.score()
            shown = v if isinstance(v, str) else "no episodes" if math.isnan(v) else f"{v:.1f}"
            seed_rows.append([task, arm, s.key_label, where, f"{int(s.last):,}", shown])
    lines += ["", "<details><summary>per-seed values</summary>", ""]
    lines += _table(
      ["task", "algo", "seed key", "run", "last sim steps", f"score@{budget}"], seed_rows
    )
    lines += ["", "</details>"]
  claims = dmc_claims(cells)
  claim_rows = []
  for c in claims:
    side = [
      summary(v, "episode_return") + f" (n={len(v)})" if v else "no complete seeds"
      for v in (c.mfsc, c.rest)
    ]
    diff = f"{np.mean(c.mfsc) - np.mean(c.rest):+.1f}" if c.mfsc and c.rest else "—"
    p = f"{c.p:.3g}" + ("*" if c.degenerate else "")
    claim_rows.append(
      [c.task, "MFSC > SAC", f"score@{budget}", *side, diff, p, f"{c.threshold:.4g}", c.verdict]
    )
  holds = sum(c.verdict == "holds" for c in claims)
  higher = sum(bool(c.mfsc and c.rest and np.mean(c.mfsc) > np.mean(c.rest)) for c in claims)
  within = 0
  for task in DMC_PAPER_TASKS:
    nums = dmc_scores(cells.get((task, "MFSC"), []))[0]
    within += bool(nums) and dmc_within(float(np.mean(nums)), DMC_PAPER[task]["MFSC"])
  lines += [
    "",
    "### DMC claims",
    "",
    f"Two-sided Welch t-tests on the complete seeds' score@{budget}, {len(claims)} tests in "
    f"their own family, Holm's step-down at family-wise alpha = {ALPHA:g}; fewer than 2 "
    "complete seeds in either arm: not run (p = 1).",
    "",
  ]
  lines += _claim_table(claims, claim_rows, "SAC")
  lines += [
    "",
    f"Issue 66's targets: MFSC's mean within the paper's ± 2 sd on {within} of "
    f"{len(DMC_PAPER_TASKS)} paper tasks; MFSC > SAC holds on {holds} of {len(claims)} "
    f"(target: at least 3; MFSC's mean is the higher on {higher}, which decides nothing).",
  ]
  excluded = [r for r in runs if r.excluded]
  if excluded:
    lines += ["", "Excluded SAC runs:", ""] + [f"- `{r.path}`: {r.excluded}" for r in excluded]
  return lines + [""]


def generate(
  runs: Sequence[Run],
  figures: str,
  doc: str,
  decision: Optional[Dict] = None,
  dmc_runs: Sequence[DMCRun] = (),
) -> str:
  """The generated block's markdown (deterministic: no timestamps, sorted inputs);
  ``decision``: the calibration's (``experiments.calibration.decide``), shown first;
  ``dmc_runs``: the kept SAC runs (:func:`load_dmc_runs`), the DMC table at the end."""
  placed = [r for r in runs if not r.excluded]
  excluded = [r for r in runs if r.excluded]
  cells = cells_of(runs)
  devices: Dict[str, int] = {}
  for r in placed:
    devices[r.device] = devices.get(r.device, 0) + 1
  dev = "; ".join(
    f"{'device unknown (no run.json)' if d == '?' else d}: {n} run{'s' if n > 1 else ''}"
    for d, n in sorted(devices.items())
  )
  lines = [
    f"Generated by `python -m benchmarks.reproduction` from {len(placed)} kept run"
    f"{'' if len(placed) == 1 else 's'} ({dev or 'no runs yet'})."
    + (f" {len(excluded)} excluded (listed at the end)." if excluded else ""),
    "",
    f"{{success, return}}@X: episode-weighted over the episodes that ended in "
    f"(X - {WINDOW / 1e6:g}M, X] env steps of each seed; mean [Student-t 95%] over the "
    "seeds that reached X. first 0.8: seeds whose window success reached 0.8 by the "
    "horizon, of those that did or ran to it; median with never = +inf.",
    "",
  ]
  if decision is not None:
    lines += calibration_section(decision)
  for task in TASKS:
    lines += task_section(task, cells, figures, doc)
  lines += claims_section(cells)
  lines += missing_view_section(cells)
  lines += ablation_section(cells)
  if excluded:
    lines += ["### Excluded runs", ""] + [f"- `{r.path}`: {r.excluded}" for r in excluded] + [""]
  lines += dmc_section(dmc_runs)
  return "\n".join(lines)


# --------------------------------------------------------------------------- doc


def _split(text: str, path: str) -> Optional[Tuple[str, str, str]]:
  """``(before incl. the BEGIN line, block, from the END line on)``; None without markers."""
  lines = text.splitlines(keepends=True)
  begins = [i for i, line in enumerate(lines) if line.strip() == BEGIN]
  ends = [i for i, line in enumerate(lines) if line.strip() == END]
  if not begins and not ends:
    return None
  if len(begins) != 1 or len(ends) != 1 or ends[0] < begins[0]:
    raise InputError(
      f"{path}: needs exactly one {BEGIN} line followed by one {END} line "
      f"(found {len(begins)} and {len(ends)})"
    )
  b, e = begins[0], ends[0]
  return "".join(lines[: b + 1]), "".join(lines[b + 1 : e]), "".join(lines[e:])


def block_text(markdown: str) -> str:
  return "\n" + markdown.rstrip("\n") + "\n\n"


def render_doc(text: str, markdown: str, path: str) -> str:
  parts = _split(text, path)
  if parts is None:
    sep = "" if not text or text.endswith("\n") else "\n"
    return text + sep + "\n" + BEGIN + "\n" + block_text(markdown) + END + "\n"
  before, _, after = parts
  if not before.endswith(("\n", "\r")):
    before += "\n"
  return before + block_text(markdown) + after


def stale_reason(text: str, markdown: str, path: str) -> Optional[str]:
  """Why the doc's generated block is not what would be generated (None: it is)."""
  parts = _split(text, path)
  if parts is None:
    return f"{path}: has no generated block ({BEGIN} ... {END})"
  if parts[1] == block_text(markdown):
    return None
  have, want = parts[1].splitlines(), block_text(markdown).splitlines()
  if have == want:
    return f"{path}: generated results are stale (same lines, other line endings)"
  for i, (a, b) in enumerate(zip(have, want)):
    if a != b:
      return f"{path}: generated results are stale (block line {i + 1}: {a[:80]!r} != {b[:80]!r})"
  return f"{path}: generated results are stale (block has {len(have)} lines, {len(want)} expected)"


# --------------------------------------------------------------------------- figures


_COLORS = {"MFSC": "tab:blue", "RAD": "tab:orange", "PPO": "tab:green"}
_OTHER_COLORS = ("tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")
_STATE_COLORS = ("0.25", "0.5", "0.7", "0.1")


def plot_task(task: str, cells: Sequence[Cell], path: str) -> None:
  """Trailing-window success (Meta-World) and episode return of each arm against env steps:
  mean over seeds, Student-t 95% band (each seed as a thin line instead with <= 3 seeds)."""
  matplotlib.use("Agg")

  proto = protocol(task)
  grid = np.arange(100_000, proto.horizon + 1, 100_000, dtype=np.float64)
  panels = ([("success_rate", "success rate")] if proto.metric == "success_rate" else []) + [
    ("episode_return", "episode return")
  ]
  fig, axes = plt.subplots(
    1,
    len(panels),
    figsize=(5.5 * len(panels) + 1, 4.8),
    dpi=110,
    layout="constrained",
    squeeze=False,
  )
  cells = sorted(cells, key=lambda c: _arm_order(c.arm))
  n_state = n_other = 0
  handles = []
  for cell in cells:
    if cell.arm.startswith("state PPO"):
      color, style = _STATE_COLORS[n_state % len(_STATE_COLORS)], "--"
      n_state += 1
    else:
      color, style = _COLORS.get(cell.arm), "-"
      if color is None:
        color = _OTHER_COLORS[n_other % len(_OTHER_COLORS)]
        n_other += 1
    seeds = cell.seeds
    reached = np.array([[s.reached(x) for x in grid] for s in seeds])
    # the mean ends where a seed that ran there has stopped or not yet reached (it would turn
    # into a mean over the others); each seed's own line goes on
    mean_ends = np.cumsum(~reached.all(0)) > 0
    for ax, (metric, _) in zip(axes[0], panels):
      v = np.array(
        [
          [s.window(x, metric) if r else np.nan for x, r in zip(grid, row)]
          for s, row in zip(seeds, reached)
        ]
      )
      n = np.sum(np.isfinite(v), 0)
      with np.errstate(invalid="ignore"):
        mean = np.where(n > 0, np.nansum(v, 0) / np.maximum(n, 1), np.nan)
      mean[mean_ends] = np.nan
      x = grid / 1e6
      (line,) = ax.plot(
        x,
        mean,
        style,
        color=color,
        lw=2,
        label=f"{cell.arm} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''})",
      )
      if len(seeds) <= 3:
        if len(seeds) > 1:
          for row in v:
            ax.plot(x, row, style, color=color, lw=0.7, alpha=0.45)
      else:
        band = [
          t_interval(col[np.isfinite(col)])[1:] if k > 1 else (np.nan, np.nan)
          for col, k in zip(v.T, n)
        ]
        lo, hi = np.array(band).T
        ax.fill_between(x, lo, hi, color=color, alpha=0.18, lw=0)
      if ax is axes[0][0]:
        handles.append(line)
  for ax, (metric, label) in zip(axes[0], panels):
    ax.set_xlabel("env steps per seed (millions)")
    ax.set_ylabel(f"{label} (trailing {WINDOW / 1e6:g}M window)")
    ax.set_xlim(0, proto.horizon / 1e6)
    if metric == "success_rate":
      ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(label)
  band = "thin lines: seeds (<= 3 seeds); band: Student-t 95%"
  fig.suptitle(f"{task}: mean over seeds ({band})", fontsize=11)
  if handles:
    fig.legend(
      handles=handles,
      loc="outside lower center",
      ncol=min(3, len(handles)),
      fontsize=9,
      frameon=False,
    )
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  fig.savefig(path, metadata={"Software": None})
  plt.close(fig)


# --------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
  ap = argparse.ArgumentParser(
    prog="python -m benchmarks.reproduction", description=__doc__.splitlines()[0]
  )
  ap.add_argument(
    "--runs",
    default="docs/reproduction/runs",
    help="kept pixel runs, searched recursively (missing: no runs yet)",
  )
  ap.add_argument(
    "--calibration",
    default="docs/reproduction/calibration",
    help="kept state-PPO calibration runs, searched recursively",
  )
  ap.add_argument(
    "--doc",
    default="docs/REPRODUCTION.md",
    help="the markdown file whose generated block is replaced",
  )
  ap.add_argument(
    "--dmc",
    default="docs/reproduction/dmc",
    help="kept SAC runs on DMC (experiments.dmc_matrix keep), searched recursively",
  )
  ap.add_argument("--figures", default="docs/reproduction", help="directory for <task>.png")
  ap.add_argument(
    "--check",
    action="store_true",
    help="write nothing; exit 1 if the doc's generated block is stale",
  )
  return ap


def main(argv=None) -> int:
  args = build_parser().parse_args(argv)
  try:
    if not os.path.isfile(args.doc):
      raise InputError(f"{args.doc}: no such file")
    with open(args.doc, newline="", encoding="utf-8") as f:
      text = f.read()
    runs = load_runs(args.runs, args.calibration)
    decision = calibration_lib.decide(args.calibration)
    markdown = generate(runs, args.figures, args.doc, decision, load_dmc_runs(args.dmc))
    if args.check:
      reason = stale_reason(text, markdown, args.doc)
      if reason:
        print(reason, file=sys.stderr)
        return 1
      print(f"{args.doc}: generated results are up to date")
      return 0
    new = render_doc(text, markdown, args.doc)
    cells = cells_of(runs)
    for task in TASKS:
      mine = [c for (t, _), c in cells.items() if t == task]
      if mine:
        plot_task(task, mine, os.path.join(args.figures, f"{task}.png"))
    if new != text:
      with open(args.doc, "w", newline="", encoding="utf-8") as f:
        f.write(new)
    print(f"{args.doc}: generated results from {sum(not r.excluded for r in runs)} runs")
  except (InputError, OSError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
