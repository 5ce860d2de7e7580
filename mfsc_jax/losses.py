"""MFSC and PPO losses: pure functions of arrays (jit / vmap / grad friendly).

Shapes: ``B`` batch, ``d`` latent, ``K`` dynamics members, ``T`` tokens or time steps,
``A`` action size.
"""

from __future__ import annotations

import math
from typing import Dict, Optional, Tuple

import jax
import jax.numpy as jnp

_EPS = 1e-12


def _normalize(x: jax.Array) -> jax.Array:
  return x * jax.lax.rsqrt(jnp.sum(jnp.square(x), axis=-1, keepdims=True) + _EPS)


def _cosine(a: jax.Array, b: jax.Array) -> jax.Array:
  """Cosine similarity along the last axis (both sides normalised here)."""
  return jnp.sum(_normalize(a) * _normalize(b), axis=-1)


def huber(x: jax.Array, delta: float = 1.0) -> jax.Array:
  """Elementwise Huber: ``0.5 x^2`` if ``|x| <= delta`` else ``delta (|x| - 0.5 delta)``.

  With ``delta = 1`` this equals PyTorch's ``smooth_l1_loss`` (beta 1) used by the released code.
  """
  a = jnp.abs(x)
  return jnp.where(a <= delta, 0.5 * jnp.square(x), delta * (a - 0.5 * delta))


def cosine_distance_matrix(z: jax.Array, other: Optional[jax.Array] = None) -> jax.Array:
  """``G`` for all pairs: ``z (B, d)`` with L2-normalised rows -> ``1 - z z^T`` ``(B, B)``;
  with ``other (C, d)``: ``1 - z other^T`` ``(B, C)``."""
  return 1.0 - z @ (z if other is None else other).T


def bisimulation_loss(
  z: jax.Array,
  rewards: jax.Array,
  next_pred: jax.Array,
  gamma: float = 0.99,
  delta: float = 1.0,
  c_r: Optional[float] = None,
  c_t: Optional[float] = None,
  columns=None,
) -> jax.Array:
  """Fusion (bisimulation) loss L_fus over all ``B x B`` pairs of a minibatch.

  ``columns=(z, rewards, next_pred)`` of the WHOLE minibatch (data-parallel: the arguments
  are one device's rows, ``columns`` all-gathered): the mean is over local rows x all columns.

  ``target_ij = c_r |r_i - r_j| + c_t G(next_pred_i, next_pred_j)`` (the whole target under
  ``stop_gradient``), ``L = mean_ij Huber_delta(G(z_i, z_j) - target_ij)``, ``G = 1 - cos``.

  Args:
    z: ``(B, d)`` L2-normalised fused states (online, gradients flow).
    rewards: ``(B,)`` (normalised) rewards.
    next_pred: ``(B, d)`` L2-normalised predicted next latents ``P(z_i, a_i)`` of one randomly
      chosen dynamics member.
    gamma: discount; defaults ``c_r = 1 - gamma``, ``c_t = gamma``.
    delta: Huber threshold.
    c_r, c_t: overrides of the reward / transition weights.

  Returns:
    scalar loss (the diagonal pairs are included in the mean; they contribute ~0).
  """
  c_r = 1.0 - gamma if c_r is None else c_r
  c_t = gamma if c_t is None else c_t
  zc, rc, nc = (None, rewards, None) if columns is None else columns
  r, rc = rewards.astype(z.dtype), rc.astype(z.dtype)
  target = c_r * jnp.abs(r[:, None] - rc[None, :]) + c_t * cosine_distance_matrix(next_pred, nc)
  target = jax.lax.stop_gradient(target)
  return jnp.mean(huber(cosine_distance_matrix(z, zc) - target, delta))


def latent_reconstruction_loss(pred: jax.Array, target: jax.Array) -> jax.Array:
  """L_rec = 1 - mean cosine over all tokens (and batch); ``target`` is stop-gradient.

  Args:
    pred: ``(B, T, d)`` prediction-head outputs of the masked branch (any norm).
    target: ``(B, T, d)`` encoder tokens of the unmasked observation (any norm).
  """
  return 1.0 - jnp.mean(_cosine(pred, jax.lax.stop_gradient(target)))


def dynamics_loss(pred: jax.Array, target_next: jax.Array) -> jax.Array:
  """L_dyn = mean over members (and batch) of ``1 - cos(pred_k, stopgrad target_next)``.

  Args:
    pred: ``(K, B, d)`` ensemble predictions from ``(z_t, a_t)``.
    target_next: ``(B, d)`` fused state of the next observation.
  """
  return 1.0 - jnp.mean(_cosine(pred, jax.lax.stop_gradient(target_next)[None]))


# --------------------------------------------------------------------------- policy


def gaussian_sample(key: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
  """An action ``mean + exp(log_std) * N(0, 1)`` of ``mean``'s shape ``(..., A)`` (unclipped)."""
  return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
  """Diagonal Gaussian log-density summed over the last (action) axis: ``(..., A) -> (...)``.

  ``log_std`` broadcasts against ``mean`` (state-independent ``(A,)`` is fine).
  """
  z = (action - mean) * jnp.exp(-log_std)
  return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * math.log(2.0 * math.pi), axis=-1)


