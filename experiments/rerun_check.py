"""Does one training program, started twice from the same key, give the same run twice?

  python -m experiments.rerun_check --task window-open --preset fast --num-envs 128 --no-dyn \\
      --standardize-fused true --seeds 2 --iterations 5 --out DIR

Seed keys 0 and 1 of a window-open program, rerun on another H100, gave runs identical at
iteration 1 to 3-4 digits, then apart, with one seed reaching success 0.5 1.6M env steps later
(benchmarks/RESULTS.md, window-open to 4M env steps). Pairing seeds by key (``results_tables
--paired``) assumes a key pins its run. This asks how much of the difference arises inside one
process: the program is compiled once and run ``--repeats`` times from ``--seed``'s key, one
iteration (one ``train_chunk``) at a time. After each iteration it reports, against the first
repeat, the largest relative difference over the logged metrics (and which metric) and
``|params - params_first| / |params_first|`` over all parameters. The same compiled program on
the same inputs differs only where a kernel's order of operations is not fixed (atomic adds in
reductions, scatters and MJX-Warp's kernels); on the GPU, ``XLA_FLAGS=
--xla_gpu_deterministic_ops=true`` asks XLA for fixed orders, to compare.

Prints a markdown row per iteration and then the first iteration that differed;
``--out`` also writes ``rerun_check.csv``.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from typing import Dict, List, Optional, Tuple

import jax
import numpy as np
from jax.flatten_util import ravel_pytree

import envs
from experiments import common
from mfsc_jax import config as config_lib
from mfsc_jax import ppo

EXPERIMENT = common.Experiment(
  prog="python -m experiments.rerun_check",
  env_prefix="metaworld/",
  default_task="window-open",
  default_preset="fast",
  description=__doc__,
)

COLUMNS = ("iteration", "repeat", "identical", "params_rel_diff", "metric_rel_diff", "metric")


def metric_difference(a: Dict, b: Dict) -> Tuple[float, str]:
  """The largest ``|b - a| / |a|`` over the entries of two metric dicts (arrays of any shape,
  compared elementwise; NaN in both is equal, NaN in one is an infinite difference; ``|a| = 0``
  with ``b != 0`` is infinite) and the name of the entry where it is: ``(0.0, "")`` when all
  are equal."""
  worst, name = 0.0, ""
  for k in sorted(a):
    x, y = np.asarray(a[k], np.float64), np.asarray(b[k], np.float64)
    same = (x == y) | (np.isnan(x) & np.isnan(y))
    with np.errstate(divide="ignore", invalid="ignore"):
      rel = np.where(same, 0.0, np.nan_to_num(np.abs(y - x) / np.abs(x), nan=np.inf, posinf=np.inf))
    top = float(rel.max()) if rel.size else 0.0
    if top > worst:
      worst, name = top, k
  return worst, name


def params_difference(a, b) -> float:
  """``|b - a| / |a|`` over every leaf of two parameter pytrees, as one flat float64 vector."""
  if jax.tree.map(np.shape, a) != jax.tree.map(np.shape, b):
    raise ValueError("the two parameter trees differ in shape")
  fa, fb = (np.asarray(ravel_pytree(t)[0], np.float64) for t in (a, b))
  na = np.linalg.norm(fa)
  return float(np.linalg.norm(fb - fa) / na) if na else float(np.linalg.norm(fb))


def build_parser():
  p = common.build_parser(EXPERIMENT)
  p.add_argument("--iterations", type=int, default=5, help="training iterations per repeat")
  p.add_argument("--repeats", type=int, default=2, help="runs of the program from the same key")
  p.add_argument("--out", default=None, help="directory for rerun_check.csv")
  return p


def main(argv: Optional[List[str]] = None) -> int:
  args = build_parser().parse_args(argv)
  try:
    cfg, _ = common.resolve_config(EXPERIMENT, args)
    if args.iterations < 1 or args.repeats < 2:
      raise common.ConfigError(
        f"--iterations must be >= 1 and --repeats >= 2, got {args.iterations} and {args.repeats}"
      )
    cfg = dataclasses.replace(cfg, iters_per_chunk=1)
    config_lib.validate(cfg)
    common.check_env(EXPERIMENT, cfg)
  except common.ConfigError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  env = envs.make(cfg.env, **common.env_options(cfg))
  trainer = ppo.make_train(cfg, env)
  states = [trainer.init(jax.random.PRNGKey(cfg.seed)) for _ in range(args.repeats)]
  rows: List[Dict] = []
  flags = os.environ.get("XLA_FLAGS", "")
  print(
    f"{cfg.env}, {cfg.num_seeds} seed(s) x {cfg.num_envs} worlds x {cfg.num_steps} steps, "
    f"{cfg.compute_dtype}, {args.repeats} repeats on {jax.devices()[0].device_kind}"
    f"{', XLA_FLAGS=' + flags if flags else ''}",
    flush=True,
  )
  for it in range(1, args.iterations + 1):
    out = [trainer.train_chunk(s) for s in states]
    states = [s for s, _ in out]
    metrics = [jax.tree.map(np.asarray, m) for _, m in out]
    for r in range(1, args.repeats):
      m_rel, m_name = metric_difference(metrics[0], metrics[r])
      p_rel = params_difference(states[0].params, states[r].params)
      rows.append(
        {
          "iteration": it,
          "repeat": r,
          "identical": m_rel == 0.0 and p_rel == 0.0,
          "params_rel_diff": p_rel,
          "metric_rel_diff": m_rel,
          "metric": m_name,
        }
      )
      shown = {
        **rows[-1],
        **{k: f"{rows[-1][k]:.3g}" for k in ("params_rel_diff", "metric_rel_diff")},
      }
      table = common.markdown_rows([shown], COLUMNS)
      print("\n".join(table if len(rows) == 1 else table[-1:]), flush=True)
    if args.out:
      common.write_rows_csv(rows, COLUMNS, os.path.join(args.out, "rerun_check.csv"))
  first_diff = next((row["iteration"] for row in rows if not row["identical"]), None)
  print(
    f"bitwise identical through iteration {args.iterations}"
    if first_diff is None
    else f"first difference at iteration {first_diff}"
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
