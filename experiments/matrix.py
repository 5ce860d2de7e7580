"""The reproduction matrix's cells, in the protocol's order: what to run next, and keeping a run.

  python -m experiments.matrix next                  # the next program to run, as a command
  python -m experiments.matrix next --seeds 1 --count 2   # two one-seed programs, side by side
  python -m experiments.matrix list                  # every program and whether it is kept
  python -m experiments.matrix keep runs/<name> --device "NVIDIA H100 80GB HBM3" \\
      --commit abc1234 --date 2026-12-24             # into docs/reproduction/runs/<name>/
  python -m experiments.matrix cut s2.json s4.json   # amendment 6: seeds per program
  python -m experiments.matrix check runs/<name>      # worlds within njmax (what keep requires)

docs/REPRODUCTION.md fixes the cells. A cell (task, arm) has seed keys 0-3; a program trains
two of them (``--seeds 2 --first-seed 0`` or ``2``), so a 4M-step program fits one device
lease. ``next`` is the first program in the protocol's order whose seed keys are not all in the
kept runs (``docs/reproduction/runs``, read as the report reads them), skipping tasks that the
calibration keeps back (no candidate shape learns them from state). It runs at the
``reproduction`` preset; while the calibration has not decided, a program is provisional (it
counts only if the calibration chooses the preset's shape), and once it has decided otherwise,
``next`` refuses until the preset follows the recipe. By amendment 6 a cell's four keys may
run as one program (``next --per-program 4``) when ``cut`` finds, from two ``benchmarks.train``
measurements of the fused loop (2 and 4 seeds, one machine), that 4 run at least
``CUT_RATIO`` times the env-steps/s of 2.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import shutil
import sys
from typing import Any, Dict, List, Optional, Sequence, Set, Tuple

from benchmarks import reproduction
from experiments import calibration
from mfsc_jax import config as config_lib

PRESET = "reproduction"
RUNS = "docs/reproduction/runs"
CALIBRATION = "docs/reproduction/calibration"
SEEDS_PER_PROGRAM = 2  # keys 0-1 and 2-3: a 2-seed 4M program fits one device lease
PER_PROGRAM_CHOICES = (1, 2, 4)  # the ways to split SEED_KEYS into programs (amendment 6: 4)
SEED_KEYS = (0, 1, 2, 3)
CUT_RATIO = 1.15  # amendment 6: 4 seeds a program when their fused rate is >= 1.15x 2 seeds
# amendment 6's outcome (cut on an H200, 2026-12-25: 4 seeds 1.20x 2): `next`'s default
DECIDED_PER_PROGRAM = 4
ORDER = ("window-open", "drawer-close", "peg-unplug-side", "box-close", "push-wall", "hammer")


@dataclasses.dataclass(frozen=True)
class Arm:
  name: str  # as the report names it (benchmarks.reproduction.arm_of)
  flags: Tuple[str, ...]  # experiment flags beyond --task / --seeds / --first-seed


MFSC = Arm("MFSC", ("--algo", "mfsc", "--no-dyn"))
RAD = Arm("RAD", ("--algo", "rad"))
PPO = Arm("PPO", ("--algo", "ppo"))
ABLATIONS = (
  Arm("MFSC w/o Bis", ("--algo", "mfsc", "--no-dyn", "--no-bisim")),
  Arm("MFSC w/o MLR", ("--algo", "mfsc", "--no-dyn", "--no-mlr")),
  Arm("MFSC w/o SAFM", ("--algo", "mfsc", "--no-dyn", "--fusion", "mean")),
)
PAPER_AS_WRITTEN = Arm("MFSC (L_dyn trained)", ("--algo", "mfsc"))


@dataclasses.dataclass(frozen=True)
class Program:
  task: str
  arm: Arm
  first_seed: int
  seeds: int = SEEDS_PER_PROGRAM
  reward_version: str = "v3"  # "v1": the task's cells run on Meta-World v1's reward (amendment 5)

  @property
  def keys(self) -> Tuple[int, ...]:
    return tuple(range(self.first_seed, self.first_seed + self.seeds))

  @property
  def name(self) -> str:
    label = self.arm.name.lower().replace(" ", "-").replace("/", "").replace("(", "")
    label = label.replace(")", "").replace("_", "")
    return f"{self.task}.{label}.keys{self.keys[0]}-{self.keys[-1]}"

  def argv(self) -> List[str]:
    """The training command's arguments (``python -m <module> ...``)."""
    module = (
      "experiments.ppo_ant" if self.task in reproduction.ANT_TASKS else "experiments.ppo_metaworld"
    )
    horizon = reproduction.protocol(self.task).horizon
    return [
      "-m",
      module,
      "--task",
      self.task,
      "--preset",
      PRESET,
      *self.arm.flags,
      *(["--reward-version", self.reward_version] if self.reward_version != "v3" else []),
      "--seeds",
      str(self.seeds),
      "--first-seed",
      str(self.first_seed),
      "--total-timesteps",
      str(horizon),
      "--name",
      self.name,
    ]


