"""experiments.state_ppo: the native state-PPO diagnostic (CPU, a few seconds)."""

import csv
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.metaworld.native import make_native
from experiments import plot, state_ppo

# the CLI runs' shape: two envs of 8-step episodes, 16-step rollouts in one minibatch, small MLPs
TINY = "--num-envs 2 --num-steps 16 --minibatch-size 16 --episode-length 8 --hidden 32".split()


def test_episode_tracker_aggregates_finished_episodes():
  tr = state_ppo.EpisodeTracker(2)
  assert tr.update([1.0, 2.0], [0, 0], [0, 0]) == []
  assert tr.update([3.0, 4.0], [1, 0], [1, 0]) == [(4.0, 1.0, 2)]
  # slot 0 restarted: its success flag and return are reset
  assert tr.update([5.0, 6.0], [0, 0], [1, 1]) == [(5.0, 0.0, 1), (12.0, 0.0, 3)]
  s = state_ppo.summarise_episodes([(4.0, 1.0, 2), (5.0, 0.0, 1)])
  assert s == {"episodes": 2, "episode_return": 4.5, "success_rate": 0.5, "episode_length": 1.5}
  assert math.isnan(state_ppo.summarise_episodes([])["episode_return"])


def test_vec_env_returns_match_native_metaworld_episodes():
  """Zero actions, 6-step episodes, 2 episodes per slot (the slot env is reused for a new random
  MT1 task): every finished episode's return equals the sum of rewards of a FRESH native env of
  that task index stepped the same way, and done fires at our limit, not metaworld's 500."""
  L, task = 6, "window-open"
  venv = state_ppo.NativeVecEnv(task, 2, seed=3, episode_length=L)
  venv.reset()
  tr = state_ppo.EpisodeTracker(2)
  finished = []
  for t in range(2 * L):
    idx = venv.task_index.copy()
    _, r, d, s = venv.step(np.zeros((2, 4)))
    assert d.tolist() == ([1.0, 1.0] if (t + 1) % L == 0 else [0.0, 0.0])
    for (ret, _, n), i in zip(tr.update(r, s, d), np.flatnonzero(d)):
      finished.append((ret, n, int(idx[i])))
  assert len(finished) == 4
  for ret, n, k in finished:
    env = make_native("window-open-v3", seed=3, task_index=k)
    env.reset()
    ref = sum(env.step(np.zeros(4))[1] for _ in range(L))
    assert n == L
    np.testing.assert_allclose(ret, ref, rtol=1e-9)


def test_staggered_clocks_end_first_episodes_early_and_are_not_counted():
  """stagger: slot i's first episode lasts episode_length - first_offset[i] steps and is not
  reported; from then on every episode lasts episode_length and is; episodes end in different
  steps (the point of staggering); without stagger all offsets are 0."""
  L, n = 6, 8
  venv = state_ppo.NativeVecEnv("drawer-close", n, seed=1, episode_length=L, stagger=True)
  venv.reset()
  off = venv.first_offset.copy()
  assert off.shape == (n,) and off.min() >= 0 and off.max() < L and len(set(off.tolist())) > 1
  tr = state_ppo.EpisodeTracker(n, skip_first=off > 0)
  ends = {i: [] for i in range(n)}
  reported = []
  for t in range(1, 3 * L + 1):
    _, r, d, s = venv.step(np.zeros((n, 4)))
    for i in np.flatnonzero(d):
      ends[i].append(t)
    reported += tr.update(r, s, d)
  for i in range(n):
    first = L - off[i]
    assert ends[i] == list(range(first, 3 * L + 1, L)), (i, off[i], ends[i])
  # reported: every episode but the shortened first ones, each of full length
  expected = sum(len(ends[i]) - (off[i] > 0) for i in range(n))
  assert len(reported) == expected and all(length == L for _, _, length in reported)
  plain = state_ppo.NativeVecEnv("drawer-close", 2, seed=1, episode_length=L)
  plain.reset()
  assert plain.first_offset.tolist() == [0, 0]


