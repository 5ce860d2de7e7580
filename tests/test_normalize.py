"""Reward normaliser against a numpy transcription of baselines' VecNormalize."""

import jax
import jax.numpy as jnp
import numpy as np

from mfsc_jax import normalize as R


class _NumpyRMS:
  def __init__(self):
    self.mean, self.var, self.count = 0.0, 1.0, 1e-4

  def update(self, x):
    bm, bv, bc = np.mean(x), np.var(x), x.shape[0]
    delta = bm - self.mean
    tot = self.count + bc
    m2 = self.var * self.count + bv * bc + delta**2 * self.count * bc / tot
    self.mean, self.var, self.count = self.mean + delta * bc / tot, m2 / tot, tot


def _numpy_reference(rewards, dones, gamma):
  rms = _NumpyRMS()
  ret = np.zeros(rewards.shape[1])
  out = []
  for r, d in zip(rewards.astype(np.float64), dones.astype(bool)):
    ret = ret * gamma + r
    rms.update(ret)
    out.append(np.clip(r / np.sqrt(rms.var + 1e-8), -10, 10))
    ret[d] = 0.0
  return np.stack(out), rms, ret


def _stream(seed, t_len=300, b=6):
  rng = np.random.default_rng(seed)
  rewards = (rng.normal(size=(t_len, b)) * 3 + 1).astype(np.float32)
  dones = (rng.uniform(size=(t_len, b)) < 0.03).astype(np.float32)
  dones[49::50] = 1.0  # fixed-length episodes on top of random ends
  return rewards, dones


def test_rollout_matches_numpy_reference():
  rewards, dones = _stream(0)
  ref, rms, ret = _numpy_reference(rewards, dones, 0.99)
  state = R.init_reward_norm(rewards.shape[1])
  # process the stream in three rollouts, as training does
  outs = []
  f = jax.jit(R.update_reward_norm_rollout, static_argnames="gamma")
  for sl in (slice(0, 100), slice(100, 200), slice(200, 300)):
    state, out = f(state, rewards[sl], dones[sl], gamma=0.99)
    outs.append(out)
  np.testing.assert_allclose(np.concatenate(outs), ref, rtol=2e-4, atol=1e-5)
  np.testing.assert_allclose(float(state.var), rms.var, rtol=2e-4)
  np.testing.assert_allclose(float(state.mean), rms.mean, rtol=2e-4, atol=1e-5)
  np.testing.assert_allclose(float(state.count), rms.count, rtol=1e-6)
  np.testing.assert_allclose(state.returns, ret, rtol=2e-4, atol=1e-4)


def test_step_equals_rollout_and_clip():
  rewards, dones = _stream(1, t_len=20, b=3)
  s1 = R.init_reward_norm(3)
  outs = []
  step = jax.jit(R.update_reward_norm)
  for r, d in zip(rewards, dones):
    s1, o = step(s1, r, d)
    outs.append(o)
  s2, out = R.update_reward_norm_rollout(R.init_reward_norm(3), rewards, dones)
  np.testing.assert_allclose(np.stack(outs), out, rtol=1e-5, atol=1e-6)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6), s1, s2)
  # not mean-centred: a constant positive reward stays positive
  s, out = R.update_reward_norm_rollout(
    R.init_reward_norm(2), jnp.ones((30, 2)), jnp.zeros((30, 2))
  )
  assert np.all(np.asarray(out) > 0)
  # clipping at +-10 with a tiny running std
  st = R.init_reward_norm(2).replace(var=jnp.asarray(1e-6, jnp.float32))
  np.testing.assert_allclose(R.normalize_rewards(st, jnp.array([5.0, -5.0])), [10.0, -10.0])


def test_init_state():
  s = R.init_reward_norm(4)
  assert s.returns.shape == (4,) and s.returns.dtype == jnp.float32
  assert float(s.var) == 1.0 and float(s.mean) == 0.0
  np.testing.assert_allclose(float(s.count), 1e-4)


def test_moments_per_feature_match_numpy_over_all_batches():
  # (B, D) samples (experiments.state_ppo's observations): per-feature running moments over
  # three batches equal numpy's mean / population variance of all 3B rows, up to the prior
  # (mean 0, var 1 at count 1e-4), which adds count * mean^2 / 48 ~ 5e-5 to the variance of
  # the feature at 5.0.
  rng = np.random.default_rng(0)
  xs = [rng.normal(loc=[0.0, 5.0, -2.0], scale=[1.0, 0.01, 3.0], size=(16, 3)) for _ in range(3)]
  stats = (jnp.zeros(3), jnp.ones(3), jnp.asarray(R.COUNT_INIT))
  for x in xs:
    stats = R.update_moments(*stats, jnp.asarray(x, jnp.float32))
  allx = np.concatenate(xs)
  np.testing.assert_allclose(stats[0], allx.mean(0), rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(stats[1], allx.var(0), rtol=1e-3, atol=1e-4)
  assert float(stats[2]) == np.float32(48 + R.COUNT_INIT)
