"""benchmarks.results_tables: each benchmark's JSON becomes a markdown table with its ratio."""

import json
import math

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pytest

from benchmarks import results_tables as rt
from experiments import plot


def _cells(line):
  return [c.strip() for c in line.strip("|").split("|")]


def test_render_physics_train_tables():
  render = {
    "jax_device": "H100",
    "mujoco_renderer": [{"size": 64, "images_per_s": 400.0}],
    "mjx": [
      {
        "size": 64,
        "batch": 1024,
        "images_per_s": 120000.0,
        "env_steps_per_s": 40000.0,
        "first_call_s": 12.0,
        "ratio_vs_mujoco_renderer": 300.0,
      }
    ],
  }
  rows = rt.tables(render)
  assert _cells(rows[-1]) == ["64²", "1024", "120,000.0", "40,000.0", "12.0", "400.0", "300.0×"]
  physics = {
    "device": "gpu",
    "cores": 16,
    "steps": 100,
    "tasks": {
      "drawer-close": {
        "native": 2000.0,
        "native_physics": 5000.0,
        "pool": 20000.0,
        "mjx": {"1024": {"steps_per_s": 90000.0}, "4096": {"steps_per_s": 200000.0}},
      }
    },
  }
  cells = _cells(rt.tables(physics)[-1])
  assert cells[0] == "drawer-close" and cells[4:] == ["90,000", "200,000", "100.0×", "10.0×"]
  train = {
    "device": "gpu",
    "cpus": 16,
    "presets": [
      {
        "preset": "fast",
        "world_batch": 1024,
        "rollout_steps": 32,
        "config": {"num_seeds": 1},
        "fused_sps": 40000.0,
        "fused_first_s": 95.4,
        "baseline": {"sps": 2000.0, "workers": 16},
      }
    ],
  }
  cells = _cells(rt.tables(train)[4])
  assert cells[6:] == ["40,000", "2,000 (16)", "20.0×", "1.7 min", "95"]


def test_learning_table_reads_a_run_dir(tmp_path):
  (tmp_path / "config.json").write_text(
    json.dumps({"config": {"env": "metaworld/drawer-close", "algo": "mfsc"}})
  )
  lines = ["iteration,env_steps,seed,sps,wall_time,episode_return,step_reward,success_rate"]
  for it in range(1, 41):  # 40 iterations of 32,768 steps: 1.31M per seed
    for seed in (0, 1):
      succ = "nan" if it < 16 else str(0.5 * seed + it / 100)
      lines.append(f"{it},{it * 32768},{seed},{6000 + seed},{it * 10.0},{it},{0.01 * it},{succ}")
  (tmp_path / "metrics.csv").write_text("\n".join(lines) + "\n")
  rows = rt.learning_table(str(tmp_path))
  assert "drawer-close MFSC, 2 seeds" in rows[0]
  body = [_cells(r) for r in rows[4:]]
  assert [b[0] for b in body] == ["0.49M", "0.98M", "1.31M"]  # 0.5M, 1M marks, then the last
  # at iteration 30 (0.98M) the window is iterations 26..30: success 0.28, 0.78 (mean of i/100)
  assert body[1][1] == "300" and body[1][2] == "6,000"
  assert body[1][3] == "0.28 / 0.78" and body[1][4] == "28.0 / 28.0" and body[1][5] == "0.300"
  # 0.49M is iteration 15: no episode had ended, so no success figure
  assert body[0][3] == "- / -"


