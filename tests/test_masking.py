"""Cube masking, patch application and augmentations (mfsc_jax.masking)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfsc_jax import masking as M

cube_mask = jax.jit(M.cube_mask, static_argnames=("batch", "grid", "ratio", "per_sample"))


@pytest.mark.parametrize("grid,ratio", [(12, 0.8), (12, 0.9), (12, 0.5), (4, 0.3)])
def test_cube_mask_exact_counts(grid, ratio):
  m = np.asarray(cube_mask(jax.random.PRNGKey(0), batch=16, grid=grid, ratio=ratio))
  assert m.shape == (16, grid, grid) and m.dtype == bool
  np.testing.assert_array_equal(m.sum(axis=(1, 2)), round(ratio * grid * grid))
  assert M.num_masked(12, 0.8) == 115


def test_cube_mask_per_sample_vs_shared():
  key = jax.random.PRNGKey(1)
  m = np.asarray(cube_mask(key, batch=8))
  assert len({row.tobytes() for row in m}) == 8  # samples differ
  s = np.asarray(cube_mask(key, batch=8, per_sample=False))
  assert all(np.array_equal(s[0], s[i]) for i in range(8))
  np.testing.assert_array_equal(s.sum(axis=(1, 2)), 115)
  # fixed key -> identical mask; another key -> another mask
  np.testing.assert_array_equal(m, cube_mask(key, batch=8))
  assert not np.array_equal(m, cube_mask(jax.random.PRNGKey(2), batch=8))


def test_cube_mask_is_roughly_uniform():
  m = np.asarray(cube_mask(jax.random.PRNGKey(3), batch=2000, grid=4, ratio=0.5))
  freq = m.mean(axis=0)
  np.testing.assert_allclose(freq, 0.5, atol=0.05)


@pytest.mark.parametrize("size", [108, 64, 50])
def test_apply_patch_mask_shared_across_views(size):
  b, v, c, g = 3, 3, 6, 12
  mask = cube_mask(jax.random.PRNGKey(4), batch=b, grid=g, ratio=0.8)
  x = jnp.asarray(np.random.default_rng(0).uniform(0.1, 1.0, (b, v, size, size, c)), jnp.float32)
  y = np.asarray(jax.jit(M.apply_patch_mask)(x, mask))
  assert y.shape == x.shape and y.dtype == x.dtype
  zero = y == 0.0
  # same spatial mask for every view and channel of a sample
  for i in range(b):
    for j in range(v):
      np.testing.assert_array_equal(zero[i, j], zero[i, 0])
    np.testing.assert_array_equal(zero[i, 0], zero[i, 0, :, :, :1].repeat(c, axis=-1))
  assert not np.array_equal(zero[0, 0], zero[1, 0])  # ... but differs across samples
  # unmasked pixels untouched
  np.testing.assert_array_equal(y[~zero], np.asarray(x)[~zero])
  # numpy reference of the documented mapping: row y -> patch (y * G) // H
  idx = (np.arange(size) * g) // size
  ref = np.asarray(mask)[:, idx][:, :, idx]
  np.testing.assert_array_equal(zero[:, 0, :, :, 0], ref)
  # every patch band is floor or ceil of size / G; masked fraction of pixels
  counts = np.bincount(idx, minlength=g)
  assert set(counts) <= {size // g, -(-size // g)}
  if size == 108:
    assert np.all(counts == 9)
    np.testing.assert_allclose(zero[:, 0, :, :, 0].mean(axis=(1, 2)), 115 / 144)


def test_apply_patch_mask_rejects_uint8():
  with pytest.raises(TypeError):
    M.apply_patch_mask(jnp.zeros((1, 1, 12, 12, 3), jnp.uint8), jnp.zeros((1, 12, 12), bool))


def test_intensity_augment():
  x = jnp.ones((64, 2, 4, 4, 3))
  aug = jax.jit(M.intensity_augment)
  y = np.asarray(aug(jax.random.PRNGKey(5), x))
  f = y[:, 0, 0, 0, 0]
  assert np.all(y == f[:, None, None, None, None])  # one factor per sample
  assert np.all(np.abs(f - 1.0) <= 0.1 + 1e-6) and np.std(f) > 0.01
  assert len(np.unique(f)) > 32
  np.testing.assert_array_equal(y, aug(jax.random.PRNGKey(5), x))  # fixed key


def test_view_dropout_never_all_missing():
  vd = jax.jit(M.view_dropout, static_argnames=("batch", "num_views"))
  present = np.asarray(vd(jax.random.PRNGKey(6), batch=4000, num_views=3, p=0.5))
  assert present.shape == (4000, 3) and present.dtype == bool
  assert np.all(present.any(axis=1))
  # rows that would have lost all views keep exactly one
  assert np.any(present.sum(axis=1) == 1)
  np.testing.assert_allclose(present.mean(), 1 - 0.5 + 0.5**3 / 3, atol=0.02)
  always = np.asarray(vd(jax.random.PRNGKey(7), batch=100, num_views=3, p=1.0))
  np.testing.assert_array_equal(always.sum(axis=1), 1)
  never = np.asarray(vd(jax.random.PRNGKey(7), batch=100, num_views=3, p=0.0))
  assert never.all()


def test_drop_one_view():
  present = np.asarray(M.drop_one_view(jax.random.PRNGKey(8), 300, 3))
  np.testing.assert_array_equal(present.sum(axis=1), 2)
  assert set(np.argmin(present, axis=1)) == {0, 1, 2}


def test_sometimes_one_view_missing():
  present = np.asarray(M.sometimes_one_view_missing(jax.random.PRNGKey(9), 2000, 3, 0.3))
  lost = 3 - present.sum(axis=1)
  assert set(lost.tolist()) == {0, 1}
  np.testing.assert_allclose(lost.mean(), 0.3, atol=0.04)
  np.testing.assert_allclose(
    np.bincount(np.argmin(present[lost == 1], axis=1)) / (lost == 1).sum(), 1 / 3, atol=0.06
  )
  assert np.asarray(M.sometimes_one_view_missing(jax.random.PRNGKey(9), 50, 3, 0.0)).all()
  assert (
    np.asarray(M.sometimes_one_view_missing(jax.random.PRNGKey(9), 50, 3, 1.0)).sum(axis=1) == 2
  ).all()
