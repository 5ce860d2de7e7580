"""experiments.fused_spread and mfsc_jax.evaluate's spread of features along the encoder."""
from __future__ import annotations

import csv
import os

import jax
import numpy as np

from experiments import fused_spread
from mfsc_jax import evaluate as ev
from mfsc_jax import networks, ppo


def test_unit_spread_is_the_mean_pairwise_cosine_distance():
  rng = np.random.default_rng(0)
  x = rng.normal(size=(40, 7)) + np.array([3.0] + [0.0] * 6)      # a common direction
  u = x / np.linalg.norm(x, axis=1, keepdims=True)
  pairwise = np.mean(1.0 - u @ u.T)                                # over all (i, j), i = j too
  assert np.isclose(ev.unit_spread(x), pairwise, rtol=1e-10)
  assert np.isclose(ev.unit_spread(5.0 * x), pairwise, rtol=1e-10)  # lengths do not count
  assert abs(ev.unit_spread(np.tile(x[:1], (9, 1)))) < 1e-12         # one direction: 0
  assert np.isclose(ev.unit_spread(np.concatenate([np.eye(7), -np.eye(7)])), 1.0)


def test_run_rows_match_the_encoder_computed_stage_by_stage(trained_run, tmp_path):
  # The CLI on a trained run: one row per seed; each stage checked against the encoder's
  # modules applied by hand to the same observations (same policy, same key).
  assert fused_spread.main([trained_run, "--worlds", "2", "--steps", "3", "--out",
                            str(tmp_path)]) == 0
  with open(tmp_path / "fused_spread.csv") as f:
    rows = list(csv.DictReader(f))
  config, params, _ = ev.load_run(trained_run)
  assert [int(r["seed"]) for r in rows] == list(range(config.num_seeds))
  env = ev.make_eval_env(config, 2)
  for r in rows:
    p = jax.tree.map(lambda x: x[int(r["seed"])], params)
    pix, prop = ev.collect_observations(p, config, env, 3, jax.random.PRNGKey(0),
                                        deterministic=False)
    pix, prop = pix.reshape((-1,) + pix.shape[2:]), prop.reshape((-1,) + prop.shape[2:])
    assert int(r["observations"]) == pix.shape[0] == 6
    x, m = ev.network_input(config, pix)
    views = networks.ViewEncoder(ppo.encoder_config(config).view).apply(
        {"params": p["params"]["encoder"]["view_encoder"]}, networks.scale_pixels(x))
    _, _, _, out = ev.policy_outputs(ev.agent_of(p, config), config, p, pix, prop)
    views = np.asarray(views)
    # transition: each member's predictions for the policy's sampled actions (PRNGKey(0)),
    # mean over all pairs of 1 - cos, written out pairwise here; then the mean over members.
    mean, log_std, _ = ev.agent_of(p, config).apply(p, out.fused, method=ppo.Agent.policy)
    action = mean + jax.numpy.exp(log_std) * jax.random.normal(jax.random.PRNGKey(0), mean.shape)
    preds = networks.DynamicsEnsemble(num_members=config.dyn_members).apply(
        {"params": p["params"]["dynamics_model"]}, out.fused, action)
    pairwise = []
    for pk in np.asarray(preds, np.float64):
      u = pk / np.linalg.norm(pk, axis=1, keepdims=True)
      pairwise.append(np.mean(1.0 - u @ u.T))
    want = {"views": ev.unit_spread(views.reshape(-1, views.shape[-1])),
            "per_view": np.mean([ev.unit_spread(views[:, i]) for i in range(views.shape[1])]),
            "state_token": ev.unit_spread(out.tokens[:, 0]), "fused": ev.unit_spread(out.fused),
            "transition": np.mean(pairwise)}
    for k, v in want.items():
      assert np.isclose(float(r[k]), v, rtol=1e-4, atol=1e-6), (k, r[k], v)
      assert 0.0 <= float(r[k]) <= 1.0 + 1e-6


def test_fresh_inits_and_bad_arguments(trained_run, capsys):
  assert fused_spread.main(["--env", "toy/reach", "--preset", "tiny", "--inits", "2",
                            "--worlds", "2", "--steps", "2", "--set", "image_size=16",
                            "--set", "crop_size=16", "--set", "mask_grid=4"]) == 0
  table = [l for l in capsys.readouterr().out.splitlines() if l.startswith("| toy/reach")]
  assert len(table) == 2 and all("tiny init" in l for l in table)
  assert fused_spread.main([]) == 2                                     # neither
  assert fused_spread.main([trained_run, "--task", "window-open"]) == 2  # both
  assert fused_spread.main([trained_run, "--seeds", "5"]) == 2           # no such seed
  assert "out of range" in capsys.readouterr().err
  assert fused_spread.main([os.path.join(trained_run, "missing")]) == 2