def gaussian_entropy(log_std: jax.Array, batch_shape: Tuple[int, ...] = ()) -> jax.Array:
  """Entropy of a diagonal Gaussian, ``sum_A (0.5 + 0.5 log 2 pi + log_std)``.

  ``log_std (..., A)``; the result is broadcast to ``batch_shape`` (e.g. ``(B,)``).
  """
  ent = jnp.sum(0.5 + 0.5 * math.log(2.0 * math.pi) + log_std, axis=-1)
  return jnp.broadcast_to(ent, jnp.broadcast_shapes(tuple(batch_shape), ent.shape))


def ppo_loss(
  log_prob: jax.Array,
  old_log_prob: jax.Array,
  advantages: jax.Array,
  value: jax.Array,
  value_target: jax.Array,
  entropy: jax.Array,
  clip_eps: float = 0.2,
  value_coef: float = 0.5,
  entropy_coef: float = 0.0,
  normalize_advantages: bool = True,
) -> Tuple[jax.Array, Dict[str, jax.Array]]:
  """Clipped-surrogate PPO loss.

  ``ratio = exp(log_prob - old_log_prob)``;
  ``policy_loss = -mean(min(ratio A, clip(ratio, 1 +- clip_eps) A))`` with ``A`` standardised
  over the minibatch (``(A - mean) / (std + 1e-8)``) when ``normalize_advantages``;
  ``value_loss = mean((value - value_target)^2)`` (no 1/2, no value clipping);
  ``loss = policy_loss + value_coef * value_loss - entropy_coef * mean(entropy)``.

  Args: all ``(B,)`` (``entropy`` may be a scalar); ``old_log_prob``, ``advantages`` and
    ``value_target`` are treated as constants (stop_gradient).

  Returns:
    ``(loss, metrics)`` with metrics ``policy_loss``, ``value_loss``, ``entropy``,
    ``approx_kl`` (mean of ``(r - 1) - log r``, Schulman's k3 estimator of KL(old || new)),
    ``clip_fraction`` (fraction with ``|r - 1| > clip_eps``).
  """
  old_log_prob = jax.lax.stop_gradient(old_log_prob)
  adv = jax.lax.stop_gradient(advantages)
  value_target = jax.lax.stop_gradient(value_target)
  if normalize_advantages:
    adv = (adv - jnp.mean(adv)) / (jnp.std(adv) + 1e-8)
  log_ratio = log_prob - old_log_prob
  ratio = jnp.exp(log_ratio)
  surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * adv)
  policy_loss = -jnp.mean(surrogate)
  value_loss = jnp.mean(jnp.square(value - value_target))
  ent = jnp.mean(entropy)
  loss = policy_loss + value_coef * value_loss - entropy_coef * ent
  metrics = {
    "policy_loss": policy_loss,
    "value_loss": value_loss,
    "entropy": ent,
    "approx_kl": jax.lax.stop_gradient(jnp.mean((ratio - 1.0) - log_ratio)),
    "clip_fraction": jax.lax.stop_gradient(
      jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(ratio.dtype))
    ),
  }
  return loss, metrics


def gae(
  rewards: jax.Array,
  values: jax.Array,
  dones: jax.Array,
  truncations: jax.Array,
  last_value: jax.Array,
  gamma: float = 0.99,
  lam: float = 0.95,
) -> Tuple[jax.Array, jax.Array]:
  """Generalised advantage estimation over a rollout with auto-reset envs.

  Conventions (those of ``envs``): at step ``t``, ``values[t] = V(s_t)``, the action gives
  ``rewards[t]``; ``dones[t] = 1`` if the episode ended at that step (termination OR time
  limit) and ``truncations[t] = 1`` if it ended by the time limit only. After a done, the next
  observation is the NEW episode's first, so ``values[t+1]`` (or ``last_value``, the value of
  the observation after the last step) belongs to another episode and is never bootstrapped
  across ``dones[t] = 1``.

  Exactly (``next_v[t] = values[t+1]``, ``next_v[T-1] = last_value``)::

    delta[t] = (rewards[t] + gamma * (1 - dones[t]) * next_v[t] - values[t]) * (1 - trunc[t])
    adv[t]   = delta[t] + gamma * lam * (1 - dones[t]) * adv[t+1],    adv[T] = 0
    returns  = adv + values

  A truncated step (time limit): its true successor observation is not available (the state
  holds the reset), so, like Brax, its TD error is zeroed: ``adv[t] = 0`` and its value target
  is ``values[t]`` (the step contributes no policy/value signal); the step before it still
  bootstraps from ``V(s_t)`` of the truncated step, which is in the same episode. A true
  termination bootstraps with 0. The Meta-World paper setting (time limit treated as
  terminal) is ``truncations = 0``.

  Args:
    rewards, values, dones, truncations: ``(T, B)``.
    last_value: ``(B,)``.
    gamma, lam: discount and GAE lambda.

  Returns:
    ``(advantages (T, B), returns (T, B))``, both stop-gradient.
  """
  dtype = values.dtype
  dones = dones.astype(dtype)
  trunc = truncations.astype(dtype)
  not_done = 1.0 - dones
  next_v = jnp.concatenate([values[1:], last_value[None].astype(dtype)], axis=0)
  deltas = (rewards.astype(dtype) + gamma * not_done * next_v - values) * (1.0 - trunc)

  def step(acc, xs):
    delta, nd = xs
    acc = delta + gamma * lam * nd * acc
    return acc, acc

  _, adv = jax.lax.scan(
    step, jnp.zeros_like(last_value, dtype=dtype), (deltas, not_done), reverse=True
  )
  adv = jax.lax.stop_gradient(adv)
  return adv, jax.lax.stop_gradient(adv + values)
