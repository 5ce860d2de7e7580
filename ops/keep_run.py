"""Copies a learning run's config.json and metrics.csv into benchmarks/results, metrics rounded.

  python -m ops.keep_run <device call's files>/runs/<run> \\
      benchmarks/results/<date>-<device>-<topic>/runs/<name>

Every run that RESULTS.md cites is kept in the repository, and every device call carries the
repository, so the kept metrics are rounded to 4 significant digits (a sixth smaller than full
float32 digits); integers (iteration, env_steps, seed, counts) and ``nan`` stay as they are.
The checkpoint stays out (hundreds of MiB). The rounded copy is read back and checked against the
original (same columns and rows, every number within the rounding) before the command returns.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import shutil
import sys
from typing import List

SIGNIFICANT_DIGITS = 4


def round_cell(cell: str) -> str:
  """One CSV cell: an integer or a non-number as it is, a float to 4 significant digits."""
  if cell.lstrip("-").isdigit():
    return cell
  try:
    x = float(cell)
  except ValueError:
    return cell
  if not math.isfinite(x):
    return cell
  return f"{x:.{SIGNIFICANT_DIGITS}g}"


def _read(path: str) -> List[List[str]]:
  with open(path, newline="") as f:
    return list(csv.reader(f))


def _check_copy(original: List[List[str]], kept: List[List[str]]) -> None:
  """Raises ValueError unless ``kept`` is ``original`` to within the rounding."""
  if len(original) != len(kept) or original[:1] != kept[:1]:
    raise ValueError("the rounded metrics lost rows or columns")
  tol = 0.5 * 10.0 ** (1 - SIGNIFICANT_DIGITS)
  for a_row, b_row in zip(original[1:], kept[1:]):
    if len(a_row) != len(b_row):
      raise ValueError(f"row {a_row[:3]}: {len(a_row)} cells became {len(b_row)}")
    for a, b in zip(a_row, b_row):
      if a == b:
        continue
      x, y = float(a), float(b)
      if not math.isclose(x, y, rel_tol=tol):
        raise ValueError(f"{a} was rounded to {b}")


def keep_run(src: str, dst: str, overwrite: bool = False) -> str:
  """Copies ``src``'s config.json and rounded metrics.csv into the new folder ``dst``.

  Returns the size line printed by the CLI. Raises FileNotFoundError when ``src`` is not a run
  folder, FileExistsError when ``dst`` exists (unless ``overwrite``).
  """
  names = ("config.json", "metrics.csv")
  missing = [n for n in names if not os.path.isfile(os.path.join(src, n))]
  if missing:
    raise FileNotFoundError(f"{src}: no {' or '.join(missing)} (not a learning run's folder)")
  if os.path.exists(dst) and not overwrite:
    raise FileExistsError(f"{dst} exists (pass --overwrite to replace it)")
  original = _read(os.path.join(src, "metrics.csv"))
  rounded = [original[0]] + [[round_cell(c) for c in row] for row in original[1:]]
  os.makedirs(dst, exist_ok=True)
  shutil.copyfile(os.path.join(src, "config.json"), os.path.join(dst, "config.json"))
  out = os.path.join(dst, "metrics.csv")
  with open(out, "w", newline="") as f:
    csv.writer(f).writerows(rounded)  # csv's \r\n, as the training writes it
  _check_copy(original, _read(out))
  before, after = os.path.getsize(os.path.join(src, "metrics.csv")), os.path.getsize(out)
  return (
    f"{dst}: metrics.csv {before / 1024:.0f} KiB -> {after / 1024:.0f} KiB "
    f"({len(original) - 1} rows), config.json"
  )


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("src", help="a learning run's folder (config.json, metrics.csv)")
  p.add_argument(
    "dst", help="the new folder, e.g. benchmarks/results/<date>-<device>-<topic>/runs/<name>"
  )
  p.add_argument("--overwrite", action="store_true", help="replace dst's two files if it exists")
  args = p.parse_args(argv)
  try:
    print(keep_run(args.src, args.dst, args.overwrite))
  except (FileNotFoundError, FileExistsError, ValueError) as e:
    print(f"keep_run: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
