"""mfsc_jax.losses against plain numpy references."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfsc_jax import losses as L


def _unit(rng, *shape):
  x = rng.normal(size=shape)
  return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def _huber(x, delta):
  return 0.5 * x * x if abs(x) <= delta else delta * (abs(x) - 0.5 * delta)


def _cos(a, b):
  return float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))


def test_cosine_distance_matrix():
  z = _unit(np.random.default_rng(0), 7, 16)
  g = np.asarray(L.cosine_distance_matrix(jnp.asarray(z)))
  ref = np.array([[1 - _cos(a, b) for b in z] for a in z])
  np.testing.assert_allclose(g, ref, atol=1e-5)
  np.testing.assert_allclose(np.diag(g), 0.0, atol=1e-5)


@pytest.mark.parametrize(
  "gamma,delta,c_r,c_t", [(0.99, 1.0, None, None), (0.9, 0.05, None, None), (0.99, 1.0, 0.5, 0.3)]
)
def test_bisimulation_loss_matches_double_loop(gamma, delta, c_r, c_t):
  rng = np.random.default_rng(1)
  b = 9
  z, nxt = _unit(rng, b, 16), _unit(rng, b, 16)
  r = (rng.normal(size=b) * 30).astype(np.float32)  # large rewards: exercise both Huber branches
  cr = 1 - gamma if c_r is None else c_r
  ct = gamma if c_t is None else c_t
  total = 0.0
  for i in range(b):
    for j in range(b):
      target = cr * abs(r[i] - r[j]) + ct * (1 - _cos(nxt[i], nxt[j]))
      total += _huber((1 - _cos(z[i], z[j])) - target, delta)
  ref = total / (b * b)
  got = jax.jit(L.bisimulation_loss, static_argnames=("gamma", "delta", "c_r", "c_t"))(
    jnp.asarray(z), jnp.asarray(r), jnp.asarray(nxt), gamma=gamma, delta=delta, c_r=c_r, c_t=c_t
  )
  np.testing.assert_allclose(float(got), ref, rtol=1e-5, atol=1e-6)


def test_bisimulation_gradients_stop_at_target():
  rng = np.random.default_rng(2)
  z, nxt = jnp.asarray(_unit(rng, 6, 8)), jnp.asarray(_unit(rng, 6, 8))
  r = jnp.asarray(rng.normal(size=6), jnp.float32)
  gz, gr, gn = jax.grad(L.bisimulation_loss, argnums=(0, 1, 2))(z, r, nxt)
  assert np.all(np.asarray(gr) == 0.0) and np.all(np.asarray(gn) == 0.0)
  assert np.any(np.asarray(gz) != 0.0)


def test_latent_reconstruction_loss():
  rng = np.random.default_rng(3)
  pred = rng.normal(size=(4, 5, 8)).astype(np.float32) * 3
  target = rng.normal(size=(4, 5, 8)).astype(np.float32)
  ref = 1 - np.mean([[_cos(pred[i, t], target[i, t]) for t in range(5)] for i in range(4)])
  got = L.latent_reconstruction_loss(jnp.asarray(pred), jnp.asarray(target))
  np.testing.assert_allclose(float(got), ref, rtol=1e-5)
  np.testing.assert_allclose(float(L.latent_reconstruction_loss(pred, 2 * pred)), 0.0, atol=1e-6)
  gp, gt = jax.grad(L.latent_reconstruction_loss, argnums=(0, 1))(
    jnp.asarray(pred), jnp.asarray(target)
  )
  assert np.all(np.asarray(gt) == 0.0) and np.any(np.asarray(gp) != 0.0)


def test_dynamics_loss():
  rng = np.random.default_rng(4)
  pred = _unit(rng, 5, 6, 8)
  target = rng.normal(size=(6, 8)).astype(np.float32)
  ref = np.mean([[1 - _cos(pred[k, i], target[i]) for i in range(6)] for k in range(5)])
  got = L.dynamics_loss(jnp.asarray(pred), jnp.asarray(target))
  np.testing.assert_allclose(float(got), ref, rtol=1e-5)
  gp, gt = jax.grad(L.dynamics_loss, argnums=(0, 1))(jnp.asarray(pred), jnp.asarray(target))
  assert np.all(np.asarray(gt) == 0.0) and np.any(np.asarray(gp) != 0.0)


def test_gaussian_log_prob_and_entropy():
  rng = np.random.default_rng(5)
  mean = rng.normal(size=(7, 3)).astype(np.float32)
  log_std = rng.normal(size=(3,)).astype(np.float32) * 0.5
  act = rng.normal(size=(7, 3)).astype(np.float32)
  std = np.exp(log_std)
  ref = np.sum(-0.5 * ((act - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi), -1)
  np.testing.assert_allclose(L.gaussian_log_prob(mean, log_std, act), ref, rtol=1e-5, atol=1e-5)
  ent = np.asarray(L.gaussian_entropy(log_std, (7,)))
  assert ent.shape == (7,)
  np.testing.assert_allclose(ent, np.sum(0.5 * np.log(2 * np.pi * np.e * std**2)), rtol=1e-5)
  assert L.gaussian_entropy(jnp.zeros(4)).shape == ()
  np.testing.assert_allclose(
    float(L.gaussian_entropy(jnp.zeros(4))), 4 * 0.5 * math.log(2 * math.pi * math.e), rtol=1e-6
  )


def _ppo_ref(lp, olp, adv, v, vt, ent, clip_eps, vc, ec, norm):
  if norm:
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
  ratio = np.exp(lp - olp)
  pl = -np.mean(np.minimum(ratio * adv, np.clip(ratio, 1 - clip_eps, 1 + clip_eps) * adv))
  vl = np.mean((v - vt) ** 2)
  e = np.mean(ent)
  return (
    pl + vc * vl - ec * e,
    pl,
    vl,
    e,
    np.mean((ratio - 1) - np.log(ratio)),
    np.mean(np.abs(ratio - 1) > clip_eps),
  )


@pytest.mark.parametrize("norm,ec", [(True, 0.0), (False, 0.01)])
def test_ppo_loss_matches_numpy(norm, ec):
  rng = np.random.default_rng(6)
  n = 64
  lp = rng.normal(size=n).astype(np.float32)
  olp = (lp + rng.normal(size=n) * 0.3).astype(np.float32)
  adv = (rng.normal(size=n) * 2 + 0.5).astype(np.float32)
  v, vt = rng.normal(size=(2, n)).astype(np.float32)
  ent = rng.normal(size=n).astype(np.float32)
  loss, m = jax.jit(
    L.ppo_loss, static_argnames=("clip_eps", "value_coef", "entropy_coef", "normalize_advantages")
  )(
    lp,
    olp,
    adv,
    v,
    vt,
    ent,
    clip_eps=0.2,
    value_coef=0.5,
    entropy_coef=ec,
    normalize_advantages=norm,
  )
  ref = _ppo_ref(lp, olp, adv, v, vt, ent, 0.2, 0.5, ec, norm)
  got = (loss, m["policy_loss"], m["value_loss"], m["entropy"], m["approx_kl"], m["clip_fraction"])
  np.testing.assert_allclose(
    np.array(got, np.float64), np.array(ref, np.float64), rtol=2e-5, atol=1e-6
  )
  assert 0 < float(m["clip_fraction"]) < 1 and float(m["approx_kl"]) > 0
  # gradients flow to log_prob and value only
  g = jax.grad(lambda *a: L.ppo_loss(*a)[0], argnums=(0, 1, 2, 3, 4))(lp, olp, adv, v, vt, ent)
  assert np.any(np.asarray(g[0]) != 0) and np.any(np.asarray(g[3]) != 0)
  for i in (1, 2, 4):
    assert np.all(np.asarray(g[i]) == 0)


def _gae_ref(r, v, d, tr, last, gamma, lam):
  t_len, b = r.shape
  adv = np.zeros((t_len, b))
  for j in range(b):
    acc = 0.0
    for t in reversed(range(t_len)):
      nv = last[j] if t == t_len - 1 else v[t + 1, j]
      if tr[t, j]:  # time limit: no successor available -> no signal from this step
        acc = 0.0
      elif d[t, j]:  # true termination: bootstrap 0, do not carry the next episode
        acc = r[t, j] - v[t, j]
      else:
        acc = r[t, j] + gamma * nv - v[t, j] + gamma * lam * acc
      adv[t, j] = acc
  return adv, adv + v


@pytest.mark.parametrize("with_truncation", [False, True])
def test_gae_matches_numpy_loop(with_truncation):
  rng = np.random.default_rng(7)
  t_len, b = 23, 5
  r = rng.normal(size=(t_len, b)).astype(np.float32)
  v = rng.normal(size=(t_len, b)).astype(np.float32)
  last = rng.normal(size=b).astype(np.float32)
  d = (rng.uniform(size=(t_len, b)) < 0.15).astype(np.float32)
  d[-1, 0] = 1.0  # a done on the last step
  tr = np.zeros_like(d)
  if with_truncation:
    tr = d * (rng.uniform(size=d.shape) < 0.5)
    d[7, 1] = tr[7, 1] = 1.0  # explicit truncations, incl. the last step
    d[-1, 2] = tr[-1, 2] = 1.0
  adv, ret = jax.jit(L.gae, static_argnames=("gamma", "lam"))(
    r, v, d, tr, last, gamma=0.99, lam=0.95
  )
  ref_adv, ref_ret = _gae_ref(r, v, d, tr, last, 0.99, 0.95)
  np.testing.assert_allclose(adv, ref_adv, rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(ret, ref_ret, rtol=1e-4, atol=1e-5)
  if with_truncation:
    assert np.all(np.asarray(adv)[tr > 0] == 0.0)
    np.testing.assert_array_equal(np.asarray(ret)[tr > 0], v[tr > 0])


def test_gae_no_dones_is_discounted_lambda_return():
  # lam = 1, no dones: returns are the discounted sum of rewards bootstrapped by last_value
  r = np.ones((4, 1), np.float32)
  v = np.zeros((4, 1), np.float32)
  z = np.zeros((4, 1), np.float32)
  _, ret = L.gae(r, v, z, z, np.array([10.0], np.float32), gamma=0.5, lam=1.0)
  np.testing.assert_allclose(
    np.asarray(ret)[:, 0],
    [
      1 + 0.5 + 0.25 + 0.125 + 10 * 0.0625,
      1 + 0.5 + 0.25 + 10 * 0.125,
      1 + 0.5 + 10 * 0.25,
      1 + 10 * 0.5,
    ],
  )
