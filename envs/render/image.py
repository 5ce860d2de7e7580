"""Pure image helpers on batched multi-view pixels ``(B, V, H, W, C)`` (jittable)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["center_crop", "random_crop", "stack_frames", "to_float"]


def center_crop(x: jax.Array, size: int) -> jax.Array:
    """Centre ``size`` x ``size`` crop of ``x`` (B, V, H, W, C); offset (H - size) // 2."""
    h, w = x.shape[-3], x.shape[-2]
    if size > h or size > w:
        raise ValueError(f"crop {size} larger than image {h}x{w}")
    top, left = (h - size) // 2, (w - size) // 2
    return x[..., top:top + size, left:left + size, :]


def random_crop(key: jax.Array, x: jax.Array, size: int, return_offsets: bool = False,
                rows=None):
    """Random ``size`` crop with an independent offset per sample and per view.

    Offsets (top, left) are uniform integers in ``0 .. H - size`` (inclusive), drawn
    independently for every (b, v). With ``return_offsets`` also returns them, int32 (B, V, 2).
    ``rows=(start, total)``: ``x`` is rows ``start..start+B`` of a batch of ``total`` (a
    device's shard of a minibatch); offsets are drawn for ``total`` rows and these taken.
    """
    b, v, h, w, c = x.shape
    if size > h or size > w:
        raise ValueError(f"crop {size} larger than image {h}x{w}")
    kt, kl = jax.random.split(key)
    n = b if rows is None else rows[1]
    top = jax.random.randint(kt, (n, v), 0, h - size + 1)
    left = jax.random.randint(kl, (n, v), 0, w - size + 1)
    if rows is not None:
        top = jax.lax.dynamic_slice_in_dim(top, rows[0], b, 0)
        left = jax.lax.dynamic_slice_in_dim(left, rows[0], b, 0)

    def crop_one(img, t, l):
        return jax.lax.dynamic_slice(img, (t, l, 0), (size, size, c))

    out = jax.vmap(jax.vmap(crop_one))(x, top, left)
    if return_offsets:
        return out, jnp.stack([top, left], -1).astype(jnp.int32)
    return out


def stack_frames(prev: jax.Array, new: jax.Array) -> jax.Array:
    """Frame stack in channels: drop the oldest frame of ``prev`` (B, V, H, W, 3k), append
    ``new`` (B, V, H, W, 3); the newest frame is last in C. For k = 1 this returns ``new``."""
    if prev.shape[-1] % 3 or new.shape[-1] != 3:
        raise ValueError(f"expected 3-channel frames, got {prev.shape} and {new.shape}")
    return jnp.concatenate([prev[..., 3:], new.astype(prev.dtype)], axis=-1)


def to_float(x: jax.Array) -> jax.Array:
    """uint8 [0, 255] -> float32 [-1, 1] (x / 127.5 - 1)."""
    return x.astype(jnp.float32) * (2.0 / 255.0) - 1.0
