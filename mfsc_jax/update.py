"""The PPO update, independent of what is learnt: GAE, then epochs of minibatch steps with the
target-KL stop, all inside ``lax.scan`` (no Python control flow).

Used by the pixel learner (:mod:`mfsc_jax.learner`) and by the state-based diagnostic
(``experiments/state_ppo.py``). Shapes: ``T`` rollout steps, ``E`` worlds, ``N = T * E``
transitions, ``M`` minibatch size.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, Optional, Tuple

import jax
import jax.numpy as jnp

from mfsc_jax import losses


def advantages(
  reward,
  value,
  done,
  truncation,
  last_value,
  gamma: float,
  gae_lambda: float,
  bootstrap_truncation: bool = False,
):
  """GAE of one rollout: ``(T, E)`` rewards / values / dones / truncations and the value
  ``(E,)`` of the observation after it -> ``(advantages, value targets)``, both ``(T, E)``.

  Without ``bootstrap_truncation`` a time limit is treated as terminal (the paper's choice):
  the truncation flags are ignored."""
  if not bootstrap_truncation:
    truncation = jnp.zeros_like(truncation)
  return losses.gae(reward, value, done, truncation, last_value, gamma, gae_lambda)


def kl_limit(target_kl: Optional[float]):
  """The epoch mean approx-KL above which later epochs are skipped: 1.5 x ``target_kl``
  (None / 0: never)."""
  return 1.5 * target_kl if target_kl else jnp.inf


def where_active(active, new, old):
  """``new`` where the scalar bool ``active`` holds, else ``old`` (leaf by leaf)."""
  return jax.tree.map(lambda x, y: jnp.where(active, x, y), new, old)


def run_epochs(
  update_minibatch: Callable,
  learner: Any,
  key,
  *,
  epochs: int,
  num_samples: int,
  minibatch_size: int,
  target_kl: Optional[float],
  minibatch_keys: bool = True,
  prepare_epoch: Optional[Callable] = None,
) -> Tuple[Any, Dict[str, jax.Array]]:
  """``epochs`` passes over ``num_samples`` transitions in random minibatches of
  ``minibatch_size`` -> ``(learner, metrics)``.

  Args:
    update_minibatch: ``(learner, rows int (M,), key or None, epoch_data) -> (learner,
      metrics)``: one optimiser step on the transitions ``rows``; its metrics must hold
      ``approx_kl``.
    learner: the pytree that the steps update (params, optimiser state, ...).
    key: this update's PRNG key; epoch ``i`` uses ``split(key, epochs)[i]``.
    minibatch_keys: split each epoch's key into the permutation's and one key per minibatch
      (passed to ``update_minibatch``, e.g. for augmentation); False: the epoch key is the
      permutation's and ``update_minibatch`` gets None.
    prepare_epoch: ``learner -> epoch_data`` computed as each epoch starts (e.g. advantages
      from the current critic); None passes None.

  Target-KL early stop: once an epoch's mean ``approx_kl`` exceeds :func:`kl_limit`, later
  epochs still run but their updates are masked out. The returned metrics are the means over
  the epochs that updated, plus ``epochs`` (how many did).
  """
  num_minibatches = num_samples // minibatch_size
  limit = kl_limit(target_kl)

  def epoch_step(carry, k):
    learner, active = carry
    if minibatch_keys:
      k_perm, k_minibatches = jax.random.split(k)
    else:
      k_perm = k
    rows = jax.random.permutation(k_perm, num_samples).reshape(num_minibatches, minibatch_size)
    epoch_data = None if prepare_epoch is None else prepare_epoch(learner)

    def minibatch_step(carry, xs):
      learner, active = carry
      rows, k_minibatch = xs if minibatch_keys else (xs, None)
      new_learner, metrics = update_minibatch(learner, rows, k_minibatch, epoch_data)
      return (where_active(active, new_learner, learner), active), metrics

    xs = (rows, jax.random.split(k_minibatches, num_minibatches)) if minibatch_keys else rows
    (learner, active), metrics = jax.lax.scan(minibatch_step, (learner, active), xs)
    metrics = jax.tree.map(jnp.mean, metrics)
    metrics["active"] = active.astype(jnp.float32)
    active = active & (metrics["approx_kl"] <= limit)
    return (learner, active), metrics

  (learner, _), metrics = jax.lax.scan(
    epoch_step, (learner, jnp.ones((), bool)), jax.random.split(key, epochs)
  )
  weight = metrics.pop("active")
  metrics = jax.tree.map(lambda m: jnp.sum(m * weight) / jnp.maximum(jnp.sum(weight), 1.0), metrics)
  metrics["epochs"] = jnp.sum(weight)
  return learner, metrics
