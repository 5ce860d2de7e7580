"""Markdown tables for benchmarks/RESULTS.md from the benchmarks' JSON (no transcription by hand).

  python -m benchmarks.results_tables render.json physics.json train.json runs/<run>
  python -m benchmarks.results_tables --around 100000 runs/<run>   # episode-weighted, +-100k steps
  python -m benchmarks.results_tables --first-at 0.5,0.8 runs/<a> runs/<b>  # when each seed got
                                                                # there (the runs' seeds pooled)
  python -m benchmarks.results_tables --first-at 0.5 --compare 1e6 runs/*  # arms (runs pooled by
                                    # config) against each other: seeds there by 1M, Fisher's test
  python -m benchmarks.results_tables --first-at 0.5 --compare 1e6 --chart first_at.png runs/*
                                    # the same seeds as a strip chart, one row per arm

  python -m benchmarks.results_tables --sweep out/ [--write benchmarks/RESULTS.md]
                                    # a worker sweep's files (benchmarks.sweep_tables)

Each file is recognised by its content: benchmarks.render (``mjx`` + ``mujoco_renderer``),
benchmarks.physics (``tasks``), benchmarks.train (``presets``); a directory is a learning run
(its ``metrics.csv`` + ``config.json``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import sys
from typing import List

import numpy as np
from matplotlib.lines import Line2D
from scipy import stats

from benchmarks import sweep_tables
from experiments import plot


def _f(x, nd=1):
  return "-" if x is None else f"{x:,.{nd}f}"


def render_table(r: dict) -> List[str]:
  base = {b["size"]: b["images_per_s"] for b in r["mujoco_renderer"]}
  rows = [
    f"device: jax {r.get('jax_device')}, warp {r.get('warp_device')}, MUJOCO_GL="
    f"{r.get('mujoco_gl')}, {r.get('date')}, commit {r.get('commit')}",
    "",
    "| size | batch | MJX-Warp view-images/s | world-steps/s | first call s | "
    "mujoco.Renderer images/s | ratio |",
    "|---|---|---|---|---|---|---|",
  ]
  for m in r["mjx"]:
    rows.append(
      f"| {m['size']}² | {m['batch']} | {_f(m['images_per_s'])} | "
      f"{_f(m['env_steps_per_s'])} | {_f(m['first_call_s'])} | "
      f"{_f(base.get(m['size']))} | {m['ratio_vs_mujoco_renderer']:.1f}× |"
    )
  return rows


def physics_table(r: dict) -> List[str]:
  sizes = sorted({int(n) for t in r["tasks"].values() for n in t["mjx"]})
  head = (
    "| task | native /s | native physics /s | pool /s | "
    + " | ".join(f"MJX B={n} /s" for n in sizes)
    + f" | MJX B={sizes[-1]} / native | "
    f"MJX B={sizes[-1]} / pool |"
  )
  rows = [
    f"device: {r.get('device')}, {r.get('cores')} host cores, scan of {r.get('steps')} steps",
    "",
    head,
    "|" + "---|" * (6 + len(sizes)),
  ]
  for task, t in r["tasks"].items():
    mjx = {int(n): m["steps_per_s"] for n, m in t["mjx"].items()}
    top = mjx.get(sizes[-1])
    ratio = lambda b: "-" if (top is None or not b) else f"{top / b:.1f}×"
    rows.append(
      f"| {task} | {_f(t['native'], 0)} | {_f(t['native_physics'], 0)} | "
      f"{_f(t.get('pool'), 0)} | "
      + " | ".join(_f(mjx.get(n), 0) for n in sizes)
      + f" | {ratio(t['native'])} | {ratio(t.get('pool'))} |"
    )
  return rows


def train_table(r: dict) -> List[str]:
  rows = [
    f"device: {r.get('device')}, {r.get('cpus')} host cores",
    "",
    "| preset | worlds x steps | physics | render | collect | learn | fused | "
    "conventional (workers) | fused / conventional | 4M steps at fused | "
    "fused first call s |",
    "|---|---|---|---|---|---|---|---|---|---|---|",
  ]
  for p in r["presets"]:
    b = p.get("baseline") or {}
    fused = p.get("fused_sps")
    conv = b.get("sps")
    ratio = f"{fused / conv:.1f}×" if fused and conv else "-"
    t4m = f"{4e6 * p['config'].get('num_seeds', 1) / fused / 60:.1f} min" if fused else "-"
    rows.append(
      f"| {p['preset']} | {p['world_batch']} x {p['rollout_steps']} | "
      + " | ".join(
        _f(p.get(f"{k}_sps"), 0) for k in ("physics", "render", "collect", "learn", "fused")
      )
      + f" | {_f(conv, 0)} ({b.get('workers', '-')}) | {ratio} | {t4m} | "
      + f"{_f(p.get('fused_first_s'), 0)} |"
    )
  rows.append("")
  rows.append(
    "(env-steps/s of every piece, all worlds counted; 4M steps per seed; first call: "
    "compile + one chunk, s)"
  )
  return rows


LEARN_MARKS = (0.5e6, 1e6, 2e6, 3e6, 4e6)  # env steps per seed


def episode_weighted_around(value, episodes, steps, at: float, half_width: float):
  """Per seed, the mean of ``value`` (S, T) over the iterations whose ``steps`` (T,) lie within
  ``at`` +- ``half_width`` env steps, each iteration weighted by its ``episodes`` (S, T), the
  episodes that ended in it (so the figure is the mean over those episodes); NaN where none
  ended."""
  sel = np.abs(np.asarray(steps) - at) <= half_width
  v, e = value[:, sel], episodes[:, sel]
  w = np.where(np.isnan(v) | np.isnan(e), 0.0, e)  # an iteration without a figure weighs 0
  total = w.sum(axis=1)
  with np.errstate(invalid="ignore", divide="ignore"):
    return np.where(total > 0, (np.nan_to_num(v) * w).sum(axis=1) / total, np.nan)


def learning_table(run_dir: str, window: int = 5, around: float = None) -> List[str]:
  """A learning run at 0.5M / 1M / 2M / 3M / 4M env steps per seed (those it reached) and its
  last iteration: each seed's success rate and episode return, NaN-mean over the ``window``
  logged iterations up to that point (an iteration's figure covers only the episodes that ended
  in it), the mean step reward, and the run's env-steps/s (all seeds) and wall time.

  With ``around`` (env steps), success and return are instead the mean over the episodes that
  ended within +- ``around`` of each mark (``episode_weighted_around``; needs the ``episodes``
  column), the measure of benchmarks/RESULTS.md's state-PPO tables."""
  m = plot.load_metrics(
    run_dir,
    (
      "success_rate",
      "episode_return",
      "step_reward",
      "sps",
      "wall_time",
      "episodes",
      "steps_per_s",
      "wall_s",
    ),
  )
  for name, alias in (("sps", "steps_per_s"), ("wall_time", "wall_s")):  # experiments.state_ppo's
    if np.all(np.isnan(m[name])):
      m[name] = m[alias]
  steps = m["env_steps"]
  info = plot.run_info(run_dir)
  S = m["success_rate"].shape[0]
  marks = [int(np.searchsorted(steps, x, side="right")) - 1 for x in LEARN_MARKS if x <= steps[-1]]
  marks = sorted(set(i for i in marks if i >= 0) | {len(steps) - 1})

  def seeds(v, nd):
    return " / ".join("-" if np.isnan(x) else f"{x:.{nd}f}" for x in v)

  if around is None:
    succ = plot.trailing_mean(m["success_rate"], window)  # (S, T)
    ret = plot.trailing_mean(m["episode_return"], window)
    at = lambda a, i: a[:, i]
    how = f"NaN-mean over the last {window} logged iterations"
  else:
    if np.all(np.isnan(m["episodes"])):
      raise ValueError(f"{run_dir}: --around needs an 'episodes' column in metrics.csv")
    succ, ret = m["success_rate"], m["episode_return"]
    at = lambda a, i: episode_weighted_around(a, m["episodes"], steps, steps[i], around)
    how = f"mean over the episodes that ended within +-{around:,.0f} env steps"

  rows = [
    f"{info['task']} {info['label']}, {S} seeds, {run_dir}; success / return: {how}, per seed",
    "",
    "| env steps / seed | wall s | env-steps/s (all seeds) | success rate | episode return "
    "| step reward |",
    "|---|---|---|---|---|---|",
  ]
  for i in marks:
    rows.append(
      f"| {steps[i] / 1e6:.2f}M | {_f(np.nanmax(m['wall_time'][:, i]), 0)} | "
      f"{_f(float(np.nanmean(m['sps'][:, : i + 1])), 0)} | "
      f"{seeds(at(succ, i), 2)} | {seeds(at(ret, i), 1)} | "
      f"{float(np.nanmean(m['step_reward'][:, i])):.3f} |"
    )
  return rows