def test_cli_tiny_run_writes_metrics_and_plots(tmp_path):
  out = str(tmp_path / "run")
  rc = state_ppo.main(["--task", "drawer-close", "--total-steps", "64", *TINY, "--out", out])
  assert rc == 0
  with open(os.path.join(out, "metrics.csv")) as f:
    rows = list(csv.DictReader(f))
  assert len(rows) == 2
  for col in (
    "iteration",
    "env_steps",
    "seed",
    "episode_return",
    "success_rate",
    "entropy",
    "approx_kl",
    "value_loss",
    "policy_loss",
    "steps_per_s",
    *(f"mean_action_{i}" for i in range(4)),
  ):
    assert col in rows[0], col
  for r in rows:
    assert float(r["episodes"]) == 4 and float(r["episode_length"]) == 8
    for col in ("value_loss", "policy_loss", "approx_kl", "entropy", "episode_return"):
      assert math.isfinite(float(r[col])), (col, r[col])
    assert 0.0 <= float(r["success_rate"]) <= 1.0
  assert [int(r["env_steps"]) for r in rows] == [32, 64]
  # initial entropy of a 4-D Gaussian with log_std 0
  assert abs(float(rows[0]["entropy"]) - 4 * (0.5 + 0.5 * math.log(2 * math.pi))) < 0.05
  paths = plot.plot_learning_curves(
    [out], str(tmp_path / "plots"), metrics=("success_rate", "episode_return")
  )
  assert paths and all(os.path.exists(p) for p in paths)


def test_reward_version_v1_trains_on_v1_reward_and_rejects_other_tasks(tmp_path, capsys):
  """v3's rewards are in [0, 10]; v1's hammer reward is negative before a grasp (its reach term
  is minus the hand's distance to the hammer), so short random episodes return < 0 under v1."""
  returns = {}
  for version in ("v3", "v1"):
    out = str(tmp_path / version)
    argv = ["--task", "hammer", "--total-steps", "32", *TINY, "--reward-version", version]
    assert state_ppo.main(argv + ["--out", out]) == 0
    with open(os.path.join(out, "metrics.csv")) as f:
      returns[version] = [float(r["episode_return"]) for r in csv.DictReader(f)]
    with open(os.path.join(out, "config.json")) as f:
      assert json.load(f)["config"]["reward_version"] == version
  assert all(r >= 0 for r in returns["v3"]) and all(r < 0 for r in returns["v1"]), returns
  for bad, msg in (
    (["--task", "window-open", "--reward-version", "v1"], "no v1 reward"),
    (["--reward-version", "v2"], "reward_version"),
  ):
    with pytest.raises(SystemExit) as e:
      state_ppo.parse_args(bad + ["--out", str(tmp_path / "bad")])
    assert e.value.code == 2 and msg in capsys.readouterr().err


