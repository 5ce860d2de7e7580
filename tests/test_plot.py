"""experiments.plot on a synthetic runs/ directory (no training, no jax programs)."""

from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest
from PIL import Image
from scipy import stats

from experiments import eval_sweep, plot


def _run(root, name, algo, layout, seeds=2, iters=6, env="toy/reach", **cfg):
  d = os.path.join(root, name)
  os.makedirs(d)
  with open(os.path.join(d, "config.json"), "w") as f:
    json.dump(
      {
        "config": {"env": env, "algo": algo, "num_seeds": seeds, **cfg},
        "env_views": ["view1", "view2", "view3"],
      },
      f,
    )
  rng = np.random.default_rng(abs(hash(name)) % 2**32)
  rows = []
  for it in range(1, iters + 1):
    per = [
      {
        "success_rate": min(1.0, it / iters + 0.1 * rng.random()),
        "episode_return": -50 + 5 * it + rng.normal(),
      }
      for _ in range(seeds)
    ]
    if it == 1:
      for p in per:
        p["success_rate"] = float("nan")  # no episode ended yet
    rows.append((it, it * 128, per))
  with open(os.path.join(d, "metrics.csv"), "w", newline="") as f:
    w = csv.writer(f)
    if layout == "long":  # what experiments.common writes
      w.writerow(
        [
          "iteration",
          "env_steps",
          "seed",
          "sps",
          "episode_return",
          "loss",
          "success_rate",
          "fused_spread",
        ]
      )
      for it, st, per in rows:
        for s, p in enumerate(per):
          w.writerow([it, st, s, 1.0, p["episode_return"], 0.1, p["success_rate"], 0.5 / it])
    elif layout == "wide":
      w.writerow(
        ["iteration", "env_steps"] + [f"{m}_seed{s}" for m in plot.METRICS for s in range(seeds)]
      )
      for it, st, per in rows:
        w.writerow([it, st] + [p[m] for m in plot.METRICS for p in per])
    else:  # seed means only
      w.writerow(["iteration", "env_steps", "success_rate", "episode_return"])
      for it, st, per in rows:
        w.writerow([it, st] + [np.mean([p[m] for p in per]) for m in plot.METRICS])
  return d


@pytest.fixture
def runs(tmp_path):
  root = str(tmp_path / "runs")
  os.makedirs(root)
  return [
    _run(root, "a-mfsc", "mfsc", "long", seeds=3),
    _run(root, "b-mfsc", "mfsc", "wide", seeds=2),  # pooled with a: 5 seeds
    _run(root, "c-ppo", "ppo", "mean", seeds=4),
    _run(root, "d-nobis", "mfsc", "long", bisim=False),
    _run(root, "f-nodyn", "mfsc", "long", dyn=False),
    _run(root, "e-mw", "rad", "long", env="metaworld/drawer-close", iters=4),
  ]


def test_load_metrics_layouts(runs):
  a = plot.load_metrics(runs[0])
  assert a["env_steps"].tolist() == [128 * i for i in range(1, 7)]
  assert a["success_rate"].shape == (3, 6) and np.isnan(a["success_rate"][:, 0]).all()
  assert plot.load_metrics(runs[1])["episode_return"].shape == (2, 6)
  assert plot.load_metrics(runs[2])["episode_return"].shape == (1, 6)
  g = plot.group_runs(runs)
  assert set(g) == {"toy/reach", "metaworld/drawer-close"}
  assert set(g["toy/reach"]) == {"MFSC", "PPO", "MFSC (w/o Bis)", "MFSC (w/o Dyn)"}
  assert g["toy/reach"]["MFSC"]["success_rate"].shape == (5, 6)


def test_mean_ci_matches_scipy():
  rng = np.random.default_rng(0)
  v = rng.normal(size=(4, 5))
  v[0, 1] = np.nan  # column 1 has 3 values
  v[1:, 2] = np.nan  # column 2 has 1 value: no interval
  mean, lo, hi, n = plot.mean_ci(v)
  for t in (0, 1, 3):
    col = v[:, t][~np.isnan(v[:, t])]
    ref = stats.t.interval(0.95, len(col) - 1, loc=col.mean(), scale=stats.sem(col))
    np.testing.assert_allclose([lo[t], hi[t]], ref, rtol=1e-10)
    assert mean[t] == pytest.approx(col.mean()) and n[t] == len(col)
  assert np.isnan(lo[2]) and mean[2] == v[0, 2]


