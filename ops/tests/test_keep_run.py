"""ops.keep_run: a run's metrics kept to 4 significant digits, nothing else changed."""

import csv
import json

import numpy as np
import pytest

from benchmarks import results_tables as rt
from ops import keep_run as kr


@pytest.fixture()
def run_dir(tmp_path):
  """A run folder as the training writes it: config.json and a csv.writer metrics.csv."""
  d = tmp_path / "device_run"
  d.mkdir()
  (d / "config.json").write_text(
    json.dumps({"config": {"env": "metaworld/window-open", "algo": "mfsc", "num_seeds": 2}})
  )
  rng = np.random.default_rng(0)
  with open(d / "metrics.csv", "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(
      [
        "iteration",
        "env_steps",
        "seed",
        "sps",
        "approx_kl",
        "value_mean",
        "episodes",
        "success_rate",
        "note",
      ]
    )
    for it in range(1, 31):
      for seed in (0, 1):
        success = "nan" if it < 5 else repr(float(min(1.0, it / 20 + 0.01 * seed)))
        w.writerow(
          [
            it,
            it * 4096,
            seed,
            repr(float(rng.uniform(5e3, 2e4))),
            repr(float(rng.uniform(1e-7, 1e-3))),
            repr(float(rng.normal(0, 50))),
            3 if it >= 5 else 0,
            success,
            "inf" if it == 7 else "text",
          ]
        )
  return d


def _rows(path):
  with open(path, newline="") as f:
    return list(csv.reader(f))


def test_floats_keep_4_significant_digits_and_the_rest_is_unchanged(run_dir, tmp_path):
  kept = tmp_path / "kept"
  kr.keep_run(str(run_dir), str(kept))
  assert (kept / "config.json").read_text() == (run_dir / "config.json").read_text()
  before, after = _rows(run_dir / "metrics.csv"), _rows(kept / "metrics.csv")
  assert before[0] == after[0] and len(before) == len(after)
  for a_row, b_row in zip(before[1:], after[1:]):
    for name, a, b in zip(before[0], a_row, b_row):
      if name in ("iteration", "env_steps", "seed", "episodes", "note") or a in ("nan", "inf"):
        assert a == b, name
      else:  # numpy's scientific notation with 3 decimals is 4 significant digits
        assert float(b) == float(np.format_float_scientific(float(a), precision=3)), (name, a, b)
  assert (kept / "metrics.csv").stat().st_size < (run_dir / "metrics.csv").stat().st_size
  # keeping a kept run again changes nothing, byte for byte
  again = tmp_path / "again"
  kr.keep_run(str(kept), str(again))
  assert (again / "metrics.csv").read_bytes() == (kept / "metrics.csv").read_bytes()


def test_kept_run_gives_results_tables_the_same_answers(run_dir, tmp_path):
  kept = tmp_path / "kept"
  kr.keep_run(str(run_dir), str(kept))
  for levels in ([0.5], [0.8]):
    assert (
      rt.first_at_table([str(kept)], levels, around=1e4)[2:]
      == rt.first_at_table([str(run_dir)], levels, around=1e4)[2:]
    )


def test_bad_input_is_refused_with_the_reason(run_dir, tmp_path, capsys):
  assert kr.main([str(tmp_path / "nowhere"), str(tmp_path / "a")]) == 2
  assert "not a learning run's folder" in capsys.readouterr().err
  kept = tmp_path / "kept"
  assert kr.main([str(run_dir), str(kept)]) == 0
  assert kr.main([str(run_dir), str(kept)]) == 2
  assert "exists" in capsys.readouterr().err
  assert kr.main([str(run_dir), str(kept), "--overwrite"]) == 0
