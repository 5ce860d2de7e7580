"""SAC's losses (Haarnoja et al. 2018, in DrQ's form): pure functions of arrays.

Shapes: ``B`` batch, ``A`` action size. ``alpha = exp(log_alpha)`` is the entropy temperature.
"""

from __future__ import annotations

import math
from typing import Tuple

import jax
import jax.numpy as jnp

from mfsc_jax import losses


def tanh_gaussian_sample(key, mean, log_std) -> Tuple[jax.Array, jax.Array]:
  """``a = tanh(u)``, ``u ~ N(mean, exp(log_std)^2)`` (reparameterised) -> ``(a (B, A),
  log pi(a) (B,))`` with the change of variables ``log pi(a) = log N(u) - sum log(1 -
  tanh(u)^2)``, the correction written ``2 (log 2 - u - softplus(-2u))`` (stable in float32)."""
  u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
  return jnp.tanh(u), tanh_gaussian_log_prob(mean, log_std, u)


def tanh_gaussian_log_prob(mean, log_std, u) -> jax.Array:
  """``log pi(tanh(u))`` (B,) of pre-tanh samples ``u (B, A)``."""
  correction = 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))
  return losses.gaussian_log_prob(mean, log_std, u) - jnp.sum(correction, axis=-1)


def critic_target(reward, discount, next_q1, next_q2, next_log_prob, alpha) -> jax.Array:
  """``y = r + discount (min(Q1', Q2') - alpha log pi(a'|s'))`` (B,), no gradient;
  ``discount = gamma (1 - terminal)``; ``Q'`` from the target critic at ``a' ~ pi(s')``."""
  soft_v = jnp.minimum(next_q1, next_q2) - alpha * next_log_prob
  return jax.lax.stop_gradient(reward + discount * soft_v)


def critic_loss(q1, q2, target) -> jax.Array:
  """``mean (Q1 - y)^2 + mean (Q2 - y)^2`` (DrQ's sum of the two MSEs)."""
  target = jax.lax.stop_gradient(target)
  return jnp.mean(jnp.square(q1 - target)) + jnp.mean(jnp.square(q2 - target))


def actor_loss(log_prob, q1, q2, alpha) -> jax.Array:
  """``mean(alpha log pi(a|s) - min(Q1, Q2)(s, a))`` with ``a ~ pi(s)`` reparameterised;
  alpha is a constant here."""
  return jnp.mean(jax.lax.stop_gradient(alpha) * log_prob - jnp.minimum(q1, q2))


def temperature_loss(log_alpha, log_prob, target_entropy: float) -> jax.Array:
  """``mean(alpha (-log pi(a|s) - target_entropy))`` with ``log pi`` a constant: lowers alpha
  while the policy's entropy exceeds the target, raises it below (DrQ's form, gradient
  through ``alpha = exp(log_alpha)``)."""
  entropy = -jax.lax.stop_gradient(log_prob)
  return jnp.mean(jnp.exp(log_alpha) * (entropy - target_entropy))


def soft_update(target, online, tau: float):
  """``tau online + (1 - tau) target`` leaf by leaf."""
  return jax.tree.map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)