def first_reached(value, episodes, steps, levels, half_width: float):
  """Per seed, the first logged env step (``steps`` (T,)) at which ``episode_weighted_around``
  of ``value`` (S, T) over +- ``half_width`` reaches each of ``levels`` (a number or (L,)); NaN
  for a seed that never does. levels.shape + (S,) env steps. The window looks ahead by
  ``half_width``, so a mark can come before the iteration whose episodes lift it."""
  steps = np.asarray(steps, dtype=float)
  levels = np.asarray(levels, dtype=float)
  near = np.stack(
    [episode_weighted_around(value, episodes, steps, x, half_width) for x in steps], axis=-1
  )  # (S, T), NaN where none ended
  hit = np.nan_to_num(near, nan=-np.inf) >= levels[..., None, None]  # levels.shape + (S, T)
  return np.where(hit.any(-1), steps[hit.argmax(-1)], np.nan)


def _run_firsts(run_dir: str, levels, around: float, option: str):
  """:func:`first_reached` of a run's seeds (``levels.shape + (S,)`` env steps) and its last
  logged env step; ValueError naming ``option`` when the run logs no episode counts."""
  m = plot.load_metrics(run_dir, ("success_rate", "episodes"))
  if np.all(np.isnan(m["episodes"])):
    raise ValueError(f"{run_dir}: {option} needs an 'episodes' column in metrics.csv")
  return (
    first_reached(m["success_rate"], m["episodes"], m["env_steps"], levels, around),
    m["env_steps"][-1],
  )


