"""Shapes, masking semantics, jit/vmap and determinism of mfsc_jax.networks.

CPU compile time dominates here, so modules are initialised once per config (module-scoped
fixtures) and applied through one jitted function per config.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfsc_jax import networks as N

B, V, H, C, A = 3, 3, 16, 6, 4

# Small CNN (fast on CPU); the transformer and heads keep the spec sizes (d = 128).
SMALL = N.EncoderConfig(view=N.ViewEncoderConfig(channels=8))


def _key(seed):
  """Init keys: XLA CPU compiles threefry-based conv inits very slowly (~10 s), the "rbg"
  generator in ~1 s; the modules see ordinary typed PRNG keys either way."""
  return jax.random.key(seed, impl="rbg")


def _pixels(seed, dtype=jnp.uint8):
  x = np.random.default_rng(seed).integers(0, 256, (B, V, H, H, C))
  if dtype == jnp.uint8:
    return jnp.asarray(x, jnp.uint8)
  return jnp.asarray(x / 127.5 - 1.0, jnp.float32)


ALL = jnp.ones((B, V), bool)
PROP = jnp.ones((B, 1), jnp.float32)


_INIT = {}


def _jit_init(cfg):
  """One jitted init per encoder config (each new ``jax.jit`` wrapper would recompile)."""
  if cfg not in _INIT:
    _INIT[cfg] = jax.jit(N.MFSCEncoder(cfg).init)
  return _INIT[cfg]


class _Enc:
  """An initialised encoder with a jitted apply."""

  def __init__(self, cfg, seed=0):
    self.module = N.MFSCEncoder(cfg)
    self.params = _jit_init(cfg)(_key(seed), _pixels(1), ALL, PROP)
    self.apply = jax.jit(self.module.apply)


@pytest.fixture(scope="module")
def att():
  return _Enc(SMALL)


@pytest.fixture(scope="module")
def mean():
  return _Enc(dataclasses.replace(SMALL, fusion="mean"))


@pytest.fixture(scope="module", params=["attention", "mean"])
def enc(request, att, mean):
  return att if request.param == "attention" else mean


def _with_mask_token(params, delta):
  params = jax.tree.map(lambda x: x, params)
  params["params"]["fusion"]["mask_token"] = params["params"]["fusion"]["mask_token"] + delta
  return params


def test_encoder_shapes_uint8_and_float(att):
  out_u8 = att.apply(att.params, _pixels(2), ALL, PROP)
  out_f = att.apply(att.params, _pixels(2, jnp.float32), ALL, PROP)
  for out in (out_u8, out_f):
    assert out.fused.shape == (B, 128) and out.fused.dtype == jnp.float32
    assert out.tokens.shape == (B, V + 1, 128) and out.tokens.dtype == jnp.float32
    assert out.attention.shape == (B, SMALL.transformer.num_heads, V + 1, V + 1)
    np.testing.assert_allclose(np.linalg.norm(out.fused, axis=-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.sum(out.attention, axis=-1), 1.0, atol=1e-5)
    assert np.all(np.isfinite(out.tokens))
  # uint8 is scaled inside exactly as x / 127.5 - 1
  np.testing.assert_allclose(out_u8.fused, out_f.fused, atol=1e-5)
  np.testing.assert_allclose(out_u8.tokens, out_f.tokens, atol=1e-5)
  # view_mask=None means all views present
  out_none = att.apply(att.params, _pixels(2), None, PROP)
  for a, b in zip(out_none, out_u8):
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_default_view_encoder_shapes():
  enc = N.ViewEncoder()
  x = jnp.zeros((2, 3, 20, 20, 3))
  shapes = jax.eval_shape(enc.init, _key(0), x)
  k = shapes["params"]
  assert k["conv0"]["kernel"].shape == (3, 3, 3, 64)
  assert all(k[f"conv{i}"]["kernel"].shape == (3, 3, 64, 64) for i in (1, 2, 3))
  # 20 -> 9 (stride 2) -> 7 -> 5 -> 3, VALID; flatten 3*3*64
  assert k["proj"]["kernel"].shape == (3 * 3 * 64, 128)
  assert "norm" in k
  assert jax.eval_shape(enc.apply, shapes, x).shape == (2, 3, 128)
  # default encoder end to end (shapes only), Meta-World paper sizes
  full = N.MFSCEncoder()
  px = jax.ShapeDtypeStruct((2, 3, 108, 108, 3), jnp.uint8)
  p = jax.eval_shape(full.init, _key(0), px, None, jnp.zeros((2, 1)))
  out = jax.eval_shape(full.apply, p, px, None, jnp.zeros((2, 1)))
  assert out.fused.shape == (2, 128) and out.attention.shape == (2, 4, 4, 4)
  assert p["params"]["fused_head"]["proj"]["kernel"].shape == (129, 128)


def test_proprio_optional_and_changes_output(att):
  # without proprio (Ant): no projection, fused = normalised [state] token
  p = jax.eval_shape(att.module.init, _key(0), _pixels(1))
  assert "fused_head" not in p["params"]
  params = {"params": {k: v for k, v in att.params["params"].items() if k != "fused_head"}}
  out = att.apply(params, _pixels(3), ALL, None)
  np.testing.assert_allclose(out.fused, N.l2_normalize(out.tokens[:, 0]), atol=1e-6)
  assert att.params["params"]["fused_head"]["proj"]["kernel"].shape == (129, 128)
  a = att.apply(att.params, _pixels(3), ALL, 0.0 * PROP)
  b = att.apply(att.params, _pixels(3), ALL, PROP)
  assert not np.allclose(a.fused, b.fused)
  np.testing.assert_array_equal(a.tokens, b.tokens)
  np.testing.assert_array_equal(a.tokens, out.tokens)


def test_masked_view_pixels_do_not_matter(enc):
  px = _pixels(4)
  other = _pixels(5)
  vm = ALL.at[:, 1].set(False)
  px2 = px.at[:, 1].set(other[:, 1])
  o1 = enc.apply(enc.params, px, vm, PROP)
  o2 = enc.apply(enc.params, px2, vm, PROP)
  for a, b in zip(o1, o2):
    np.testing.assert_array_equal(a, b)
  # ... but changing a present view does change the outputs
  px3 = px.at[:, 0].set(other[:, 0])
  assert not np.allclose(enc.apply(enc.params, px3, vm, PROP).fused, o1.fused)
  # and without the mask, view 1 matters
  assert not np.allclose(
    enc.apply(enc.params, px, ALL, PROP).fused, enc.apply(enc.params, px2, ALL, PROP).fused
  )


def test_mask_token_only_acts_on_masked_views(enc):
  px = _pixels(6)
  params2 = _with_mask_token(enc.params, 1.0)
  o1, o2 = enc.apply(enc.params, px, ALL, PROP), enc.apply(params2, px, ALL, PROP)
  for a, b in zip(o1, o2):
    np.testing.assert_array_equal(a, b)
  vm = ALL.at[0, 2].set(False)  # only sample 0 misses a view
  o1, o2 = enc.apply(enc.params, px, vm, PROP), enc.apply(params2, px, vm, PROP)
  assert not np.allclose(o1.fused[0], o2.fused[0])
  np.testing.assert_array_equal(o1.fused[1:], o2.fused[1:])
  np.testing.assert_array_equal(o1.tokens[1:], o2.tokens[1:])


def test_mask_token_gradient(att):
  px = _pixels(6)

  @jax.jit
  def g(p, vm):
    f = lambda p: jnp.sum(att.module.apply(p, px, vm, PROP).fused * jnp.arange(128.0))
    return jax.grad(f)(p)["params"]["fusion"]["mask_token"]

  assert np.all(np.asarray(g(att.params, ALL)) == 0.0)
  assert np.any(np.asarray(g(att.params, ALL.at[0, 2].set(False))) != 0.0)


def test_mean_fusion_is_mean_of_views(mean):
  assert "pos_embedding" not in mean.params["params"]["fusion"]
  out = mean.apply(mean.params, _pixels(7), ALL, PROP)
  np.testing.assert_allclose(out.tokens[:, 0], jnp.mean(out.tokens[:, 1:], axis=1), atol=1e-6)
  mix = np.asarray(out.attention)
  row0 = np.broadcast_to([0, 1 / 3, 1 / 3, 1 / 3], mix[:, :, 0].shape)
  np.testing.assert_allclose(mix[:, :, 0], row0, rtol=1e-6)
  np.testing.assert_allclose(mix[:, :, 1:, 1:], np.broadcast_to(np.eye(3), mix[:, :, 1:, 1:].shape))
  vm = ALL.at[:, 0].set(False)
  out = mean.apply(mean.params, _pixels(7), vm, PROP)
  np.testing.assert_allclose(
    out.tokens[:, 1], jnp.broadcast_to(mean.params["params"]["fusion"]["mask_token"], (B, 128))
  )


def test_fusion_transformer_params_and_attention():
  x = jax.random.normal(jax.random.PRNGKey(0), (B, V, 128))
  ft = N.FusionTransformer(N.FusionConfig(num_heads=2))
  p = jax.eval_shape(ft.init, _key(1), x)["params"]
  assert p["pos_embedding"].shape == (V + 1, 128)
  assert p["state_token"].shape == (128,) and p["mask_token"].shape == (128,)
  assert p["block0"]["mlp_in"]["kernel"].shape == (128, 256)
  assert p["block0"]["mlp_out"]["kernel"].shape == (256, 128)
  assert {k for k in p if k.startswith("block")} == {"block0", "block1"}
  assert "final_norm" in p
  tokens, attn = jax.eval_shape(ft.apply, {"params": p}, x)
  assert tokens.shape == (B, V + 1, 128) and attn.shape == (B, 2, V + 1, V + 1)
  p = jax.eval_shape(N.FusionTransformer(N.FusionConfig(final_norm=False)).init, _key(1), x)
  assert "final_norm" not in p["params"]
  with pytest.raises(ValueError):
    jax.eval_shape(N.FusionTransformer(N.FusionConfig(num_heads=3)).init, _key(1), x)


def test_view_order_matters_through_positional_embedding(att):
  px = _pixels(8)
  params = jax.tree.map(lambda x: x, att.params)
  params["params"]["fusion"]["pos_embedding"] = jax.random.normal(
    jax.random.PRNGKey(2), (V + 1, 128)
  )
  t1 = att.apply(params, px, ALL, PROP).fused
  t2 = att.apply(params, px[:, ::-1], ALL, PROP).fused
  assert not np.allclose(t1, t2, atol=1e-4)


@pytest.fixture(scope="module")
def heads():
  z = N.l2_normalize(jax.random.normal(jax.random.PRNGKey(0), (B, 128)))
  a = jax.random.normal(jax.random.PRNGKey(1), (B, A))
  tokens = jax.random.normal(jax.random.PRNGKey(2), (B, V + 1, 128))
  out = {}
  for name, mod, args, key in (
    ("pred", N.PredictionHead(), (tokens,), _key(0)),
    ("dyn", N.DynamicsEnsemble(num_members=5), (z, a), jax.random.PRNGKey(0)),  # legacy key
    ("ac", N.ActorCritic(A), (z,), _key(0)),
  ):
    out[name] = (mod, jax.jit(mod.init)(key, *args), jax.jit(mod.apply), args)
  return out


def test_heads(heads):
  ph, pp, ph_apply, (tokens,) = heads["pred"]
  assert pp["params"]["fc1"]["kernel"].shape == (128, 256)
  assert ph_apply(pp, tokens).shape == (B, V + 1, 128)

  dyn, pd, dyn_apply, (z, a) = heads["dyn"]
  assert pd["params"]["members"]["fc1"]["kernel"].shape == (5, 128 + A, 512)
  assert pd["params"]["members"]["norm"]["scale"].shape == (5, 512)
  preds_j = dyn_apply(pd, z, a)
  preds = np.asarray(preds_j)
  assert preds.shape == (5, B, 128)
  np.testing.assert_allclose(np.linalg.norm(preds, axis=-1), 1.0, atol=1e-5)
  assert not np.allclose(preds[0], preds[1])  # members are initialised independently
  sample_member = jax.jit(N.sample_member, static_argnames="per_sample")
  s = np.asarray(sample_member(jax.random.PRNGKey(3), preds_j))
  assert s.shape == (B, 128)
  assert any(np.array_equal(s, preds[k]) for k in range(5))
  s2 = np.asarray(sample_member(jax.random.PRNGKey(3), preds_j, per_sample=True))
  for i in range(B):
    assert any(np.array_equal(s2[i], preds[k, i]) for k in range(5))
  per_row_fn = jax.jit(jax.vmap(lambda k: sample_member(k, preds_j, per_sample=True)))
  per_row = np.asarray(per_row_fn(jax.random.split(jax.random.PRNGKey(5), 20)))
  rows_mixed = [
    len({next(k for k in range(5) if np.array_equal(r[i], preds[k, i])) for i in range(B)})
    for r in per_row
  ]
  assert max(rows_mixed) > 1  # per-sample draws pick different members within a batch
  sample = jax.jit(jax.vmap(N.sample_member, in_axes=(0, None)))
  picks = np.asarray(sample(jax.random.split(jax.random.PRNGKey(4), 40), preds_j))
  chosen = {next(k for k in range(5) if np.array_equal(p, preds[k])) for p in picks}
  assert len(chosen) > 1

  _, pa, ac_apply, _ = heads["ac"]
  mean, log_std, value = ac_apply(pa, z)
  assert mean.shape == (B, A) and log_std.shape == (A,) and value.shape == (B,)
  np.testing.assert_array_equal(log_std, 0.0)
  assert set(pa["params"]) == {"actor", "critic", "log_std"}
  assert pa["params"]["actor"]["kernel"].shape == (128, A)
  assert pa["params"]["critic"]["kernel"].shape == (128, 1)


def test_jit_vmap_and_determinism(att, heads):
  px = _pixels(9)
  vm = ALL.at[1, 0].set(False)
  jitted = att.apply(att.params, px, vm, PROP)
  # vmap over an extra leading axis of the inputs (e.g. seeds x batch)
  vout = jax.jit(jax.vmap(att.module.apply, in_axes=(None, 0, 0, None)))(
    att.params, jnp.stack([px, px[::-1]]), jnp.stack([vm, vm[::-1]]), PROP
  )
  assert vout.fused.shape == (2, B, 128)
  np.testing.assert_allclose(vout.fused[0], jitted.fused, atol=1e-5)
  # fixed key -> identical parameters and outputs; another key -> other parameters
  again = _Enc(SMALL)
  jax.tree.map(np.testing.assert_array_equal, att.params, again.params)
  for a, b in zip(jitted, att.apply(again.params, px, vm, PROP)):
    np.testing.assert_array_equal(a, b)
  assert not np.allclose(
    _Enc(SMALL, seed=1).params["params"]["fusion"]["pos_embedding"],
    att.params["params"]["fusion"]["pos_embedding"],
  )
  # heads: jitted apply == vmapped apply
  for mod, p, apply, args in heads.values():
    ref = apply(p, *args)
    vargs = tuple(jnp.stack([x, 2 * x]) for x in args)
    vgot = jax.jit(jax.vmap(mod.apply, in_axes=(None,) + (0,) * len(args)))(p, *vargs)
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x[0], y, atol=1e-5), vgot, ref)


def test_unknown_fusion_raises():
  enc = N.MFSCEncoder(dataclasses.replace(SMALL, fusion="sum"))
  with pytest.raises(ValueError):
    jax.eval_shape(enc.init, _key(0), _pixels(0))


def _jaxpr_ops(jaxpr, out=None):
  """(primitive name, output dtype) of every equation, nested jaxprs included."""
  out = [] if out is None else out
  for e in jaxpr.eqns:
    out += [(e.primitive.name, str(v.aval.dtype)) for v in e.outvars]
    for p in e.params.values():
      for sub in p if isinstance(p, (tuple, list)) else (p,):
        if hasattr(sub, "jaxpr") and hasattr(sub.jaxpr, "eqns"):
          _jaxpr_ops(sub.jaxpr, out)
        elif hasattr(sub, "eqns"):
          _jaxpr_ops(sub, out)
  return out


def test_bfloat16_compute_close_to_float32(att):
  """dtype=bfloat16 on the same float32 params: convs / matmuls run in bf16, outputs stay
  float32 and close to the float32 encoder. Tolerances (bf16 has an 8-bit mantissa, ~4e-3
  relative): fused (unit vectors) 1e-2 abs and cosine > 0.999; tokens (LayerNorm-ed, O(1))
  0.1 abs; attention weights 2e-2 abs (measured: 3e-3, 2.4e-2, 5e-3)."""
  bf = jnp.bfloat16
  cfg = dataclasses.replace(
    SMALL,
    view=dataclasses.replace(SMALL.view, dtype=bf),
    transformer=dataclasses.replace(SMALL.transformer, dtype=bf),
    fused=N.FusedStateConfig(dtype=bf),
  )
  module = N.MFSCEncoder(cfg)
  px, vm = _pixels(3), ALL.at[0, 1].set(False)
  ref = att.apply(att.params, px, vm, PROP)
  out = jax.jit(module.apply)(att.params, px, vm, PROP)  # the one new compile
  for x in out:
    assert x.dtype == jnp.float32
  np.testing.assert_allclose(out.fused, ref.fused, atol=1e-2)
  assert np.all(np.sum(np.asarray(out.fused) * np.asarray(ref.fused), -1) > 0.999)
  np.testing.assert_allclose(out.tokens, ref.tokens, atol=0.1)
  np.testing.assert_allclose(out.attention, ref.attention, atol=2e-2)
  np.testing.assert_allclose(out.attention.sum(-1), 1.0, atol=1e-5)  # float32 softmax
  ops = _jaxpr_ops(jax.make_jaxpr(module.apply)(att.params, px, vm, PROP).jaxpr)
  assert ("conv_general_dilated", "bfloat16") in ops and ("dot_general", "bfloat16") in ops
  assert ("conv_general_dilated", "float32") not in ops
  # params are float32 whatever the compute dtype
  p = jax.eval_shape(module.init, _key(0), px, ALL, PROP)
  assert {x.dtype for x in jax.tree.leaves(p)} == {jnp.dtype(jnp.float32)}
  # heads: float32 outputs with bf16 compute (shapes only, no compile)
  z = jnp.zeros((B, 128))
  a = jnp.zeros((B, A))
  for mod, args in (
    (N.ActorCritic(A, N.ActorCriticConfig(dtype=bf)), (z,)),
    (N.PredictionHead(N.PredictionHeadConfig(dtype=bf)), (z,)),
    (N.DynamicsEnsemble(2, N.DynamicsConfig(dtype=bf)), (z, a)),
  ):
    p = jax.eval_shape(mod.init, _key(0), *args)
    assert {x.dtype for x in jax.tree.leaves(p)} == {jnp.dtype(jnp.float32)}
    for y in jax.tree.leaves(jax.eval_shape(mod.apply, p, *args)):
      assert y.dtype == jnp.float32, mod


def _linear_heads_ref(p, x):
  """numpy ActorCritic heads on its input ``x (B, d)``: (actor mean (B, A), value (B,))."""
  mean = x @ np.asarray(p["actor"]["kernel"]) + np.asarray(p["actor"]["bias"])
  value = (x @ np.asarray(p["critic"]["kernel"]))[:, 0] + np.asarray(p["critic"]["bias"])[0]
  return mean, value


def test_standardized_heads_read_running_statistics_and_do_not_train_them():
  # ActorCriticConfig.standardize_input: the heads see clip((z - mean) / sqrt(var + 1e-8), +-10)
  # with per-feature statistics in the "head_norm" collection; update_head_norm moves them by
  # the parallel-moments update (count capped), and the loss's gradient leaves them alone.
  rng = np.random.default_rng(3)
  d, n = 8, 64
  mod = N.ActorCritic(A, N.ActorCriticConfig(standardize_input=True))
  z0 = jnp.asarray(rng.normal(size=(n, d)) * 0.05 + 0.3, jnp.float32)  # small spread, offset
  v = mod.init(_key(0), z0)
  assert set(v["head_norm"]) == {"mean", "var", "count"}
  v = N.update_head_norm(v, z0)
  hn = v["head_norm"]
  # numpy restatement: the prior (mean 0, var 1, count 1e-4) merged with the batch's moments
  c0, b = 1e-4, float(n)
  bm, bv = np.asarray(z0).mean(0), np.asarray(z0).var(0)
  m_ref = bm * b / (c0 + b)
  v_ref = (1.0 * c0 + bv * b + bm**2 * c0 * b / (c0 + b)) / (c0 + b)
  np.testing.assert_allclose(np.asarray(hn["mean"]), m_ref, rtol=1e-5)
  np.testing.assert_allclose(np.asarray(hn["var"]), v_ref, rtol=1e-4)
  assert float(hn["count"]) == pytest.approx(c0 + b)

  z = jnp.asarray(
    np.asarray(z0) + rng.normal(size=(n, d)) * np.r_[[0.05] * (d - 1), [5.0]], jnp.float32
  )  # the last feature far outside the statistics: clipped
  mean, log_std, value = mod.apply(v, z)
  x = np.clip((np.asarray(z) - m_ref) / np.sqrt(v_ref + 1e-8), -10, 10)
  assert np.abs(x).max() == 10.0
  mean_ref, value_ref = _linear_heads_ref(v["params"], x)
  np.testing.assert_allclose(np.asarray(mean), mean_ref, rtol=1e-4, atol=1e-6)
  np.testing.assert_allclose(np.asarray(value), value_ref, rtol=1e-4, atol=1e-5)

  g = jax.grad(lambda v_: sum(jnp.sum(o) for o in mod.apply(v_, z)))(v)
  assert all(float(jnp.abs(x_).max()) == 0.0 for x_ in jax.tree.leaves(g["head_norm"]))
  assert float(jnp.abs(g["params"]["actor"]["kernel"]).max()) > 0

  # the count stops at HEAD_NORM_MAX_COUNT: a new batch keeps a weight of n / (cap + n)
  capped = N.update_head_norm({**v, "head_norm": {**hn, "count": jnp.float32(1e9)}}, z0 + 1.0)
  w = b / (N.HEAD_NORM_MAX_COUNT + b)
  np.testing.assert_allclose(
    np.asarray(capped["head_norm"]["mean"]), m_ref + w * (bm + 1.0 - m_ref), rtol=1e-4
  )
  # without the option there is no collection and the update is the identity
  plain = N.ActorCritic(A).init(_key(0), z0)
  assert "head_norm" not in plain and N.update_head_norm(plain, z0) is plain


def test_centred_heads_subtract_the_running_mean_only():
  # standardize_scale=False: the heads read z - mean (no division by the running std), so
  # centring can be told apart from scaling; asking for it without statistics is an error.
  rng = np.random.default_rng(4)
  d, n = 8, 32
  mod = N.ActorCritic(A, N.ActorCriticConfig(standardize_input=True, standardize_scale=False))
  z0 = jnp.asarray(rng.normal(size=(n, d)) * 0.05 + 0.3, jnp.float32)
  v = N.update_head_norm(mod.init(_key(0), z0), z0)
  mean_hn = np.asarray(v["head_norm"]["mean"])
  assert np.all(np.abs(mean_hn - 0.3) < 0.05)  # the statistics moved to the batch's mean
  assert not np.allclose(np.asarray(v["head_norm"]["var"]), 1.0)  # variance still tracked
  mean, _, value = mod.apply(v, z0)
  x = np.asarray(z0) - mean_hn
  mean_ref, value_ref = _linear_heads_ref(v["params"], x)
  np.testing.assert_allclose(np.asarray(mean), mean_ref, rtol=1e-4, atol=1e-7)
  np.testing.assert_allclose(np.asarray(value), value_ref, rtol=1e-4, atol=1e-6)
  with pytest.raises(ValueError, match="standardize_input"):
    N.ActorCriticConfig(standardize_scale=False)
