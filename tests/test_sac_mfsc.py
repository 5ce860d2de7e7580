"""One MFSC-SAC update (4 frame-stack views of one camera, fused by attention) on a ring of
random frames: every part of the agent is trained, L_fus, L_rec and L_dyn are computed on the
critic's encoder, and the target critic holds the encoder and Q heads only.

The update alone is compiled (not a whole chunk): MFSC's graph is the suite's costliest here.
"""

import jax
import jax.numpy as jnp
import numpy as np

from mfsc_jax import normalize, replay, sac_config, sac_training
from mfsc_jax.sac_networks import make_agent

A, STEPS = 2, 12


def _changed(a, b):
  return any(
    not np.array_equal(np.asarray(x), np.asarray(y))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))
  )


def _ring(cfg, key):
  e, h = cfg.num_envs, cfg.image_size
  frames = jax.random.randint(key, (STEPS, e, h, h, 3), 0, 256).astype(jnp.uint8)

  def step(r, t):
    r = replay.add_frame(r, frames[t], jnp.full((e,), t, jnp.int32))
    a = jnp.tanh(jnp.sin(t + jnp.arange(e * A, dtype=jnp.float32))).reshape(e, A)
    return replay.add_step(r, a, -jnp.abs(a[:, 0]), jnp.zeros((e,)), jnp.zeros((e,))), None

  r0 = replay.init(e, cfg.slots_per_world, h, h, A)
  return jax.jit(lambda r: jax.lax.scan(step, r, jnp.arange(STEPS))[0])(r0)


def test_mfsc_update_trains_every_part():
  cfg = sac_config.SACConfig(**sac_config.PRESETS["tiny"])
  assert cfg.algo == "mfsc" and cfg.views == 4 and cfg.frame_stack == 3
  agent = make_agent(cfg, A)
  tx = sac_training.make_optimizers(cfg)
  k_param, k_ring, k_update = jax.random.split(jax.random.PRNGKey(0), 3)
  obs = jnp.zeros((1, cfg.views, cfg.image_size, cfg.image_size, 3 * cfg.frame_stack), jnp.uint8)
  params = agent.init(k_param, obs, None, jnp.zeros((1, A)))
  ln = sac_training.init_learner(cfg, agent, tx, params)
  rp = _ring(cfg, k_ring)
  norm = normalize.init_reward_norm(cfg.num_envs)
  update = sac_training.make_update(cfg, agent, tx, A)
  new, m = jax.jit(
    lambda ln, rp: update(ln, rp, replay.cdf(replay.valid(rp, cfg.history)), norm, k_update, 0)
  )(ln, rp)
  for name in ("loss_fus", "loss_rec", "loss_dyn", "critic_loss", "actor_loss", "alpha"):
    assert np.isfinite(float(m[name])), name
  before, after = params["params"], new.params["params"]
  assert set(after) == {"encoder", "q", "actor", "predictor", "dynamics_model"}
  for name in after:  # u = 0: the critic, actor, temperature, target and representation steps
    assert _changed(before[name], after[name]), name
  assert "block0" in after["encoder"]["fusion"]  # the views are fused by attention
  assert set(new.target["params"]) == {"encoder", "q"}
  assert _changed(ln.target, new.target) and float(new.log_alpha) != float(ln.log_alpha)