def test_learning_curve_pngs(runs, tmp_path):
  paths = plot.plot_learning_curves(runs, str(tmp_path / "fig"), smooth=2)
  assert sorted(os.path.basename(p) for p in paths) == [
    "curves_metaworld_drawer-close.png",
    "curves_toy_reach.png",
  ]
  for p in paths:
    assert os.path.getsize(p) > 5000
    with Image.open(p) as im:  # charts are stored as palette PNGs (small in the repo)
      assert im.mode == "P" and min(im.size) > 300, (im.mode, im.size)
  assert plot.main(["curves", *runs, "--out", str(tmp_path / "cli")]) == 0


def test_extra_metric_panels(runs, tmp_path, capsys):
  g = plot.group_runs(runs, ("fused_spread",))
  np.testing.assert_allclose(
    g["toy/reach"]["MFSC (w/o Dyn)"]["fused_spread"][0], [0.5 / it for it in range(1, 7)]
  )
  assert np.isnan(g["toy/reach"]["PPO"]["fused_spread"]).all()  # a column that run lacks
  assert (
    plot.main(
      ["curves", *runs, "--metrics", "success_rate,fused_spread", "--out", str(tmp_path / "fig")]
    )
    == 0
  )
  assert plot.main(["curves", *runs, "--metrics", "fused_sprad", "--out", str(tmp_path)]) == 2
  assert "fused_sprad not in any metrics.csv" in capsys.readouterr().err


def test_a_panel_leaves_out_labels_without_the_metric_and_keeps_colours(runs):
  plt = plot._plt()
  by_label = plot.group_runs(runs, tuple(plot.METRICS) + ("fused_spread",))["toy/reach"]
  colors = plot.curve_colors(by_label)
  fig, (a, b) = plt.subplots(1, 2)
  plot.draw_curve_panel(a, by_label, "success_rate", colors)
  plot.draw_curve_panel(b, by_label, "fused_spread", colors)
  drawn = {
    ax: {
      ln.get_label().split(" (n=")[0]: ln.get_color()
      for ln in ax.get_lines()
      if not ln.get_label().startswith("_")
    }
    for ax in (a, b)
  }
  assert set(drawn[a]) == set(by_label)
  assert "PPO" not in drawn[b] and "MFSC (w/o Dyn)" in drawn[b]  # the ppo run logs no spread
  assert all(drawn[a][k] == c for k, c in drawn[b].items())  # a label keeps its colour
  # n counts the seeds that log it: MFSC's wide-layout run (2 of its 5 seeds) has no spread column
  assert [t.get_text() for t in b.get_legend().get_texts()] == [
    "MFSC (n=3)",
    "MFSC (w/o Bis) (n=2)",
    "MFSC (w/o Dyn) (n=2)",
  ]
  plt.close(fig)


def _eval_rows(run, algo, env, conds, rng, seeds=3):
  rows = []
  for c in conds:
    for metric in ("success_rate", "episode_return"):
      vals = rng.random(seeds) if metric == "success_rate" else -rng.random(seeds) * 10
      rows.append(
        {
          "run": run,
          "env": env,
          "algo": algo,
          "checkpoint_step": 10,
          "env_steps": 1280,
          "condition": c,
          "mode": "deterministic",
          "metric": metric,
          "mean": float(vals.mean()),
          "ci_low": 0.0,
          "ci_high": 1.0,
          "n_seeds": seeds,
          "episodes": 10,
          "per_seed": list(vals),
        }
      )
  return rows


def test_condition_bar_pngs(runs, tmp_path):
  rng = np.random.default_rng(1)
  conds = ["full", "missing:view1", "missing:view2", "missing:random"]
  # an eval.csv inside its run dir (label from its config) and a combined sweep CSV
  eval_sweep.write_csv(
    os.path.join(runs[0], "eval.csv"), _eval_rows("a-mfsc", "mfsc", "toy/reach", conds, rng)
  )
  combined = str(tmp_path / "eval_sweep.csv")
  eval_sweep.write_csv(
    combined,
    _eval_rows("c-ppo", "ppo", "toy/reach", conds, rng)
    + [
      dict(r, label="MFSC (noisy view)")
      for r in _eval_rows("n-mfsc", "mfsc", "toy/reach", ["noisy"], rng)
    ],
  )
  back = eval_sweep.read_csv(combined)
  assert len(back) == 10 and len(back[0]["per_seed"]) == 3
  md = eval_sweep.markdown(back)
  assert md.count("\n") == 2 + 5 and "noisy" in md
  paths = plot.plot_condition_bars(
    [os.path.join(runs[0], "eval.csv"), combined], str(tmp_path / "fig")
  )
  assert [os.path.basename(p) for p in paths] == ["bars_toy_reach_success_rate.png"]
  assert plot._strip_noisy("MFSC (noisy view)") == "MFSC"
  assert plot._strip_noisy("MFSC (w/o Bis, noisy view)") == "MFSC (w/o Bis)"
  assert os.path.getsize(paths[0]) > 5000
  assert (
    plot.main(["bars", combined, "--metric", "episode_return", "--out", str(tmp_path / "cli")]) == 0
  )