def test_learning_table_around_weights_each_iteration_by_its_episodes(tmp_path):
  (tmp_path / "config.json").write_text(
    json.dumps({"config": {"env": "metaworld/window-open", "algo": "state_ppo"}})
  )
  # experiments.state_ppo's layout: one seed, steps_per_s / wall_s, an episodes column
  lines = [
    "iteration,env_steps,seed,episodes,success_rate,episode_return,step_reward,steps_per_s,wall_s"
  ]
  rows = []
  for it in range(1, 41):  # 25,000 env steps an iteration: 1M at iteration 40
    eps = 0 if it < 5 else it % 3 + 1
    succ = (it % 4) / 4
    rows.append((it * 25000, eps, succ))
    s = "nan" if eps == 0 else str(succ)
    lines.append(
      f"{it},{it * 25000},0,{eps},{s},{100 * succ if eps else 'nan'},0.5,2000,{it * 12.5}"
    )
  (tmp_path / "metrics.csv").write_text("\n".join(lines) + "\n")
  body = [_cells(r) for r in rt.learning_table(str(tmp_path), around=100000)[4:]]
  assert [b[0] for b in body] == ["0.50M", "1.00M"]

  def expected(at):  # the mean over episodes, by hand
    near = [(e, v) for x, e, v in rows if abs(x - at) <= 100000 and e > 0]
    return sum(e * v for e, v in near) / sum(e for e, _ in near)

  assert body[0][3] == f"{expected(500000):.2f}" and body[1][3] == f"{expected(1e6):.2f}"
  assert body[1][4] == f"{100 * expected(1e6):.1f}"
  assert body[1][1] == "500" and body[1][2] == "2,000"  # state_ppo's wall_s / steps_per_s
  # the unweighted mean over the same window differs, so the weights are what is tested
  near = [v for x, e, v in rows if abs(x - 1e6) <= 100000 and e > 0]
  assert not math.isclose(sum(near) / len(near), expected(1e6), abs_tol=0.005)
  with pytest.raises(SystemExit):
    rt.main(["--around", "0", str(tmp_path)])


def test_first_at_gives_each_seeds_first_step_at_a_success_level(tmp_path, capsys):
  (tmp_path / "config.json").write_text(
    json.dumps({"config": {"env": "metaworld/window-open", "algo": "mfsc"}})
  )
  # 40 iterations of 25,000 steps per seed, 2 episodes ending in each; seed 0 succeeds in every
  # episode from iteration 20 (500k) on, seed 1 never. Within +-100k (iterations k-4..k+4) seed 0's
  # mean is (k - 15) / 9: >= 0.5 first at k = 20 (500k), >= 0.8 first at k = 23 (575k).
  lines = ["iteration,env_steps,seed,episodes,success_rate"]
  for it in range(1, 41):
    lines += [f"{it},{it * 25000},0,2,{float(it >= 20)}", f"{it},{it * 25000},1,2,0.0"]
  (tmp_path / "metrics.csv").write_text("\n".join(lines) + "\n")
  rows = rt.first_at_table(str(tmp_path), [0.5, 0.8], around=100000)
  assert "window-open MFSC, 2 seeds" in rows[0]
  assert _cells(rows[2])[2:] == ["seeds by 0.5M", "seeds by 1M", "seeds by the last step"]
  assert _cells(rows[4]) == ["0.5", "0.50 / -", "1 of 2", "1 of 2", "1 of 2"]
  assert _cells(rows[5])[2:] == ["0 of 2", "1 of 2", "1 of 2"]
  m = np.array([[float(it >= 20) for it in range(1, 41)], [0.0] * 40])
  first = rt.first_reached(m, np.full((2, 40), 2.0), np.arange(1, 41) * 25000, 0.8, 100000)
  assert first[0] == 575000 and math.isnan(first[1])
  rt.main(["--first-at", "0.5,0.8", str(tmp_path)])
  assert f"| 0.8 | {575000 / 1e6:.2f} / - |" in capsys.readouterr().out
  # a second run (one seed, successful from the start, stopped one step short of 1M) pools in
  other = tmp_path / "other"
  other.mkdir()
  (other / "config.json").write_text((tmp_path / "config.json").read_text())
  (other / "metrics.csv").write_text(
    "iteration,env_steps,seed,episodes,success_rate\n"
    + "".join(f"{it},{it * 25000 - (it == 40)},0,2,1.0\n" for it in range(1, 41))
  )
  rows = rt.first_at_table([str(tmp_path), str(other)], [0.5], around=100000)
  assert "3 seeds" in rows[0] and "seeds by 1M" in rows[2]
  assert _cells(rows[4])[2:] == ["2 of 3", "2 of 3", "2 of 3"]
  # a run shorter than the first mark (0.5M) has no "seeds by" columns, and no empty one either
  short = tmp_path / "short"
  short.mkdir()
  (short / "config.json").write_text((tmp_path / "config.json").read_text())
  (short / "metrics.csv").write_text(
    "iteration,env_steps,seed,episodes,success_rate\n"
    + "".join(f"{it},{it * 25000},0,2,1.0\n" for it in range(1, 9))
  )
  rows = rt.first_at_table(str(short), [0.5], around=100000)
  assert _cells(rows[2]) == [
    "success >=",
    "first at, per seed (M env steps)",
    "seeds by the last step",
  ]
  assert len(_cells(rows[3])) == len(_cells(rows[4])) == 3
  with pytest.raises(SystemExit):
    rt.main(["--first-at", "80", str(tmp_path)])


