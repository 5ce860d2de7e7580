"""Evaluate trained runs under every view condition: checkpoints in, a table out.

  python -m experiments.eval_sweep runs/<a> runs/<b> ... --episodes 10 --conditions all
  python -m experiments.eval_sweep runs/* --conditions full,missing:view2 --modes both \\
      --out results/

Each run is evaluated as ONE jitted program (``mfsc_jax.evaluate``: conditions x modes x seeds x
episodes in one world batch). Written per run into the run directory (or ``--out``):
``eval.csv`` (one row per condition, mode, metric: mean, 95% CI over seeds, per-seed values)
and ``eval.md``; plus, when several runs are given, ``eval_sweep.csv`` / ``eval_sweep.md``
combining them (in ``--out``, else next to the runs: their common parent directory).
Conditions: ``all`` = full (``noisy`` for runs trained with the noisy view), ``missing:<view>``
for every view, ``missing:random``; see ``mfsc_jax/evaluate.py``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from typing import Dict, List, Optional, Sequence

import jax

from experiments import common, plot
from mfsc_jax import evaluate as ev
from mfsc_jax import run_io

CSV_FIELDS = (
  "run",
  "env",
  "algo",
  "label",
  "checkpoint_step",
  "env_steps",
  "condition",
  "mode",
  "metric",
  "mean",
  "ci_low",
  "ci_high",
  "n_seeds",
  "episodes",
  "per_seed",
)


def _fmt(x: float, digits: int = 3) -> str:
  return "nan" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}g}"


def write_csv(path: str, rows: Sequence[Dict]) -> None:
  with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
    w.writeheader()
    for r in rows:
      out = dict(r)
      out["per_seed"] = ";".join(f"{v:.6g}" for v in r["per_seed"])
      for k in ("mean", "ci_low", "ci_high"):
        out[k] = f"{r[k]:.6g}"
      w.writerow({k: out.get(k, "") for k in CSV_FIELDS})


def read_csv(path: str) -> List[Dict]:
  """Rows of an eval CSV with numbers parsed (per_seed -> list of floats)."""
  rows = []
  with open(path, newline="") as f:
    for r in csv.DictReader(f):
      for k in ("mean", "ci_low", "ci_high"):
        r[k] = float(r[k])
      r["per_seed"] = [float(v) for v in r["per_seed"].split(";") if v]
      rows.append(r)
  return rows


def markdown(rows: Sequence[Dict], metrics=("success_rate", "episode_return")) -> str:
  """One table: a row per (run, mode, condition), a ``mean [low, high]`` column per metric."""
  keyed: Dict[tuple, Dict[str, Dict]] = {}
  for r in rows:
    keyed.setdefault((r["run"], r["mode"], r["condition"]), {})[r["metric"]] = r
  head = (
    "| run | agent | mode | condition | seeds | episodes | "
    + " | ".join(f"{m} (mean [95% CI])" for m in metrics)
    + " |"
  )
  lines = [head, "|" + "---|" * (6 + len(metrics))]
  for (run, mode, cond), per in keyed.items():
    any_r = next(iter(per.values()))
    cells = []
    for m in metrics:
      r = per.get(m)
      cells.append(
        "" if r is None else f"{_fmt(r['mean'])} [{_fmt(r['ci_low'])}, {_fmt(r['ci_high'])}]"
      )
    lines.append(
      f"| {run} | {any_r.get('label') or any_r['algo']} | {mode} | {cond} | "
      f"{any_r['n_seeds']} | {any_r['episodes']} | " + " | ".join(cells) + " |"
    )
  return "\n".join(lines) + "\n"


def evaluate_run(
  run_dir: str,
  conditions: str,
  episodes: int,
  modes,
  parallel_episodes: Optional[int],
  seeds,
  step: Optional[int],
  key_seed: Optional[int],
) -> List[Dict]:
  config, params, info = run_io.load_run(run_dir, step)
  key = None if key_seed is None else jax.random.PRNGKey(key_seed)
  t0 = time.time()
  result = ev.evaluate(
    params,
    config,
    None,
    conditions,
    seeds,
    episodes,
    parallel_episodes,
    modes,
    key=key,
    noisy_view=info["noisy_view"],
  )
  dt = time.time() - t0
  host = _host(run_dir, info["step"])
  label = plot.run_info(run_dir)["label"]
  name = os.path.basename(os.path.normpath(run_dir))
  rows = []
  for r in result.summary():
    rows.append(
      {
        "run": name,
        "env": config.env,
        "algo": config.algo,
        "label": label,
        "checkpoint_step": info["step"],
        "env_steps": host.get("env_steps", ""),
        **r,
      }
    )
  print(
    f"{name}: {len(result.conditions)} condition x mode pairs, {len(result.seeds)} seeds, "
    f"{episodes} episodes each in {dt:.1f} s (compile included)",
    flush=True,
  )
  return rows


def _host(run_dir: str, step) -> Dict:
  path = os.path.join(run_dir, "checkpoints", f"host_{step}.json")
  if os.path.exists(path):
    with open(path) as f:
      return json.load(f)
  return {}


def build_parser() -> argparse.ArgumentParser:
  p = common.Parser(
    prog="python -m experiments.eval_sweep",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  p.add_argument("runs", nargs="+", help="run directories (runs/<name>)")
  p.add_argument("--episodes", type=int, default=10, help="per condition, mode and seed")
  p.add_argument(
    "--conditions",
    default="all",
    help="all | comma list of full, noisy, missing:<view>, missing:random",
  )
  p.add_argument(
    "--modes",
    default="deterministic",
    help="deterministic | stochastic | both (comma list allowed)",
  )
  p.add_argument(
    "--parallel-episodes",
    type=int,
    default=None,
    help="episodes side by side per (condition, mode, seed); default all",
  )
  p.add_argument("--seeds", default=None, help="seed indices, e.g. 0,1 (default all)")
  p.add_argument(
    "--step", type=int, default=None, help="checkpoint step (default the newest intact one)"
  )
  p.add_argument("--key", type=int, default=None, help="eval PRNG seed (default config seed+10000)")
  p.add_argument("--out", default=None, help="output directory (default: next to the runs)")
  return p


def main(argv=None) -> int:
  args = build_parser().parse_args(argv)
  modes = args.modes.split(",")
  if modes == ["both"]:
    modes = ["deterministic", "stochastic"]
  seeds = None if args.seeds is None else tuple(int(s) for s in args.seeds.split(","))
  for r in args.runs:
    if not os.path.exists(os.path.join(r, "config.json")):
      print(f"eval_sweep: error: {r} is not a run directory (no config.json)", file=sys.stderr)
      return 2
    if args.step is not None:
      steps = run_io.checkpoint_steps(r)
      if args.step not in steps:
        print(
          f"eval_sweep: error: {r}: no checkpoint at step {args.step} (steps: "
          f"{', '.join(map(str, steps)) or 'none'})",
          file=sys.stderr,
        )
        return 2
  if args.episodes < 1:
    print("eval_sweep: error: --episodes must be >= 1", file=sys.stderr)
    return 2
  if args.out:
    os.makedirs(args.out, exist_ok=True)
  all_rows: List[Dict] = []
  for run_dir in args.runs:
    try:
      rows = evaluate_run(
        run_dir,
        args.conditions,
        args.episodes,
        modes,
        args.parallel_episodes,
        seeds,
        args.step,
        args.key,
      )
    except (ValueError, FileNotFoundError) as e:
      print(f"eval_sweep: error: {run_dir}: {e}", file=sys.stderr)
      return 2
    out_dir = args.out or run_dir
    stem = "eval" if not args.out else f"eval_{os.path.basename(os.path.normpath(run_dir))}"
    write_csv(os.path.join(out_dir, stem + ".csv"), rows)
    with open(os.path.join(out_dir, stem + ".md"), "w") as f:
      f.write(markdown(rows))
    all_rows += rows
  if len(args.runs) > 1 or args.out:
    out_dir = args.out or os.path.commonpath(
      [os.path.dirname(os.path.abspath(os.path.normpath(r))) for r in args.runs]
    )
    write_csv(os.path.join(out_dir, "eval_sweep.csv"), all_rows)
    with open(os.path.join(out_dir, "eval_sweep.md"), "w") as f:
      f.write(markdown(all_rows))
    print(f"wrote {os.path.join(out_dir, 'eval_sweep.csv')} and eval_sweep.md")
  print(markdown(all_rows))
  return 0


if __name__ == "__main__":
  sys.exit(main())