def arms(run_dirs) -> dict:
  """Run directories grouped into arms as ``experiments.plot`` pools them (same task, label and
  hyperparameters; seeds may differ): {(task, label): [run_dir, ...]}, runs in the order given."""
  labels = plot.distinguishing_labels(run_dirs)
  grouped: dict = {}
  for d in run_dirs:
    grouped.setdefault((plot.run_info(d)["task"], labels[d]), []).append(d)
  return grouped


def first_at_table(run_dirs, levels, around: float = 1e5) -> List[str]:
  """For each success ``level``: the env step (per seed) at which the mean success over the
  episodes that ended within +- ``around`` steps first reached it, and how many seeds had by each
  of ``LEARN_MARKS`` that every run reached: the count RESULTS' verdicts are stated in. Several
  run directories (e.g. one seed each) are pooled into one table, seeds in the order given."""
  run_dirs = [run_dirs] if isinstance(run_dirs, str) else list(run_dirs)
  firsts, lasts, labels = [], [], set()
  for d in run_dirs:
    first, last = _run_firsts(d, levels, around, "--first-at")
    firsts.append(first)
    lasts += [last] * first.shape[-1]
    info = plot.run_info(d)
    labels.add(f"{info['task']} {info['label']}")
  lasts = np.asarray(lasts)
  # 1% slack: a run stopped at 999,424 env steps counts as having reached 1M
  marks = [x for x in LEARN_MARKS if x <= 1.01 * lasts.min()]
  S = len(lasts)
  rows = [
    f"{', '.join(sorted(labels))}, {S} seeds, {', '.join(run_dirs)}; success: mean over the "
    f"episodes that ended within +-{around:,.0f} env steps; last logged step "
    f"{lasts.min() / 1e6:.2f}M"
    + ("" if lasts.min() == lasts.max() else f"-{lasts.max() / 1e6:.2f}M"),
    "",
    "| "
    + " | ".join(
      ["success >=", "first at, per seed (M env steps)"]
      + [f"seeds by {x / 1e6:g}M" for x in marks]
      + ["seeds by the last step"]
    )
    + " |",
    "|---|---|" + "---|" * (len(marks) + 1),
  ]
  for lv, first in zip(levels, np.concatenate(firsts, axis=-1)):  # first: (S,) of all runs
    cells = " / ".join("-" if np.isnan(x) else f"{x / 1e6:.2f}" for x in first)
    counts = [f"{int(np.sum(first <= x))} of {S}" for x in marks] + [
      f"{int(np.sum(first <= lasts))} of {S}"
    ]
    rows.append(f"| {lv:g} | {cells} | " + " | ".join(counts) + " |")
  return rows