def _switch_run(root, name, successes, iters=40, **cfg):
  """A window-open MFSC run dir ``root/name`` with one seed per entry of ``successes``: the
  iteration from which that seed succeeds in every episode (None: never); 2 episodes end in each
  of ``iters`` iterations of 25,000 env steps, so the +-100k mean first reaches 0.5 at the
  switch's own iteration. ``cfg``: config fields over lr 2e-4."""
  d = root / name
  d.mkdir()
  (d / "config.json").write_text(
    json.dumps({"config": {"env": "metaworld/window-open", "algo": "mfsc", "lr": 2e-4, **cfg}})
  )
  lines = ["iteration,env_steps,seed,episodes,success_rate"]
  for it in range(1, iters + 1):
    lines += [
      f"{it},{it * 25000},{s},2,{float(k is not None and it >= k)}" for s, k in enumerate(successes)
    ]
  (d / "metrics.csv").write_text("\n".join(lines) + "\n")
  return str(d)


def test_compare_pools_arms_and_gives_fishers_one_sided_p(tmp_path, capsys):
  run = lambda name, successes, iters=40, **cfg: _switch_run(
    tmp_path, name, successes, iters, **cfg
  )

  # the +-100k mean reaches 0.5 at the switch's own iteration (5 of its 9 iterations succeed), so
  # full-a's third seed gets there at 1.1M: after the budget, though within the run
  runs = [
    run("full-a", [None, None, 44], iters=48, seed=0),
    run("full-b", [None, None], seed=1),
    run("nodyn", [8, 12, 20, None], dyn=False),
    run("short", [5, 5], iters=20, algo="rad"),
  ]  # an arm stopped at 0.5M
  rows = rt.compare_table(runs, 0.5, 1e6)
  body = {
    tuple(_cells(r)[1:2]): _cells(r)
    for r in rows
    if r.startswith("| metaworld") and " vs " not in r
  }
  assert body[("MFSC",)][2:5] == ["2", "5", "0 of 5"]  # two runs pooled: 5 seeds
  assert body[("MFSC (w/o Dyn)",)][2:5] == ["1", "4", "3 of 4"]
  assert body[("RAD",)][4] == "n/a: stopped at 0.50M"
  tests = [_cells(r) for r in rows if r.startswith("| metaworld") and " vs " in r]
  assert len(tests) == 1  # the short arm is left out
  assert tests[0][1:4] == ["MFSC (w/o Dyn)", "MFSC", "3 of 4 vs 0 of 5"]
  # one-sided Fisher: P(X >= 3) for X ~ Hypergeometric(9 seeds, 3 reached, 4 drawn)
  p = sum(math.comb(3, x) * math.comb(6, 4 - x) for x in range(3, 4)) / math.comb(9, 4)
  assert float(tests[0][4]) == pytest.approx(p, rel=1e-2)
  rt.main(["--first-at", "0.5", "--compare", "1e6", *runs])
  assert "3 of 4 vs 0 of 5" in capsys.readouterr().out
  # --first-at alone: one table per arm, the two MFSC runs pooled, not all runs in one table
  rt.main(["--first-at", "0.5", *runs])
  out = capsys.readouterr().out
  heads = [line for line in out.splitlines() if line.startswith("metaworld/window-open")]
  assert len(heads) == 3 and [h.split(", ")[1] for h in heads] == ["5 seeds", "4 seeds", "2 seeds"]
  with pytest.raises(SystemExit):
    rt.main(["--compare", "1e6", *runs])  # needs --first-at
  # the strip chart: per arm (sorted), a filled dot at each seed's first step, an open one at the
  # last logged step of a seed that never got there
  matplotlib.use("Agg")
  fig, ax = plt.subplots()
  rt.draw_first_at_panel(ax, rt.pooled_firsts(runs, 0.5), "metaworld/window-open", 0.5, 1e6)
  xs = [sorted(c.get_offsets()[:, 0].tolist()) for c in ax.collections]
  assert xs[:4] == [
    [1.1],
    [1.0, 1.0, 1.2, 1.2],  # MFSC: full-a's third seed, the rest
    [0.2, 0.3, 0.5],
    [1.0],
  ]  # MFSC (w/o Dyn)
  assert ax.collections[1].get_facecolors().size == 0  # open markers: no face
  assert [tk.get_text() for tk in ax.get_yticklabels()] == [
    "MFSC\n0 of 5 by 1M",
    "MFSC (w/o Dyn)\n3 of 4 by 1M",
    "RAD\nstopped at 0.50M",
  ]
  plt.close(fig)
  png = tmp_path / "chart" / "first_at.png"
  rt.main(["--first-at", "0.5,0.8", "--compare", "1e6", "--chart", str(png), *runs])
  assert png.stat().st_size > 0
  with pytest.raises(SystemExit):
    rt.main(["--first-at", "0.5", "--chart", str(png), *runs])  # needs --compare