def test_attention_and_gradcam_pngs(tmp_path):
  rng = np.random.default_rng(2)
  images = rng.integers(0, 256, (2, 3, 28, 28, 6), dtype=np.uint8)  # frame stack 2
  att = rng.random((5, 2, 4, 4))
  att /= att.sum(-1, keepdims=True)
  p1 = plot.plot_attention(images[0], att, ("view1", "view2", "view3"), str(tmp_path / "att.png"))
  p2 = plot.plot_gradcam(
    images, rng.random((2, 3, 12, 12)), ("view1", "view2", "view3"), str(tmp_path / "cam.png")
  )
  for p in (p1, p2):
    assert os.path.getsize(p) > 5000


def test_sparse_success_points_are_kept_and_joined():
  # worlds that all end their episodes together log success every 16th iteration only
  x = np.arange(1, 65) * 32768.0
  v = np.full((2, 64), np.nan)
  v[:, 15::16] = [[0.1, 0.5, 0.8, 0.9], [0.2, 0.6, 0.7, 1.0]]
  px, mean, lo, hi, n = plot.curve_points(x, v)
  assert px.tolist() == (x[15::16]).tolist() and n.tolist() == [2, 2, 2, 2]
  np.testing.assert_allclose(mean, [0.15, 0.55, 0.75, 0.95])
  assert np.all(lo < mean) and np.all(hi > mean)


def test_runs_of_different_hyperparameters_are_not_pooled(tmp_path):
  # Two MFSC runs on one task that differ in lr (and in num_seeds / iters_per_chunk, which say
  # nothing about what is learned) are two curves; a third run with the first's lr pools with
  # it, and the run off the common lr is named by it.
  root = str(tmp_path)
  a = _run(root, "a", "mfsc", "long", seeds=2, lr=2e-4, iters_per_chunk=4)
  b = _run(root, "b", "mfsc", "long", seeds=3, lr=6e-4, iters_per_chunk=1)
  c = _run(root, "c", "mfsc", "long", seeds=1, lr=2e-4, iters_per_chunk=1)
  nodyn = _run(root, "d", "mfsc", "long", seeds=2, lr=2e-4, dyn=False)
  labels = plot.distinguishing_labels([a, b, c, nodyn])
  # (the lr most of them share is left unnamed)
  assert labels == {a: "MFSC", b: "MFSC (lr=0.0006)", c: "MFSC", nodyn: "MFSC (w/o Dyn)"}
  g = plot.group_runs([a, b, c, nodyn])["toy/reach"]
  assert sorted(g) == ["MFSC", "MFSC (lr=0.0006)", "MFSC (w/o Dyn)"]
  assert g["MFSC"]["episode_return"].shape[0] == 3  # a's 2 seeds + c's 1
  assert g["MFSC (lr=0.0006)"]["episode_return"].shape[0] == 3


def test_runs_of_different_compute_dtypes_are_not_pooled(tmp_path):
  # bfloat16 compute changes the arithmetic of every matmul and convolution, so a float32 set of
  # seeds is its own arm (two 4-seed w/o SAFM sets, one of each, learned very differently)
  root = str(tmp_path)
  bf = _run(root, "bf", "mfsc", "long", seeds=4, fusion="mean", compute_dtype="bfloat16")
  f32 = _run(
    root, "f32", "mfsc", "long", seeds=4, fusion="mean", compute_dtype="float32", first_seed=4
  )
  labels = plot.distinguishing_labels([bf, f32])
  assert labels == {
    bf: "MFSC (w/o SAFM, compute_dtype=bfloat16)",
    f32: "MFSC (w/o SAFM, compute_dtype=float32)",
  }
  assert sorted(plot.group_runs([bf, f32])["toy/reach"]) == sorted(labels.values())