@pytest.mark.parametrize("centre_only", [False, True])
def test_cli_fused_heads_standardized_train_and_bad_combination_fails(
  tmp_path, centre_only, capsys
):
  # heads=fused: the pixel agent's head shape (L2-normalised trunk -> networks.ActorCritic),
  # with the heads' input standardised (or only centred) by running statistics
  out = str(tmp_path / "run")
  fused = ["--heads", "fused", "--latent-dim", "8", "--standardize-fused"]
  extra = ["--center-fused-only"] if centre_only else ["--stagger-episodes"]
  argv = ["--task", "drawer-close", "--total-steps", "64", *TINY, *fused, *extra]
  rc = state_ppo.main(argv + ["--out", out])
  assert rc == 0
  with open(os.path.join(out, "config.json")) as f:
    cfg = json.load(f)["config"]
  assert cfg["center_fused_only"] is centre_only and cfg["stagger_episodes"] is not centre_only
  with open(os.path.join(out, "metrics.csv")) as f:
    rows = list(csv.DictReader(f))
  assert len(rows) == 2
  for r in rows:
    # staggered or not, only full 8-step episodes are reported
    assert float(r["episodes"]) == 0 or float(r["episode_length"]) == 8
    assert 0.0 <= float(r["fused_spread"]) <= 1.0
    for col in ("value_loss", "policy_loss", "approx_kl", "entropy", "std_0"):
      assert math.isfinite(float(r[col])), (col, r[col])
  for argv, message in (
    (["--standardize-fused"], "heads='fused'"),
    (["--heads", "fused", "--center-fused-only"], "needs standardize_fused"),
  ):
    with pytest.raises(SystemExit) as e:
      state_ppo.main(["--task", "drawer-close", *argv, "--out", str(tmp_path / "x")])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_recompute_advantages_is_one_epoch_at_a_time_from_the_current_critic():
  # --recompute-advantages with 2 epochs == 2 one-epoch updates, the second on GAE from the
  # critic the first left (one minibatch, so the epochs' shuffles do not matter; no KL stop)
  T, N, D, A = 8, 4, 5, 4
  kw = dict(num_envs=N, num_steps=T, minibatch_size=T * N, hidden=16, target_kl=0.0)
  once = state_ppo.make_learner(state_ppo.StatePPOConfig(epochs=1, **kw), D, A)
  twice = state_ppo.make_learner(
    state_ppo.StatePPOConfig(epochs=2, recompute_advantages=True, **kw), D, A
  )
  stale = state_ppo.make_learner(state_ppo.StatePPOConfig(epochs=2, **kw), D, A)
  rng = np.random.default_rng(0)
  params, opt = once["init"](jax.random.PRNGKey(0))
  obs = jnp.asarray(rng.normal(size=(T, N, D)), jnp.float32)
  last_obs = jnp.asarray(rng.normal(size=(N, D)), jnp.float32)
  values = lambda p: once["value"](p, obs.reshape(T * N, D)).reshape(T, N)
  traj = {
    "obs": obs,
    "action": jnp.asarray(rng.normal(size=(T, N, A)), jnp.float32),
    "log_prob": jnp.asarray(rng.normal(size=(T, N)), jnp.float32),
    "reward": jnp.asarray(rng.normal(size=(T, N)), jnp.float32),
    "done": jnp.asarray(rng.random((T, N)) < 0.1, jnp.float32),
    "value": values(params),
  }
  key = jax.random.PRNGKey(1)
  p1, o1, _ = once["learn"](params, opt, traj, last_obs, key)
  p2, _, _ = once["learn"](p1, o1, {**traj, "value": values(p1)}, last_obs, key)
  got, _, _ = twice["learn"](params, opt, traj, last_obs, key)
  for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(p2)):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
  # and it is not what the default (advantages fixed for the whole update) does
  fixed, _, _ = stale["learn"](params, opt, traj, last_obs, key)
  assert (
    max(
      float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(fixed))
    )
    > 1e-5
  )


def test_success_window_counts_episodes_of_the_last_window_only():
  w = state_ppo.SuccessWindow(window=300)
  assert math.isnan(w.rate()) and not w.reached(0.0)
  w.add(100, successes=0.0, episodes=4)
  w.add(200, successes=3.0, episodes=4)
  assert w.rate() == 3 / 8 and not w.reached(0.1)  # the window is not full yet
  w.add(300, successes=0.0, episodes=0)
  assert w.rate() == 3 / 8 and w.reached(0.375) and not w.reached(0.376)
  w.add(400, successes=4.0, episodes=4)  # (100, 400]: the first row drops out
  assert w.rate() == 7 / 8


class _AlwaysSucceeds(state_ppo.NativeVecEnv):
  """A stand-in vec env whose every step reports success (episodes of episode_length)."""

  def __init__(self, task, num_envs, seed=0, episode_length=200, stagger=False):
    self.n, self.episode_length, self.stagger = num_envs, episode_length, stagger
    self.rng = np.random.default_rng(seed)
    self.steps = np.zeros(num_envs, np.int64)
    self.first_offset = np.zeros(num_envs, np.int64)

  def reset(self):
    self.steps[:] = 0
    return self.rng.normal(size=(self.n, 39))

  def step(self, action):
    self.steps += 1
    done = (self.steps >= self.episode_length).astype(np.float64)
    self.steps[done > 0] = 0
    return self.rng.normal(size=(self.n, 39)), np.ones(self.n), done, np.ones(self.n)