def programs(per_program: int = SEEDS_PER_PROGRAM) -> List[Program]:
  """Every program of the matrix, in the protocol's order, ``per_program`` seed keys each."""
  cells: List[Tuple[str, Arm]] = []
  for arm in (MFSC, RAD, PPO):
    cells += [(task, arm) for task in ORDER]
  cells += [("box-close", arm) for arm in ABLATIONS]
  cells += [(task, PAPER_AS_WRITTEN) for task in ("box-close", "peg-unplug-side")]
  cells += [(task, arm) for task in reproduction.ANT_TASKS for arm in (MFSC, RAD, PPO)]
  if per_program not in PER_PROGRAM_CHOICES:
    raise ValueError(f"per_program must be one of {PER_PROGRAM_CHOICES}, not {per_program}")
  return [
    Program(task, arm, k, seeds=per_program)
    for task, arm in cells
    for k in SEED_KEYS[::per_program]
  ]


def kept_keys(
  runs_root: str = RUNS, rewards: Optional[Dict[str, str]] = None
) -> Dict[Tuple[str, str], Set[int]]:
  """(task, arm) -> the seed keys (base key 0) the kept runs hold, complete or not; with
  ``rewards`` (task -> reward version), only the runs on that task's reward count."""
  out: Dict[Tuple[str, str], Set[int]] = {}
  for run in reproduction.load_runs(runs_root, ""):
    if run.excluded:
      continue
    if rewards and reproduction.reward_version(run) != rewards.get(run.task, "v3"):
      continue
    for s in run.seeds:
      if s.key[0] == 0:
        out.setdefault((run.task, run.arm), set()).add(s.key[1])
  return out


HELD_BECAUSE = {
  "pending": "no candidate shape learns it from state: waits for the SB3 / v1 check",
  "sb3 learns": "SB3's PPO learns it from state and ours does not: our PPO is the suspect",
}


def _check_outcomes(calibration_root: str) -> Dict[str, str]:
  """task -> the SB3 / v1 check's outcome, for the tasks no candidate shape learns."""
  d = calibration.decide(calibration_root)
  out = {}
  for task in calibration.TASKS:
    if all(d["pairs"][(shape, task)] is False for shape in calibration.COST_ORDER):
      out[task] = calibration.state_check(calibration_root, task)["outcome"]
  return out


def held_back(calibration_root: str = CALIBRATION) -> Dict[str, str]:
  """Tasks the calibration keeps out of the matrix, with why: no candidate shape learns them
  from state and the SB3 / v1-reward check has not ended, or only SB3's PPO learns them. A task
  the check finds no PPO learns is not held: its cells run on the recipe and report the failure
  (the protocol: a result, not a reason to retune); one state PPO learns on v1's reward runs on
  that reward (:func:`rewards`)."""
  return {
    t: HELD_BECAUSE[o] for t, o in _check_outcomes(calibration_root).items() if o in HELD_BECAUSE
  }


def rewards(calibration_root: str = CALIBRATION) -> Dict[str, str]:
  """task -> "v1" for the tasks whose cells run on Meta-World v1's reward (amendment 5)."""
  return {t: "v1" for t, o in _check_outcomes(calibration_root).items() if o == "v1 learns"}


