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
    (["--lr", "nan"], ["lr must be a finite number"]),
    (["--lr", "-1"], ["lr must be > 0"]),
    (["--gamma", "5"], ["gamma must be in [0, 1]"]),
    (["--checkpoint-every", "-1"], ["checkpoint_every must be >= 0"]),
    (["--keep-checkpoints", "0"], ["keep_checkpoints must be >= 1"]),
    (["--set", "target_kl=-0.1"], ["target_kl must be >= 0"]),
    (["--bogus", "1"], ["unrecognized arguments: --bogus"]),
    (["--resume-step", "3"], ["--resume-step needs --resume"]),
    (["--task", "drawer-close", "--reward-version", "v1"], ["v1", "metaworld/box-close"]),
    (["--reward-version", "v2"], ["reward_version", "v3", "v1"]),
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
  assert "error:" in err and len(err.strip().splitlines()) == 1, err  # no usage dump
  for e in expect:
    assert e in err, (e, err)


def test_help_documents_every_config_field_and_lists_the_tasks(capsys):
  """Each config flag's help is its field's doc with the default of the entry point's preset;
  each entry point lists its own tasks."""
  import dataclasses

  from experiments import ppo_ant
  from mfsc_jax import fields
  from mfsc_jax.config import TrainConfig

  with pytest.raises(SystemExit) as e:
    ppo_metaworld.main(["--help"])
  assert e.value.code == 0
  out = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
  for f in dataclasses.fields(TrainConfig):
    assert f.metadata.get("doc"), f"{f.name} has no doc"
    if f.name in ("env", "algo", "momentum_target", "noisy_view"):  # hand-written flags
      continue
    flag = "--" + f.name.replace("_", "-")
    assert f"{flag} {fields.type_name(TrainConfig, f)} {f.metadata['doc'][:20]}" in out, flag
  assert "Adam learning rate (> 0; default 0.0002)" in out
  assert "worlds per seed (worlds; >= 1; default 1024; --preset paper 16" in out  # fast preset
  assert "tasks (--task, default drawer-close): box-close, drawer-close, hammer" in out
  with pytest.raises(SystemExit):
    ppo_ant.main(["--help"])
  out = " ".join(capsys.readouterr().out.split())
  assert "tasks (--task, default ant): ant, ant-nocolor" in out and "drawer-close" not in out
  assert "frames stacked per view (frames; >= 1; default 2" in out  # Ant's default over paper
  assert ppo_ant.main(["--task", "ant-blue"]) == 2
  err = capsys.readouterr().err
  assert "unknown task 'ant-blue'; valid tasks: ant, ant-nocolor" in err and "drawer" not in err
  assert ppo_ant.main(["--task", "metaworld/drawer-close"]) == 2  # not one of Ant's tasks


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


class Proc:
  """A training subprocess whose stdout / stderr go to files, read while it runs."""

  def __init__(self, tmp, name, args, env=None):
    self.out, self.err = tmp / f"{name}.out", tmp / f"{name}.err"
    with open(self.out, "w") as o, open(self.err, "w") as e:
      self.p = subprocess.Popen(
        CMD + list(args), cwd=ROOT, stdout=o, stderr=e, env={**os.environ, **(env or {})}
      )

  def text(self):
    return self.out.read_text() + self.err.read_text()

  def wait_for(self, marker, hang_guard=600):
    """Until ``marker`` is in the output (or the process ended: then the test fails)."""
    deadline = time.time() + hang_guard  # against a hung child only, not a timing check
    while marker not in self.text():
      assert self.p.poll() is None, f"ended before {marker!r}:\n{self.text()}"
      assert time.time() < deadline, f"no {marker!r} in {hang_guard} s:\n{self.text()}"
      time.sleep(0.1)

  def signal(self, sig=signal.SIGINT):
    self.p.send_signal(sig)

  def finish(self, hang_guard=600):
    self.p.wait(timeout=hang_guard)
    return self.p.returncode, self.text()