def pooled_firsts(run_dirs, level: float, around: float = 1e5) -> dict:
  """Per arm (:func:`arms`), the env step at which each seed first reached success ``level``
  (NaN: not by its last step) and each seed's last logged step: {(task, label): {"runs": int,
  "first": [S floats], "last": [S floats]}}, seeds in the order of the runs given."""
  run_dirs = [run_dirs] if isinstance(run_dirs, str) else list(run_dirs)
  pooled: dict = {}
  for arm, dirs in arms(run_dirs).items():
    a = pooled[arm] = {"runs": len(dirs), "first": [], "last": []}
    for d in dirs:
      first, last = _run_firsts(d, level, around, "--compare")
      a["first"] += list(first)
      a["last"] += [last] * len(first)
  return pooled


def _stopped_short(arm: dict, by: float) -> bool:
  """An arm of :func:`pooled_firsts` whose runs stopped before ``by`` env steps (1% slack: a run
  stopped at 999,424 reached 1M): its seeds that had not reached a level may still have."""
  return min(arm["last"]) < 0.99 * by


def draw_first_at_panel(ax, pooled: dict, task: str, level: float, by: float) -> None:
  """One row per arm of ``task`` (``pooled`` as :func:`pooled_firsts` gives it): a filled dot at
  each seed's first step at success >= ``level``, an open one at the last logged step of a seed
  that had not got there, and a dashed line at the budget ``by``; the row's label counts the
  seeds there by ``by`` (or says where an arm stopped short of it). Seeds of a row are spread a
  little in y so equal steps stay visible."""
  labels = sorted(label for t, label in pooled if t == task)
  ticks = []
  for row, label in enumerate(labels):
    a = pooled[(task, label)]
    first, last = np.asarray(a["first"], float), np.asarray(a["last"], float)
    y = row + np.linspace(-0.2, 0.2, len(first)) if len(first) > 1 else np.full(len(first), row)
    got = ~np.isnan(first)
    ax.scatter(first[got] / 1e6, y[got], color=f"C{row % 10}", zorder=3)
    ax.scatter(last[~got] / 1e6, y[~got], facecolors="none", edgecolors=f"C{row % 10}", zorder=3)
    ticks.append(
      f"{label}\n"
      + (
        f"stopped at {last.min() / 1e6:.2f}M"
        if _stopped_short(a, by)
        else f"{int(np.sum(first <= by))} of {len(first)} by {by / 1e6:g}M"
      )
    )
  ax.axvline(by / 1e6, color="0.3", linestyle="--", linewidth=1)
  ax.set_yticks(range(len(labels)))
  ax.set_yticklabels(ticks, fontsize=8)
  ax.set_ylim(-0.5, len(labels) - 0.5)
  ax.set_xlim(left=0)
  ax.set_xlabel("env steps per seed (M)")
  ax.legend(
    handles=[
      Line2D([], [], marker="o", linestyle="", color="0.3", label=f"first at success >= {level:g}"),
      Line2D(
        [],
        [],
        marker="o",
        linestyle="",
        markerfacecolor="none",
        color="0.3",
        label="not by its last logged step",
      ),
    ],
    loc="upper center",
    bbox_to_anchor=(0.5, -0.22),
    ncol=2,
    fontsize=8,
    frameon=False,
  )
  ax.set_title(f"{task}:\nwhen each seed first reached success {level:g}", fontsize=9)
  ax.grid(axis="x", alpha=0.3)


def first_at_chart(run_dirs, levels, by: float, out_path: str, around: float = 1e5) -> str:
  """:func:`draw_first_at_panel` for every task (rows) and level (columns) of the runs, as one
  PNG at ``out_path``; returns the path."""
  plt = plot._plt()
  per_level = [pooled_firsts(run_dirs, lv, around) for lv in levels]
  tasks = sorted({t for t, _ in per_level[0]})
  n_arms = max(sum(1 for t, _ in per_level[0] if t == task) for task in tasks)
  # each panel's arm labels sit left of its axes: room for the longest (~0.065 in a character
  # at fontsize 8), so a long "field=value" label does not run into the panel beside it
  longest = max(len(label) for _, label in per_level[0])
  fig, axes = plt.subplots(
    len(tasks),
    len(levels),
    squeeze=False,
    figsize=((3.8 + 0.065 * longest) * len(levels), (0.55 * n_arms + 1.3) * len(tasks)),
  )
  for i, task in enumerate(tasks):
    for j, (lv, pooled) in enumerate(zip(levels, per_level)):
      draw_first_at_panel(axes[i][j], pooled, task, lv, by)
  fig.tight_layout()
  os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
  plot._save_chart(fig, out_path)
  plt.close(fig)
  return out_path


