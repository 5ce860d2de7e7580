"""MFSC-SAC's chunk on toy/reach (one camera, 4 frame-stack views): every part of the agent is
trained, L_fus, L_rec and L_dyn are computed on the critic's encoder, the target critic holds
the encoder and Q heads."""

import jax
import numpy as np

import envs
from mfsc_jax import sac, sac_config


def _changed(a, b):
  return any(
    not np.array_equal(np.asarray(x), np.asarray(y))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))
  )


def test_mfsc_chunk_trains_the_critic_encoder():
  cfg = sac_config.SACConfig(**sac_config.PRESETS["tiny"])  # algo mfsc, one chunk of updates
  assert cfg.algo == "mfsc" and cfg.views == 4 and cfg.frame_stack == 3
  env = envs.make(cfg.env, **sac_config.env_options(cfg))
  trainer = sac.make_train(cfg, env)
  state = trainer.init(jax.random.PRNGKey(0))
  before = jax.tree.map(np.asarray, state.learner.params["params"])
  state, m = trainer.train_chunk(state)
  after = state.learner.params["params"]
  for name in ("loss_fus", "loss_rec", "loss_dyn", "critic_loss", "actor_loss", "alpha"):
    assert np.all(np.isfinite(np.asarray(m[name]))), name
  assert float(m["updates"][0]) == cfg.updates_per_chunk
  assert set(after) == {"encoder", "q", "actor", "predictor", "dynamics_model"}
  for name in ("encoder", "predictor", "dynamics_model", "q", "actor"):
    assert _changed(before[name], after[name]), name
  # the encoder's fusion transformer is trained (4 views fused by attention)
  assert "fusion" in after["encoder"] and "block0" in after["encoder"]["fusion"]
  # the target critic follows the critic's encoder and heads only
  assert set(state.learner.target["params"]) == {"encoder", "q"}