def next_program(
  runs_root: str = RUNS, calibration_root: str = CALIBRATION, seeds: Optional[int] = None
) -> Tuple[Optional[Program], str]:
  """The first program not yet kept (its keys not yet kept; at most ``seeds`` of them when
  given, for a lease too short for two), or None with the reason."""
  progs, why = next_programs(runs_root, calibration_root, seeds, count=1)
  return (progs[0] if progs else None), why


def next_programs(
  runs_root: str = RUNS,
  calibration_root: str = CALIBRATION,
  seeds: Optional[int] = None,
  count: int = 1,
  per_program: int = SEEDS_PER_PROGRAM,
) -> Tuple[List[Program], str]:
  """The first ``count`` programs not yet kept, to train side by side: each takes the keys
  that neither the kept runs nor the programs before it hold (at most ``seeds`` of them), of
  a cell split into programs of ``per_program`` keys (a cell with keys kept keeps the
  remaining keys of its program together, e.g. keys 2-3 of a 4-key program).
  An empty list comes with the reason; otherwise the reason is a note ("" or provisional)."""
  d = calibration.decide(calibration_root)
  if PRESET not in config_lib.PRESETS:
    return [], f"no '{PRESET}' preset yet: the recipe is not chosen ({d['why']})"
  shape = preset_shape()
  if d["recipe"] is not None and d["recipe"] != shape:
    return [], (
      f"the '{PRESET}' preset has the {shape} shape but the calibration chose "
      f"{d['recipe']}: the preset must follow it"
    )
  note = (
    ""
    if d["recipe"]
    else (
      f"provisional: the calibration is {d['why']}; a run of the {shape} shape counts only if "
      f"the calibration chooses it (protocol amendment 2)"
    )
  )
  reward_of = rewards(calibration_root)
  kept, held = kept_keys(runs_root, reward_of), held_back(calibration_root)
  out: List[Program] = []
  for prog in programs(per_program):
    if prog.task in held:
      continue
    if prog.task in reward_of:
      prog = dataclasses.replace(prog, reward_version=reward_of[prog.task])
    have = kept.setdefault((prog.task, prog.arm.name), set())
    while len(out) < count:
      missing = [k for k in prog.keys if k not in have]
      if not missing:
        break
      # the run of keys not yet kept from the first of them (a lease may have run one; with
      # 4 keys a program, one kept between missing ones ends the run)
      left = 1
      while missing[0] + left in missing:
        left += 1
      take = dataclasses.replace(
        prog, first_seed=missing[0], seeds=left if seeds is None else min(seeds, left)
      )
      out.append(take)
      have.update(take.keys)
  if not out:
    return [], "every program is kept"
  return out, note


def preset_shape() -> Optional[str]:
  """The calibration shape (``calibration.SHAPES``) the ``reproduction`` preset trains at."""
  p = config_lib.preset(PRESET)
  for name, (envs, steps, mb, epochs, stagger) in calibration.SHAPES.items():
    if (p.num_envs, p.num_steps, p.minibatch_size, p.update_epochs, p.stagger_episodes) == (
      envs,
      steps,
      mb,
      epochs,
      stagger,
    ):
      return name
  return None


def run_njmax(config: dict) -> Optional[int]:
  """The constraint rows per world a run's env had: config.json's ``env_njmax``; for a
  Meta-World run written before that key existed, its task's current ``njmax``; else None."""
  if config.get("env_njmax") is not None:
    return int(config["env_njmax"])
  env = config.get("config", {}).get("env", "")
  if env.startswith("metaworld/"):
    from envs.metaworld import tasks

    return tasks.spec(env.split("/", 1)[1]).njmax
  return None


# amendment 7: the share of (iteration, seed) rows in which EPA's fixed horizon may have lost a
# contact (env_max_epa_horizon) before a run is refused
EPA_ROW_SHARE = 0.01


def _flagged(rows: List[Dict[str, str]], column: str, above: float = 0.0) -> List[Dict[str, str]]:
  return [r for r in rows if float(r.get(column) or 0) > above]


