"""experiments.rerun_check: the same program twice from one key, compared iteration by iteration."""

from __future__ import annotations

import csv
import math

import jax
import numpy as np

from experiments import rerun_check as rc
from mfsc_jax import ppo


def test_metric_difference_finds_the_largest_relative_change_and_its_name():
  a = {"loss": np.array([2.0, 4.0]), "kl": np.array([1e-3]), "success": np.array([np.nan])}
  assert rc.metric_difference(a, {k: v.copy() for k, v in a.items()}) == (0.0, "")
  b = {"loss": np.array([2.0, 4.2]), "kl": np.array([1.1e-3]), "success": np.array([np.nan])}
  rel, name = rc.metric_difference(a, b)
  assert name == "kl" and math.isclose(rel, 0.1)  # 0.1 > 0.05 of loss
  assert rc.metric_difference(a, {**b, "success": np.array([0.5])})[0] == math.inf
  zero = {"x": np.array([0.0])}
  assert rc.metric_difference(zero, {"x": np.array([0.0])}) == (0.0, "")
  assert rc.metric_difference(zero, {"x": np.array([1e-9])}) == (math.inf, "x")


def test_params_difference_is_over_all_leaves():
  a = {"w": np.array([3.0, 0.0]), "b": {"c": np.array([4.0])}}
  b = {"w": np.array([3.0, 0.0]), "b": {"c": np.array([4.5])}}
  assert rc.params_difference(a, a) == 0.0
  assert math.isclose(rc.params_difference(a, b), 0.5 / 5.0)
  try:
    rc.params_difference(a, {"w": np.zeros(3), "b": {"c": np.zeros(1)}})
  except ValueError as e:
    assert "shape" in str(e)
  else:
    raise AssertionError("shapes differ: no error")


def test_cli_reruns_a_tiny_program_and_writes_its_rows(tmp_path, capsys):
  assert (
    rc.main(
      [
        "--env",
        "toy/reach",
        "--preset",
        "tiny",
        "--num-envs",
        "4",
        "--num-steps",
        "8",
        "--set",
        "minibatch_size=16",
        "--set",
        "update_epochs=1",
        "--seeds",
        "2",
        "--iterations",
        "2",
        "--repeats",
        "3",
        "--out",
        str(tmp_path),
      ]
    )
    == 0
  )
  out = capsys.readouterr().out
  with open(tmp_path / "rerun_check.csv") as f:
    rows = list(csv.DictReader(f))
  assert [(r["iteration"], r["repeat"]) for r in rows] == [
    ("1", "1"),
    ("1", "2"),
    ("2", "1"),
    ("2", "2"),
  ]
  assert out.count("| iteration |") == 1  # one header, then rows
  # XLA's CPU programs fix their order of operations: the repeats are the same run
  assert all(r["identical"] == "True" and float(r["params_rel_diff"]) == 0.0 for r in rows)
  assert "bitwise identical through iteration 2" in out
  assert rc.main(["--env", "toy/reach", "--preset", "tiny", "--repeats", "1"]) == 2


def test_cli_reports_where_a_repeat_departs(tmp_path, capsys, monkeypatch):
  """A stand-in nondeterminism: the second repeat's params are nudged after iteration 2."""
  real = ppo.make_train
  calls = []

  def make_train(cfg, env):
    t = real(cfg, env)

    def chunk(state):
      calls.append(1)
      state, m = t.train_chunk(state)
      if len(calls) == 4:  # iteration 2, repeat 1
        state = state.replace(params=jax.tree.map(lambda x: x + 1e-3, state.params))
      return state, m

    return t._replace(train_chunk=chunk)

  monkeypatch.setattr(ppo, "make_train", make_train)
  assert (
    rc.main(
      [
        "--env",
        "toy/reach",
        "--preset",
        "tiny",
        "--num-envs",
        "4",
        "--num-steps",
        "8",
        "--set",
        "minibatch_size=16",
        "--set",
        "update_epochs=1",
        "--iterations",
        "3",
        "--out",
        str(tmp_path),
      ]
    )
    == 0
  )
  out = capsys.readouterr().out
  with open(tmp_path / "rerun_check.csv") as f:
    rows = list(csv.DictReader(f))
  assert [r["identical"] for r in rows] == ["True", "False", "False"]
  assert float(rows[1]["params_rel_diff"]) > 0 and float(rows[2]["metric_rel_diff"]) > 0
  assert "first difference at iteration 2" in out
