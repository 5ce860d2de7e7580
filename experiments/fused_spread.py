"""Where an agent's features draw together: the spread of its encoder's outputs over observations.

  python -m experiments.fused_spread runs/<run> [runs/<b> ...] --worlds 16 --steps 50
  python -m experiments.fused_spread --task window-open --preset fast --inits 3    # fresh inits

Spread = ``1 - |mean of the unit vectors|^2`` (``mfsc_jax.analysis.unit_spread``; training logs it
for the fused state as ``fused_spread``): 0 when all observations map to one direction, ~1 when
they are spread over the sphere. It is measured at four places: the per-view CNN embeddings (all
views pooled, and per view), the fusion's [state] token and the fused state. Comparing them shows
which stage loses the differences between observations. ``transition`` is the same spread of the
dynamics ensemble's predictions ``P(z, a)`` (MFSC): L_fus's transition target, the term that keeps
the fused states apart when rewards differ little. Near 0 with a near-0 ``fused`` is the fixed
point where L_fus and L_dyn both hold the collapse (``mfsc_jax.analysis.feature_spreads``).
Observations come from ``--worlds`` worlds x ``--steps`` steps of each seed's own policy, with
sampled actions (for fresh inits, seed 0's policy, so that every init sees the same observations).

A second table, ``missing_shift``, asks whether the agent copes with a missing view: per view,
how far the fused state and the policy's mean action move when that view is missing (MFSC: the
mask token takes its place), in units of the median distance between two observations' own
(``mfsc_jax.analysis.missing_view_shifts``). Near 0 the mask token stands in for the view; near 1
losing it is like seeing another observation, and the eval's ``missing:<view>`` success drops.

Prints markdown tables; ``--out`` also writes them as fused_spread.csv and missing_shift.csv.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Dict, List, Optional

import jax

from experiments import common
from mfsc_jax import analysis, run_io
from mfsc_jax import config as config_lib
from mfsc_jax import evaluate as ev

COLUMNS = (
  "source",
  "seed",
  "observations",
  "views",
  "per_view",
  "state_token",
  "fused",
  "transition",
)
SHIFT_COLUMNS = ("source", "seed", "view", "fused_shift", "action_shift")


def spreads_of(
  config, params, env, seeds, steps: int, key_seed: int = 0, shared_observations: bool = False
):
  """``(spread rows, shift rows)``: per seed index in ``seeds``, one row of
  :func:`mfsc_jax.analysis.feature_spreads` and one per view of
  :func:`mfsc_jax.analysis.missing_view_shifts`, on observations of that seed's policy (or of
  the first seed's, ``shared_observations``)."""
  rows, shifts, obs = [], [], None
  for s in seeds:
    p = jax.tree.map(lambda x: x[s], params)
    if obs is None or not shared_observations:
      pix, prop = analysis.collect_observations(
        p, config, env, steps, jax.random.PRNGKey(key_seed), deterministic=False
      )
      obs = (pix.reshape((-1,) + pix.shape[2:]), prop.reshape((-1,) + prop.shape[2:]))
    rows.append(
      {"seed": s, "observations": obs[0].shape[0], **analysis.feature_spreads(p, config, *obs)}
    )
    shifts += [{"seed": s, **r} for r in analysis.missing_view_shifts(p, config, *obs, env.views)]
  return rows, shifts


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(
    prog="python -m experiments.fused_spread",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  p.add_argument("runs", nargs="*", help="run directories (their latest checkpoint)")
  p.add_argument("--task", default=None, help="fresh inits on metaworld/<task> (instead of runs)")
  p.add_argument("--env", default=None, help="fresh inits on this env (e.g. toy/reach)")
  p.add_argument("--preset", default="fast", help="config preset of the fresh inits")
  p.add_argument(
    "--set",
    action="append",
    default=[],
    metavar="FIELD=VALUE",
    help="config overrides of the fresh inits (repeatable)",
  )
  p.add_argument("--inits", type=int, default=3, help="fresh inits (keys 0 .. N-1)")
  p.add_argument("--seeds", default=None, help="a run's seed indices, e.g. 0,1 (default all)")
  p.add_argument("--step", type=int, default=None, help="checkpoint step (default latest)")
  p.add_argument("--worlds", type=int, default=16)
  p.add_argument("--steps", type=int, default=50)
  p.add_argument("--out", default=None, help="directory for fused_spread.csv and missing_shift.csv")
  return p


def main(argv: Optional[List[str]] = None) -> int:
  args = build_parser().parse_args(argv)
  fresh = args.task is not None or args.env is not None
  if fresh == bool(args.runs):
    print("give run directories, or --task / --env for fresh inits (not both)", file=sys.stderr)
    return 2
  if min(args.worlds, args.steps, args.inits) < 1:
    print("--worlds, --steps and --inits must be >= 1", file=sys.stderr)
    return 2
  rows: List[Dict] = []
  shifts: List[Dict] = []
  try:
    if fresh:
      env_name = args.env or f"metaworld/{args.task}"
      overrides = common.parse_set(args.set)
      config = config_lib.preset(
        args.preset, **{**overrides, "env": env_name, "num_seeds": args.inits}
      )
      env = run_io.make_eval_env(config, args.worlds)
      params = run_io.init_params(config, env, jax.random.split(jax.random.PRNGKey(0), args.inits))
      source = f"{env_name} {args.preset} init"
      spread, shift = spreads_of(
        config, params, env, range(args.inits), args.steps, shared_observations=True
      )
      rows += [{"source": source, **r} for r in spread]
      shifts += [{"source": source, **r} for r in shift]
    for run in args.runs:
      config, params, info = run_io.load_run(run, args.step)
      env = run_io.make_eval_env(config, args.worlds, info["noisy_view"])
      try:
        seeds = ev.seed_indices(
          params, None if args.seeds is None else [int(x) for x in args.seeds.split(",")]
        )
      except ValueError as e:
        raise ValueError(f"{run}: {e}") from None
      source = f"{os.path.basename(os.path.normpath(run))} step {info['step']}"
      spread, shift = spreads_of(config, params, env, seeds, args.steps)
      rows += [{"source": source, **r} for r in spread]
      shifts += [{"source": source, **r} for r in shift]
  except (ValueError, FileNotFoundError, config_lib.ConfigError) as e:
    print(f"fused_spread: {e}", file=sys.stderr)
    return 2
  common.report_rows(rows, COLUMNS, args.out, "fused_spread.csv")
  print()
  common.report_rows(shifts, SHIFT_COLUMNS, args.out, "missing_shift.csv")
  return 0


if __name__ == "__main__":
  sys.exit(main())
