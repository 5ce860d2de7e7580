"""The report's DMC table (protocol amendment 4) and experiments.dmc_matrix, on run directories
written here with known numbers: score@1M, mean ± sd, the t interval, the paper's ± 2 sd and the
MFSC > SAC tests against numpy / scipy statements of the protocol's definitions.

A fake run has a row per 10,000 simulator steps (a chunk) and seed; ``episodes`` ended in the
chunk with mean return ``episode_return`` (NaN and 0 where none ended).
"""

import csv
import json
import os

import numpy as np
import pytest
from scipy import stats

from benchmarks import reproduction as rp
from experiments import dmc_matrix

M = 1_000_000
CHUNK = 10_000
FIELDS = ("iteration", "env_steps", "seed", "episodes", "episode_return", "sim_steps", "utd")


def write_sac_run(root, name, task, algo, seeds, seed=0, run_json=None, learner="sac", **cfg):
  """``seeds``: per seed a list of (sim_steps, episodes, episode_return) rows."""
  d = os.path.join(str(root), name)
  os.makedirs(d, exist_ok=True)
  config = {
    "env": f"dmc/{task}",
    "algo": algo,
    "seed": seed,
    "num_seeds": len(seeds),
    "num_envs": 8,
    "updates_per_step": 8.0,
    "bisim": True,
    "mlr": True,
    "dyn": True,
    **cfg,
  }
  with open(os.path.join(d, "config.json"), "w") as f:
    json.dump({"config": config, "learner": learner}, f)
  rows = []
  for i, seed_rows in enumerate(seeds):
    for it, (x, n, r) in enumerate(seed_rows, start=1):
      rows.append(
        {
          "iteration": it,
          "env_steps": x // 2,
          "seed": i,
          "episodes": n,
          "episode_return": r,
          "sim_steps": f"{x:.6g}",  # as experiments.sac_dmc writes metrics
          "utd": 1.0,
        }
      )
  rows.sort(key=lambda r: (r["iteration"], r["seed"]))
  with open(os.path.join(d, "metrics.csv"), "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=FIELDS)
    w.writeheader()
    w.writerows(rows)
  if run_json is not None:
    with open(os.path.join(d, "run.json"), "w") as f:
      json.dump(run_json, f)
  return d


def seed_rows(rng, level, last=M, spread=20.0, seed_sd=0.0):
  """Rows every CHUNK to ``last``: 8 episodes every other chunk at the seed's level (``level``
  + ``seed_sd`` noise) + ``spread`` noise per chunk."""
  base, out = level + seed_sd * rng.normal(), []
  for x in range(CHUNK, last + 1, CHUNK):
    ended = (x // CHUNK) % 2 == 0
    out.append((x, 8 if ended else 0, float(base + spread * rng.normal()) if ended else "nan"))
  return out


def score_by_numpy(rows, budget=M, window=50_000):
  x = np.array([r[0] for r in rows], float)
  n = np.array([r[1] for r in rows], float)
  ret = np.array([float(r[2]) for r in rows])
  m = (x > budget - window) & (x <= budget) & (n > 0)
  return float(np.sum(n[m] * ret[m]) / np.sum(n[m]))


def table_row(md, task, arm):
  for line in md.splitlines():
    cells = [c.strip() for c in line.strip().strip("|").split("|")]
    if len(cells) > 2 and cells[0] == task and cells[1] == arm:
      return cells
  raise AssertionError(f"no row {task} / {arm}")


def claim_row(md, task):
  for line in md.splitlines():
    cells = [c.strip() for c in line.strip().strip("|").split("|")]
    if len(cells) > 2 and cells[0] == task and cells[1] == "MFSC > SAC":
      return cells
  raise AssertionError(f"no claim row {task}")


def generate(root):
  return "\n".join(rp.dmc_section(rp.load_dmc_runs(str(root))))


def test_score_is_the_episode_weighted_half_open_window(tmp_path):
  rows = [(x, 0, "nan") for x in range(CHUNK, M + 1, CHUNK)]
  rows[94] = (950_000, 8, 5000.0)  # at 1M - 50k: outside the window
  rows[95] = (960_000, 2, 100.0)
  rows[99] = (1_000_000, 6, 300.0)
  rows += [(1_010_000, 8, 9000.0)]  # after the budget: outside
  write_sac_run(tmp_path, "r", "cartpole-swingup", "mfsc", [rows])
  (run,) = rp.load_dmc_runs(str(tmp_path))
  assert run.seeds[0].score() == pytest.approx((2 * 100 + 6 * 300) / 8)
  assert run.seeds[0].score() == pytest.approx(score_by_numpy(rows))
  short = rows[:99]  # last row 990k < 1M: incomplete
  write_sac_run(tmp_path, "r", "cartpole-swingup", "mfsc", [short])
  (run,) = rp.load_dmc_runs(str(tmp_path))
  assert run.seeds[0].score() == rp.INCOMPLETE


def test_table_against_numpy(tmp_path):
  rng, root = np.random.default_rng(0), tmp_path / "dmc"
  mfsc = [seed_rows(rng, 830) for _ in range(4)]
  sac = [seed_rows(rng, 500, spread=80) for _ in range(4)]
  dev = {"device": "NVIDIA H100 80GB HBM3", "date": "2026-12-24", "commit": "abc"}
  write_sac_run(root, "c.mfsc", "cartpole-swingup", "mfsc", mfsc, run_json=dev)
  write_sac_run(root, "c.sac", "cartpole-swingup", "sac", sac, num_envs=16)
  # a fifth SAC seed (another base key) stopped at 500k: incomplete, left out
  write_sac_run(root, "c.sac.more", "cartpole-swingup", "sac", [seed_rows(rng, 0, 500_000)], 5)
  md = generate(root)

  v = np.array([score_by_numpy(r) for r in mfsc])
  mean, sd = v.mean(), v.std(ddof=1)
  lo, hi = stats.t.interval(0.95, len(v) - 1, loc=mean, scale=sd / np.sqrt(len(v)))
  row = table_row(md, "cartpole-swingup", "MFSC")
  assert row[2:8] == [
    "4",
    "1.00M",
    f"{mean:.1f} ± {sd:.1f}",
    f"[{lo:.1f}, {hi:.1f}]",
    "832 ± 29",
    "yes" if abs(mean - 832) <= 2 * 29 else "no",
  ]
  assert row[8:] == ["1", "8", "NVIDIA H100 80GB HBM3"]  # UTD 8 / 8, 8 worlds per seed

  w = np.array([score_by_numpy(r) for r in sac])
  row = table_row(md, "cartpole-swingup", "SAC")
  assert row[2] == "5" and row[3] == "0.50M"  # the shortest seed's last row
  assert row[4] == f"{w.mean():.1f} ± {w.std(ddof=1):.1f} (4 of 5 seeds; 1 incomplete)"
  assert row[6] == "717 ± 134 (SAC); 865 ± 15 (DrQ-v2)"
  want = [abs(w.mean() - m) <= 2 * s for m, s in ((717, 134), (865, 15))]
  assert row[7] == f"{'yes' if want[0] else 'no'} (SAC); {'yes' if want[1] else 'no'} (DrQ-v2)"
  assert row[8:10] == ["0.5; 1", "16; 8"]  # the runs' UTD and worlds, pooled
  assert table_row(md, "walker-walk", "MFSC")[4] == "not run"
  assert table_row(md, "reacher-easy", "SAC")[6:8] == ["—", "—"]  # no paper value
  assert "| cartpole-swingup | SAC | 5:0 | `dmc/c.sac.more` | 500,000 | incomplete |" in md


def test_claims_welch_and_holm_against_scipy(tmp_path):
  rng = np.random.default_rng(1)
  levels = {  # (MFSC, SAC) per task, SAC seeds
    "cartpole-swingup": (830, 300, 4),  # far apart: holds
    "cheetah-run": (600, 590, 4),  # close: undecided
    "finger-spin": (300, 950, 4),  # SAC far above: reversed
    "walker-walk": (900, 50, 1),  # one SAC seed: not run
  }
  scores = {}
  for task, (a, b, n_sac) in levels.items():
    m = [seed_rows(rng, a, seed_sd=30) for _ in range(4)]
    s = [seed_rows(rng, b, seed_sd=30) for _ in range(n_sac)]
    write_sac_run(tmp_path, f"{task}.mfsc", task, "mfsc", m)
    write_sac_run(tmp_path, f"{task}.sac", task, "sac", s)
    scores[task] = ([score_by_numpy(r) for r in m], [score_by_numpy(r) for r in s])
  md = generate(tmp_path)

  tasks = list(levels)
  p = np.ones(len(tasks))
  for i, t in enumerate(tasks[:3]):
    p[i] = stats.ttest_ind(*scores[t], equal_var=False).pvalue
  order = np.argsort(p, kind="stable")
  thresholds = np.empty(len(p))
  thresholds[order] = 0.05 / (len(p) - np.arange(len(p)))
  rejected = np.zeros(len(p), bool)
  for i in order:  # Holm: stop at the first p above its threshold
    if p[i] > thresholds[i]:
      break
    rejected[i] = True
  for i, t in enumerate(tasks):
    row = claim_row(md, t)
    assert row[6] == f"{p[i]:.3g}" and row[7] == f"{thresholds[i]:.4g}"
    a, b = (np.mean(v) for v in scores[t])
    want = (
      "not run" if i == 3 else "undecided" if not rejected[i] else "holds" if a > b else "reversed"
    )
    assert row[8] == want, (t, p, thresholds)
  assert [claim_row(md, t)[8] for t in tasks] == ["holds", "undecided", "reversed", "not run"]
  holds = int(sum(claim_row(md, t)[8] == "holds" for t in tasks))
  within = sum(
    abs(np.mean(scores[t][0]) - rp.DMC_PAPER[t]["MFSC"][0]) <= 2 * rp.DMC_PAPER[t]["MFSC"][1]
    for t in tasks
  )
  assert f"within the paper's ± 2 sd on {within} of 4 paper tasks" in md
  assert f"MFSC > SAC holds on {holds} of 4" in md


def test_exclusions_and_bad_input(tmp_path, capsys):
  rng = np.random.default_rng(2)
  write_sac_run(tmp_path / "dmc", "abl", "cheetah-run", "mfsc", [seed_rows(rng, 1)], bisim=False)
  write_sac_run(tmp_path / "dmc", "ppo", "cheetah-run", "mfsc", [seed_rows(rng, 1)], learner=None)
  write_sac_run(tmp_path / "dmc", "toy", "reach", "sac", [seed_rows(rng, 1)])
  md = generate(tmp_path / "dmc")
  assert "- `dmc/abl`: an MFSC ablation (bisim=false): no DMC cell" in md
  assert "- `dmc/ppo`: not a SAC run" in md and "- `dmc/toy`: env 'dmc/reach' is not" in md
  assert table_row(md, "cheetah-run", "MFSC")[2] == "0"

  # the same seed key in two run directories of one cell: one error line from the generator
  write_sac_run(tmp_path / "dmc", "a", "finger-spin", "sac", [seed_rows(rng, 1)])
  write_sac_run(tmp_path / "dmc", "b", "finger-spin", "sac", [seed_rows(rng, 1)])
  doc = tmp_path / "doc.md"
  doc.write_text("x\n")
  args = ["--runs", str(tmp_path / "none"), "--calibration", str(tmp_path / "none")]
  args += ["--dmc", str(tmp_path / "dmc"), "--doc", str(doc), "--figures", str(tmp_path / "f")]
  assert rp.main(args) == 2
  err = capsys.readouterr().err
  assert err.count("\n") == 1 and "seed key 0:0 of finger-spin SAC" in err
  assert doc.read_text() == "x\n"
  os.remove(tmp_path / "dmc" / "b" / "metrics.csv")
  write_sac_run(tmp_path / "dmc", "b2", "finger-spin", "mfsc", [seed_rows(rng, 1)])
  with open(tmp_path / "dmc" / "b2" / "metrics.csv", "w") as f:
    f.write("iteration,env_steps,seed,episodes,episode_return\n1,10,0,0,nan\n")
  os.rename(tmp_path / "dmc" / "b" / "config.json", tmp_path / "b.json")
  assert rp.main(args) == 2
  assert "no 'sim_steps' column" in capsys.readouterr().err
  with open(tmp_path / "dmc" / "b2" / "metrics.csv", "w") as f:
    f.write("iteration,env_steps,seed,episodes,episode_return,sim_steps\n1,10,0,0,nan,25\n")
  assert rp.main(args) == 2
  assert "sim_steps is not env_steps x one action repeat" in capsys.readouterr().err


def test_dmc_matrix_next_list_keep(tmp_path, capsys):
  kept = str(tmp_path / "kept")
  assert dmc_matrix.main(["--runs", kept, "next"]) == 0
  first = capsys.readouterr().out.strip()
  assert first == (
    "python -m experiments.sac_dmc --task cartpole-swingup --algo mfsc --preset paper "
    "--seeds 4 --total-sim-steps 1000000 --name cartpole-swingup.mfsc.keys0-3"
  )
  rng = np.random.default_rng(3)
  run = write_sac_run(
    tmp_path / "runs",
    "cartpole-swingup.mfsc.keys0-3",
    "cartpole-swingup",
    "mfsc",
    [seed_rows(rng, 800) for _ in range(4)],
  )
  info = ["--device", "NVIDIA H100 80GB HBM3", "--commit", "abc1234", "--date", "2026-12-24"]
  assert dmc_matrix.main(["--runs", kept, "keep", run] + info) == 0
  out = os.path.join(kept, "cartpole-swingup.mfsc.keys0-3")
  assert capsys.readouterr().out.strip() == out
  assert sorted(os.listdir(out)) == ["config.json", "metrics.csv", "run.json"]
  with open(os.path.join(out, "run.json")) as f:
    record = json.load(f)
  assert {k: record[k] for k in ("device", "date", "commit")} == {
    "device": "NVIDIA H100 80GB HBM3",
    "date": "2026-12-24",
    "commit": "abc1234",
  }
  # no buffer columns in this fake log: nothing to peak, no EPA rows among its 400 rows
  assert record["buffers"] == {
    "njmax": None,
    "peak_nefc": None,
    "peak_pool_use": None,
    "epa_horizon_rows": 0,
    "rows": 400,
  }
  (kept_run,) = rp.load_dmc_runs(kept)  # the report reads the kept copy as the original
  (orig,) = rp.load_dmc_runs(str(tmp_path / "runs"))
  for a, b in zip(kept_run.seeds, orig.seeds):
    assert a.score() == pytest.approx(b.score(), rel=1e-3)  # 4 significant digits
  assert dmc_matrix.main(["--runs", kept, "next"]) == 0
  assert "--task cartpole-swingup --algo sac" in capsys.readouterr().out
  assert dmc_matrix.main(["--runs", kept, "list"]) == 0
  listing = capsys.readouterr().out.splitlines()
  assert len(listing) == 12 and listing[0].split() == ["cartpole-swingup.mfsc.keys0-3", "kept"]
  assert listing[1].endswith("0 of 4 keys kept: to run")
  # a run that is not SAC on a protocol task is refused in one line
  toy = write_sac_run(tmp_path / "runs", "toy", "reach", "sac", [seed_rows(rng, 1)])
  with pytest.raises(SystemExit, match="not a DMC task of the protocol"):
    dmc_matrix.main(["--runs", kept, "keep", toy] + info)


def test_every_program_is_a_valid_sac_dmc_command(tmp_path, capsys):
  from experiments import sac_dmc

  progs = dmc_matrix.programs()
  assert [(p.task, p.algo) for p in progs[:2]] == [
    ("cartpole-swingup", "mfsc"),
    ("cartpole-swingup", "sac"),
  ]
  assert {p.task for p in progs} == set(rp.DMC_TASKS) and len(progs) == 12
  for prog in progs:
    argv = prog.argv()
    assert argv[:2] == ["-m", "experiments.sac_dmc"]
    assert sac_dmc.main(argv[2:] + ["--dry-run", "--runs-dir", str(tmp_path)]) == 0, prog
    out = capsys.readouterr().out
    assert "1,000,000 simulator steps per seed" in out and "x 4 seeds" in out
