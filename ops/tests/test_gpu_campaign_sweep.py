"""ops/gpu_campaign.sh sweep without a GPU: it runs the three benchmark CLIs with the N sweep
(1, 2, 4, 8, 16), >= 5 repeats and their JSON in $OUT, each under its own time limit, then the
real table generator over whatever they wrote (here nothing: every table "not measured")."""

import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
CAMPAIGN = str(ROOT / "ops" / "gpu_campaign.sh")


def _stand_in(tmp_path):
  """An interpreter that logs each benchmark's argv (one line per call) and runs only the
  table generator for real."""
  log = tmp_path / "calls.txt"
  py = tmp_path / "py"
  py.write_text(
    "#!/bin/bash\n"
    f'if [ "$2" = benchmarks.sweep_tables ]; then exec {sys.executable} "$@"; fi\n'
    f'echo "$*" >> {log}\n'
  )
  py.chmod(0o755)
  return py, log


def _run(tmp_path, **env):
  py, log = _stand_in(tmp_path)
  out = tmp_path / "out"
  r = subprocess.run(
    ["bash", CAMPAIGN, "sweep"],
    cwd=ROOT,
    env={**os.environ, "OUT": str(out), "PYTHON": str(py), **env},
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert r.returncode == 0, r.stdout + r.stderr
  return r.stdout, log.read_text().splitlines(), out


def test_sweep_runs_every_benchmark_with_the_worker_sweep(tmp_path):
  stdout, calls, out = _run(tmp_path)
  mods = [c.split()[1] for c in calls]
  assert mods == ["benchmarks.train", "benchmarks.render", "benchmarks.physics"]
  train, render, physics = calls
  assert "--baseline-workers 16,8,4,2,1" in train and "--presets paper" in train
  assert "--pieces learn,fused,baseline" in train and "--baseline-steps 20" in train
  assert "--workers 1,2,4,8,16" in render and "--actions scripted,random" in render
  assert "--workers 1,2,4,8,16" in physics and "--tasks drawer-close" in physics
  for c, name in zip(calls, ("train", "render", "physics")):
    assert "--repeats 5" in c and f"--out {out}/{name}.json" in c
  tables = (out / "sweep.md").read_text()
  assert tables.count("not measured") == 6  # three tables and three ratios
  assert "README ratios:" in stdout


def test_sweep_options_pick_steps_workers_and_repeats(tmp_path):
  _, calls, _ = _run(tmp_path, SWEEP_STEPS="physics", SWEEP_WORKERS="1,2", SWEEP_REPEATS="7")
  assert len(calls) == 1 and calls[0].split()[1] == "benchmarks.physics"
  assert "--workers 1,2" in calls[0] and "--repeats 7" in calls[0]