def compare_table(run_dirs, level: float, by: float, around: float = 1e5) -> List[str]:
  """Arms against each other at one budget: for each arm (runs pooled as in
  ``experiments.plot``: same task, label and hyperparameters, seeds differing), how many seeds
  reached success ``level`` (the episode-weighted mean over +- ``around`` env steps) within
  ``by`` env steps per seed, and for each pair of arms of a task Fisher's exact test, one-sided
  (the arm with more seeds there against the other): the verdicts RESULTS gives. An arm whose
  runs stopped before ``by`` (1% slack) is listed but left out of the tests, since a seed that
  had not reached the level yet would count as failed."""
  pooled = pooled_firsts(run_dirs, level, around)
  rows = [
    f"success >= {level:g} by {by / 1e6:g}M env steps per seed (success: mean over the "
    f"episodes that ended within +-{around:,.0f} env steps)",
    "",
    f"| task | arm | runs | seeds | reached by {by / 1e6:g}M | first at, per seed (M env steps) |",
    "|---|---|---|---|---|---|",
  ]
  counted = {}
  for (task, label), a in sorted(pooled.items()):
    first, n = np.asarray(a["first"]), len(a["first"])
    k = int(np.sum(first <= by))
    cells = " / ".join("-" if np.isnan(x) else f"{x / 1e6:.2f}" for x in first)
    if _stopped_short(a, by):
      reached = f"n/a: stopped at {min(a['last']) / 1e6:.2f}M"
    else:
      reached = f"{k} of {n}"
      counted[(task, label)] = (k, n)
    rows.append(f"| {task} | {label} | {a['runs']} | {n} | {reached} | {cells} |")
  pairs = []
  for (ta, la), (tb, lb) in itertools.combinations(sorted(counted), 2):
    if ta != tb:
      continue
    (ka, na), (kb, nb) = counted[(ta, la)], counted[(tb, lb)]
    if kb / nb > ka / na:
      (la, ka, na), (lb, kb, nb) = (lb, kb, nb), (la, ka, na)
    p = stats.fisher_exact([[ka, na - ka], [kb, nb - kb]], alternative="greater").pvalue
    pairs.append(f"| {ta} | {la} | {lb} | {ka} of {na} vs {kb} of {nb} | {p:.2g} |")
  if pairs:
    rows += [
      "",
      "| task | arm | against | reached | Fisher's exact test, one-sided p |",
      "|---|---|---|---|---|",
    ] + pairs
  return rows


# --paired run: not a config field but the run itself, so a seed pairs with the same seed key of
# the same config in another run (a replicate): how far apart one key lands on a rerun
REPLICATES = "run"


def _seed_firsts_by_key(run_dirs, field: str, level: float, around: float) -> dict:
  """The seeds of ``run_dirs`` grouped for pairing on ``field``: {(task, label, rest of the
  config): {value of field: {(base seed, seed index): (first step at success >= level or NaN,
  last logged step)}}}. A seed's index is its program's ``first_seed`` plus its place in the run,
  so seed 5 of base key 0 is the same agent and env key (``mfsc_jax.ppo.seed_keys``) in any run.
  ``field`` ``REPLICATES`` pairs on the run directory: runs of one config. ValueError when one
  seed of one arm and value appears in two runs."""
  out: dict = {}
  for d in run_dirs:
    c = plot._config(d)
    cfg = {**plot._config_defaults(c.get("algo", "")), **c}
    if field == REPLICATES:
      value = d
    elif field in cfg:
      value = str(plot._hashable(cfg[field]))
    else:
      raise ValueError(
        f"{d}: no config field {field!r} to pair on ('{REPLICATES}': the runs "
        "themselves, for reruns of one config)"
      )
    info = plot.run_info(d)
    rest = tuple(
      sorted(
        (k, repr(plot._hashable(v)))
        for k, v in cfg.items()
        if k != field and k not in plot.SEED_OR_SPEED_FIELDS
      )
    )
    first, last = _run_firsts(d, level, around, "--paired")
    seeds = out.setdefault((info["task"], info["label"], rest), {}).setdefault(value, {})
    for i, f in enumerate(first):
      key = (cfg.get("seed", 0), cfg.get("first_seed", 0) + i)
      if key in seeds:
        raise ValueError(
          f"{d}: seed {key[1]} of base key {key[0]} is in two runs of "
          f"{info['label']} with {field}={value}: keep one of them"
        )
      seeds[key] = (float(f), float(last))
  return out


