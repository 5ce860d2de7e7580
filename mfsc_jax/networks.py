"""MFSC networks (Flax Linen): view CNN, self-attention fusion, heads.

Shapes: ``B`` batch, ``V`` views, ``H, W`` pixels, ``C`` channels (3 x frame stack, the
frame stack lives in channels), ``A`` action size, ``d`` latent size (128).

Every module takes a frozen dataclass config whose defaults follow
``shared/spec/MFSC.md`` (Meta-World / Ant PPO variant).

Design choices that the paper leaves open (see each config for the knob):
  * ``FusionConfig.num_heads = 4`` (head size 32 at d = 128). The paper says "multi-head";
    the released code uses 1 head.
  * ``FusionConfig.final_norm = True``: a ViT-style LayerNorm on the transformer outputs.
  * The mask token replaces the CNN embedding of a missing view BEFORE the positional
    embedding is added, so a masked view still carries its view identity (MAE style), and it
    keeps taking part in attention.
  * ``FusedStateHead`` projects with ``Dense(d)`` only when proprioception is given (Meta-World:
    concat(z0, gripper) -> Linear(129 -> 128)); without it (Ant) the fused state is the
    L2-normalised ``[state]`` output.

Mixed precision: every config has a ``dtype``, the computation dtype of its conv / dense /
attention matmuls (``jnp.bfloat16`` for bf16 compute; default float32). Parameters stay float32
(``param_dtype``), and LayerNorm, the softmax, L2-normalisation and every module output stay
float32: the transformer's residual stream, the view embeddings, the fused state, the
attention weights, head outputs (so losses and the Gaussian log-prob are computed in float32).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

from mfsc_jax import normalize

F32 = jnp.float32


def l2_normalize(x: jax.Array, axis: int = -1, eps: float = 1e-12) -> jax.Array:
  """``x / ||x||`` along ``axis`` in float32 (``eps`` inside the square root keeps gradients
  finite); low-precision inputs are upcast first."""
  if jnp.issubdtype(x.dtype, jnp.floating) and jnp.finfo(x.dtype).bits < 32:
    x = x.astype(F32)
  return x * jax.lax.rsqrt(jnp.sum(jnp.square(x), axis=axis, keepdims=True) + eps)


def scale_pixels(pixels: jax.Array) -> jax.Array:
  """uint8 (or any integer) pixels -> float32 in [-1, 1] (``x / 127.5 - 1``); floats pass."""
  if jnp.issubdtype(pixels.dtype, jnp.integer):
    return pixels.astype(jnp.float32) / 127.5 - 1.0
  return pixels.astype(jnp.float32)


def seed_map(fn):
  """``fn`` over a leading seed axis ``S`` of every argument, one seed after another.

  ``seed_map(f)(params (S, ...), x (S, ...), ...)`` = ``jax.vmap(f)(...)`` in values, but as a
  ``lax.map`` (a scan over seeds). ``vmap`` over per-seed parameters turns every convolution
  into ONE grouped convolution (``feature_group_count = S``), and cuDNN's grouped kernels,
  backward ones above all, are far slower: on an H100 the fast preset's 2-seed training
  iteration took 62.9 s vmapped against 5.0 s for one seed (benchmarks/RESULTS.md, Training).
  Each seed's batch (hundreds of samples x views) already fills the GPU, so running the seeds
  in sequence loses nothing.
  """

  def mapped(*args):
    return jax.lax.map(lambda a: fn(*a), args)

  return mapped


# --------------------------------------------------------------------------- view encoder


@dataclasses.dataclass(frozen=True)
class ViewEncoderConfig:
  """Per-view CNN.

  Attributes:
    channels: feature maps of every conv layer (64).
    num_layers: conv layers in total; the first has stride ``first_stride``, the rest 1 (4).
    kernel_size: square kernel (3).
    first_stride: stride of the first conv (2).
    embed_dim: output embedding size ``d`` (128).
    layer_norm: LayerNorm after the Dense projection (True).
    dtype: computation dtype of the convs and the projection (params and output: float32).
  """

  channels: int = 64
  num_layers: int = 4
  kernel_size: int = 3
  first_stride: int = 2
  embed_dim: int = 128
  layer_norm: bool = True
  dtype: Any = F32


class ViewEncoder(nn.Module):
  """Shared CNN applied to every view independently.

  ``(..., H, W, C)`` float in [-1, 1] -> ``(..., d)``; leading axes (e.g. ``B, V``) are flattened
  for the convolutions and restored afterwards, so the same weights serve all views.
  Conv(C->64, 3x3, s2) ReLU, 3x [Conv(64->64, 3x3, s1) ReLU], VALID padding, flatten,
  Dense(d), LayerNorm.
  """

  config: ViewEncoderConfig = ViewEncoderConfig()

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    cfg = self.config
    lead = x.shape[:-3]
    x = x.reshape((-1,) + x.shape[-3:])
    k = (cfg.kernel_size, cfg.kernel_size)
    for i in range(cfg.num_layers):
      stride = cfg.first_stride if i == 0 else 1
      x = nn.Conv(
        cfg.channels, k, strides=(stride, stride), padding="VALID", dtype=cfg.dtype, name=f"conv{i}"
      )(x)
      x = nn.relu(x)
    x = x.reshape((x.shape[0], -1))
    x = nn.Dense(cfg.embed_dim, dtype=cfg.dtype, name="proj")(x)
    if cfg.layer_norm:
      x = nn.LayerNorm(dtype=F32, name="norm")(x)
    return x.astype(F32).reshape(lead + (cfg.embed_dim,))


# --------------------------------------------------------------------------- fusion


@dataclasses.dataclass(frozen=True)
class FusionConfig:
  """Self-attention fusion module (SAFM).

  Attributes:
    num_layers: transformer blocks L (2).
    num_heads: attention heads (4; must divide d). The paper says multi-head, code uses 1.
    mlp_dim: hidden size of each block's MLP (256), GELU.
    final_norm: LayerNorm on all output tokens (True, ViT style).
    pos_init_std: std of the normal init of the learnable positional embedding (0.02).
    token_init_std: std of the normal init of the [state] and mask tokens (0.02).
    dtype: computation dtype of the qkv / output projections, attention matmuls and MLP
      (LayerNorms, softmax and the residual stream stay float32).
  """

  num_layers: int = 2
  num_heads: int = 4
  mlp_dim: int = 256
  final_norm: bool = True
  pos_init_std: float = 0.02
  token_init_std: float = 0.02
  dtype: Any = F32


class SelfAttention(nn.Module):
  """Multi-head self-attention that also returns its weights.

  ``x (B, N, d)`` -> ``(y (B, N, d), weights (B, heads, N, N))``; rows of ``weights`` sum to 1.
  Projections and the two attention matmuls run in ``dtype``; logits are upcast and the
  softmax (and the returned weights) are float32.
  """

  num_heads: int
  dtype: Any = F32

  @nn.compact
  def __call__(self, x: jax.Array):
    d = x.shape[-1]
    if d % self.num_heads:
      raise ValueError(f"num_heads={self.num_heads} must divide the embedding size {d}")
    hd = d // self.num_heads
    qkv = nn.DenseGeneral((3, self.num_heads, hd), dtype=self.dtype, name="qkv")(x)
    q, k, v = qkv[..., 0, :, :], qkv[..., 1, :, :], qkv[..., 2, :, :]  # (B, N, h, hd)
    logits = jnp.einsum("...qhc,...khc->...hqk", q, k).astype(F32) / jnp.sqrt(hd).astype(F32)
    weights = jax.nn.softmax(logits, axis=-1)
    y = jnp.einsum("...hqk,...khc->...qhc", weights.astype(self.dtype), v)
    y = nn.DenseGeneral(d, axis=(-2, -1), dtype=self.dtype, name="out")(y)
    return y.astype(F32), weights


class TransformerBlock(nn.Module):
  """Pre-LN block: ``z' = MHSA(LN z) + z``; ``z = MLP(LN z') + z'`` (MLP d->mlp_dim->d, GELU).

  ``z (B, N, d)`` -> ``(z (B, N, d), attention (B, heads, N, N))``. The residual stream ``z``
  and the LayerNorms are float32; attention and MLP compute in ``dtype``.
  """

  num_heads: int
  mlp_dim: int
  dtype: Any = F32

  @nn.compact
  def __call__(self, z: jax.Array):
    d = z.shape[-1]
    y, attn = SelfAttention(self.num_heads, self.dtype, name="attn")(
      nn.LayerNorm(dtype=F32, name="ln1")(z)
    )
    z = z + y
    y = nn.LayerNorm(dtype=F32, name="ln2")(z)
    y = nn.Dense(self.mlp_dim, dtype=self.dtype, name="mlp_in")(y)
    y = nn.gelu(y)
    y = nn.Dense(d, dtype=self.dtype, name="mlp_out")(y)
    return z + y.astype(F32), attn


def _substitute_mask_token(
  x: jax.Array, view_mask: Optional[jax.Array], mask_token: jax.Array
) -> jax.Array:
  """Replaces ``x[b, v]`` by ``mask_token`` where ``view_mask[b, v]`` is False."""
  if view_mask is None:
    return x
  return jnp.where(view_mask[..., None], x, mask_token.astype(x.dtype))


class FusionTransformer(nn.Module):
  """[state] token + learnable positional embedding + L pre-LN blocks.

  Args:
    x: view embeddings ``(B, V, d)``.
    view_mask: ``(B, V)`` bool, True = view present; missing views are replaced by the
      learnable mask token (before the positional embedding). None = all present.

  Returns:
    ``(tokens (B, V+1, d), attention (B, heads, V+1, V+1))``: all output tokens (index 0 is
    the [state] token) and the last block's attention weights.
  """

  config: FusionConfig = FusionConfig()

  @nn.compact
  def __call__(self, x: jax.Array, view_mask: Optional[jax.Array] = None):
    cfg = self.config
    x = x.astype(F32)
    b, v, d = x.shape
    state_token = self.param("state_token", nn.initializers.normal(cfg.token_init_std), (d,))
    mask_token = self.param("mask_token", nn.initializers.normal(cfg.token_init_std), (d,))
    pos = self.param("pos_embedding", nn.initializers.normal(cfg.pos_init_std), (v + 1, d))
    x = _substitute_mask_token(x, view_mask, mask_token)
    s = jnp.broadcast_to(state_token.astype(x.dtype), (b, 1, d))
    z = jnp.concatenate([s, x], axis=1) + pos.astype(x.dtype)
    attn = None
    for i in range(cfg.num_layers):
      z, attn = TransformerBlock(cfg.num_heads, cfg.mlp_dim, cfg.dtype, name=f"block{i}")(z)
    if attn is None:  # num_layers == 0: report "no mixing"
      attn = jnp.broadcast_to(jnp.eye(v + 1, dtype=x.dtype), (b, cfg.num_heads, v + 1, v + 1))
    if cfg.final_norm:
      z = nn.LayerNorm(dtype=F32, name="final_norm")(z)
    return z, attn


class MeanFusion(nn.Module):
  """w/o-SAFM ablation: the fused token is the mean of the view embeddings.

  The mask-token substitution still applies (the mean runs over all V slots, missing views
  contributing the mask token). Returns ``(tokens (B, V+1, d) = [mean, views...],
  attention (B, heads, V+1, V+1))`` where the "attention" is the effective mixing matrix:
  row 0 = ``[0, 1/V, ..., 1/V]``, row i = e_i.
  """

  config: FusionConfig = FusionConfig()

  @nn.compact
  def __call__(self, x: jax.Array, view_mask: Optional[jax.Array] = None):
    b, v, d = x.shape
    mask_token = self.param("mask_token", nn.initializers.normal(self.config.token_init_std), (d,))
    x = _substitute_mask_token(x, view_mask, mask_token)
    tokens = jnp.concatenate([jnp.mean(x, axis=1, keepdims=True), x], axis=1)
    mix = (
      jnp.eye(v + 1, dtype=x.dtype)
      .at[0]
      .set(jnp.concatenate([jnp.zeros((1,), x.dtype), jnp.full((v,), 1.0 / v, x.dtype)]))
    )
    attn = jnp.broadcast_to(mix, (b, self.config.num_heads, v + 1, v + 1))
    return tokens, attn


# --------------------------------------------------------------------------- fused state


@dataclasses.dataclass(frozen=True)
class FusedStateConfig:
  """Fused-state head.

  Attributes:
    dtype: computation dtype of the projection (the L2-normalised output is float32).
  """

  dtype: Any = F32


class FusedStateHead(nn.Module):
  """``[state]`` token ``(B, d)`` (+ proprio ``(B, P)``) -> fused state ``(B, d)``, L2-normalised.

  With proprio (P > 0): ``l2norm(Dense(d)(concat(z0, proprio)))`` (Meta-World: 129 -> 128).
  Without (Ant): ``l2norm(z0)``.
  """

  config: FusedStateConfig = FusedStateConfig()

  @nn.compact
  def __call__(self, z0: jax.Array, proprio: Optional[jax.Array] = None) -> jax.Array:
    d = z0.shape[-1]
    has_proprio = proprio is not None and proprio.shape[-1] > 0
    if has_proprio:
      z0 = jnp.concatenate([z0, proprio.astype(z0.dtype)], axis=-1)
      z0 = nn.Dense(d, dtype=self.config.dtype, name="proj")(z0)
    return l2_normalize(z0.astype(F32))


# --------------------------------------------------------------------------- full encoder


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
  """MFSC encoder = ViewEncoder + fusion + FusedStateHead.

  Attributes:
    view: per-view CNN config.
    transformer: fusion transformer config (also gives the mask-token init and the head
      count of the reported attention in ``"mean"`` mode).
    fused: fused-state head config.
    fusion: ``"attention"`` (SAFM) or ``"mean"`` (w/o-SAFM ablation).
  """

  view: ViewEncoderConfig = ViewEncoderConfig()
  transformer: FusionConfig = FusionConfig()
  fused: FusedStateConfig = FusedStateConfig()
  fusion: str = "attention"


class EncoderOutput(NamedTuple):
  """Output of :class:`MFSCEncoder`.

  Attributes:
    fused: ``(B, d)`` L2-normalised fused state (input of actor/critic and of L_fus).
    tokens: ``(B, V+1, d)`` fusion outputs (index 0 = [state] token), used by L_rec.
    attention: ``(B, heads, V+1, V+1)`` last block's attention weights.
  """

  fused: jax.Array
  tokens: jax.Array
  attention: jax.Array


class MFSCEncoder(nn.Module):
  """Multi-view pixels -> fused state.

  Args:
    pixels: ``(B, V, H, W, C)``; uint8 is scaled to [-1, 1] inside (``x / 127.5 - 1``), float
      input is taken as already in [-1, 1].
    view_mask: ``(B, V)`` bool, True = present; False views are replaced by the mask token.
    proprio: ``(B, P)`` float or None (Meta-World: the gripper indicator, P = 1).

  Returns:
    :class:`EncoderOutput`.
  """

  config: EncoderConfig = EncoderConfig()

  @nn.compact
  def __call__(
    self,
    pixels: jax.Array,
    view_mask: Optional[jax.Array] = None,
    proprio: Optional[jax.Array] = None,
  ) -> EncoderOutput:
    cfg = self.config
    x = ViewEncoder(cfg.view, name="view_encoder")(scale_pixels(pixels))  # (B, V, d)
    if view_mask is not None:
      view_mask = jnp.asarray(view_mask).astype(bool)
    if cfg.fusion == "attention":
      tokens, attn = FusionTransformer(cfg.transformer, name="fusion")(x, view_mask)
    elif cfg.fusion == "mean":
      tokens, attn = MeanFusion(cfg.transformer, name="fusion")(x, view_mask)
    else:
      raise ValueError(f"unknown fusion {cfg.fusion!r}; expected 'attention' or 'mean'")
    fused = FusedStateHead(cfg.fused, name="fused_head")(tokens[:, 0], proprio)
    return EncoderOutput(fused=fused, tokens=tokens, attention=attn)


# --------------------------------------------------------------------------- heads


@dataclasses.dataclass(frozen=True)
class PredictionHeadConfig:
  """SimSiam-style predictor: d -> hidden (256) -> ReLU -> d; ``dtype``: computation dtype."""

  hidden_dim: int = 256
  dtype: Any = F32


class PredictionHead(nn.Module):
  """``(..., d) -> (..., d)`` float32: Dense(hidden) ReLU Dense(d) (no normalisation)."""

  config: PredictionHeadConfig = PredictionHeadConfig()

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    d = x.shape[-1]
    x = nn.Dense(self.config.hidden_dim, dtype=self.config.dtype, name="fc1")(x)
    x = nn.relu(x)
    return nn.Dense(d, dtype=self.config.dtype, name="fc2")(x).astype(F32)


@dataclasses.dataclass(frozen=True)
class DynamicsConfig:
  """Latent dynamics ensemble member: Dense(d+A -> hidden) LayerNorm ReLU Dense(-> d), L2.

  ``dtype``: computation dtype of the Dense layers (LayerNorm and the L2 output: float32)."""

  hidden_dim: int = 512
  dtype: Any = F32


class DynamicsMember(nn.Module):
  """One member: ``z (B, d), a (B, A) -> (B, d)`` L2-normalised."""

  config: DynamicsConfig = DynamicsConfig()

  @nn.compact
  def __call__(self, z: jax.Array, a: jax.Array) -> jax.Array:
    d = z.shape[-1]
    x = jnp.concatenate([z, a.astype(z.dtype)], axis=-1)
    x = nn.Dense(self.config.hidden_dim, dtype=self.config.dtype, name="fc1")(x)
    x = nn.LayerNorm(dtype=F32, name="norm")(x)
    x = nn.relu(x)
    x = nn.Dense(d, dtype=self.config.dtype, name="fc2")(x)
    return l2_normalize(x.astype(F32))


class DynamicsEnsemble(nn.Module):
  """``num_members`` independent members with stacked parameters (``nn.vmap``).

  ``z (B, d), a (B, A) -> (K, B, d)``, each L2-normalised. Parameters have a leading ``K`` axis.
  """

  num_members: int = 5
  config: DynamicsConfig = DynamicsConfig()

  @nn.compact
  def __call__(self, z: jax.Array, a: jax.Array) -> jax.Array:
    members = nn.vmap(
      DynamicsMember,
      variable_axes={"params": 0},
      split_rngs={"params": True},
      in_axes=None,
      out_axes=0,
      axis_size=self.num_members,
    )
    return members(self.config, name="members")(z, a)


def sample_member(key: jax.Array, preds: jax.Array, per_sample: bool = False) -> jax.Array:
  """Picks a random ensemble member: ``preds (K, B, d) -> (B, d)``.

  ``per_sample=False`` (default) uses one member for the whole batch; True draws one per row.
  """
  k, b = preds.shape[0], preds.shape[1]
  if per_sample:
    idx = jax.random.randint(key, (b,), 0, k)
    return preds[idx, jnp.arange(b)]
  return preds[jax.random.randint(key, (), 0, k)]


@dataclasses.dataclass(frozen=True)
class ActorCriticConfig:
  """Linear actor/critic heads.

  Attributes:
    actor_init_scale: orthogonal init scale of the actor mean layer (0.01, the usual PPO
      choice: near-zero initial mean).
    critic_init_scale: orthogonal init scale of the critic (1.0).
    log_std_init: initial state-independent log-std (0.0).
    standardize_input: feed the heads ``clip((fused - mean) / sqrt(var + 1e-8), +-10)`` with a
      per-feature running mean / var held in the ``"head_norm"`` variable collection (not
      trained: the heads see them through ``stop_gradient``; ``update_head_norm`` moves them).
      Off in the paper; the observation standardisation of state PPO, applied to the fused state.
    standardize_scale: with ``standardize_input``, divide by the running std (True); False only
      centres, ``fused - mean`` (separates centring from scaling; the variance is still tracked).
    dtype: computation dtype of the two Dense layers (outputs and log-std: float32).
  """

  actor_init_scale: float = 0.01
  critic_init_scale: float = 1.0
  log_std_init: float = 0.0
  standardize_input: bool = False
  standardize_scale: bool = True
  dtype: Any = F32

  def __post_init__(self):
    if not self.standardize_scale and not self.standardize_input:
      raise ValueError("standardize_scale=False (centre only) needs standardize_input=True")


HEAD_NORM = "head_norm"  # variable collection of ActorCritic's input statistics
# The statistics' sample count is capped at this many samples, so they follow the encoder as it
# trains (an exponential window of about this many fused states) instead of averaging all history.
HEAD_NORM_MAX_COUNT = 262_144.0


def update_head_norm(variables, fused: jax.Array, axis_name: Optional[str] = None):
  """``variables`` (an ActorCritic's, or a model's holding one) with the ``"head_norm"`` moments
  moved by the fused states ``(N, d)`` the policy acted on (``normalize.update_moments``, count
  capped at ``HEAD_NORM_MAX_COUNT``); ``variables`` unchanged if it has no such collection.
  ``axis_name``: the samples of all devices along that mapped axis."""
  if HEAD_NORM not in variables:
    return variables

  def update(stats):
    count = jnp.minimum(stats["count"], HEAD_NORM_MAX_COUNT)
    mean, var, count = normalize.update_moments(
      stats["mean"], stats["var"], count, fused.astype(F32), axis_name
    )
    return {"mean": mean, "var": var, "count": count}

  return {**variables, HEAD_NORM: _map_stats(variables[HEAD_NORM], update)}


def _map_stats(tree, fn):
  """Applies ``fn`` to every ``{"mean", "var", "count"}`` dict in ``tree``."""
  if isinstance(tree, dict) and "count" in tree and "mean" in tree:
    return fn(tree)
  return {k: _map_stats(v, fn) for k, v in tree.items()}


class ActorCritic(nn.Module):
  """Fused state ``(B, d)`` -> ``(mean (B, A), log_std (A,), value (B,))``.

  Gaussian policy with a state-independent log-std parameter; no tanh (actions are clipped
  only when sent to the env). With ``standardize_input`` the heads read the standardised fused
  state (statistics in the ``"head_norm"`` collection, see :func:`update_head_norm`).
  """

  action_size: int
  config: ActorCriticConfig = ActorCriticConfig()

  @nn.compact
  def __call__(self, fused: jax.Array):
    cfg = self.config
    if cfg.standardize_input:
      m0, v0, c0 = normalize.init_moments(fused.shape[-1:])
      mu = jax.lax.stop_gradient(self.variable(HEAD_NORM, "mean", lambda: m0).value)
      var = jax.lax.stop_gradient(self.variable(HEAD_NORM, "var", lambda: v0).value)
      self.variable(HEAD_NORM, "count", lambda: c0)
      fused = fused.astype(F32)
      fused = normalize.standardize(fused, mu, var) if cfg.standardize_scale else fused - mu
    mean = nn.Dense(
      self.action_size,
      kernel_init=nn.initializers.orthogonal(cfg.actor_init_scale),
      bias_init=nn.initializers.zeros,
      dtype=cfg.dtype,
      name="actor",
    )(fused)
    log_std = self.param("log_std", nn.initializers.constant(cfg.log_std_init), (self.action_size,))
    value = nn.Dense(
      1,
      kernel_init=nn.initializers.orthogonal(cfg.critic_init_scale),
      bias_init=nn.initializers.zeros,
      dtype=cfg.dtype,
      name="critic",
    )(fused)[..., 0]
    return mean.astype(F32), log_std, value.astype(F32)