def constraint_overflow(config: dict, rows: List[Dict[str, str]]) -> Optional[str]:
  """Why a run's physics is not to be trusted, or None. MJX-Warp drops the constraint rows a
  world asks for past ``njmax``, and contacts past its contact pool, which changes that world's
  physics. metrics.csv says so in ``env_max_dropped`` (its buffer flags, every substep),
  ``env_max_pool_use`` (above 1: the pool overflowed, last substep) and, for runs logged before
  those columns, in ``env_max_nefc`` (counts past ``njmax``, last substep only). EPA's fixed
  horizon (``env_max_epa_horizon``) loses one pair's contact for one substep: a run is refused
  when that happened in more than :data:`EPA_ROW_SHARE` of its rows (amendment 7)."""
  from envs.core import overflow_names

  dropped = _flagged(rows, "env_max_dropped")
  if dropped:
    values = sorted({int(float(r["env_max_dropped"])) for r in dropped})
    flags = dict.fromkeys(n for v in values for n in overflow_names(v))
    old_log = " (or any flag, where env_max_dropped was logged as 0/1)" if values == [1] else ""
    return (
      f"its worlds dropped constraint rows or contacts (MJX-Warp's overflow flags, "
      f"env_max_dropped) in {len(dropped)} of {len(rows)} (iteration, seed) rows, first at "
      f"iteration {dropped[0]['iteration']}, so their physics is wrong; flags seen: "
      f"{', '.join(flags)}{old_log}"
    )
  pool = _flagged(rows, "env_max_pool_use", above=1.0)
  if pool:
    top = max(float(r["env_max_pool_use"]) for r in pool)
    return (
      f"its contact pool overflowed (env_max_pool_use above 1) in {len(pool)} of {len(rows)} "
      f"(iteration, seed) rows (peak {top:.2f}x), so contacts were dropped"
    )
  epa = _flagged(rows, "env_max_epa_horizon")
  if len(epa) > EPA_ROW_SHARE * len(rows):
    return (
      f"EPA's fixed horizon lost contacts (env_max_epa_horizon) in {len(epa)} of {len(rows)} "
      f"(iteration, seed) rows, more than amendment 7's {EPA_ROW_SHARE:.0%}"
    )
  njmax = run_njmax(config)
  peak = [(float(r["env_max_nefc"]), r["iteration"]) for r in rows if r.get("env_max_nefc")]
  if njmax is None or not peak:
    return None
  over = [p for p in peak if p[0] > njmax]
  if not over:
    return None
  top = max(over)
  return (
    f"its worlds asked for more constraint rows than njmax {njmax} in {len(over)} of "
    f"{len(peak)} (iteration, seed) rows (peak {top[0]:g} at iteration {top[1]}): MJX-Warp "
    "dropped the rows past it, so its contacts are wrong"
  )


def buffer_summary(config: dict, rows: List[Dict[str, str]]) -> Dict[str, Any]:
  """What a kept run's buffers saw, for its run.json: the peak rows against ``njmax``, the peak
  contact-pool use, and the rows in which EPA's horizon lost a contact (amendment 7)."""

  def peak(column: str) -> Optional[float]:
    vals = [float(r[column]) for r in rows if r.get(column)]
    return max(vals) if vals else None

  return {
    "njmax": run_njmax(config),
    "peak_nefc": peak("env_max_nefc"),
    "peak_pool_use": peak("env_max_pool_use"),
    "epa_horizon_rows": len(_flagged(rows, "env_max_epa_horizon")),
    "rows": len(rows),
  }


def _read_run(run_dir: str) -> Tuple[dict, List[List[str]]]:
  """(config.json's object, metrics.csv's rows as strings, the header first)."""
  with open(os.path.join(run_dir, "config.json")) as f:
    config = json.load(f)
  with open(os.path.join(run_dir, "metrics.csv"), newline="") as f:
    return config, list(csv.reader(f))


def _records(rows: List[List[str]]) -> List[Dict[str, str]]:
  """metrics.csv's rows (header first) as one dict per row."""
  return [dict(zip(rows[0], r)) for r in rows[1:]] if rows else []


