"""experiments.sb3_ppo: SB3's PPO on native metaworld state (needs the optional `check` extra)."""

import csv
import json
import math
import os

import pytest

pytest.importorskip("stable_baselines3")

from experiments import sb3_ppo  # noqa: E402

# two envs of 8-step episodes, 16-step rollouts in one minibatch of one epoch, small MLPs
TINY = "--task drawer-close --num-envs 2 --num-steps 16 --minibatch-size 16 --epochs 1".split()
TINY += "--episode-length 8 --hidden 16".split()


def test_tiny_run_logs_each_update_with_the_episodes_it_ended(tmp_path):
  out = str(tmp_path / "run")
  argv = [*TINY, "--total-steps", "64", "--success-window", "32", "--out", out]
  assert sb3_ppo.main(argv) == 0
  with open(os.path.join(out, "config.json")) as f:
    cfg = json.load(f)["config"]
  assert (cfg["algo"], cfg["env"], cfg["num_steps"]) == ("sb3_ppo", "metaworld/drawer-close", 16)
  with open(os.path.join(out, "metrics.csv")) as f:
    rows = list(csv.DictReader(f))
  assert [int(r["env_steps"]) for r in rows] == [32, 64]
  for r in rows:  # 2 envs x 16 steps of 8-step episodes: 4 episodes end in each update
    assert int(r["episodes"]) == 4
    assert 0.0 <= float(r["success_rate"]) <= 1.0
    # metaworld's reward is in [0, 10] per step: an 8-step return lies in [0, 80]
    assert 0.0 <= float(r["episode_return"]) <= 80.0 and math.isfinite(float(r["wall_s"]))


def test_bad_input_is_a_usage_error(capsys):
  with pytest.raises(SystemExit):
    sb3_ppo.main(["--task", "reach", "--out", "x"])
  assert "unknown task 'reach'" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    sb3_ppo.main(["--task", "hammer", "--epochs", "0", "--out", "x"])
  assert "epochs must be >= 1" in capsys.readouterr().err


def test_checkpoint_and_resume_continue_the_run_without_repeating_an_update(tmp_path, capsys):
  out = str(tmp_path / "run")
  common = [*TINY, "--success-window", "64", "--checkpoint-every", "1", "--out", out]
  assert sb3_ppo.main(common + ["--total-steps", "64"]) == 0
  with open(os.path.join(out, "checkpoint", "state.json")) as f:
    state = json.load(f)
  assert (state["iteration"], state["env_steps"]) == (2, 64)
  with open(os.path.join(out, "metrics.csv")) as f:
    before = list(csv.DictReader(f))
  # extend the run to 4 updates; --resume takes the saved config
  path = os.path.join(out, "config.json")
  with open(path) as f:
    saved = json.load(f)
  saved["config"]["total_steps"] = 128
  with open(path, "w") as f:
    json.dump(saved, f)
  assert sb3_ppo.main(["--out", out, "--resume"]) == 0
  assert "resumed" in capsys.readouterr().out
  with open(os.path.join(out, "metrics.csv")) as f:
    rows = list(csv.DictReader(f))
  assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4]
  assert [int(r["env_steps"]) for r in rows] == [32, 64, 96, 128]
  assert rows[:2] == before
  # the window (64 env steps) after update 3 holds updates 2 and 3: rebuilt from the kept rows
  eps = [int(r["episodes"]) for r in rows]
  wins = [float(r["success_rate"]) * e for r, e in zip(rows, eps)]
  assert float(rows[2]["window_success"]) == pytest.approx((wins[1] + wins[2]) / (eps[1] + eps[2]))
  assert float(rows[-1]["wall_s"]) >= float(rows[1]["wall_s"])


def test_resume_without_a_checkpoint_is_a_usage_error(tmp_path, capsys):
  with pytest.raises(SystemExit):
    sb3_ppo.main(["--out", str(tmp_path), "--resume"])
  assert "no checkpoint/" in capsys.readouterr().err
