"""RESULTS.md tables and the README's speed ratios from the files of `gpu_campaign.sh sweep`.

  python -m benchmarks.results_tables --sweep out/            # print the section and the ratios
  python -m benchmarks.results_tables --sweep out/ --write benchmarks/RESULTS.md

Reads ``render.json`` (benchmarks.render), ``physics.json`` (benchmarks.physics) and
``train.json`` (benchmarks.train with the conventional sweep) from the directory; a file that is
missing, or a benchmark it does not hold, gives a table that says "not measured". Every figure
is the median of the file's timed repeats with min-max beside it. ``--write`` replaces the
section between ``<!-- sweep:begin -->`` and ``<!-- sweep:end -->`` of the file (appends it
when absent) and leaves the rest as it is. The ratios are printed for the README (the lead
merges them by hand): each MJX figure over the conventional baseline at its best N, same call.
"""

from __future__ import annotations

import json
import os
from typing import Any, Dict, List, Optional

BEGIN, END = "<!-- sweep:begin -->", "<!-- sweep:end -->"
NOT_MEASURED = "not measured"


def _load(path: str) -> Optional[dict]:
  if not os.path.exists(path):
    return None
  with open(path) as f:
    return json.load(f)


def cell(s: Optional[dict], nd: int = 0) -> str:
  """ "median (min-max)" of a spread dict, or "-"."""
  if not s:
    return "-"
  return f"{s['median']:,.{nd}f} ({s['min']:,.{nd}f}-{s['max']:,.{nd}f})"


def _provenance(doc: dict, device: str) -> str:
  host = doc.get("host_device") or doc.get("device") or {}
  cpus = host.get("cpu_count") if isinstance(host, dict) else None
  cpu = f", {cpus} host CPUs" if cpus else ""
  return f"device {device}{cpu}, {doc.get('date', '?')}, commit {doc.get('commit', '?')}"


def _sweep_rows(sw: dict, key: str) -> List[str]:
  """One line per (policy, N) of a benchmarks.conventional sweep result: ``key`` spread."""
  out = []
  for r in sw.get("rows", []):
    out.append(
      f"| {r['policy']} | {r['workers']} | {r['num_envs']} | {cell(r.get(key), 1)} | "
      f"{r['speedup_vs_first']:.2f}x | {r['breakdown_median']['ncon_per_env_step']:.2f} |"
    )
  return out


def _render_best(doc: dict) -> Dict[tuple, dict]:
  """{(size, policy): the best N of the mujoco.Renderer sweep at that size for those poses}."""
  return {
    (sw["size"], key.split("/")[0]): b
    for sw in doc["mujoco_renderer_sweeps"]
    for key, b in sw["best"].items()
    if key.endswith("/shm")
  }


def render_section(doc: Optional[dict]) -> List[str]:
  rows = ["### Rendering: MJX-Warp against mujoco.Renderer in N processes", ""]
  if not doc or "mujoco_renderer_sweeps" not in doc:
    return rows + [f"{NOT_MEASURED} (no benchmarks.render result with a worker sweep)"]
  rows += [
    f"`benchmarks.render`, {', '.join(doc['views'])}, poses from recorded rollouts "
    f"(scripted: metaworld's expert; random actions), MUJOCO_GL={doc.get('mujoco_gl')}; "
    + _provenance(doc, doc.get("jax_device", "?"))
    + f"; median (min-max) of {doc.get('repeats')} timed repeats.",
    "",
    "| size | poses | MJX worlds | MJX view-images/s | first call s | mujoco.Renderer best N | "
    "its images/s | ratio |",
    "|---|---|---|---|---|---|---|---|",
  ]
  best = _render_best(doc)
  for m in doc["mjx"]:
    b = best.get((m["size"], m["policy"]))
    ratio = f"{m['images_per_s']['median'] / b['images_per_s']:.1f}x" if b else "-"
    rows.append(
      f"| {m['size']}² | {m['policy']} | {m['batch']} | {cell(m['images_per_s'], 1)} | "
      f"{m['first_call_s']:.1f} | {b['workers'] if b else '-'} | "
      f"{'-' if not b else format(b['images_per_s'], ',.1f')} | {ratio} |"
    )
  rows += [
    "",
    "mujoco.Renderer sweep (N worker processes, each its own renderer; images/s = envs x 3 "
    "views x steps / s; contacts of the recorded poses):",
    "",
  ]
  for sw in doc["mujoco_renderer_sweeps"]:
    rows += (
      [
        f"{sw['size']}²:",
        "",
        "| poses | N | envs | images/s | vs N=1 | contacts/env-step |",
        "|---|---|---|---|---|---|",
      ]
      + _sweep_rows(sw, "images_per_s")
      + [""]
    )
  return rows