def test_stop_at_success_ends_the_run_once_a_full_window_reaches_it(tmp_path, monkeypatch):
  monkeypatch.setattr(state_ppo, "NativeVecEnv", _AlwaysSucceeds)
  out = str(tmp_path / "run")
  base = [
    "--task",
    "drawer-close",
    "--num-envs",
    "2",
    "--num-steps",
    "8",
    "--minibatch-size",
    "16",
    "--episode-length",
    "4",
    "--hidden",
    "16",
    "--total-steps",
    "160",
  ]
  assert (
    state_ppo.main(base + ["--stop-at-success", "0.9", "--success-window", "48", "--out", out]) == 0
  )
  with open(os.path.join(out, "metrics.csv")) as f:
    rows = list(csv.DictReader(f))
  # every episode succeeds, so the run stops at the first full 48-step window: 3 iterations
  assert [int(r["env_steps"]) for r in rows] == [16, 32, 48]
  assert float(rows[-1]["window_success"]) == 1.0
  full = str(tmp_path / "full")
  assert state_ppo.main(base + ["--out", full]) == 0
  with open(os.path.join(full, "metrics.csv")) as f:
    assert len(list(csv.DictReader(f))) == 10


def test_resume_continues_from_the_checkpoint_with_the_saved_config(tmp_path, capsys):
  out = str(tmp_path / "run")
  argv = [
    "--task",
    "drawer-close",
    "--num-envs",
    "2",
    "--num-steps",
    "8",
    "--minibatch-size",
    "16",
    "--episode-length",
    "4",
    "--hidden",
    "16",
    "--heads",
    "fused",
    "--latent-dim",
    "8",
    "--standardize-fused",
    "--checkpoint-every",
    "1",
    "--out",
    out,
  ]
  assert state_ppo.main(argv + ["--total-steps", "32"]) == 0
  with open(os.path.join(out, "metrics.csv")) as f:
    first = list(csv.DictReader(f))
  assert state_ppo.main(["--out", out, "--resume", "--total-steps", "64"]) == 0
  with open(os.path.join(out, "metrics.csv")) as f:
    rows = list(csv.DictReader(f))
  assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4]
  assert [int(r["env_steps"]) for r in rows] == [16, 32, 48, 64]
  assert rows[:2] == first  # the kept rows are the run's own
  # the learner went on from the checkpoint: its policy std is not back at the initial 1.0
  assert float(rows[2]["std_0"]) != 1.0
  with open(os.path.join(out, "config.json")) as f:
    assert json.load(f)["config"]["total_steps"] == 64
  with pytest.raises(SystemExit):
    state_ppo.main(["--out", out, "--resume", "--num-envs", "4"])
  assert "only total_steps may change" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    state_ppo.main(["--out", str(tmp_path / "none"), "--resume"])
  assert "no checkpoint.msgpack" in capsys.readouterr().err


def test_interrupt_mid_rollout_checkpoints_the_last_whole_iteration(tmp_path, monkeypatch):
  class Interrupted(_AlwaysSucceeds):
    calls = 0

    def step(self, action):
      Interrupted.calls += 1
      if Interrupted.calls == 8 * 2 + 3:  # 3 steps into the third 8-step rollout
        raise KeyboardInterrupt
      return super().step(action)

  monkeypatch.setattr(state_ppo, "NativeVecEnv", Interrupted)
  out = str(tmp_path / "run")
  assert (
    state_ppo.main(
      [
        "--task",
        "drawer-close",
        "--num-envs",
        "2",
        "--num-steps",
        "8",
        "--minibatch-size",
        "16",
        "--episode-length",
        "4",
        "--hidden",
        "16",
        "--total-steps",
        "160",
        "--checkpoint-every",
        "5",
        "--out",
        out,
      ]
    )
    == 0
  )
  _, host = state_ppo.load_checkpoint(os.path.join(out, state_ppo.CHECKPOINT), {})
  assert (host["iteration"], host["env_steps"]) == (2, 32)
  with open(os.path.join(out, "metrics.csv")) as f:
    assert [int(r["iteration"]) for r in csv.DictReader(f)] == [1, 2]