def _order(a, b):
  """Which of two seeds (each ``(first step or NaN, last logged step)``) reached a level first:
  "a", "b", "tie" (the same step), "neither", or "undecided" (one got there after the other's
  run had stopped, so the other might have been first)."""
  (fa, la), (fb, lb) = a, b
  if math.isnan(fa) and math.isnan(fb):
    return "neither"
  if math.isnan(fb):
    return "a" if fa <= lb else "undecided"
  if math.isnan(fa):
    return "b" if fb <= la else "undecided"
  return "tie" if fa == fb else ("a" if fa < fb else "b")


def _pair_summary(task: str, arm: str, va: str, vb: str, pairs) -> str:
  """One summary row of :func:`paired_table` for ``pairs``: [(order from :func:`_order`, first
  step of va's seed, first step of vb's seed)]."""
  count = lambda o: sum(p[0] == o for p in pairs)
  (win, lose), sign = ((va, vb), 1) if count("a") >= count("b") else ((vb, va), -1)
  nw, nl = max(count("a"), count("b")), min(count("a"), count("b"))
  sign_p = stats.binomtest(nw, nw + nl, 0.5, alternative="greater").pvalue if nw + nl else 1.0
  lag = np.array([sign * (fb - fa) for _, fa, fb in pairs if not (np.isnan(fa) or np.isnan(fb))])
  row = (
    f"| {task} | {arm} | {win} first in {nw} of {nw + nl} ordered pairs (against {lose}; "
    f"{count('neither')} neither, {count('undecided')} undecided, {count('tie')} tied) | "
    f"{sign_p:.2g} | {len(lag)} | "
  )
  if np.any(lag != 0):
    w = stats.wilcoxon(lag, alternative="greater", method="exact")
    return row + f"{np.median(lag) / 1e6:+.2f} | {w.pvalue:.2g} |"
  return row + "- | - |"


def paired_table(run_dirs, field: str, level: float, around: float = 1e5) -> List[str]:
  """Seeds paired across runs that differ only in config ``field`` (and in seed or speed
  fields): the same task, label, rest of the config, base seed and seed index, so each pair
  starts from the same agent and env key. Per pair, the env step at which each first reached
  success ``level`` (:func:`first_reached`); per arm and two values of ``field`` (and over all
  arms of a task, where several pair up), how many pairs one value got there first (a seed that
  never did counts as later only where it ran past the other's step), the sign test on those
  pairs and the exact Wilcoxon signed-rank test on the step differences of the pairs where both
  got there, both one-sided in the direction seen."""
  run_dirs = [run_dirs] if isinstance(run_dirs, str) else list(run_dirs)
  groups = _seed_firsts_by_key(run_dirs, field, level, around)
  cell = lambda s: "-" if np.isnan(s[0]) else f"{s[0] / 1e6:.2f}"
  rows, summary, per_task = [], [], {}
  for (task, label, _), by_value in sorted(groups.items(), key=lambda kv: kv[0][:2]):
    for va, vb in itertools.combinations(sorted(by_value), 2):
      keys = sorted(set(by_value[va]) & set(by_value[vb]))
      if not keys:
        continue
      pairs = []
      for k in keys:
        a, b = by_value[va][k], by_value[vb][k]
        order = _order(a, b)
        pairs.append((order, a[0], b[0]))
        rows.append(
          f"| {task} | {label} | {k[0]}, {k[1]} | {cell(a)} / {cell(b)} | "
          f"{ {'a': va, 'b': vb}.get(order, order) } |"
        )
      summary.append(_pair_summary(task, label, va, vb, pairs))
      per_task.setdefault((task, va, vb), []).append(pairs)
  if not rows:
    return [
      f"success >= {level:g}: no seeds pair up on {field} (same task, arm, rest of the "
      "config, base key and seed index)"
    ]
  for (task, va, vb), arms_pairs in sorted(per_task.items()):
    if len(arms_pairs) > 1:
      summary.append(
        _pair_summary(
          task, f"all {len(arms_pairs)} arms", va, vb, [p for pairs in arms_pairs for p in pairs]
        )
      )
  values = sorted({v for by_value in groups.values() for v in by_value})
  runs_of = (
    "reruns of one config (runs that differ only in seed or speed fields)"
    if field == REPLICATES
    else f"runs that differ only in {field}"
  )
  return (
    [
      f"success >= {level:g}: seeds of the same base key and index, in {runs_of} (success: "
      f"mean over the episodes that ended within +-{around:,.0f} env steps; -: not by the "
      "run's last logged step)",
      "",
      f"| task | arm | seed (base key, index) | first at (M env steps), {field} "
      f"{' / '.join(values)} | first |",
      "|---|---|---|---|---|",
    ]
    + rows
    + [
      "",
      f"| task | arm | which {field} got there first | sign test, one-sided p | pairs "
      "where both did | median lag of the other (M env steps) | Wilcoxon signed-rank, "
      "one-sided p |",
      "|---|---|---|---|---|---|---|",
    ]
    + summary
  )


