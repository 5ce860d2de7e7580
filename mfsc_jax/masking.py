"""Multiview-based "cube" masking and the augmentations of the masked branch.

All functions are pure and jittable (``batch``, ``grid``, ``ratio``, ``num_views`` are static).

Patch -> pixel mapping (``apply_patch_mask``): pixel row ``y`` of an ``H``-row image belongs to
patch row ``(y * G) // H`` (columns likewise with ``W``). When ``G`` divides ``H`` this is the
usual tiling with patch size ``H // G`` (9 pixels for a 108 crop and G = 12); otherwise the
``H`` rows are split into ``G`` contiguous bands of ``floor(H/G)`` or ``ceil(H/G)`` rows (e.g.
64 px, G = 12: bands of 5 or 6 rows), so every pixel belongs to exactly one patch and no
remainder is left unmasked.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def num_masked(grid: int = 12, ratio: float = 0.8) -> int:
  """Patches masked per sample: ``round(ratio * grid * grid)`` (Python rounding)."""
  return int(round(ratio * grid * grid))


def cube_mask(
  key: jax.Array, batch: int, grid: int = 12, ratio: float = 0.8, per_sample: bool = True
) -> jax.Array:
  """Random patch masks with exactly ``round(ratio * grid**2)`` masked patches per sample.

  Args:
    key: PRNG key.
    batch: ``B``.
    grid: ``G``, patches per side.
    ratio: fraction of patches masked.
    per_sample: True = an independent mask per sample; False = one mask shared by the whole
      batch (the released code).

  Returns:
    bool ``(B, G, G)``, True = masked. The same spatial mask is meant for every view of a
    sample ("cube depth" = number of views), see :func:`apply_patch_mask`.
  """
  n = num_masked(grid, ratio)
  rows = batch if per_sample else 1
  noise = jax.random.uniform(key, (rows, grid * grid))
  ranks = jnp.argsort(jnp.argsort(noise, axis=-1), axis=-1)  # a random permutation per row
  mask = (ranks < n).reshape(rows, grid, grid)
  return jnp.broadcast_to(mask, (batch, grid, grid))


def patch_to_pixel_mask(mask: jax.Array, height: int, width: int) -> jax.Array:
  """``(B, G, G)`` patch mask -> ``(B, H, W)`` pixel mask (mapping in the module docstring)."""
  g_h, g_w = mask.shape[-2], mask.shape[-1]
  rows = (jnp.arange(height) * g_h) // height
  cols = (jnp.arange(width) * g_w) // width
  return mask[..., rows, :][..., :, cols]


def apply_patch_mask(pixels: jax.Array, mask: jax.Array, fill: float = 0.0) -> jax.Array:
  """Sets masked patches to ``fill`` (0 = mid-grey on the [-1, 1] scale).

  Args:
    pixels: float ``(B, V, H, W, C)`` in [-1, 1] (scale uint8 first, e.g.
      ``networks.scale_pixels``).
    mask: bool ``(B, G, G)``, True = masked; the same spatial mask is applied to every view
      and channel of a sample.
    fill: value of masked pixels.

  Returns:
    ``(B, V, H, W, C)``, same dtype as ``pixels``.
  """
  if not jnp.issubdtype(pixels.dtype, jnp.floating):
    raise TypeError("apply_patch_mask expects float pixels in [-1, 1]; scale uint8 first")
  pix = patch_to_pixel_mask(mask, pixels.shape[-3], pixels.shape[-2])  # (B, H, W)
  pix = pix[:, None, :, :, None]
  return jnp.where(pix, jnp.asarray(fill, pixels.dtype), pixels)


def intensity_factors(
  key: jax.Array, batch: int, ndim: int, scale: float = 0.05, clip: float = 2.0, dtype=jnp.float32
) -> jax.Array:
  """``1 + scale * clip(N(0, 1), -clip, clip)``, one factor per sample: ``(batch, 1, ...)``
  with ``ndim`` axes, to multiply a ``(batch, ...)`` array."""
  noise = jax.random.normal(key, (batch,) + (1,) * (ndim - 1), dtype=dtype)
  return 1.0 + scale * jnp.clip(noise, -clip, clip)


def intensity_augment(
  key: jax.Array, x: jax.Array, scale: float = 0.05, clip: float = 2.0
) -> jax.Array:
  """``x * (1 + scale * clip(N(0, 1), -clip, clip))`` with one factor per sample (axis 0)."""
  return x * intensity_factors(key, x.shape[0], x.ndim, scale, clip, x.dtype)


def view_dropout(key: jax.Array, batch: int, num_views: int, p: float) -> jax.Array:
  """Random missing views: bool ``(B, V)``, True = present.

  Each view is dropped independently with probability ``p``; a sample whose views would all
  be dropped keeps one view chosen uniformly at random, so no sample loses every view.
  """
  k_drop, k_keep = jax.random.split(key)
  present = jax.random.uniform(k_drop, (batch, num_views)) >= p
  keep = jax.random.randint(k_keep, (batch,), 0, num_views)
  rescue = jax.nn.one_hot(keep, num_views, dtype=bool)
  all_missing = ~jnp.any(present, axis=-1, keepdims=True)
  return jnp.where(all_missing, rescue, present)


def drop_one_view(key: jax.Array, batch: int, num_views: int) -> jax.Array:
  """Test-time missing view: exactly one view per sample, uniform at random, is absent.

  Returns bool ``(B, V)``, True = present.
  """
  missing = jax.random.randint(key, (batch,), 0, num_views)
  return ~jax.nn.one_hot(missing, num_views, dtype=bool)


def sometimes_one_view_missing(key: jax.Array, batch: int, num_views: int, p: float) -> jax.Array:
  """Acting with a view missing (``TrainConfig.act_view_dropout``): each sample, with
  probability ``p``, loses one view drawn uniformly (:func:`drop_one_view`), else keeps all.

  Returns bool ``(B, V)``, True = present.
  """
  k_which, k_when = jax.random.split(key)
  dropped = drop_one_view(k_which, batch, num_views)
  when = jax.random.uniform(k_when, (batch, 1)) < p
  return jnp.where(when, dropped, True)
