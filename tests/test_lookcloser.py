"""LookCloser (mfsc_jax/lookcloser.py): its cross-view attention against a numpy statement of
the original's block, missing views, a tiny run end to end, bad input."""

from __future__ import annotations

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfsc_jax import config as config_lib
from mfsc_jax import lookcloser as lc

# one iteration of toy/reach: 2 worlds x 8 steps, 16-row minibatches
TINY_RUN = (
  "--num-envs 2 --num-steps 8 --minibatch-size 16 --update-epochs 1 --episode-length 4 "
  "--image-size 16 --crop-size 16 --total-timesteps 16 --lc-filters 4 --lc-projection-dim 8 "
  "--lc-shared-layers 2 --lc-head-layers 1"
).split()


def _layer_norm(x, p, eps=1e-6):
  mu, var = x.mean(), x.var()  # over the whole (H', W', F) map
  return (x - mu) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def _dense(x, p):
  return x @ p["kernel"] + p["bias"]


def _gelu(x):
  return 0.5 * x * (1.0 + np.vectorize(math.erf)(x / math.sqrt(2.0)))


def block_numpy(p, xi, xj):
  """The original's contextual block (AttentionBlock + norm + Mlp) for one sample (H, W, F)."""
  h, w, f = xi.shape
  query, key, value = (
    _layer_norm(x, p[n]) for x, n in ((xi, "norm_q"), (xj, "norm_k"), (xj, "norm_v"))
  )
  q, k, v = (_dense(x, p[n]).reshape(h * w, f) for x, n in ((query, "q"), (key, "k"), (value, "v")))
  logits = q @ k.T / math.sqrt(f)
  att = np.exp(logits - logits.max(1, keepdims=True))
  att /= att.sum(1, keepdims=True)
  a = query + (att @ v).reshape(h, w, f)
  y = _layer_norm(a, p["norm"])
  return _dense(_gelu(_dense(y, p["mlp_in"])), p["mlp_out"])


def test_cross_view_block_matches_numpy_statement():
  cfg = lc.LookCloserConfig(num_views=2, filters=6)
  block = lc.CrossViewBlock(cfg)
  rng = np.random.default_rng(0)
  xi, xj = (rng.normal(size=(2, 3, 4, 6)).astype(np.float32) for _ in range(2))
  params = jax.jit(block.init)(jax.random.PRNGKey(0), xi, xj)
  # perturb the LayerNorms away from their identity init, so they are tested too
  params = jax.tree.map(lambda a: a + 0.1 * rng.normal(size=a.shape).astype(np.float32), params)
  got = jax.jit(block.apply)(params, xi, xj)
  p = jax.tree.map(np.asarray, params["params"])
  for b in range(2):
    np.testing.assert_allclose(got[b], block_numpy(p, xi[b], xj[b]), rtol=2e-4, atol=2e-5)


def test_cross_attention_matches_numpy():
  rng = np.random.default_rng(1)
  q, k, v = rng.normal(size=(2, 5, 4)), rng.normal(size=(2, 7, 4)), rng.normal(size=(2, 7, 4))
  logits = np.einsum("bqc,bkc->bqk", q, k) / 2.0
  w = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
  got = jax.jit(lc.cross_attention)(*(x.astype(np.float32) for x in (q, k, v)))
  np.testing.assert_allclose(got, np.einsum("bqk,bkc->bqc", w, v), rtol=1e-4, atol=1e-6)


# --------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
  from experiments import ppo_metaworld

  runs = tmp_path_factory.mktemp("runs")
  argv = ["--env", "toy/reach", "--preset", "tiny", "--algo", "lookcloser", "--runs-dir"]
  argv += [str(runs), "--name", "lc", "--no-progress", *TINY_RUN]
  assert ppo_metaworld.main(argv) == 0
  return os.path.join(str(runs), "lc")


def test_tiny_run_trains_and_evaluates_with_a_missing_view(tiny_run):
  from mfsc_jax import evaluate as ev
  from mfsc_jax import run_io

  with open(os.path.join(tiny_run, "metrics.csv")) as f:
    row = dict(zip(f.readline().strip().split(","), f.readline().strip().split(",")))
  assert np.isfinite(float(row["loss_ppo"])) and np.isfinite(float(row["grad_norm"]))
  config, params, _ = run_io.load_run(tiny_run)
  assert config.algo == "lookcloser"
  result = ev.evaluate(params, config, conditions="full,missing:view1", episodes=1)
  assert result.conditions == ("full", "missing:view1")
  assert np.all(np.isfinite(result.returns)) and np.all(np.asarray(result.lengths) == 4)


def test_a_missing_view_takes_no_part(tiny_run):
  """With view 2 masked its pixels do not change the fused state, and the other two views
  attend only to each other."""
  from mfsc_jax import run_io

  config, params, _ = run_io.load_run(tiny_run)
  enc = lc.encoder_config(config).make_encoder()
  variables = {"params": jax.tree.map(lambda x: x[0], params["params"]["encoder"])}
  px = jax.random.randint(jax.random.PRNGKey(0), (2, 3, 16, 16, 3), 0, 256).astype(jnp.uint8)
  mask = jnp.asarray([[True, True, True], [True, False, True]])
  apply = jax.jit(lambda v, x, m: enc.apply(v, x, m, jnp.zeros((2, 1))))  # toy: proprio (B, 1)
  out, out2 = apply(variables, px, mask), apply(variables, px.at[:, 1].set(0), mask)
  np.testing.assert_allclose(out2.fused[1], out.fused[1], rtol=1e-6)
  assert not np.allclose(out2.fused[0], out.fused[0])  # view 2 present in row 0
  assert out.fused.shape == (2, config.lc_projection_dim)


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
  "overrides, message",
  [
    (dict(views=("view1",)), "at least 2 views"),
    (dict(crop_size=16, image_size=16), "too small"),
    (dict(lc_filters=0), "lc_filters"),
  ],
)
def test_bad_config_is_refused_before_compiling(overrides, message):
  cfg = config_lib.preset("tiny", algo="lookcloser", **overrides)
  with pytest.raises(config_lib.ConfigError, match=message):
    config_lib.validate(cfg)


def test_lookcloser_options_need_the_algo():
  cfg = config_lib.preset("tiny", algo="rad", lc_filters=8)
  with pytest.raises(config_lib.ConfigError, match="lc_filters"):
    config_lib.validate(cfg, explicit=("lc_filters",))