def paired_chart(run_dirs, field: str, levels, out_path: str, around: float = 1e5) -> str:
  """:func:`paired_table`'s pairs as a dumbbell chart at ``out_path``, one panel per success
  level: one row per pair of seeds (arm, base key, index), a dot per value of ``field`` where that
  seed first reached the level (an open one at its last logged step where it never did), and a
  line between the two, so a lag shows as the line's length and its side. Returns the path."""
  plt = plot._plt()
  run_dirs = [run_dirs] if isinstance(run_dirs, str) else list(run_dirs)
  per_level = [_seed_firsts_by_key(run_dirs, field, lv, around) for lv in levels]
  values = sorted({v for by_value in per_level[0].values() for v in by_value})
  rows = []  # (row label, [(value, (first, last)) per level])
  for group in sorted(per_level[0], key=lambda g: g[:2]):
    task, label, _ = group
    for va, vb in itertools.combinations(sorted(per_level[0][group]), 2):
      for k in sorted(set(per_level[0][group][va]) & set(per_level[0][group][vb])):
        rows.append(
          (
            f"{label}, seed {k[0]}/{k[1]}",
            [{v: g[group][v][k] for v in (va, vb)} for g in per_level],
          )
        )
  if not rows:
    raise ValueError(f"no seeds pair up on {field}")
  fig, axes = plt.subplots(
    1,
    len(levels),
    squeeze=False,
    sharey=True,
    figsize=(3.5 + 4.2 * len(levels), 0.32 * len(rows) + 1.8),
  )
  colors = {v: f"C{i % 10}" for i, v in enumerate(values)}
  for j, lv in enumerate(levels):
    ax = axes[0][j]
    for y, (_, per) in enumerate(rows):
      seeds = per[j]
      xs = [(s[0] if not np.isnan(s[0]) else s[1]) / 1e6 for s in seeds.values()]
      ax.plot(xs, [y] * len(xs), color="0.75", linewidth=2, zorder=1)
      for v, s in seeds.items():
        got = not np.isnan(s[0])
        ax.scatter(
          [(s[0] if got else s[1]) / 1e6],
          [y],
          zorder=3,
          edgecolors=colors[v],
          facecolors=colors[v] if got else "none",
        )
    ax.set_yticks(range(len(rows)))
    ax.set_yticklabels([r[0] for r in rows], fontsize=8)
    ax.set_ylim(len(rows) - 0.5, -0.5)
    ax.set_xlim(left=0)
    ax.set_xlabel("env steps per seed (M)")
    ax.set_title(
      f"{', '.join(sorted({t for t, _, _ in per_level[0]}))}:\nwhen each seed first "
      f"reached success {lv:g}, paired on {field}",
      fontsize=9,
    )
    ax.grid(axis="x", alpha=0.3)
  handles = [
    Line2D([], [], marker="o", linestyle="", color=colors[v], label=f"{field}={v}") for v in values
  ]
  handles.append(
    Line2D(
      [],
      [],
      marker="o",
      linestyle="",
      color="0.3",
      markerfacecolor="none",
      label="not by its last logged step",
    )
  )
  fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
  fig.tight_layout(rect=(0, 0.06, 1, 1))
  os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
  plot._save_chart(fig, out_path)
  plt.close(fig)
  return out_path


def tables(doc: dict) -> List[str]:
  if "mjx" in doc and "mujoco_renderer" in doc:
    return render_table(doc)
  if "tasks" in doc:
    return physics_table(doc)
  if "presets" in doc:
    return train_table(doc)
  raise ValueError("not a benchmarks.render / physics / train JSON")


