"""CLI of experiments.ppo_metaworld (subprocesses): clear errors, run directory, Ctrl-C, resume."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from experiments import ppo_metaworld

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CMD = [sys.executable, "-m", "experiments.ppo_metaworld"]


def cli(*args, timeout=120):
  return subprocess.run(CMD + list(args), cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize(
  "args, expect",
  [
    (["--algo", "sac"], ["mfsc", "ppo", "rad"]),
    (["--preset", "huge"], ["paper", "fast", "reproduction", "tiny"]),
    (["--algo", "ppo", "--no-bisim"], ["--no-bisim", "mfsc"]),
    (["--algo", "rad", "--fusion", "mean"], ["--fusion", "mfsc"]),
    (["--set", "minibatch_size=1000"], ["minibatch_size=1000", "must divide"]),
    (["--set", "bogus=1"], ["unknown config field", "minibatch_size"]),
    (["--num-envs", "many"], ["num_envs", "int"]),
    (["--fusion", "max"], ["attention", "mean"]),
    (["--task", "drawer-close", "--env", "toy/reach"], ["either --task or --env"]),
    (["--preset", "tiny", "--set", "crop_size=40"], ["crop_size=40", "image_size=32"]),
    (["--first-seed", "-4"], ["first_seed must be >= 0"]),
    (["--act-view-dropout", "1.5"], ["act_view_dropout must be in [0, 1]"]),
    (["--algo", "rad", "--act-view-dropout", "0.2"], ["act_view_dropout", "mfsc"]),
    (["--act-view-dropout", "0.2", "--act-view-dropout-unit", "world"], ["step", "episode"]),
    (["--act-view-dropout-unit", "episode"], ["act_view_dropout > 0"]),
  ],
)
def test_bad_input_fails_fast_without_traceback(args, expect, capsys):
  # In-process (the subprocess tests below cover the real entry point): an exception other than
  # argparse's exit would fail this test with its traceback.
  try:
    code = ppo_metaworld.main(args)
  except SystemExit as e:  # argparse's usage errors
    code = e.code
  err = capsys.readouterr().err
  assert code == 2, err
  assert "error:" in err
  for e in expect:
    assert e in err, (e, err)


def test_unknown_task_and_view_name_the_valid_ones(tmp_path, capsys):
  r = cli("--task", "drawer-open-wide", "--runs-dir", str(tmp_path))  # the real entry point
  assert r.returncode == 2 and "Traceback" not in r.stdout + r.stderr
  assert "unknown task 'drawer-open-wide'" in r.stderr and "valid tasks:" in r.stderr
  assert (
    ppo_metaworld.main(
      [
        "--env",
        "toy/reach",
        "--preset",
        "tiny",
        "--views",
        "view1,top",
        "--runs-dir",
        str(tmp_path),
        "--name",
        "v",
      ]
    )
    == 2
  )
  err = capsys.readouterr().err
  assert "top" in err and "view1, view2, view3" in err
  assert not os.path.exists(tmp_path / "v" / "config.json")  # nothing created before the env


def _rows(path):
  with open(path) as f:
    return list(csv.DictReader(f))


def test_run_interrupt_and_resume(tmp_path):
  """Train toy/reach (rad) from the CLI, Ctrl-C after the first logged iteration, resume."""
  runs, cache = tmp_path / "runs", tmp_path / "xla"
  batch = 4 * 8
  common = [
    "--env",
    "toy/reach",
    "--preset",
    "tiny",
    "--algo",
    "rad",
    "--seeds",
    "2",
    "--num-envs",
    "4",
    "--num-steps",
    "8",
    "--minibatch-size",
    "16",
    "--runs-dir",
    str(runs),
    "--no-progress",
    "--compile-cache",
    str(cache),
    "--checkpoint-every",
    "0",
  ]
  proc = subprocess.Popen(
    CMD + common + ["--name", "demo", "--total-timesteps", str(1000 * batch)],
    cwd=ROOT,
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
  )
  run_dir = runs / "demo"
  metrics = run_dir / "metrics.csv"
  deadline = time.time() + 240
  while time.time() < deadline and proc.poll() is None:
    if metrics.exists() and len(_rows(metrics)) >= 2:
      break
    time.sleep(0.5)
  assert proc.poll() is None, proc.communicate()
  proc.send_signal(signal.SIGINT)
  out, err = proc.communicate(timeout=120)
  assert proc.returncode == 130, out + err
  assert "Traceback" not in err and "--resume" in err
  cfg = json.load(open(run_dir / "config.json"))["config"]
  assert cfg["num_seeds"] == 2 and cfg["algo"] == "rad" and cfg["env"] == "toy/reach"
  done = int(_rows(metrics)[-1]["iteration"])
  steps = [int(s) for s in os.listdir(run_dir / "checkpoints") if s.isdigit()]
  assert steps and max(steps) == done
  assert any(f.startswith("events") for f in os.listdir(run_dir / "tb"))
  # Resume: one more iteration than were done, from the saved config.
  r = cli(
    "--resume",
    str(run_dir),
    "--total-timesteps",
    str((done + 1) * batch),
    "--no-progress",
    "--compile-cache",
    str(cache),
    timeout=240,
  )
  assert r.returncode == 0, r.stdout + r.stderr
  assert f"resumed from iteration {done}" in r.stdout
  rows = _rows(metrics)
  assert len(rows) == 2 * (done + 1) and rows[-1]["iteration"] == str(done + 1)
  for k in (
    "env_steps",
    "episode_return",
    "success_rate",
    "loss",
    "loss_ppo",
    "value_loss",
    "approx_kl",
    "sps",
  ):
    assert k in rows[0], k
  for row in rows:
    for k in ("loss", "loss_ppo", "value_loss", "approx_kl"):
      assert np.isfinite(float(row[k])), (k, row)
  assert "loss_fus" not in rows[0]
  # Changing the algorithm of an existing run is refused.
  r = cli("--resume", str(run_dir), "--algo", "ppo")
  assert r.returncode == 2 and "only" in r.stderr and "Traceback" not in r.stderr