def check_rows(run_dir: str) -> Tuple[bool, str]:
  """(whether the run's worlds stayed within njmax, a line that says so) from its config.json
  and metrics.csv: what ``keep`` requires, readable while the run still trains."""
  name = os.path.basename(os.path.normpath(run_dir))
  try:
    config, table = _read_run(run_dir)
  except (OSError, ValueError) as e:
    return False, f"{name}: cannot read its config.json and metrics.csv ({e})"
  rows = _records(table)
  why = constraint_overflow(config, rows)
  if why:
    return False, f"{name}: not keepable: {why}"
  b = buffer_summary(config, rows)
  peak = f"peak {b['peak_nefc']:g}" if b["peak_nefc"] is not None else "no env_max_nefc logged"
  pool = f"; contact pool peak {b['peak_pool_use']:.2f}" if b["peak_pool_use"] is not None else ""
  epa = (
    f"; EPA horizon in {b['epa_horizon_rows']} of {b['rows']} rows" if b["epa_horizon_rows"] else ""
  )
  return True, f"{name}: constraint rows within njmax {b['njmax']} ({peak}){pool}{epa}"


def keep(run_dir: str, dest_root: str, device: str, commit: str, date: str) -> str:
  """Copies a finished pixel run into ``dest_root/<its name>/``: config.json, metrics.csv (to 4
  significant digits), eval_sweep.csv if present, run.json (device, date, commit, and
  :func:`buffer_summary`). A run whose worlds dropped rows or contacts
  (:func:`constraint_overflow`) is refused."""
  if not os.path.exists(os.path.join(run_dir, "metrics.csv")):
    raise SystemExit(f"error: {run_dir} has no metrics.csv")
  config, rows = _read_run(run_dir)
  records = _records(rows)
  why = constraint_overflow(config, records)
  if why:
    raise SystemExit(f"error: {run_dir} is not kept: {why}")
  name = os.path.basename(os.path.normpath(run_dir))
  out = os.path.join(dest_root, name)
  os.makedirs(out, exist_ok=True)
  shutil.copyfile(os.path.join(run_dir, "config.json"), os.path.join(out, "config.json"))
  with open(os.path.join(out, "metrics.csv"), "w", newline="") as f:
    csv.writer(f).writerows([rows[0]] + [[calibration._round(v) for v in r] for r in rows[1:]])
  for extra in ("eval_sweep.csv",):
    if os.path.exists(os.path.join(run_dir, extra)):
      shutil.copyfile(os.path.join(run_dir, extra), os.path.join(out, extra))
  with open(os.path.join(out, "run.json"), "w") as f:
    buffers = buffer_summary(config, records)
    json.dump({"device": device, "date": date, "commit": commit, "buffers": buffers}, f, indent=1)
  return out


def per_program_from(two: dict, four: dict) -> Tuple[int, float, str]:
  """Amendment 6's rule from two ``benchmarks.train`` results (their JSON, the fused piece of
  the ``reproduction`` preset at 2 and at 4 seeds on one device): (seed keys per program, the
  4-over-2 ratio of env-steps/s, a line that says so)."""

  def fused(result: dict, seeds: int) -> Tuple[float, dict]:
    rows = [r for r in result.get("presets", []) if r.get("preset") == PRESET]
    if not rows or "fused_sps" not in rows[0]:
      raise reproduction.InputError(
        f"no fused rate of the '{PRESET}' preset in the {seeds}-seed file"
      )
    if rows[0]["config"]["num_seeds"] != seeds:
      raise reproduction.InputError(
        f"the {seeds}-seed file measured {rows[0]['config']['num_seeds']} seeds"
      )
    return float(rows[0]["fused_sps"]), rows[0]["config"]

  (a, ca), (b, cb) = fused(two, 2), fused(four, 4)
  if two.get("device") != four.get("device") or ca["env"] != cb["env"]:
    raise reproduction.InputError(
      f"the two measurements differ in device or env ({two.get('device')} {ca['env']}, "
      f"{four.get('device')} {cb['env']}): amendment 6 compares one machine"
    )
  ratio = b / a
  per = 4 if ratio >= CUT_RATIO else SEEDS_PER_PROGRAM
  line = (
    f"amendment 6: 4 seeds {b:,.0f} env-steps/s, 2 seeds {a:,.0f} ({ratio:.2f}x, rule "
    f">= {CUT_RATIO}; {four.get('device')}, {ca['env']}): per_program={per}"
  )
  return per, ratio, line