def _levels(text: str) -> List[float]:
  return [float(x) for x in text.split(",")]


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("paths", nargs="*", help="benchmark JSON files and learning-run directories")
  ap.add_argument(
    "--sweep",
    default=None,
    metavar="DIR",
    help="the files of `ops/gpu_campaign.sh sweep` (render.json physics.json train.json): "
    "print RESULTS.md's worker-sweep section and the README's ratios (benchmarks.sweep_tables)",
  )
  ap.add_argument(
    "--write",
    default=None,
    metavar="RESULTS_MD",
    help="with --sweep: replace the marked sweep section of this file",
  )
  ap.add_argument(
    "--around",
    type=float,
    default=None,
    metavar="STEPS",
    help="learning runs: success / return as the mean over the episodes that ended "
    "within +-STEPS env steps of each mark (default: the last 5 iterations)",
  )
  ap.add_argument(
    "--first-at",
    type=_levels,
    default=None,
    metavar="LEVEL[,LEVEL...]",
    help="learning runs: instead, when each seed's success (episode-weighted over "
    "+-STEPS of --around, default 100,000) first reached each LEVEL in [0, 1]",
  )
  ap.add_argument(
    "--compare",
    type=float,
    default=None,
    metavar="STEPS",
    help="with --first-at: the runs pooled into arms by config, each arm's seeds "
    "that reached each LEVEL within STEPS env steps, and Fisher's exact test "
    "between every two arms of a task",
  )
  ap.add_argument(
    "--chart",
    default=None,
    metavar="PNG",
    help="with --compare: also draw each arm's seeds (when they reached each "
    "LEVEL) as a strip chart into PNG",
  )
  ap.add_argument(
    "--paired",
    default=None,
    metavar="FIELD",
    help="with --first-at: seeds of the same base key and index in runs that "
    "differ only in config FIELD (e.g. compute_dtype), paired, with a sign "
    "test and Wilcoxon's signed-rank test on when each reached each LEVEL; "
    "FIELD 'run': reruns of one config, how far apart one seed key lands",
  )
  ap.add_argument(
    "--paired-chart",
    default=None,
    metavar="PNG",
    help="with --paired: also draw the pairs as a dumbbell chart into PNG",
  )
  args = ap.parse_args(argv)
  if args.write is not None and args.sweep is None:
    ap.error("--write RESULTS_MD needs --sweep DIR")
  if args.sweep is not None:
    if not os.path.isdir(args.sweep):
      ap.error(f"--sweep: {args.sweep} is not a directory")
    sweep_tables.main([args.sweep] + (["--write", args.write] if args.write else []))
    if not args.paths:
      return 0
  if not args.paths:
    ap.error("give benchmark files or run directories (or --sweep DIR)")
  if args.paired is not None and args.first_at is None:
    ap.error("--paired FIELD needs --first-at LEVEL")
  if args.paired_chart is not None and args.paired is None:
    ap.error("--paired-chart PNG needs --first-at LEVEL --paired FIELD")
  if args.compare is not None and (args.first_at is None or args.compare <= 0):
    ap.error("--compare STEPS needs --first-at LEVEL and STEPS > 0")
  if args.chart is not None and args.compare is None:
    ap.error("--chart PNG needs --first-at LEVEL --compare STEPS")
  if args.around is not None and args.around <= 0:
    ap.error(f"--around must be > 0 env steps, got {args.around}")
  if args.first_at is not None and not all(0 <= x <= 1 for x in args.first_at):
    ap.error(f"--first-at levels are success rates in [0, 1], got {args.first_at}")
  paths = args.paths
  if args.first_at is not None:  # the run directories, by arm
    runs = [p for p in paths if os.path.isdir(p)]
    paths = [p for p in paths if not os.path.isdir(p)]
    if runs and args.paired is not None:
      for level in args.first_at:
        try:
          rows = paired_table(runs, args.paired, level, around=args.around or 1e5)
        except ValueError as e:
          ap.error(str(e))
        print("\n".join(rows) + "\n")
      if args.paired_chart:
        try:
          print(
            paired_chart(
              runs, args.paired, args.first_at, args.paired_chart, around=args.around or 1e5
            )
            + "\n"
          )
        except ValueError as e:
          ap.error(str(e))
    if runs and args.compare is not None:
      for level in args.first_at:
        print("\n".join(compare_table(runs, level, args.compare, around=args.around or 1e5)) + "\n")
      if args.chart:
        print(
          first_at_chart(runs, args.first_at, args.compare, args.chart, around=args.around or 1e5)
          + "\n"
        )
    elif runs and args.paired is None:  # one table per arm: runs of one config pool
      for dirs in arms(runs).values():
        print("\n".join(first_at_table(dirs, args.first_at, around=args.around or 1e5)) + "\n")
  for path in paths:
    if os.path.isdir(path):
      rows = learning_table(path, around=args.around)
    else:
      with open(path) as f:
        rows = tables(json.load(f))
    print(f"<!-- {path} -->")
    print("\n".join(rows))
    print()
  return 0


if __name__ == "__main__":
  sys.exit(main())