def physics_section(doc: Optional[dict]) -> List[str]:
  rows = ["### Physics: MJX-Warp against native metaworld, one process and N processes", ""]
  tasks = (doc or {}).get("tasks", {})
  if not tasks or not any("pool_sweep" in t for t in tasks.values()):
    return rows + [f"{NOT_MEASURED} (no benchmarks.physics result with a pool sweep)"]
  rows += [
    "`benchmarks.physics`: env-steps/s; "
    + _provenance(doc, doc.get("device", "?"))
    + f"; median (min-max) of {doc.get('repeats')} timed repeats. MJX actions: random, or "
    "contact (a reach-grasp-carry controller, closed loop); native: random, or metaworld's "
    "scripted expert replayed.",
    "",
    "| task | native random | native scripted | native physics | pool best N random | "
    "pool best N scripted | MJX worlds | MJX random | MJX contact | contacts/world-step "
    "random / contact | MJX random / pool random | MJX contact / pool scripted |",
    "|---|---|---|---|---|---|---|---|---|---|---|---|",
  ]
  for task, t in tasks.items():
    nat = t.get("native", {})
    pb = t.get("pool_best", {})
    pr, ps = pb.get("random/shm"), pb.get("scripted/shm")
    pool = lambda b: "-" if not b else f"{b['env_steps_per_s']:,.0f} (N={b['workers']})"
    for n, m in (t.get("mjx") or {"-": {}}).items():
      mr, mc = m.get("random"), m.get("contact")
      ratio = lambda a, b: f"{a['median'] / b['env_steps_per_s']:.1f}x" if a and b else "-"
      con = " / ".join("-" if not x else f"{x['contacts_per_world_step']:.2f}" for x in (mr, mc))
      rows.append(
        f"| {task} | {cell(nat.get('random'))} | {cell(nat.get('scripted'))} | "
        f"{cell(t.get('native_physics'))} | {pool(pr)} | {pool(ps)} | {n} | {cell(mr)} | "
        f"{cell(mc)} | {con} | {ratio(mr, pr)} | {ratio(mc, ps)} |"
      )
  for task, t in tasks.items():
    if "pool_sweep" in t:
      rows += [
        "",
        f"{task}, pool sweep (N workers x {t['pool_sweep']['config']['envs_per_worker']} envs, "
        "construction outside the timers):",
        "",
        "| actions | N | envs | env-steps/s | vs N=1 | contacts/env-step |",
        "|---|---|---|---|---|---|",
      ] + _sweep_rows(t["pool_sweep"], "env_steps_per_s")
  return rows


def train_section(doc: Optional[dict]) -> List[str]:
  rows = ["### Training: the fused loop against the conventional pipeline, same learner", ""]
  presets = [p for p in (doc or {}).get("presets", []) if (p.get("baseline") or {}).get("rows")]
  if not presets:
    return rows + [f"{NOT_MEASURED} (no benchmarks.train result with a conventional sweep)"]
  rows += [
    "`benchmarks.train`: env-steps/s (all worlds); "
    + _provenance(doc, doc.get("device", "?"))
    + f"; median (min-max) of {doc.get('repeats')} timed repeats. Conventional: "
    "`benchmarks.conventional.VecEnv` of N workers (native metaworld + mujoco.Renderer, the "
    "rig's 3 views at the preset's size, no shadows), the same policy and learner.",
    "",
  ]
  for p in presets:
    b = p["baseline"]
    fused = p.get("fused_sps_spread")
    rows += [
      f"{p['preset']} preset, {p['world_batch']} worlds x {p['rollout_steps']} steps, "
      f"{b['image_size']}² images, MUJOCO_GL={b['mujoco_gl']}:",
      "",
      "| pipeline | N | iteration | env-steps/s | collect env-steps/s | s per iteration | "
      "4M env steps |",
      "|---|---|---|---|---|---|---|",
    ]
    if fused:
      t4 = 4e6 * p["config"].get("num_seeds", 1) / fused["median"] / 60
      rows.append(
        f"| fused train_chunk | - | measured | {cell(fused)} | - | "
        f"{cell(p.get('fused_s_spread'), 2)} | {t4:.1f} min | - |"
      )
    else:
      rows.append(f"| fused train_chunk | - | {NOT_MEASURED} | - | - | - | - | - |")
    for r in b["rows"]:
      t4 = 4e6 * p["config"].get("num_seeds", 1) / r["sps"]["median"] / 3600
      rows.append(
        f"| conventional | {r['workers']} | {r['iteration']} | {cell(r['sps'], 1)} | "
        f"{cell(r['collect_sps'], 1)} | {cell(r['iteration_s'], 2)} | {t4:.1f} h | "
        f"{cell(r.get('worker_render_ms'), 2)} |"
      )
    rows.append("")
  return rows