def test_runs_from_before_a_field_existed_pool_with_its_default(tmp_path):
  # A config.json written before a field was added lacks it; that run behaved as the field's
  # default, so it pools with newer runs at the default and is told apart from runs that set it.
  root = str(tmp_path)
  old = _run(root, "old", "mfsc", "long", seeds=2)  # no standardize_fused
  new = _run(root, "new", "mfsc", "long", seeds=2, standardize_fused=False)
  std = _run(root, "std", "mfsc", "long", seeds=2, standardize_fused=True)
  labels = plot.distinguishing_labels([old, new, std])
  assert labels == {old: "MFSC", new: "MFSC", std: "MFSC (standardize_fused=True)"}
  # the same for experiments.state_ppo's config (its heads field came later)
  s_old = _run(root, "s_old", "state_ppo", "long", seeds=1)
  s_new = _run(root, "s_new", "state_ppo", "long", seeds=1, heads="fused")
  labels = plot.distinguishing_labels([s_old, s_new])
  assert labels == {s_old: "STATE_PPO (heads=mlp)", s_new: "STATE_PPO (heads=fused)"}


def test_curve_panel_titles_do_not_run_into_each_other(tmp_path, monkeypatch):
  """Long metric names (the two spreads) of a long task name side by side: each title stays
  clear of its neighbour's, and the task is named once, above the panels."""
  run = _run(str(tmp_path), "wo", "mfsc", "long", env="metaworld/window-open")
  path = os.path.join(run, "metrics.csv")  # add transition_spread
  with open(path) as f:
    rows = list(csv.DictReader(f))
  with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(rows[0]) + ["transition_spread"])
    w.writeheader()
    w.writerows({**r, "transition_spread": 0.5} for r in rows)
  figs = []
  monkeypatch.setattr(plot, "_save_chart", lambda fig, p: figs.append(fig))
  monkeypatch.setattr(plot._plt(), "close", lambda fig: None)
  plot.plot_learning_curves(
    [run], str(tmp_path / "fig"), metrics=("success_rate", "fused_spread", "transition_spread")
  )
  (fig,) = figs
  fig.canvas.draw()
  renderer = fig.canvas.get_renderer()
  titles = [ax.title for ax in fig.axes]
  boxes = [t.get_window_extent(renderer) for t in titles]
  for left, right in zip(boxes, boxes[1:]):
    assert left.x1 < right.x0, (left, right)
  assert [t.get_text().replace("\n", " ") for t in titles] == [
    plot.LABELS[m] for m in ("success_rate", "fused_spread", "transition_spread")
  ]
  assert fig._suptitle.get_text().startswith("metaworld/window-open: ")


def test_a_label_of_few_seeds_is_drawn_seed_by_seed_without_a_band(runs):
  """Two seeds' t-interval spans most of the axis; their own curves are drawn instead. A label
  of more seeds keeps its band and no per-seed lines."""
  plt = plot._plt()
  by_label = plot.group_runs(runs)["toy/reach"]
  fig, ax = plt.subplots()
  plot.draw_curve_panel(ax, by_label, "episode_return", plot.curve_colors(by_label))
  seed_lines = {}
  for ln in ax.get_lines():
    if ln.get_label() == "_seed":
      seed_lines.setdefault(ln.get_color(), []).append(ln)
  colors = plot.curve_colors(by_label)
  assert len(seed_lines[colors["MFSC (w/o Dyn)"]]) == 2  # f-nodyn: 2 seeds
  np.testing.assert_allclose(
    seed_lines[colors["MFSC (w/o Dyn)"]][1].get_ydata(),
    by_label["MFSC (w/o Dyn)"]["episode_return"][1],
  )
  assert colors["MFSC"] not in seed_lines  # 5 seeds: a band
  bands = [c for c in ax.collections if c.get_facecolor().size]
  assert len(bands) == 1  # MFSC's only (PPO: 1 'seed')
  plt.close(fig)


def test_interpret_titles_wrap_to_the_figure(tmp_path, monkeypatch):
  rng = np.random.default_rng(3)
  att = rng.random((5, 2, 4, 4))
  att /= att.sum(-1, keepdims=True)
  saved = []
  monkeypatch.setattr(plot._plt().Figure, "savefig", lambda fig, *a, **k: saved.append(fig))
  monkeypatch.setattr(plot._plt(), "close", lambda fig: None)
  title = "gpu_" + ".".join(["window-open", "standardize-fused=true", "seeds=2"] * 8) + " seed 0"
  plot.plot_attention(
    rng.integers(0, 256, (3, 28, 28, 3), dtype=np.uint8),
    att,
    ("view1", "view2", "view3"),
    str(tmp_path / "att.png"),
    title=title,
  )
  (fig,) = saved
  fig.canvas.draw()
  box = fig._suptitle.get_window_extent(fig.canvas.get_renderer())
  assert 0 <= box.x0 and box.x1 <= fig.bbox.width
  text = fig._suptitle.get_text()
  assert "\n" in text and "".join(text.split()) == "".join(title.split())