def test_interrupts_at_every_phase_and_resume(tmp_path):
  """toy/reach (rad) from the CLI, signalled in each phase -- start-up, first compile, a
  checkpoint write (once, then twice), a chunk -- then resumed: every interrupt exits 130 with
  one line saying what happens, without a traceback; a name whose run stopped before its first
  checkpoint can be started again; a checkpoint cut short is skipped on resume, naming why."""
  from mfsc_jax import checkpoint as ckpt_lib

  runs, cache = tmp_path / "runs", tmp_path / "xla"
  batch = 4 * 8
  flags = [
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
  ]
  fresh = flags + ["--name", "demo", "--total-timesteps", str(1000 * batch)]
  run_dir = runs / "demo"
  metrics = run_dir / "metrics.csv"

  # Start-up (config resolved, env and state being built): stops now, leaves no directory.
  p = Proc(tmp_path, "startup", fresh)
  p.wait_for("iterations x")
  p.signal(signal.SIGTERM)  # a scheduler's stop: as Ctrl-C
  code, text = p.finish()
  assert code == 130 and "SIGTERM: stopping now, during" in text, text
  assert "Traceback" not in text and not run_dir.exists(), text
  # What a hard kill before the first checkpoint leaves does not hold the name.
  run_dir.mkdir(parents=True)
  (run_dir / "config.json").write_text("{}")
  (run_dir / "metrics.csv").write_text("iteration,seed\n7,0\n")

  # The first compile: stops now; the name is free again.
  p = Proc(tmp_path, "compile", fresh)
  p.wait_for("compiling the training program")
  p.signal()
  code, text = p.finish()
  assert "has no checkpoint (an earlier start stopped before its first): starting it afresh" in text
  assert "warning: JAX found no GPU" in text and "--preset tiny" in text  # the CPU line
  assert code == 130 and "SIGINT: stopping now, during the first compiled chunk" in text, text
  assert "Traceback" not in text and not (run_dir / "config.json").exists(), text

  # A chunk: stops after it, saves a checkpoint, 130 (the one full compile of this test).
  p = Proc(tmp_path, "chunk", fresh + ["--checkpoint-every", "0"])
  p.wait_for("iteration 2/")
  p.signal()
  code, text = p.finish()
  assert code == 130 and "SIGINT: stopping" in text and "Traceback" not in text, text
  assert f"continue with --resume {run_dir}" in text
  cfg = json.load(open(run_dir / "config.json"))["config"]
  assert cfg["num_seeds"] == 2 and cfg["algo"] == "rad" and cfg["env"] == "toy/reach"
  done = int(_rows(metrics)[-1]["iteration"])
  ck = ckpt_lib.Checkpointer(str(run_dir / "checkpoints"))
  assert ck.all_steps() == [done] and ck.verify(done) is None
  ck.close()
  assert any(f.startswith("events") for f in os.listdir(run_dir / "tb"))

  # Twice during a checkpoint write (orbax's files written, the host file not yet): the first
  # says the write will finish, the second quits at once; the previous checkpoint is intact.
  resume = ["--resume", str(run_dir), "--no-progress", "--compile-cache", str(cache)]
  p = Proc(
    tmp_path,
    "twice",
    resume + ["--checkpoint-every", "1"],
    {"MFSC_HOLD": "checkpoint", "MFSC_HOLD_SIGNALS": "2"},
  )
  p.wait_for("hold: checkpoint")
  p.signal()
  p.wait_for("SIGINT: stopping once this checkpoint is written")
  p.signal()
  code, text = p.finish()
  assert code == 130 and f"SIGINT again: quitting now (the checkpoint at iteration {done}" in text
  assert "Traceback" not in text, text
  ck = ckpt_lib.Checkpointer(str(run_dir / "checkpoints"))
  assert ck.verify(done) is None and f"host_{done + 1}.json is missing" in ck.verify(done + 1)
  ck.close()

  # Resume skips the cut-short step, saying why in one line, and trains on to the end.
  r = cli(*resume, "--total-timesteps", str((done + 2) * batch), timeout=600)
  assert r.returncode == 0, r.stdout + r.stderr
  skip = [line for line in r.stderr.splitlines() if line.startswith("resume: skipped")]
  assert len(skip) == 1 and f"step {done + 1}: host_{done + 1}.json is missing" in skip[0]
  assert f"resuming from iteration {done}" in skip[0], skip
  assert f"resumed from iteration {done}" in r.stdout
  rows = _rows(metrics)
  assert len(rows) == 2 * (done + 2) and rows[-1]["iteration"] == str(done + 2)
  assert [int(r["iteration"]) for r in rows[::2]] == list(range(1, done + 3))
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


def test_resume_refusals(tmp_path, capsys):
  """Changing the algorithm of a run, a step that is not there, a run without checkpoints:
  one line each, before any env is built."""
  run = tmp_path / "r"
  (run / "checkpoints" / "4").mkdir(parents=True)
  (run / "checkpoints" / "8").mkdir()
  cfg = ppo_metaworld.common.resolve_config(
    ppo_metaworld.EXPERIMENT,
    ppo_metaworld.common.build_parser(ppo_metaworld.EXPERIMENT).parse_args(
      ["--env", "toy/reach", "--preset", "tiny"]
    ),
  )[0]
  (run / "config.json").write_text(json.dumps({"config": cfg.to_dict()}))
  for argv, expect in [
    (["--algo", "ppo"], "only total_timesteps, checkpoint_every"),
    (["--resume-step", "7"], "--resume-step 7: no such checkpoint in"),
    (["--total-timesteps", "-5"], "total_timesteps must be >= 1"),
  ]:
    assert ppo_metaworld.main(["--resume", str(run)] + argv) == 2
    err = capsys.readouterr().err.strip()
    assert expect in err and len(err.splitlines()) == 1, err
  assert ppo_metaworld.main(["--resume", str(run), "--resume-step", "7"]) == 2
  assert "(steps: 4, 8)" in capsys.readouterr().err
  for step in ("4", "8"):
    (run / "checkpoints" / step).rmdir()
  assert ppo_metaworld.main(["--resume", str(run)]) == 2
  err = capsys.readouterr().err
  assert "no checkpoint there (the run stopped before its first); start it afresh" in err