def main(argv: Optional[Sequence[str]] = None) -> int:
  p = argparse.ArgumentParser(
    prog="python -m experiments.matrix", description=__doc__.split("\n\n")[0]
  )
  p.add_argument("--runs", default=RUNS)
  p.add_argument("--calibration", default=CALIBRATION)
  sub = p.add_subparsers(dest="cmd", required=True)
  n = sub.add_parser("next", help="print the next program's command")
  n.add_argument(
    "--seeds",
    type=int,
    choices=range(1, len(SEED_KEYS) + 1),
    default=None,
    help="at most this many seed keys (a lease too short for the whole program)",
  )
  n.add_argument(
    "--per-program",
    type=int,
    choices=PER_PROGRAM_CHOICES,
    default=DECIDED_PER_PROGRAM,
    help="seed keys of a cell per program (default: amendment 6's outcome, one program spanning"
    " leases)",
  )
  n.add_argument(
    "--count",
    type=int,
    default=1,
    help="this many programs (one command a line) with distinct seed keys, to run side by side",
  )
  sub.add_parser("list", help="every program (4 keys each: amendment 6) and whether it is kept")
  k = sub.add_parser("keep", help="copy a finished run into the kept runs")
  k.add_argument("run_dir")
  k.add_argument("--device", required=True)
  k.add_argument("--commit", required=True)
  k.add_argument("--date", required=True)
  ch = sub.add_parser("check", help="whether runs' worlds stayed within njmax (exit 1 if not)")
  ch.add_argument("run_dirs", nargs="+")
  c = sub.add_parser("cut", help="amendment 6: seed keys per program from two measurements")
  c.add_argument("two", help="benchmarks.train --out JSON of the fused loop at --seeds 2")
  c.add_argument("four", help="the same at --seeds 4")
  a = p.parse_args(argv)
  try:
    if a.cmd == "cut":
      print(per_program_from(reproduction.read_json(a.two), reproduction.read_json(a.four))[2])
      return 0
    if a.cmd == "check":
      results = [check_rows(d) for d in a.run_dirs]
      for _, line in results:
        print(line)
      return 0 if all(ok for ok, _ in results) else 1
    if a.cmd == "keep":
      print(keep(a.run_dir, a.runs, a.device, a.commit, a.date))
      return 0
    if a.cmd == "list":
      reward_of = rewards(a.calibration)
      kept, held = kept_keys(a.runs, reward_of), held_back(a.calibration)
      for prog in programs(DECIDED_PER_PROGRAM):
        have = kept.get((prog.task, prog.arm.name), set())
        state = (
          "held back: " + held[prog.task]
          if prog.task in held
          else "kept"
          if set(prog.keys) <= have
          else "to run"
        )
        if prog.task in reward_of and state != "kept":
          state += f" (on {reward_of[prog.task]}'s reward)"
        print(f"{prog.name:48s} {state}")
      return 0
    if a.count < 1:
      print(f"error: --count must be at least 1, not {a.count}", file=sys.stderr)
      return 2
    if a.seeds is not None and a.seeds > a.per_program:
      print(
        f"error: --seeds {a.seeds} is more than a program's {a.per_program} keys (--per-program)",
        file=sys.stderr,
      )
      return 2
    progs, why = next_programs(a.runs, a.calibration, a.seeds, a.count, a.per_program)
  except reproduction.InputError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if not progs:
    print(why)
    return 1
  if why:
    print(why, file=sys.stderr)
  for prog in progs:
    print("python " + " ".join(prog.argv()))
  return 0


if __name__ == "__main__":
  sys.exit(main())
