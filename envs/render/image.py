"""Pure image helpers on batched multi-view pixels ``(B, V, H, W, C)`` (jittable)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["center_crop", "crop_at", "crop_offsets", "random_crop", "stack_frames"]


def center_crop(x: jax.Array, size: int) -> jax.Array:
  """Centre ``size`` x ``size`` crop of ``x`` (B, V, H, W, C); offset (H - size) // 2."""
  h, w = x.shape[-3], x.shape[-2]
  if size > h or size > w:
    raise ValueError(f"crop {size} larger than image {h}x{w}")
  top, left = (h - size) // 2, (w - size) // 2
  return x[..., top : top + size, left : left + size, :]


def crop_offsets(
  key: jax.Array, batch: int, views: int, height: int, width: int, size: int
) -> jax.Array:
  """Random crop offsets (top, left), int32 ``(batch, views, 2)``, each uniform in
  ``0 .. H - size`` (inclusive), independent for every (b, v)."""
  if size > height or size > width:
    raise ValueError(f"crop {size} larger than image {height}x{width}")
  kt, kl = jax.random.split(key)
  top = jax.random.randint(kt, (batch, views), 0, height - size + 1)
  left = jax.random.randint(kl, (batch, views), 0, width - size + 1)
  return jnp.stack([top, left], -1).astype(jnp.int32)


def crop_at(x: jax.Array, offsets: jax.Array, size: int) -> jax.Array:
  """``size`` crops of ``x`` (B, V, H, W, C) at ``offsets`` (B, V, 2) (top, left)."""
  c = x.shape[-1]

  def crop_one(img, off):
    return jax.lax.dynamic_slice(img, (off[0], off[1], 0), (size, size, c))

  return jax.vmap(jax.vmap(crop_one))(x, offsets)


def random_crop(key: jax.Array, x: jax.Array, size: int, return_offsets: bool = False):
  """Random ``size`` crop with an independent offset per sample and per view
  (:func:`crop_offsets`). With ``return_offsets`` also returns them, int32 (B, V, 2)."""
  b, v, h, w, _ = x.shape
  offsets = crop_offsets(key, b, v, h, w, size)
  out = crop_at(x, offsets, size)
  return (out, offsets) if return_offsets else out


def stack_frames(prev: jax.Array, new: jax.Array, restart: jax.Array | None = None) -> jax.Array:
  """Frame stack in channels: drop the oldest frame of ``prev`` (B, ..., 3k), append ``new``
  (B, ..., 3); the newest frame is last in C. For k = 1 this returns ``new``.

  ``restart`` (B,) bool: worlds whose episode just began get a stack of k copies of ``new``
  instead (no frames from the previous episode).
  """
  if prev.shape[-1] % 3 or new.shape[-1] != 3:
    raise ValueError(f"expected 3-channel frames, got {prev.shape} and {new.shape}")
  new = new.astype(prev.dtype)
  stacked = jnp.concatenate([prev[..., 3:], new], axis=-1)
  if restart is None:
    return stacked
  fresh = jnp.tile(new, (1,) * (new.ndim - 1) + (prev.shape[-1] // 3,))
  return jnp.where(restart.reshape((-1,) + (1,) * (new.ndim - 1)), fresh, stacked)
