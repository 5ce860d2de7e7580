"""Running reward normalisation by the std of the discounted return (pure functions).

The scheme of OpenAI baselines' ``VecNormalize`` (used by Keypoint3D / MFSC), per step::

  ret     = ret * gamma + r              # per-env running discounted return
  rms.update(ret)                        # running mean/var over all envs' returns so far
  r_norm  = clip(r / sqrt(rms.var + 1e-8), -10, 10)   # scaled, NOT mean-centred
  ret     = where(done, 0, ret)          # the return restarts after an episode ends

``rms.update`` is the parallel-variance (Chan et al.) update of gym/baselines'
``RunningMeanStd`` with the batch of ``B`` per-env returns: mean 0, var 1, count 1e-4 at
start; ``batch_var`` is the population variance (``np.var``). State is float32 (the count is
exact up to 2^24 samples and only weakly affects the estimate beyond).
"""

from __future__ import annotations

from typing import Optional, Tuple

import jax
import jax.numpy as jnp
from flax import struct

EPSILON = 1e-8
COUNT_INIT = 1e-4
CLIP = 10.0


@struct.dataclass
class RewardNormState:
  """Running statistics of the discounted return.

  Attributes:
    mean: () running mean of the discounted returns (only used for the variance update).
    var: () running variance.
    count: () number of return samples seen (starts at 1e-4).
    returns: (B,) per-env discounted return of the current episode.
  """

  mean: jax.Array
  var: jax.Array
  count: jax.Array
  returns: jax.Array


def init_reward_norm(num_envs: int) -> RewardNormState:
  """Fresh statistics for ``num_envs`` parallel envs."""
  mean, var, count = init_moments()
  return RewardNormState(
    mean=mean, var=var, count=count, returns=jnp.zeros((num_envs,), jnp.float32)
  )


def init_moments(shape: Tuple[int, ...] = ()) -> Tuple[jax.Array, jax.Array, jax.Array]:
  """``(mean 0, var 1, count 1e-4)`` float32 running moments of features of ``shape``."""
  return (
    jnp.zeros(shape, jnp.float32),
    jnp.ones(shape, jnp.float32),
    jnp.full((), COUNT_INIT, jnp.float32),
  )


def standardize(
  x: jax.Array, mean: jax.Array, var: jax.Array, clip: float = CLIP, epsilon: float = EPSILON
) -> jax.Array:
  """``clip((x - mean) / sqrt(var + eps), -clip, clip)``: features standardised by running
  moments (observations, the fused state), unlike rewards, which are only scaled."""
  return jnp.clip((x - mean) / jnp.sqrt(var + epsilon), -clip, clip)


def update_moments(mean, var, count, x, axis_name=None):
  """Parallel mean/variance update with the samples ``x (B, ...)``, reduced over axis 0 (so
  ``(B,)`` returns give scalars, ``(B, D)`` observations per-feature moments); with
  ``axis_name``: the samples of all devices along that mapped axis, ``x`` being this device's
  equal share. Returns ``(mean, var, count)``."""
  if axis_name is None:
    b_mean = jnp.mean(x, axis=0)
    b_var = jnp.var(x, axis=0)
    b_count = jnp.asarray(x.shape[0], jnp.float32)
  else:
    b_mean = jax.lax.pmean(jnp.mean(x, axis=0), axis_name)
    b_var = jax.lax.pmean(jnp.mean(jnp.square(x - b_mean), axis=0), axis_name)
    b_count = jnp.asarray(x.shape[0], jnp.float32) * jax.lax.psum(1, axis_name)
  delta = b_mean - mean
  tot = count + b_count
  new_mean = mean + delta * b_count / tot
  m2 = var * count + b_var * b_count + jnp.square(delta) * count * b_count / tot
  return new_mean, m2 / tot, tot


def normalize_rewards(
  state: RewardNormState, rewards: jax.Array, clip: float = CLIP, epsilon: float = EPSILON
) -> jax.Array:
  """``clip(rewards / sqrt(var + eps), -clip, clip)`` with the current statistics (no update)."""
  return jnp.clip(rewards / jnp.sqrt(state.var + epsilon), -clip, clip)


def update_reward_norm(
  state: RewardNormState,
  rewards: jax.Array,
  dones: jax.Array,
  gamma: float = 0.99,
  clip: float = CLIP,
  epsilon: float = EPSILON,
  axis_name: Optional[str] = None,
) -> Tuple[RewardNormState, jax.Array]:
  """One env step: update the statistics with this step's returns, then normalise.

  ``axis_name``: data-parallel envs; batch moments over all devices' envs along that axis.

  Args:
    state: current statistics.
    rewards: ``(B,)`` raw rewards of the step.
    dones: ``(B,)`` 1 where the episode ended at this step (termination or time limit);
      the discounted return restarts there (after being used for this step's update).
    gamma: discount of the running return.

  Returns:
    ``(new_state, normalised rewards (B,))``.
  """
  rewards = rewards.astype(jnp.float32)
  returns = state.returns * gamma + rewards
  mean, var, count = update_moments(state.mean, state.var, state.count, returns, axis_name)
  new = RewardNormState(
    mean=mean, var=var, count=count, returns=jnp.where(dones.astype(bool), 0.0, returns)
  )
  return new, normalize_rewards(new, rewards, clip, epsilon)


def update_reward_norm_rollout(
  state: RewardNormState,
  rewards: jax.Array,
  dones: jax.Array,
  gamma: float = 0.99,
  clip: float = CLIP,
  epsilon: float = EPSILON,
) -> Tuple[RewardNormState, jax.Array]:
  """:func:`update_reward_norm` over a ``(T, B)`` rollout in time order (``lax.scan``).

  Each step is normalised with the statistics updated up to and including that step, exactly
  as if the steps had been processed online. Returns ``(new_state, normalised (T, B))``.
  """

  def step(s, xs):
    r, d = xs
    return update_reward_norm(s, r, d, gamma, clip, epsilon)

  return jax.lax.scan(step, state, (rewards, dones))
