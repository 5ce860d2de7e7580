"""benchmarks.train's conventional pipeline (bench_baseline) on the CPU: the VecEnv of
benchmarks.conventional feeding the same learner, swept over N = 1, 2, with the rig's views at the
preset's image size, whole iterations (learner included) timed after construction and warm-up;
bad sweep arguments give one error line before any compile.

The workers build tests/bench_fake_env.py's box env (cameras view1-3), which spares them
metaworld's and jax's imports; that the native metaworld workers render what mujoco.Renderer
renders of the same state is tests/test_conventional.py's check."""

import argparse
import os

import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")

from benchmarks import conventional  # noqa: E402
from benchmarks import train as bench_train  # noqa: E402
from envs.toy import ToyReach  # noqa: E402
from mfsc_jax import config as config_lib  # noqa: E402
from mfsc_jax import ppo  # noqa: E402
from tests.bench_fake_env import BoxFactory  # noqa: E402

SIZE = 16


@pytest.fixture(scope="module")
def trainer():
  """The tiny preset's PPO learner on drawer-close's observation shapes: 2 worlds x 2 steps, three
  views of 16², proprio (B, 1), 4 actions. Its env is toy/reach, which has those shapes (the
  learner sees only them), so no MJX metaworld program is compiled here."""
  cfg = config_lib.preset(
    "tiny",
    env="metaworld/drawer-close",
    algo="ppo",
    num_envs=2,
    num_steps=2,
    minibatch_size=4,
    update_epochs=1,
    image_size=SIZE,
    crop_size=SIZE,
    mask_grid=4,
    cnn_layers=1,
    cnn_channels=4,
    latent_dim=16,
  )
  env = ToyReach(num_envs=2, image_size=SIZE)
  return cfg, ppo.make_train(cfg, env)


def test_baseline_sweeps_workers_and_times_whole_iterations(trainer):
  cfg, tr = trainer
  args = argparse.Namespace(baseline_workers="1,2,4", baseline_steps=0, repeats=2)
  res = bench_train.bench_baseline(cfg, tr, args, factory=BoxFactory())
  assert res["cameras"] == list(conventional.RIG_CAMERAS) and res["image_size"] == SIZE
  assert res["gl_effects"] is False and res["mujoco_gl"] == "osmesa"
  assert res["workers"] == [1, 2] and res["workers_skipped"] == [4]  # 2 worlds: N <= 2
  B, T = cfg.num_envs, cfg.num_steps
  for row, n in zip(res["rows"], (1, 2)):
    assert row["workers"] == n and sum(row["envs_per_worker"]) == B
    assert row["iteration"] == "measured" and row["repeats"] == 2
    assert row["built_before_timing"] and row["construct_s"] > 0
    for k in ("vec_step_s", "env_s_per_vec_step", "policy_s_per_vec_step", "learn_s"):
      s = row[k]
      assert 0 < s["min"] <= s["median"] <= s["max"], k
    it = row["iteration_s"]
    # a whole iteration holds the T vec-steps and the learner
    assert it["min"] >= T * row["env_s_per_vec_step"]["min"] + row["learn_s"]["min"]
    assert B * T / it["max"] <= row["sps"]["median"] <= B * T / it["min"]
    assert row["worker_render_ms"]["min"] > 0
  assert res["best"]["workers"] in (1, 2) and res["sps"] == res["best"]["sps"]
  assert not [p for p in conventional.mp.active_children() if p.name.startswith("conventional")]


def test_shorter_segments_compose_the_iteration_with_the_learn_piece(trainer):
  cfg, tr = trainer
  args = argparse.Namespace(baseline_workers="2", baseline_steps=1, repeats=2)
  with pytest.raises(ValueError, match="time the learn piece"):
    bench_train.bench_baseline(cfg, tr, args, factory=BoxFactory())
  res = bench_train.bench_baseline(cfg, tr, args, learn_s=10.0, factory=BoxFactory())
  (row,) = res["rows"]
  assert row["iteration"] == "composed" and row["learn_s"] is None and row["segment_steps"] == 1
  v = row["vec_step_s"]
  assert row["iteration_s"]["median"] == pytest.approx(cfg.num_steps * v["median"] + 10.0)
  assert row["iteration_s"]["min"] == pytest.approx(cfg.num_steps * v["min"] + 10.0)


@pytest.mark.parametrize(
  "extra, words",
  [
    (["--baseline-workers", "0"], "counts >= 1"),
    (["--baseline-workers", "1,x"], "invalid literal"),
    (["--pieces", "baseline", "--baseline-steps", "1"], "add learn to --pieces"),
    (["--baseline-steps", "99"], "at most num_steps=4"),
  ],
)
def test_bad_baseline_arguments_give_one_line(extra, words, capsys):
  argv = ["--env", "metaworld/drawer-close", "--presets", "tiny", "--tiny"] + extra
  with pytest.raises(SystemExit) as e:
    bench_train.main(argv)
  assert e.value.code == 2
  err = capsys.readouterr().err
  assert err.strip().splitlines()[-1].count("error:") == 1 and words in err, err