def test_paired_matches_seeds_by_key_across_one_field_and_tests_who_got_there_first(
  tmp_path, monkeypatch
):

  run = lambda name, successes, iters=48, **cfg: _switch_run(
    tmp_path, name, successes, iters, **{"seed": 0, **cfg}
  )

  bf = dict(compute_dtype="bfloat16")
  f32 = dict(compute_dtype="float32", iters_per_chunk=4)  # a speed field: still pairs
  runs = [
    run("nodyn-bf16", [10, 20, None, 30], dyn=False, **bf),
    run("nodyn-f32-a", [8, 14], dyn=False, **f32),  # seeds 0, 1: float32 first in both
    run("nodyn-f32-b", [None, None], iters=20, dyn=False, first_seed=2, **f32),
    run("full-bf16", [13], **bf),
    run("full-f32", [6], **f32),
    run("full-f32-lr", [1], **{**f32, "lr": 6e-4}),
  ]  # another lr: pairs with nothing
  rows = rt.paired_table(runs, "compute_dtype", 0.5)
  assert "bfloat16 / float32" in rows[2]
  pairs = [_cells(r)[1:] for r in rows if r.startswith("| metaworld") and "ordered" not in r]
  assert pairs == [
    ["MFSC", "0, 0", "0.33 / 0.15", "float32"],
    ["MFSC (w/o Dyn)", "0, 0", "0.25 / 0.20", "float32"],
    ["MFSC (w/o Dyn)", "0, 1", "0.50 / 0.35", "float32"],
    ["MFSC (w/o Dyn)", "0, 2", "- / -", "neither"],
    ["MFSC (w/o Dyn)", "0, 3", "0.75 / -", "undecided"],
  ]  # float32's run stopped at 0.5M
  summary = {_cells(r)[1]: _cells(r)[2:] for r in rows if "ordered" in r}
  # sign test: P(X >= k) for X ~ Binomial(n, 1/2); Wilcoxon, all lags positive: 2^-n
  assert summary["MFSC (w/o Dyn)"][0].startswith("float32 first in 2 of 2 ordered pairs")
  assert "1 neither, 1 undecided, 0 tied" in summary["MFSC (w/o Dyn)"][0]
  assert [float(x) for x in summary["MFSC (w/o Dyn)"][1:]] == pytest.approx([0.25, 2, 0.1, 0.25])
  assert [float(x) for x in summary["all 2 arms"][1:]] == pytest.approx(
    [0.125, 3, 0.15, 0.125], rel=0.05
  )  # p printed to 2 significant digits
  # a seed in two runs of one arm and value is an error, not a silent pick of one
  runs.append(run("nodyn-f32-again", [9], dyn=False, **f32))
  with pytest.raises(ValueError, match="seed 0 of base key 0 is in two runs"):
    rt.paired_table(runs, "compute_dtype", 0.5)
  with pytest.raises(SystemExit):
    rt.main(["--first-at", "0.5", "--paired", "no_such_field", *runs[:2]])
  with pytest.raises(SystemExit):
    rt.main(["--paired", "compute_dtype", *runs[:2]])  # needs --first-at
  assert "no seeds pair up" in rt.paired_table(runs[3:4], "compute_dtype", 0.5)[0]
  # the dumbbell chart: a row per pair, filled where the seed got there, open at its last step
  matplotlib.use("Agg")
  drawn = []
  monkeypatch.setattr(plot, "_save_chart", lambda fig, path: drawn.append(fig))
  rt.paired_chart(runs[:5], "compute_dtype", [0.5], str(tmp_path / "pairs.png"))
  ax = drawn[0].axes[0]
  assert [t.get_text() for t in ax.get_yticklabels()] == [
    "MFSC, seed 0/0",
    "MFSC (w/o Dyn), seed 0/0",
    "MFSC (w/o Dyn), seed 0/1",
    "MFSC (w/o Dyn), seed 0/2",
    "MFSC (w/o Dyn), seed 0/3",
  ]
  dots = [(tuple(c.get_offsets()[0]), c.get_facecolors().size > 0) for c in ax.collections]
  assert dots[:2] == [((13 * 25000 / 1e6, 0), True), ((6 * 25000 / 1e6, 0), True)]
  assert dots[-2:] == [((0.75, 4), True), ((0.5, 4), False)]  # float32 stopped at 0.5M
  with pytest.raises(SystemExit):
    rt.main(["--first-at", "0.5", "--paired-chart", str(tmp_path / "p.png"), *runs[:2]])


