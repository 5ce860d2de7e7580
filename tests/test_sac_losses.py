"""SAC's losses against a numpy statement of the equations (Haarnoja et al. 2018; DrQ's form)."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from mfsc_jax import sac_losses


def _np_log_normal(mean, log_std, u):
  return np.sum(
    -0.5 * ((u - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi), axis=-1
  )


def _np_tanh_log_prob(mean, log_std, u):
  # change of variables a = tanh(u): log pi(a) = log N(u) - sum log(1 - tanh(u)^2)
  return _np_log_normal(mean, log_std, u) - np.sum(np.log(1.0 - np.tanh(u) ** 2), axis=-1)


def _rng():
  return np.random.default_rng(0)


def test_tanh_gaussian_log_prob_and_sample():
  r = _rng()
  mean = r.normal(size=(64, 3)).astype(np.float32)
  log_std = r.uniform(-1.5, 0.5, size=(64, 3)).astype(np.float32)
  u = (mean + np.exp(log_std) * r.normal(size=(64, 3))).astype(np.float32)
  got = jax.jit(sac_losses.tanh_gaussian_log_prob)(mean, log_std, u)
  np.testing.assert_allclose(got, _np_tanh_log_prob(mean, log_std, u), rtol=1e-4, atol=1e-4)
  a, logp = jax.jit(sac_losses.tanh_gaussian_sample)(jax.random.PRNGKey(1), mean, log_std)
  assert a.shape == (64, 3) and np.all(np.abs(a) < 1)
  pre = np.arctanh(np.clip(np.asarray(a, np.float64), -1 + 1e-7, 1 - 1e-7))
  np.testing.assert_allclose(logp, _np_tanh_log_prob(mean, log_std, pre), rtol=2e-3, atol=2e-3)


def test_critic_target_and_loss():
  r = _rng()
  b = 32
  reward, nq1, nq2, nlogp, q1, q2 = (r.normal(size=b).astype(np.float32) for _ in range(6))
  terminal = (r.uniform(size=b) < 0.3).astype(np.float32)
  gamma, alpha = 0.99, 0.1
  y_np = reward + gamma * (1 - terminal) * (np.minimum(nq1, nq2) - alpha * nlogp)
  y = sac_losses.critic_target(reward, gamma * (1 - terminal), nq1, nq2, nlogp, alpha)
  np.testing.assert_allclose(y, y_np, rtol=1e-5, atol=1e-6)
  loss = sac_losses.critic_loss(q1, q2, y)
  np.testing.assert_allclose(loss, np.mean((q1 - y_np) ** 2) + np.mean((q2 - y_np) ** 2), 1e-5)
  # the target is a constant: the gradient reaches Q1 / Q2 only, 2 (Q_i - y) / B
  g = jax.grad(lambda a, t: sac_losses.critic_loss(a, q2, t), argnums=(0, 1))(q1, y)
  np.testing.assert_allclose(g[0], 2 * (q1 - y_np) / b, rtol=1e-5, atol=1e-6)
  assert np.all(np.asarray(g[1]) == 0)


def test_actor_and_temperature_losses():
  r = _rng()
  b = 16
  logp, q1, q2 = (r.normal(size=b).astype(np.float32) for _ in range(3))
  log_alpha, target_entropy = np.float32(math.log(0.1)), -3.0
  alpha = float(np.exp(log_alpha))
  np.testing.assert_allclose(
    sac_losses.actor_loss(logp, q1, q2, alpha),
    np.mean(alpha * logp - np.minimum(q1, q2)),
    rtol=1e-5,
  )
  # alpha is a constant in the actor's loss
  assert float(jax.grad(lambda a: sac_losses.actor_loss(logp, q1, q2, a))(alpha)) == 0.0
  t_loss = sac_losses.temperature_loss(log_alpha, logp, target_entropy)
  np.testing.assert_allclose(t_loss, np.mean(alpha * (-logp - target_entropy)), rtol=1e-5)
  # d/dlog_alpha = alpha mean(-logp - target): alpha falls while entropy exceeds the target
  g = jax.grad(sac_losses.temperature_loss)(log_alpha, logp, target_entropy)
  np.testing.assert_allclose(g, alpha * np.mean(-logp - target_entropy), rtol=1e-5)
  g_logp = jax.grad(lambda lp: sac_losses.temperature_loss(log_alpha, lp, target_entropy))(logp)
  assert np.all(np.asarray(g_logp) == 0)


def test_soft_update():
  t = {"w": jnp.ones((3,)), "b": jnp.zeros(())}
  o = {"w": jnp.full((3,), 3.0), "b": jnp.ones(())}
  new = sac_losses.soft_update(t, o, 0.01)
  np.testing.assert_allclose(new["w"], 0.99 * 1 + 0.01 * 3, rtol=1e-6)
  np.testing.assert_allclose(new["b"], 0.01, rtol=1e-6)
