"""Meta-World's reward shaping helpers (``metaworld/utils/reward_utils.py``) in jax.numpy.

Same formulas as metaworld 3.0.0 (which took them from dm_control), written for jit/vmap:
no Python branches on data. Differences, all at points where metaworld raises instead:

* ``margin`` may be traced: ``margin == 0`` selects the step function with ``jnp.where`` and the
  division uses a guarded margin (no inf/nan, also not in gradients of the selected branch).
  metaworld raises for ``margin < 0``; here a negative margin is used as is (the sigmoids are
  even in ``d`` except ``linear``, so this equals using ``|margin|`` for the others).
* ``bounds`` may be arrays; ``lower > upper`` is only checked when both are Python numbers.
* ``hamacher_product`` does not check that its inputs lie in [0, 1].

``value_at_margin`` / ``value_at_1`` and ``sigmoid`` are static Python values and are validated
like metaworld does (at trace time), but only where the sigmoid is actually reachable, i.e. not
for ``margin`` that is a Python ``0`` (``inverse_tolerance`` passes ``value_at_margin=0``, which
metaworld only accepts with ``margin == 0`` or the cosine/linear/quadratic sigmoids).
"""

from __future__ import annotations

import math
from typing import Literal, get_args

import jax.numpy as jnp

DEFAULT_VALUE_AT_MARGIN = 0.1

SigmoidType = Literal[
  "gaussian",
  "hyperbolic",
  "long_tail",
  "reciprocal",
  "cosine",
  "linear",
  "quadratic",
  "tanh_squared",
]
SIGMOIDS = get_args(SigmoidType)


def _check_value_at_1(value_at_1: float, sigmoid: str) -> None:
  if sigmoid not in SIGMOIDS:
    raise ValueError(f"Unknown sigmoid type {sigmoid!r}.")
  if sigmoid in ("cosine", "linear", "quadratic"):
    if not 0 <= value_at_1 < 1:
      raise ValueError(f"`value_at_1` must be nonnegative and smaller than 1, got {value_at_1}.")
  elif not 0 < value_at_1 < 1:
    raise ValueError(f"`value_at_1` must be strictly between 0 and 1, got {value_at_1}.")


def sigmoids(x, value_at_1: float, sigmoid: SigmoidType):
  """Maps ``x`` to (0, 1]: 1 at ``x == 0`` and ``value_at_1`` at ``|x| == 1``."""
  _check_value_at_1(value_at_1, sigmoid)
  x = jnp.asarray(x)
  if not jnp.issubdtype(x.dtype, jnp.floating):
    x = x.astype(jnp.float32)
  if sigmoid == "gaussian":
    scale = math.sqrt(-2.0 * math.log(value_at_1))
    return jnp.exp(-0.5 * (x * scale) ** 2)
  if sigmoid == "hyperbolic":
    scale = math.acosh(1.0 / value_at_1)
    return 1.0 / jnp.cosh(x * scale)
  if sigmoid == "long_tail":
    scale = math.sqrt(1.0 / value_at_1 - 1.0)
    return 1.0 / ((x * scale) ** 2 + 1.0)
  if sigmoid == "reciprocal":
    scale = 1.0 / value_at_1 - 1.0
    return 1.0 / (jnp.abs(x) * scale + 1.0)
  if sigmoid == "cosine":
    scale = math.acos(2.0 * value_at_1 - 1.0) / math.pi
    sx = x * scale
    return jnp.where(jnp.abs(sx) < 1.0, (1.0 + jnp.cos(math.pi * sx)) / 2.0, 0.0)
  if sigmoid == "linear":
    scale = 1.0 - value_at_1
    sx = x * scale
    return jnp.where(jnp.abs(sx) < 1.0, 1.0 - sx, 0.0)
  if sigmoid == "quadratic":
    scale = math.sqrt(1.0 - value_at_1)
    sx = x * scale
    return jnp.where(jnp.abs(sx) < 1.0, 1.0 - sx**2, 0.0)
  # tanh_squared
  scale = math.atanh(math.sqrt(1.0 - value_at_1))
  return 1.0 - jnp.tanh(x * scale) ** 2


def _is_python_zero(v) -> bool:
  return isinstance(v, (int, float)) and not isinstance(v, bool) and v == 0


def tolerance(
  x,
  bounds=(0.0, 0.0),
  margin=0.0,
  sigmoid: SigmoidType = "gaussian",
  value_at_margin: float = DEFAULT_VALUE_AT_MARGIN,
):
  """1 where ``lower <= x <= upper``, else ``sigmoid(distance_to_bounds / margin)``.

  ``margin == 0`` (possibly traced): 0 outside the bounds.
  """
  lower, upper = bounds
  if isinstance(lower, (int, float)) and isinstance(upper, (int, float)) and lower > upper:
    raise ValueError("Lower bound must be <= upper bound.")
  x = jnp.asarray(x)
  if not jnp.issubdtype(x.dtype, jnp.floating):
    x = x.astype(jnp.float32)
  in_bounds = jnp.logical_and(lower <= x, x <= upper)
  if _is_python_zero(margin):
    return jnp.where(in_bounds, 1.0, 0.0).astype(x.dtype)
  margin = jnp.asarray(margin, dtype=x.dtype)
  zero_margin = margin == 0
  safe_margin = jnp.where(zero_margin, jnp.ones_like(margin), margin)
  d = jnp.where(x < lower, lower - x, x - upper) / safe_margin
  outside = jnp.where(zero_margin, 0.0, sigmoids(d, value_at_margin, sigmoid))
  return jnp.where(in_bounds, 1.0, outside).astype(x.dtype)


def inverse_tolerance(x, bounds=(0.0, 0.0), margin=0.0, sigmoid: SigmoidType = "reciprocal"):
  """``1 - tolerance(x, bounds, margin, sigmoid, value_at_margin=0)``: 0 inside the bounds."""
  return 1.0 - tolerance(x, bounds=bounds, margin=margin, sigmoid=sigmoid, value_at_margin=0)


def rect_prism_tolerance(curr, zero, one):
  """Product of per-axis fractions ``(curr - zero) / (one - zero)`` inside the box spanned by
  ``zero`` and ``one`` (either corner order per axis, inclusive); 1.0 outside it.

  A degenerate axis (``one == zero``, where metaworld would divide by zero) contributes
  ``curr - zero == 0`` over a guarded denominator of 1, i.e. a factor 0.
  """
  curr, zero, one = jnp.asarray(curr), jnp.asarray(zero), jnp.asarray(one)
  lo = jnp.minimum(zero, one)
  hi = jnp.maximum(zero, one)
  in_prism = jnp.all((lo <= curr) & (curr <= hi))
  diff = one - zero
  safe = jnp.where(diff == 0, jnp.ones_like(diff), diff)
  scale = jnp.prod((curr - zero) / safe)
  return jnp.where(in_prism, scale, 1.0)


def hamacher_product(a, b):
  """Hamacher t-norm ``ab / (a + b - ab)``; 0 where the denominator is not positive."""
  a = jnp.asarray(a)
  b = jnp.asarray(b)
  denom = a + b - a * b
  pos = denom > 0
  safe = jnp.where(pos, denom, jnp.ones_like(denom))
  return jnp.where(pos, (a * b) / safe, 0.0)