def test_paired_on_run_pairs_reruns_of_one_config_by_seed_key(tmp_path):
  """`--paired run`: the same seed key of the same config in two runs (here a 4-seed run and a
  2-seed rerun of its first two keys to more steps) pairs up; another config does not."""
  run = lambda name, successes, iters=48, **cfg: _switch_run(
    tmp_path, name, successes, iters, **{"seed": 0, "dyn": False, **cfg}
  )
  first = run("s46", [10, 12, 8, 9], num_seeds=4)
  rerun = run("s56", [11, 30], iters=160, num_seeds=2, total_timesteps=4_000_000)
  other = run("lr", [4, 5], lr=6e-4)
  rows = rt.paired_table([first, rerun, other], rt.REPLICATES, 0.5)
  pairs = [_cells(r)[1:] for r in rows if r.startswith("| metaworld") and "ordered" not in r]
  assert pairs == [
    ["MFSC (w/o Dyn)", "0, 0", "0.25 / 0.28", first],
    ["MFSC (w/o Dyn)", "0, 1", "0.30 / 0.75", first],
  ]
  assert f"run {other} / {first} / {rerun}" in rows[2]  # every value, sorted
  (summary,) = [_cells(r) for r in rows if "ordered" in r]
  assert summary[2].startswith(f"{first} first in 2 of 2 ordered pairs")
  assert float(summary[5]) == pytest.approx((0.025 + 0.45) / 2, abs=0.005)  # median lag, M steps
  with pytest.raises(ValueError, match="no config field 'rnu'"):
    rt.paired_table([first, rerun], "rnu", 0.5)