def ratios(render: Optional[dict], physics: Optional[dict], train: Optional[dict]) -> List[str]:
  """The README's ratios: each MJX figure over the conventional baseline at its best N."""
  out = []
  if render and "mujoco_renderer_sweeps" in render:
    best = _render_best(render)
    for m in render["mjx"]:
      b = best.get((m["size"], m["policy"]))
      if b:
        out.append(
          f"- Rendering {m['size']}², {m['policy']} poses, {m['batch']} worlds: "
          f"{m['images_per_s']['median']:,.0f} view-images/s, "
          f"{m['images_per_s']['median'] / b['images_per_s']:.1f}x `mujoco.Renderer` at its "
          f"best N ({b['workers']} processes, {b['images_per_s']:,.0f}/s) "
          f"({render.get('jax_device')}, {render.get('date')}, {render.get('commit')})"
        )
  else:
    out.append(f"- Rendering ratio: {NOT_MEASURED}")
  tasks = (physics or {}).get("tasks", {})
  if any("pool_best" in t for t in tasks.values()):
    for task, t in tasks.items():
      for n, m in t.get("mjx", {}).items():
        for act, pol in (("random", "random"), ("contact", "scripted")):
          b = t.get("pool_best", {}).get(f"{pol}/shm")
          if m.get(act) and b:
            out.append(
              f"- Physics {task}, {n} worlds, {act} actions: {m[act]['median']:,.0f} "
              f"env-steps/s, {m[act]['median'] / b['env_steps_per_s']:.1f}x the native pool at "
              f"its best N ({b['workers']} processes, {pol}, {b['env_steps_per_s']:,.0f}/s) "
              f"({physics.get('device')}, {physics.get('date')}, {physics.get('commit')})"
            )
  else:
    out.append(f"- Physics ratio: {NOT_MEASURED}")
  presets = [p for p in (train or {}).get("presets", []) if (p.get("baseline") or {}).get("best")]
  for p in presets:
    b = p["baseline"]["best"]
    if p.get("fused_sps"):
      out.append(
        f"- Training, {p['preset']} preset: fused {p['fused_sps']:,.0f} env-steps/s, "
        f"{p['fused_sps'] / b['sps']:.1f}x the conventional pipeline at its best N "
        f"({b['workers']} workers, {b['sps']:,.1f}/s) ({train.get('device')}, "
        f"{train.get('date')}, {train.get('commit')})"
      )
  if not presets:
    out.append(f"- Training ratio: {NOT_MEASURED}")
  return out


def section(directory: str) -> Dict[str, Any]:
  """{"section": RESULTS.md lines between the markers, "ratios": README lines}."""
  render = _load(os.path.join(directory, "render.json"))
  physics = _load(os.path.join(directory, "physics.json"))
  train = _load(os.path.join(directory, "train.json"))
  lines = (
    [
      BEGIN,
      "## Speed against conventional baselines (worker sweep)",
      "",
      f"Generated by `python -m benchmarks.results_tables --sweep` from `{directory}`; do not "
      "edit by hand.",
      "",
    ]
    + render_section(render)
    + [""]
    + physics_section(physics)
    + [""]
    + train_section(train)
    + [END]
  )
  return {"section": lines, "ratios": ratios(render, physics, train)}


def write_section(path: str, lines: List[str]) -> None:
  """Replaces the marked section of ``path`` with ``lines`` (appends it when absent)."""
  text = open(path).read() if os.path.exists(path) else ""
  block = "\n".join(lines)
  if BEGIN in text and END in text:
    head, rest = text.split(BEGIN, 1)
    tail = rest.split(END, 1)[1]
    text = head + block + tail
  else:
    text = text.rstrip("\n") + ("\n\n" if text else "") + block + "\n"
  with open(path, "w") as f:
    f.write(text)


def main(argv=None) -> int:
  """``python -m benchmarks.sweep_tables DIR [--write RESULTS_MD]``: the same as
  ``results_tables --sweep`` without its plotting imports (what gpu_campaign.sh runs)."""
  import argparse

  ap = argparse.ArgumentParser(prog="python -m benchmarks.sweep_tables", description=__doc__)
  ap.add_argument("directory", help="render.json physics.json train.json of one sweep")
  ap.add_argument("--write", default=None, metavar="RESULTS_MD")
  a = ap.parse_args(argv)
  if not os.path.isdir(a.directory):
    ap.error(f"{a.directory} is not a directory")
  out = section(a.directory)
  if a.write:
    write_section(a.write, out["section"])
    print(f"wrote the sweep section of {a.write}")
  else:
    print("\n".join(out["section"]))
  print("\nREADME ratios:\n" + "\n".join(out["ratios"]))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
