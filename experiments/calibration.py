"""The reproduction protocol's calibration: state PPO on every Meta-World task at each candidate
rollout shape, to choose the one shape (the recipe) the pixel matrix runs at.

  python -m experiments.calibration run runs/calibration --shapes e128,paper --jobs 2
  python -m experiments.calibration status runs/calibration
  python -m experiments.calibration decide runs/calibration

docs/REPRODUCTION.md fixes the rules this module applies:

* A run is ``experiments.state_ppo`` (native metaworld v3, its 39-D state, the pixel agent's
  fused heads with standardised input) of one task, shape and seed, to 4M env steps, stopped
  early once the success rate over the episodes of the last 200k env steps reaches 0.8.
* A (shape, task) pair LEARNS when at least 2 of its seeds reach that windowed success >= 0.5
  within 4M; it FAILS when at least 2 seeds end (at 4M) without. Seeds 0 and 1 run first;
  seed 2 only where they disagree.
* The recipe is the first shape in ``COST_ORDER`` (GPU seconds per env step, cheapest first)
  that learns every task; if none does, the shape that learns the most tasks (ties: cheaper).
  It is known as soon as no undecided pair could change it.
  ``SHAPES`` also holds the fast preset's shape, which runs but is not a candidate, and e128 on
  Meta-World v1's reward (``e128v1``, box-close and hammer only: the protocol's v1 check,
  amendment 3), which is not a candidate either.

``run`` keeps at most ``--jobs`` state_ppo processes going (lowered priority, one CPU thread
each), skips finished runs, resumes interrupted ones from their checkpoints, and prints a line
per finished run and a progress summary every ``--report-every`` seconds. Each run writes into
``DIR/<task>.<shape>.seed<k>/`` (config.json, metrics.csv, checkpoint.msgpack, log.txt).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from typing import Dict, List, Optional, Sequence, Tuple

TASKS = ("box-close", "drawer-close", "hammer", "peg-unplug-side", "push-wall", "window-open")
# name -> (num_envs, num_steps, minibatch_size, epochs, staggered first episodes)
SHAPES: Dict[str, Tuple[int, int, int, int, bool]] = {
  "fast": (1024, 32, 512, 4, True),  # the fast preset's per-seed shape
  "e128": (128, 32, 512, 4, True),  # the shape of the project's 4M-step pixel runs
  "paper": (16, 400, 64, 8, False),  # the paper's (Keypoint3D's) PPO setting
  "e128v1": (128, 32, 512, 4, True),  # e128 on Meta-World v1's reward (amendment 3)
}
# shapes that train on another reward than v3's (state_ppo --reward-version); never candidates
REWARD_VERSIONS: Dict[str, str] = {"e128v1": "v1"}
# the tasks each such shape can run (the v1 rewards ported so far: envs.metaworld.rewards_v1)
SHAPE_TASKS: Dict[str, Tuple[str, ...]] = {"e128v1": ("box-close", "hammer")}
# The shapes the recipe is chosen from, cheapest first. The fast shape is out of it (protocol
# amendment 1): its native state runs need 20-29 GB each, more than a CPU machine here holds.
COST_ORDER = ("e128", "paper")
TOTAL_STEPS = 4_000_000
WINDOW = 200_000
STOP_AT = 0.8
LEARNED_AT = 0.5
SEEDS_FIRST = (0, 1)
TIE_BREAK_SEED = 2
CHECKPOINT_EVERY = 10


def run_name(task: str, shape: str, seed: int) -> str:
  return f"{task}.{shape}.seed{seed}"


def state_ppo_argv(task: str, shape: str, seed: int, out: str) -> List[str]:
  """The ``experiments.state_ppo`` flags of one calibration run."""
  envs, steps, mb, epochs, stagger = SHAPES[shape]
  return [
    "--task",
    task,
    "--seed",
    str(seed),
    "--num-envs",
    str(envs),
    "--num-steps",
    str(steps),
    "--minibatch-size",
    str(mb),
    "--epochs",
    str(epochs),
    "--stagger-episodes" if stagger else "--no-stagger-episodes",
    "--heads",
    "fused",
    "--standardize-fused",
    "--total-steps",
    str(TOTAL_STEPS),
    "--stop-at-success",
    str(STOP_AT),
    "--success-window",
    str(WINDOW),
    "--checkpoint-every",
    str(CHECKPOINT_EVERY),
    "--out",
    out,
  ] + (["--reward-version", REWARD_VERSIONS[shape]] if shape in REWARD_VERSIONS else [])


# --------------------------------------------------------------------------- reading runs


def windowed_success(rows: Sequence[Dict[str, str]], window: int = WINDOW) -> List[float]:
  """Per row, the success rate over the episodes that ended in ``(steps - window, steps]``
  (NaN where none did); rows are metrics.csv rows of one seed in order."""
  steps = [int(r["env_steps"]) for r in rows]
  eps = [int(float(r["episodes"] or 0)) for r in rows]
  succ = [float(r["success_rate"]) * e if e else 0.0 for r, e in zip(rows, eps)]
  out, lo = [], 0
  for i, x in enumerate(steps):
    while steps[lo] <= x - window:
      lo += 1
    n = sum(eps[lo : i + 1])
    out.append(sum(succ[lo : i + 1]) / n if n else math.nan)
  return out


def first_at(rows: Sequence[Dict[str, str]], level: float, window: int = WINDOW) -> Optional[int]:
  """The first env step (>= window) whose windowed success is >= level; None if never."""
  for r, w in zip(rows, windowed_success(rows, window)):
    if int(r["env_steps"]) >= window and w >= level:
      return int(r["env_steps"])
  return None


def run_state(run_dir: str) -> Dict:
  """What a calibration run has done: ``{"status": "not started" | "running or stopped" |
  "done", "env_steps", "window", "first_0.5", "first_0.8", "learned": True / False / None}``.
  ``learned`` is None until the run has decided (reached 0.5, or ended at 4M without)."""
  path = os.path.join(run_dir, "metrics.csv")
  if not os.path.exists(path):
    return {
      "status": "not started",
      "env_steps": 0,
      "window": math.nan,
      "first_0.5": None,
      "first_0.8": None,
      "learned": None,
    }
  with open(path, newline="") as f:
    rows = list(csv.DictReader(f))
  with open(os.path.join(run_dir, "config.json")) as f:
    cfg = json.load(f)["config"]
  if not rows:
    steps, window = 0, math.nan
  else:
    steps, window = int(rows[-1]["env_steps"]), windowed_success(rows)[-1]
  per_iter = cfg["num_envs"] * cfg["num_steps"]
  f5, f8 = first_at(rows, LEARNED_AT), first_at(rows, STOP_AT)
  ended = steps > cfg["total_steps"] - per_iter or f8 is not None
  learned = True if f5 is not None else (False if ended else None)
  return {
    "status": "done" if ended else "running or stopped",
    "env_steps": steps,
    "window": window,
    "first_0.5": f5,
    "first_0.8": f8,
    "learned": learned,
  }


# --------------------------------------------------------------------------- decisions


def pair_verdict(learned: Sequence[Optional[bool]]) -> Optional[bool]:
  """A (shape, task) pair from its seeds' outcomes: True once 2 learned, False once 2 failed,
  None while undecided."""
  if sum(x is True for x in learned) >= 2:
    return True
  if sum(x is False for x in learned) >= 2:
    return False
  return None


SB3_SHAPE = "sb3"  # experiments.sb3_ppo's runs, kept beside the calibration's as <task>.sb3.seed0
V1_SHAPE = "e128v1"


def state_check(root: str, task: str) -> Dict:
  """The protocol's check of a task no candidate shape learns from state: ``{"sb3": learned,
  "v1": verdict, "outcome": text}``. ``sb3`` is seed 0 of Stable-Baselines3's PPO on v3
  (True / False / None while it runs), ``v1`` the e128v1 pair's verdict (None while undecided
  or for a task without a v1 reward). ``outcome``: "pending" until both have decided;
  "v1 learns" (the task's cells run on v1's reward); "sb3 learns" (v3 is learnable: our PPO is
  the suspect); "fails" (no PPO learns it from state: its cells run on the recipe, a result)."""
  sb3 = run_state(os.path.join(root, run_name(task, SB3_SHAPE, 0)))["learned"]
  has_v1 = task in SHAPE_TASKS[V1_SHAPE]
  v1 = (
    pair_verdict(
      [
        run_state(os.path.join(root, run_name(task, V1_SHAPE, s)))["learned"]
        for s in (*SEEDS_FIRST, TIE_BREAK_SEED)
      ]
    )
    if has_v1
    else None
  )
  if v1 is True:
    outcome = "v1 learns"
  elif sb3 is True:
    outcome = "sb3 learns"
  elif sb3 is False and (v1 is False or not has_v1):
    outcome = "fails"
  else:
    outcome = "pending"
  return {"sb3": sb3, "v1": v1, "outcome": outcome}


def decide(root: str, shapes: Sequence[str] = COST_ORDER) -> Dict:
  """``{"pairs": {(shape, task): verdict}, "needed": [run names still to run],
  "recipe": shape or None (undecided), "why": text}`` from the runs under ``root``."""
  pairs, needed = {}, []
  for shape in shapes:
    for task in TASKS:
      states = {
        s: run_state(os.path.join(root, run_name(task, shape, s)))
        for s in (*SEEDS_FIRST, TIE_BREAK_SEED)
      }
      verdict = pair_verdict([states[s]["learned"] for s in states])
      pairs[(shape, task)] = verdict
      if verdict is None:
        first = [states[s]["learned"] for s in SEEDS_FIRST]
        todo = [s for s in SEEDS_FIRST if states[s]["learned"] is None]
        if not todo and first[0] != first[1]:
          todo = [TIE_BREAK_SEED]
        needed += [run_name(task, shape, s) for s in todo]
  # the rule is: most tasks learned, a tie to the cheaper shape (a shape that learns every
  # task has the most). It is decided once no undecided pair could change the winner.
  lo = {sh: sum(pairs[(sh, t)] is True for t in TASKS) for sh in shapes}
  hi = {sh: lo[sh] + sum(pairs[(sh, t)] is None for t in TASKS) for sh in shapes}
  for i, c in enumerate(shapes):
    if all(hi[s] < lo[c] for s in shapes[:i]) and all(hi[s] <= lo[c] for s in shapes[i + 1 :]):
      if lo[c] == len(TASKS):
        why = f"{c} is the cheapest shape that learns every task"
      else:
        why = f"no shape learns every task; {c} learns the most ({lo[c]} of {len(TASKS)})"
      if any(v is None for v in pairs.values()):
        why += "; decided before every pair is: no undecided pair can change it"
      return {"pairs": pairs, "needed": needed, "recipe": c, "why": why}
  return {
    "pairs": pairs,
    "needed": needed,
    "recipe": None,
    "why": "undecided: an undecided (shape, task) pair can still change the choice",
  }


# --------------------------------------------------------------------------- running


def _child_env() -> Dict[str, str]:
  env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")
  env["XLA_FLAGS"] = (
    env.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
  ).strip()
  env["PYTHONPATH"] = os.pathsep.join(
    p
    for p in (os.path.dirname(os.path.dirname(os.path.abspath(__file__))), env.get("PYTHONPATH"))
    if p
  )
  return env


def seed_done_runs(root: str, names: Sequence[str], sources: Sequence[str]) -> List[str]:
  """Copies into ``root`` each run of ``names`` that is absent there and done in one of
  ``sources`` (the first that has it), so ``run_queue`` skips it; returns the copied names.
  Unfinished source runs are left alone: without a checkpoint they could only start over."""
  copied = []
  for name in names:
    dst = os.path.join(root, name)
    if os.path.exists(dst):
      continue
    for src_root in sources:
      src = os.path.join(src_root, name)
      if os.path.isdir(src) and run_state(src)["status"] == "done":
        shutil.copytree(src, dst)
        copied.append(name)
        break
  return copied


def run_queue(
  root: str,
  names: Sequence[str],
  jobs: int,
  report_every: float = 300.0,
  nice: int = 10,
  python: str = sys.executable,
) -> int:
  """Runs the calibration runs ``names`` (``<task>.<shape>.seed<k>``) under ``root``, at most
  ``jobs`` at a time. Returns an exit code: 0, 1 if a run exited with an error, 130 if
  interrupted (SIGINT or SIGTERM: the runs are stopped and write their checkpoints)."""
  queue = []
  for name in names:
    d = os.path.join(root, name)
    st = run_state(d)
    if st["status"] == "done":
      continue
    task, shape, seed = name.split(".")
    argv = state_ppo_argv(task, shape, int(seed.removeprefix("seed")), d)
    if os.path.exists(os.path.join(d, "checkpoint.msgpack")):
      argv = ["--out", d, "--resume", "--total-steps", str(TOTAL_STEPS)]
    queue.append((name, argv))
  print(
    f"calibration: {len(queue)} runs to go ({len(names) - len(queue)} already done), "
    f"{jobs} at a time, into {root}",
    flush=True,
  )
  running: Dict[str, subprocess.Popen] = {}
  failed, last_report = 0, time.time()

  def stop(signum, _frame):  # SIGTERM (what schedulers send) as Ctrl-C
    raise KeyboardInterrupt

  old = signal.signal(signal.SIGTERM, stop)
  # a background job of a shell starts with SIGINT ignored, and its children would inherit that
  old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
  try:
    while queue or running:
      while queue and len(running) < jobs:
        name, argv = queue.pop(0)
        os.makedirs(os.path.join(root, name), exist_ok=True)
        log = open(os.path.join(root, name, "log.txt"), "a")
        running[name] = subprocess.Popen(
          ["nice", "-n", str(nice), python, "-m", "experiments.state_ppo", *argv],
          stdout=log,
          stderr=subprocess.STDOUT,
          env=_child_env(),
          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
      time.sleep(2.0)
      for name, p in list(running.items()):
        if p.poll() is None:
          continue
        del running[name]
        st = run_state(os.path.join(root, name))
        failed += p.returncode != 0
        print(
          f"  ended {name}: rc {p.returncode}, {st['env_steps']:,} env steps, "
          f"first 0.5 at {st['first_0.5']}, first 0.8 at {st['first_0.8']}",
          flush=True,
        )
      if time.time() - last_report >= report_every and running:
        last_report = time.time()
        print(
          "  running: "
          + ", ".join(
            f"{n} {run_state(os.path.join(root, n))['env_steps'] / 1e6:.2f}M" for n in running
          ),
          flush=True,
        )
  except KeyboardInterrupt:
    for p in running.values():
      p.send_signal(signal.SIGINT)
    for p in running.values():
      p.wait()
    print("calibration: interrupted; the runs resume from their checkpoints", flush=True)
    return 130
  finally:
    signal.signal(signal.SIGTERM, old)
    signal.signal(signal.SIGINT, old_int)
  return 1 if failed else 0


KEPT_COLUMNS = (
  "iteration",
  "env_steps",
  "seed",
  "episodes",
  "success_rate",
  "episode_return",
  "episode_length",
  "step_reward",
  "entropy",
  "approx_kl",
  "value_loss",
  "epochs",
  "fused_spread",
  "window_success",
  "steps_per_s",
  "wall_s",
)


def _round(text: str) -> str:
  """A metrics value to 4 significant digits (integers and words unchanged)."""
  try:
    x = float(text)
  except ValueError:
    return text
  if not math.isfinite(x):  # nan / inf as written
    return text
  return text if x == int(x) and "." not in text and "e" not in text else f"{x:.4g}"


def keep(root: str, dest: str, device: str, commit: str, date: str) -> List[str]:
  """Copies every calibration run under ``root`` that has metrics into ``dest/<name>/``:
  config.json, metrics.csv (``KEPT_COLUMNS``, 4 significant digits) and run.json (``device``, or
  the run's own ``device.txt`` when it has one; ``date``; ``commit``). A run whose kept
  metrics.csv would not change (it travelled with a lease but did not run there) is left as it
  is, run.json included, so that its record keeps the device, date and commit it ran under.
  Returns the names copied."""
  kept = []
  for name in sorted(os.listdir(root)):
    src = os.path.join(root, name)
    if not os.path.exists(os.path.join(src, "metrics.csv")):
      continue
    with open(os.path.join(src, "metrics.csv"), newline="") as f:
      rows = list(csv.DictReader(f))
    cols = [c for c in KEPT_COLUMNS if rows and c in rows[0]]
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(cols)
    w.writerows([_round(r[c]) for c in cols] for r in rows)
    out = os.path.join(dest, name)
    kept_metrics = os.path.join(out, "metrics.csv")
    if os.path.exists(os.path.join(out, "run.json")) and os.path.exists(kept_metrics):
      with open(kept_metrics, newline="") as f:
        if f.read() == buf.getvalue():
          continue
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(src, "config.json")) as f:
      cfg = json.load(f)
    with open(os.path.join(out, "config.json"), "w") as f:
      json.dump(cfg, f, indent=1)
    with open(kept_metrics, "w", newline="") as f:
      f.write(buf.getvalue())
    where = device
    if os.path.exists(os.path.join(src, "device.txt")):
      with open(os.path.join(src, "device.txt")) as f:
        where = f.read().strip()
    with open(os.path.join(out, "run.json"), "w") as f:
      json.dump({"device": where, "date": date, "commit": commit}, f, indent=1)
    kept.append(name)
  return kept


def all_names(shapes: Sequence[str], tasks: Sequence[str], seeds: Sequence[int]) -> List[str]:
  """Every (shape, task, seed) run name, less the tasks a shape cannot run (``SHAPE_TASKS``)."""
  return [
    run_name(t, sh, s)
    for sh in shapes
    for t in tasks
    if t in SHAPE_TASKS.get(sh, TASKS)
    for s in seeds
  ]


def _fmt_steps(x: Optional[int]) -> str:
  return "never" if x is None else f"{x / 1e6:.2f}M"


def status_table(root: str) -> List[str]:
  rows = [
    "| run | status | env steps | success (last 200k) | first 0.5 | first 0.8 |",
    "|---|---|---|---|---|---|",
  ]
  for name in sorted(os.listdir(root)) if os.path.isdir(root) else []:
    if not os.path.exists(os.path.join(root, name, "config.json")):
      continue
    st = run_state(os.path.join(root, name))
    rows.append(
      f"| {name} | {st['status']} | {st['env_steps'] / 1e6:.2f}M | "
      f"{st['window']:.2f} | {_fmt_steps(st['first_0.5'])} | "
      f"{_fmt_steps(st['first_0.8'])} |"
    )
  return rows


def _list(text: str, valid: Sequence[str], what: str) -> List[str]:
  items = [x for x in text.split(",") if x]
  bad = [x for x in items if x not in valid]
  if bad:
    raise SystemExit(f"error: unknown {what} {', '.join(bad)}; valid: {', '.join(valid)}")
  return items


def main(argv=None) -> int:
  p = argparse.ArgumentParser(
    prog="python -m experiments.calibration", description=__doc__.split("\n\n")[0]
  )
  sub = p.add_subparsers(dest="cmd", required=True)
  r = sub.add_parser("run", help="run (or resume) calibration runs")
  r.add_argument("root")
  r.add_argument("--shapes", default=",".join(COST_ORDER), help=f"of {', '.join(SHAPES)}")
  r.add_argument("--tasks", default=",".join(TASKS))
  r.add_argument("--seeds", default=",".join(map(str, SEEDS_FIRST)))
  r.add_argument(
    "--needed",
    action="store_true",
    help="instead of shapes x tasks x seeds, the runs of those shapes and tasks "
    "that `decide` still needs",
  )
  r.add_argument(
    "--seed-from",
    action="append",
    default=[],
    metavar="DIR",
    help="kept runs (e.g. docs/reproduction/calibration): a run that is done there and absent "
    "here is copied in, so it is not run again",
  )
  r.add_argument("--jobs", type=int, default=2)
  r.add_argument("--report-every", type=float, default=300.0, help="seconds")
  for name in ("status", "decide"):
    sub.add_parser(name).add_argument("root")
  k = sub.add_parser("keep", help="copy the runs' metrics into the repo's kept calibration data")
  k.add_argument("root")
  k.add_argument("dest", nargs="?", default="docs/reproduction/calibration")
  k.add_argument("--device", required=True, help="where they ran (a run's device.txt wins)")
  k.add_argument("--commit", required=True)
  k.add_argument("--date", required=True)
  a = p.parse_args(argv)
  if a.cmd == "keep":
    names = keep(a.root, a.dest, a.device, a.commit, a.date)
    print(f"kept {len(names)} runs in {a.dest}")
    return 0
  if a.cmd == "status":
    print("\n".join(status_table(a.root)))
    return 0
  if a.cmd == "decide":
    d = decide(a.root)
    for (shape, task), v in d["pairs"].items():
      print(f"{shape:6s} {task:16s} {'learns' if v else 'fails' if v is False else '-'}")
    print(f"needed: {' '.join(d['needed']) or 'none'}")
    print(f"recipe: {d['recipe']} ({d['why']})")
    return 0
  if a.jobs < 1:
    raise SystemExit(f"error: --jobs must be >= 1, got {a.jobs}")
  shapes, tasks = _list(a.shapes, tuple(SHAPES), "shape"), _list(a.tasks, TASKS, "task")
  if a.needed:  # of the given shapes and tasks
    names = [
      n for n in decide(a.root)["needed"] if n.split(".")[1] in shapes and n.split(".")[0] in tasks
    ]
  else:
    seeds = [int(s) for s in _list(a.seeds, [str(i) for i in range(100)], "seed")]
    names = all_names(shapes, tasks, seeds)
  for name in seed_done_runs(a.root, names, a.seed_from):
    print(f"calibration: {name} is done in the kept runs; copied, not run again", flush=True)
  return run_queue(a.root, names, a.jobs, a.report_every)


if __name__ == "__main__":
  sys.exit(main())
