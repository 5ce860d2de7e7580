"""benchmarks.reproduction: the protocol's metric, claim tests and generated block, on fake runs.

Every run here is written by hand (config.json / metrics.csv / run.json) with known numbers;
one iteration is ``num_envs * num_steps`` = 100 x 1000 = 100,000 env steps unless a test says
otherwise, so 40 iterations end exactly at 4M.
"""

import csv
import json
import math
import os

import numpy as np
import pytest
from scipy import stats

from benchmarks import reproduction as rp
from experiments import calibration

M = 1_000_000
ITER = 100_000
FIELDS = ("iteration", "env_steps", "seed", "episodes", "success_rate", "episode_return")


def write_run(root, name, cfg, rows, run_json=None, eval_rows=None):
  """A run directory ``root/name``; ``rows``: dicts with the FIELDS (missing -> "nan")."""
  d = os.path.join(str(root), name)
  os.makedirs(d, exist_ok=True)
  base = {"num_envs": 100, "num_steps": 1000, "seed": 0, "first_seed": 0}
  with open(os.path.join(d, "config.json"), "w") as f:
    json.dump({"config": {**base, **cfg}}, f)
  with open(os.path.join(d, "metrics.csv"), "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=FIELDS)
    w.writeheader()
    for r in rows:
      w.writerow({k: r.get(k, "nan") for k in FIELDS})
  if run_json is not None:
    with open(os.path.join(d, "run.json"), "w") as f:
      json.dump(run_json, f)
  if eval_rows is not None:
    with open(os.path.join(d, "eval_sweep.csv"), "w", newline="") as f:
      w = csv.DictWriter(
        f,
        fieldnames=(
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
        ),
      )
      w.writeheader()
      for r in eval_rows:
        w.writerow(r)
  return d


def constant_rows(successes, last=4 * M, episodes=10, returns=None, step=ITER):
  """A row per iteration and seed (seed i at success ``successes[i]``, return
  ``returns[i]``, default 100 + 100 * success) up to ``last``."""
  returns = returns or [100 + 100 * s for s in successes]
  rows = []
  for it, x in enumerate(range(step, last + 1, step), start=1):
    for i, (s, r) in enumerate(zip(successes, returns)):
      rows.append(
        {
          "iteration": it,
          "env_steps": x,
          "seed": i,
          "episodes": episodes,
          "success_rate": s,
          "episode_return": r,
        }
      )
  return rows


def mfsc(task="box-close", **kw):
  return {
    "env": f"metaworld/{task}",
    "algo": "mfsc",
    "dyn": False,
    "bisim": True,
    "mlr": True,
    "fusion": "attention",
    **kw,
  }


def cells_from(tmp_path):
  runs = rp.load_runs(str(tmp_path / "runs"), str(tmp_path / "calibration"))
  return runs, rp.cells_of(runs)


def table_row(markdown, task, arm):
  for line in markdown.splitlines():
    cells = [c.strip() for c in line.strip().strip("|").split("|")]
    if len(cells) > 2 and cells[0] == task and cells[1] == arm:
      return cells
  raise AssertionError(f"no row {task} / {arm}")


# --------------------------------------------------------------------------- (a) the window


def test_success_at_x_is_episode_weighted_over_the_half_open_window(tmp_path):
  # rows every 50k: (env_steps, episodes, success, return)
  data = [
    (50_000, 2, 0.5, 10.0),
    (100_000, 0, "nan", "nan"),
    (150_000, 4, 0.25, 20.0),
    (200_000, 1, 1.0, 40.0),
    (250_000, 3, 0.0, 5.0),
    (300_000, 5, 1.0, 50.0),
  ]
  rows = [
    {
      "iteration": i + 1,
      "env_steps": x,
      "seed": 0,
      "episodes": e,
      "success_rate": s,
      "episode_return": r,
    }
    for i, (x, e, s, r) in enumerate(data)
  ]
  write_run(tmp_path / "runs", "a", mfsc(num_envs=50, num_steps=1000), rows)
  (run,) = rp.load_runs(str(tmp_path / "runs"), str(tmp_path / "none"))
  (seed,) = run.seeds
  # X = 250k: rows with 50k < env_steps <= 250k (50k is out, 250k in, 300k after X out)
  want = (4 * 0.25 + 1 * 1.0 + 3 * 0.0) / (4 + 1 + 3)
  assert want == pytest.approx(0.25)
  assert seed.window(250_000) == pytest.approx(want)
  assert seed.window(250_000, "episode_return") == pytest.approx((4 * 20 + 40 + 3 * 5) / 8)
  assert seed.value_at(250_000, "success_rate") == pytest.approx(want)
  # X = 300k: the 100k row (no episodes) adds nothing, 300k is in
  assert seed.window(300_000) == pytest.approx((4 * 0.25 + 1 + 0 + 5) / 13)
  assert math.isnan(seed.window(1_300_000))  # no rows in (1.1M, 1.3M]


def test_auc_counts_windows_without_episodes_as_zero_success(tmp_path):
  # success 1 in every episode, but none end after 2M: AUC points 0.2M..2M are 1, 2.2M..4M
  # have no episodes (0 for success; left out of the return's mean)
  rows = [
    {**r, "episodes": 10 if r["env_steps"] <= 2 * M else 0}
    for r in constant_rows([1.0], returns=[50.0])
  ]
  write_run(tmp_path / "runs", "a", mfsc(), rows)
  write_run(
    tmp_path / "runs",
    "ant",
    {"env": "ant", "algo": "mfsc"},
    [{**r, "env_steps": r["env_steps"] * 5 // 4} for r in rows],
  )  # 5M horizon
  _, cells = cells_from(tmp_path)
  assert cells[("box-close", "MFSC")].aucs() == pytest.approx([0.5])
  assert cells[("box-close", "MFSC")].final() == []  # no episode in (3.8M, 4M]
  assert cells[("ant", "MFSC")].aucs() == pytest.approx([50.0])


# --------------------------------------------------------------------------- (b) incomplete


def test_a_seed_stopped_at_3m_is_incomplete_at_4m_and_left_out(tmp_path):
  runs = tmp_path / "runs"
  write_run(runs, "full", mfsc(num_seeds=3), constant_rows([0.9, 0.8, 0.7]))
  write_run(runs, "short", mfsc(num_seeds=1, first_seed=3), constant_rows([0.1], last=3 * M))
  write_run(
    runs, "rad", {"env": "metaworld/box-close", "algo": "rad"}, constant_rows([0.2, 0.3, 0.1])
  )
  run_list, cells = cells_from(tmp_path)
  cell = cells[("box-close", "MFSC")]
  values = cell.values_at(4 * M)
  assert values.count(rp.INCOMPLETE) == 1
  assert sorted(v for v in values if v != rp.INCOMPLETE) == pytest.approx([0.7, 0.8, 0.9])
  assert sorted(cell.final()) == pytest.approx([0.7, 0.8, 0.9])
  assert len(cell.aucs()) == 3
  md = rp.generate(run_list, str(tmp_path / "fig"), str(tmp_path / "doc.md"))
  row = table_row(md, "box-close", "MFSC")
  mean, lo, hi = rp.t_interval([0.9, 0.8, 0.7])
  assert row[5] == f"{mean:.2f} [{lo:.2f}, {hi:.2f}] (3 of 4 seeds; 1 incomplete)"
  mean, lo, hi = rp.t_interval([0.9, 0.8, 0.7, 0.1])  # at 1M all four
  assert row[4] == f"{mean:.2f} [{lo:.2f}, {hi:.2f}]"
  assert row[3] == "3.00M"
  (claim,) = [
    c for c in rp.claim_tests(cells) if (c.task, c.other, c.metric) == ("box-close", "RAD", "final")
  ]
  assert sorted(claim.mfsc) == pytest.approx([0.7, 0.8, 0.9])
  p = stats.ttest_ind([0.9, 0.8, 0.7], [0.2, 0.3, 0.1], equal_var=False).pvalue
  assert claim.p == pytest.approx(p)
  # a seed only short of the last iteration before 4M has reached it (3.9M + 100k >= 4M)
  write_run(runs, "near", mfsc(num_seeds=1, first_seed=4), constant_rows([0.5], last=3_900_000))
  write_run(runs, "far", mfsc(num_seeds=1, first_seed=5), constant_rows([0.5], last=3_800_000))
  _, cells = cells_from(tmp_path)
  assert cells[("box-close", "MFSC")].values_at(4 * M).count(rp.INCOMPLETE) == 2


def test_all_seeds_short_and_calibration_stops(tmp_path):
  write_run(
    tmp_path / "runs",
    "short",
    mfsc(task="hammer", num_seeds=2),
    constant_rows([0.5, 0.5], last=2 * M),
  )
  # a state-PPO calibration run that stopped at 1.5M once its window success reached 0.8
  write_run(
    tmp_path / "calibration",
    "cal",
    {
      "algo": "state_ppo",
      "env": "metaworld/hammer",
      "seed": 7,
      "num_envs": 100,
      "num_steps": 1000,
      "minibatch_size": 500,
      "epochs": 4,
      "stop_at_success": 0.8,
    },
    [{**r, "seed": 7} for r in constant_rows([0.9], last=1_500_000)],
  )
  run_list, cells = cells_from(tmp_path)
  md = rp.generate(run_list, str(tmp_path / "fig"), str(tmp_path / "doc.md"))
  row = table_row(md, "hammer", "MFSC")
  assert row[5] == "incomplete" and row[6] == "incomplete"
  cal = table_row(md, "hammer", "state PPO 100x1000/500/4")
  assert cal[4] == "0.90" and cal[5] == "stopped (reached 0.8)"
  assert cal[6] == "0.8: 1 of 1, median 0.20M; 0.5: 1 of 1, median 0.20M"
  assert "| state PPO 100x1000/500/4 | 7 |" in md  # its seed key in the detail


# --------------------------------------------------------------------------- (c) interval


@pytest.mark.parametrize("values", [[0.2, 0.5, 0.9], [1.0, 3.0], [0.1, 0.4, 0.4, 0.8, 0.9]])
def test_t_interval_is_scipy_students_t(values):
  v = np.asarray(values)
  lo, hi = stats.t.interval(0.95, len(v) - 1, loc=v.mean(), scale=stats.sem(v))
  mean, got_lo, got_hi = rp.t_interval(values)
  assert (mean, got_lo, got_hi) == pytest.approx((v.mean(), lo, hi))
  assert rp.summary(values, "success_rate") == f"{v.mean():.2f} [{lo:.2f}, {hi:.2f}]"


def test_one_seed_has_no_interval():
  mean, lo, hi = rp.t_interval([0.4])
  assert mean == 0.4 and math.isnan(lo) and math.isnan(hi)
  assert rp.summary([0.4], "success_rate") == "0.40"


# --------------------------------------------------------------------------- (d) Holm


def test_holm_step_down_on_constructed_p_values():
  p = [0.015, 0.04, 0.03, 0.005]
  # by hand: sorted 0.005 <= 0.05/4 yes; 0.015 <= 0.05/3 yes; 0.03 <= 0.05/2 no -> stop,
  # so 0.04 (<= 0.05/1 on its own) is not rejected either. Bonferroni would keep 0.015.
  rejected, thresholds = rp.holm(p, 0.05)
  assert rejected == [True, False, False, True]
  assert thresholds == pytest.approx([0.05 / 3, 0.05 / 1, 0.05 / 2, 0.05 / 4])


def _welch_by_hand(a, b):
  a, b = np.asarray(a), np.asarray(b)
  va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
  t = (a.mean() - b.mean()) / math.sqrt(va + vb)
  df = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
  return 2 * stats.t.sf(abs(t), df)


def test_claim_verdicts_against_a_by_hand_holm(tmp_path):
  runs = tmp_path / "runs"
  hi, lo = [0.9, 0.85, 0.95, 0.8], [0.1, 0.15, 0.05, 0.2]
  same_a, same_b = [0.5, 0.6, 0.4, 0.55], [0.52, 0.58, 0.45, 0.5]
  write_run(runs, "bc-mfsc", mfsc("box-close", num_seeds=4), constant_rows(hi))
  write_run(runs, "bc-rad", {"env": "metaworld/box-close", "algo": "rad"}, constant_rows(lo))
  write_run(runs, "dc-mfsc", mfsc("drawer-close", num_seeds=4), constant_rows(lo))
  write_run(runs, "dc-ppo", {"env": "metaworld/drawer-close", "algo": "ppo"}, constant_rows(hi))
  write_run(runs, "h-mfsc", mfsc("hammer", num_seeds=4), constant_rows(same_a))
  write_run(runs, "h-rad", {"env": "metaworld/hammer", "algo": "rad"}, constant_rows(same_b))
  run_list, cells = cells_from(tmp_path)
  claims = rp.claim_tests(cells)
  assert len(claims) == 32
  # constant success per seed: success@4M and AUC are both the seed's constant
  pairs = {
    ("box-close", "RAD"): (hi, lo),
    ("drawer-close", "PPO"): (lo, hi),
    ("hammer", "RAD"): (same_a, same_b),
  }
  p = [
    (_welch_by_hand(*pairs[(c.task, c.other)]) if (c.task, c.other) in pairs else 1.0)
    for c in claims
  ]
  order = sorted(range(32), key=lambda i: p[i])
  rejected, going = [False] * 32, True
  for rank, i in enumerate(order):
    going = going and p[i] <= 0.05 / (32 - rank)
    rejected[i] = going
  for c, pi, rej in zip(claims, p, rejected):
    assert c.p == pytest.approx(pi, rel=1e-6, abs=1e-12)
    if (c.task, c.other) == ("box-close", "RAD"):
      assert rej and c.verdict == "holds"
    elif (c.task, c.other) == ("drawer-close", "PPO"):
      assert rej and c.verdict == "reversed"
    elif (c.task, c.other) == ("hammer", "RAD"):
      assert not rej and c.verdict == "undecided"
    else:
      assert c.verdict == "not run" and c.p == 1.0
  md = rp.generate(run_list, str(tmp_path / "fig"), str(tmp_path / "doc.md"))
  row = table_row(md, "hammer", "MFSC > PPO")  # hammer has no PPO run
  assert row[-1] == "not run" and row[4] == "no complete seeds"
  assert table_row(md, "box-close", "MFSC > RAD")[-1] == "holds"


def test_zero_variance_groups():
  assert rp.welch([1.0, 1.0], [0.0, 0.0]) == (0.0, True)
  assert rp.welch([0.5, 0.5], [0.5, 0.5]) == (1.0, True)
  p, degenerate = rp.welch([1.0, 1.0], [0.0, 0.2])
  assert not degenerate and p == pytest.approx(_welch_by_hand([1.0, 1.0], [0.0, 0.2]))


def test_a_zero_variance_claim_is_starred_with_its_footnote(tmp_path):
  runs = tmp_path / "runs"
  write_run(runs, "dc-mfsc", mfsc("drawer-close", num_seeds=2), constant_rows([1.0, 1.0]))
  write_run(runs, "dc-rad", {"env": "metaworld/drawer-close", "algo": "rad"}, constant_rows([0.0]))
  run_list, _ = cells_from(tmp_path)
  md = rp.generate(run_list, str(tmp_path / "fig"), str(tmp_path / "doc.md"))
  assert "zero variance" not in md  # one RAD seed: the test is not run, nothing degenerate
  rad2 = {"env": "metaworld/drawer-close", "algo": "rad", "num_seeds": 2}
  write_run(runs, "dc-rad", rad2, constant_rows([0.0, 0.0]))
  run_list, _ = cells_from(tmp_path)
  md = rp.generate(run_list, str(tmp_path / "fig"), str(tmp_path / "doc.md"))
  row = table_row(md, "drawer-close", "MFSC > RAD")
  assert row[6] == "0*" and row[-1] == "holds"
  assert "\\* both arms' per-seed values have zero variance" in md


# --------------------------------------------------------------------------- (e) first 0.8


def _ramp(first_full, last=4 * M):
  """Success 0 before ``first_full`` env steps and 1 from there on (10 episodes a row)."""
  return [0.0 if x < first_full else 1.0 for x in range(ITER, last + 1, ITER)]


def test_first_level_and_k_of_n(tmp_path):
  runs = tmp_path / "runs"
  seeds = [_ramp(1_200_000), _ramp(1_900_000), _ramp(10 * M)]
  rows = []
  for i, s in enumerate(seeds):
    for it, v in enumerate(s, start=1):
      rows.append(
        {
          "iteration": it,
          "env_steps": it * ITER,
          "seed": i,
          "episodes": 10,
          "success_rate": v,
          "episode_return": v,
        }
      )
  write_run(runs, "three", mfsc(num_seeds=3), rows)
  write_run(runs, "short", mfsc(num_seeds=1, first_seed=3), constant_rows([0.0], last=M))
  run_list, cells = cells_from(tmp_path)
  got = {s.key: s.first_at(0.8, 4 * M) for s in cells[("box-close", "MFSC")].seeds}
  # window (X - 200k, X]: success 1 in both rows from first_full + 100k on (0.5 at first_full)
  assert got == {(0, 0): 1_300_000, (0, 1): 2_000_000, (0, 2): math.inf, (0, 3): None}
  md = rp.generate(run_list, str(tmp_path / "fig"), str(tmp_path / "doc.md"))
  assert table_row(md, "box-close", "MFSC")[6] == "2 of 3, median 2.00M (1 incomplete)"
  assert rp.first_summary([1e6, math.inf, math.inf], 4 * M) == "1 of 3, median > 4M"
  # the first window counted is at W = 200k, even when success is 1 from the first row
  write_run(tmp_path / "runs2", "early", mfsc(), constant_rows([1.0], last=M))
  (seed,) = rp.load_runs(str(tmp_path / "runs2"), "")[0].seeds
  assert seed.first_at(0.8, 4 * M) == rp.WINDOW


# --------------------------------------------------------------------------- (f) the doc


def test_generated_block_replaces_only_its_region_and_check(tmp_path, capsys):
  write_run(
    tmp_path / "runs",
    "bc",
    mfsc(num_seeds=2),
    constant_rows([0.9, 0.8]),
    run_json={"device": "NVIDIA H100 80GB HBM3", "date": "2026-12-24", "commit": "abc"},
  )
  before = "# Protocol\r\n\nHand-written text  \n\n" + rp.BEGIN + "\n"
  after = rp.END + "\n\ntrailing *text* without newline"
  doc = tmp_path / "docs" / "REPRODUCTION.md"
  doc.parent.mkdir()
  doc.write_bytes((before + "old stale block\n" + after).encode())
  args = [
    "--runs",
    str(tmp_path / "runs"),
    "--calibration",
    str(tmp_path / "cal"),
    "--doc",
    str(doc),
    "--figures",
    str(tmp_path / "docs" / "reproduction"),
  ]
  assert rp.main(args + ["--check"]) == 1
  assert "stale" in capsys.readouterr().err
  assert not (tmp_path / "docs" / "reproduction").exists()  # --check writes nothing
  assert rp.main(args) == 0
  text = doc.read_bytes().decode()
  assert text.startswith(before) and text.endswith(after)
  block = text[len(before) : -len(after)]
  assert "old stale block" not in block
  assert "from 1 kept run (NVIDIA H100 80GB HBM3: 1 run)" in block
  assert "![box-close](reproduction/box-close.png)" in block
  assert rp.main(args + ["--check"]) == 0
  assert rp.main(args) == 0 and doc.read_bytes().decode() == text  # idempotent
  assert "| 0.85 [" in text
  doc.write_bytes(text.replace("| 0.85 [", "| 0.86 [", 1).encode())
  assert rp.main(args + ["--check"]) == 1
  # a doc without markers gets both appended; one marker alone is an error
  doc.write_text("# only prose\n")
  assert rp.main(args) == 0
  text = doc.read_text()
  assert text.startswith("# only prose\n\n" + rp.BEGIN + "\n") and text.endswith(rp.END + "\n")
  capsys.readouterr()
  doc.write_text("x\n" + rp.BEGIN + "\n")
  assert rp.main(args) == 2
  err = capsys.readouterr().err
  assert err.count("\n") == 1 and "Traceback" not in err
  assert rp.main(args[:4] + ["--doc", str(tmp_path / "missing.md")]) == 2


def test_no_runs_yet(tmp_path):
  md = rp.generate(
    rp.load_runs(str(tmp_path / "nothing"), str(tmp_path / "none")), "figs", "doc.md"
  )
  assert "from 0 kept runs (no runs yet)" in md
  assert table_row(md, "window-open", "MFSC")[4:7] == ["not run"] * 3
  assert table_row(md, "ant", "PPO")[4:6] == ["not run"] * 2
  assert "![" not in md


# --------------------------------------------------------------------------- (g) bad input


def test_duplicate_seed_key_and_bad_run_dirs_are_one_line_errors(tmp_path, capsys):
  runs = tmp_path / "runs"
  write_run(runs, "a", mfsc(num_seeds=2, seed=3), constant_rows([0.5, 0.5], last=M))
  write_run(runs, "b/deeper", mfsc(num_seeds=1, seed=3, first_seed=1), constant_rows([0.5], last=M))
  doc = tmp_path / "doc.md"
  doc.write_text("x\n")
  args = [
    "--runs",
    str(runs),
    "--calibration",
    str(tmp_path / "cal"),
    "--doc",
    str(doc),
    "--figures",
    str(tmp_path / "fig"),
  ]
  assert rp.main(args) == 2
  err = capsys.readouterr().err
  assert err.count("\n") == 1 and "Traceback" not in err
  assert "3:1" in err and "runs/a" in err and "runs/b/deeper" in err
  assert doc.read_text() == "x\n"
  # the same key in another cell is fine
  write_run(
    runs,
    "b/deeper",
    mfsc(num_seeds=1, seed=3, first_seed=1, dyn=True),
    constant_rows([0.5], last=M),
  )
  assert rp.main(args) == 0
  os.remove(runs / "a" / "metrics.csv")
  capsys.readouterr()
  assert rp.main(args) == 2
  err = capsys.readouterr().err
  assert err.count("\n") == 1 and "no metrics.csv" in err


def test_a_cell_on_v1s_reward_is_labelled_and_may_not_pool_v3_runs(tmp_path):
  runs = tmp_path / "runs"
  write_run(runs, "a", mfsc(num_seeds=2, reward_version="v1"), constant_rows([0.5, 0.7]))
  loaded, cells = cells_from(tmp_path)
  row = table_row(
    "\n".join(rp.task_section("box-close", cells, str(tmp_path), "d.md")),
    "box-close",
    "MFSC (v1 reward)",
  )
  assert row[2] == "2"
  # the claims still read it as the MFSC cell
  assert [c.mfsc for c in rp.claim_tests(cells) if c.task == "box-close"][0] == [0.5, 0.7]
  write_run(runs, "b", mfsc(num_seeds=1, first_seed=2), constant_rows([0.1]))
  with pytest.raises(rp.InputError, match="two rewards"):
    cells_from(tmp_path)


def test_arms_from_config():
  assert rp.arm_of(mfsc()) == "MFSC"
  assert rp.arm_of(mfsc(dyn=True)) == "MFSC (L_dyn trained)"
  assert rp.arm_of(mfsc(bisim=False)) == "MFSC w/o Bis"
  assert rp.arm_of(mfsc(mlr=False)) == "MFSC w/o MLR"
  assert rp.arm_of(mfsc(fusion="mean")) == "MFSC w/o SAFM"
  assert rp.arm_of(mfsc(noisy_view=True)) == "MFSC +noisy view"
  assert rp.arm_of(mfsc(dyn=True, bisim=False)) == "MFSC (other: dyn=True, bisim=False)"
  assert rp.arm_of({"algo": "rad", "noisy_view": True}) == "RAD +noisy view"
  assert (
    rp.arm_of(
      {"algo": "state_ppo", "num_envs": 128, "num_steps": 32, "minibatch_size": 512, "epochs": 4}
    )
    == "state PPO 128x32/512/4"
  )
  state = {"algo": "state_ppo", "num_envs": 128, "num_steps": 32, "minibatch_size": 512}
  assert rp.arm_of({**state, "epochs": 4, "reward_version": "v1"}) == (
    "state PPO 128x32/512/4 v1 reward"
  )
  assert (
    rp.arm_of(
      {"algo": "sb3_ppo", "num_envs": 16, "num_steps": 400, "minibatch_size": 64, "epochs": 8}
    )
    == "state PPO (SB3) 16x400/64/8"
  )
  assert rp.task_of("ant") == "ant" and rp.task_of("ant/ant-nocolor") == "ant-nocolor"
  assert rp.task_of("metaworld/box-close") == "box-close" and rp.task_of("toy/reach") is None


def test_missing_view_table_pools_eval_csvs(tmp_path):
  def ev(cond, per_seed, mode="deterministic", step=40):
    return {
      "run": "r",
      "env": "metaworld/window-open",
      "algo": "mfsc",
      "label": "MFSC",
      "checkpoint_step": step,
      "env_steps": 4 * M,
      "condition": cond,
      "mode": mode,
      "metric": "success_rate",
      "mean": 0,
      "ci_low": 0,
      "ci_high": 0,
      "n_seeds": len(per_seed),
      "episodes": 30,
      "per_seed": ";".join(map(str, per_seed)),
    }

  runs = tmp_path / "runs"
  write_run(
    runs,
    "a",
    mfsc("window-open", num_seeds=2),
    constant_rows([0.5, 0.5], last=M),
    eval_rows=[
      ev("full", [0.9, 0.8]),
      ev("full", [0.0, 0.0], step=20),
      ev("full", [0.1, 0.1], mode="stochastic"),
      ev("missing:view2", [0.3, 0.5]),
    ],
  )
  write_run(
    runs,
    "b",
    mfsc("window-open", num_seeds=1, first_seed=2),
    constant_rows([0.5], last=M),
    eval_rows=[ev("full", [0.7])],
  )
  run_list, _ = cells_from(tmp_path)
  md = rp.generate(run_list, "fig", "doc.md")
  row = [r for r in md.splitlines() if r.startswith("| window-open | MFSC | 0.")][0].split(" | ")
  mean, lo, hi = rp.t_interval([0.9, 0.8, 0.7])
  assert row[2] == f"{mean:.2f} [{lo:.2f}, {hi:.2f}] (n=3)"
  assert row[4].startswith("0.40 [") and row[3] == "not run"


# --------------------------------------------------------------------------- (h) figure


def test_png_is_written_for_tasks_with_runs(tmp_path):
  write_run(
    tmp_path / "runs",
    "ant",
    {"env": "ant", "algo": "mfsc", "num_seeds": 2},
    constant_rows([math.nan, math.nan], last=M, returns=[150.0, 250.0]),
  )
  write_run(
    tmp_path / "runs",
    "wo",
    mfsc("window-open", num_seeds=4),
    constant_rows([0.1, 0.2, 0.3, 0.4], last=M),
  )
  doc = tmp_path / "doc.md"
  doc.write_text("")
  fig = tmp_path / "fig"
  assert (
    rp.main(
      [
        "--runs",
        str(tmp_path / "runs"),
        "--calibration",
        str(tmp_path / "c"),
        "--doc",
        str(doc),
        "--figures",
        str(fig),
      ]
    )
    == 0
  )
  assert sorted(os.listdir(fig)) == ["ant.png", "window-open.png"]
  for name in ("ant.png", "window-open.png"):
    with open(fig / name, "rb") as f:
      assert f.read(8) == b"\x89PNG\r\n\x1a\n"
  assert "![window-open](fig/window-open.png)" in doc.read_text()
  # return at 1M (not success): mean of 150 and 250 with its interval
  assert table_row(doc.read_text(), "ant", "MFSC")[4].startswith("200.0 [")


def test_calibration_section_shows_verdicts_and_the_recipe(tmp_path):
  cal = str(tmp_path / "cal")
  md = rp.generate([], "fig", "doc.md", calibration.decide(cal))
  assert "### Calibration (state PPO)" in md and "Recipe: not chosen yet" in md
  assert "provisional" in md and "box-close.e128.seed0" in md
  for task in calibration.TASKS:  # e128 learns every task: it is the recipe at once
    for seed in (0, 1):
      d = os.path.join(cal, calibration.run_name(task, "e128", seed))
      os.makedirs(d)
      with open(os.path.join(d, "config.json"), "w") as f:
        json.dump({"config": {"num_envs": 128, "num_steps": 32, "total_steps": 4_000_000}}, f)
      with open(os.path.join(d, "metrics.csv"), "w") as f:
        f.write("iteration,env_steps,episodes,success_rate\n")
        f.write("".join(f"{i},{i * 100_000},{10 * i},0.9\n" for i in range(1, 4)))
  md = rp.generate([], "fig", "doc.md", calibration.decide(cal))
  assert "**Recipe: e128** (e128 is the cheapest shape that learns every task" in md
  assert "| box-close | learns | undecided |" in md


def test_the_repositorys_report_is_up_to_date_with_its_kept_runs():
  """docs/REPRODUCTION.md's generated block is what the kept runs give (regenerate it with
  `python -m benchmarks.reproduction` after keeping runs)."""
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  argv = [
    "--runs",
    os.path.join(root, "docs/reproduction/runs"),
    "--calibration",
    os.path.join(root, "docs/reproduction/calibration"),
    "--dmc",
    os.path.join(root, "docs/reproduction/dmc"),
    "--doc",
    os.path.join(root, "docs/REPRODUCTION.md"),
    "--figures",
    os.path.join(root, "docs/reproduction"),
    "--check",
  ]
  assert rp.main(argv) == 0
