"""SAC's networks (Flax Linen): the critic's encoder, twin Q heads, a tanh-Gaussian actor.

:class:`SACAgent` is an :class:`mfsc_jax.agent.Agent` (so :mod:`mfsc_jax.representation`'s
L_fus / L_rec / L_dyn run on it unchanged: ``encode``, ``predict`` and ``dynamics`` are the
Agent's) whose PPO heads are replaced by SAC's:

* critic: the MFSC encoder (view CNN -> fusion -> L2-normalised fused state ``z (B, d)``)
  followed by two MLPs ``Q_i(z, a)`` (``hidden_layers`` x ``hidden_dim``, ReLU);
* actor: an MLP on the critic's fused state, read without gradient (the actor never trains
  the encoder, as in SAC-AE / DrQ), giving the mean and a log-std squashed into
  ``[log_std_min, log_std_max]`` (DrQ's ``tanh`` rescaling) of a Gaussian whose samples are
  squashed by ``tanh``;
* MFSC: the prediction head and the dynamics ensemble, on the critic's encoder.

Parameters live in one tree ``{"params": {"encoder", "q", "actor", "predictor",
"dynamics_model"}}``; :mod:`mfsc_jax.sac_training` updates its parts with separate optimisers.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from mfsc_jax import networks
from mfsc_jax.agent import Agent
from mfsc_jax.sac_config import SACConfig

F32 = jnp.float32


@dataclasses.dataclass(frozen=True)
class HeadConfig:
  """The Q and actor MLPs: ``layers`` x ``hidden`` ReLU; the actor's log-std bounds."""

  hidden: int = 1024
  layers: int = 2
  log_std_min: float = -10.0
  log_std_max: float = 2.0


def _mlp(x, hidden: int, layers: int, out: int, name: str):
  init = nn.initializers.orthogonal()
  for i in range(layers):
    x = nn.relu(nn.Dense(hidden, kernel_init=init, name=f"{name}_fc{i}")(x))
  return nn.Dense(out, kernel_init=init, name=f"{name}_out")(x)


class TwinQ(nn.Module):
  """``z (B, d), a (B, A) -> (q1 (B,), q2 (B,))``."""

  config: HeadConfig = HeadConfig()

  @nn.compact
  def __call__(self, z, a):
    x = jnp.concatenate([z.astype(F32), a.astype(F32)], axis=-1)
    cfg = self.config
    return tuple(_mlp(x, cfg.hidden, cfg.layers, 1, f"q{i}")[..., 0] for i in (1, 2))


class TanhGaussianActor(nn.Module):
  """``z (B, d) -> (mean (B, A), log_std (B, A))`` of the pre-tanh Gaussian."""

  action_size: int
  config: HeadConfig = HeadConfig()

  @nn.compact
  def __call__(self, z):
    cfg = self.config
    out = _mlp(z.astype(F32), cfg.hidden, cfg.layers, 2 * self.action_size, "pi")
    mean, log_std = jnp.split(out, 2, axis=-1)
    log_std = jnp.tanh(log_std)
    log_std = cfg.log_std_min + 0.5 * (cfg.log_std_max - cfg.log_std_min) * (log_std + 1.0)
    return mean, log_std


class SACAgent(Agent):
  """Critic encoder + twin Q + actor (+ MFSC's prediction head and dynamics ensemble)."""

  head_config: HeadConfig = HeadConfig()

  def setup(self):
    self.encoder = networks.MFSCEncoder(self.encoder_config)
    self.q = TwinQ(self.head_config)
    self.actor = TanhGaussianActor(self.action_size, self.head_config)
    if self.representation_heads:
      self.predictor = networks.PredictionHead()
      self.dynamics_model = networks.DynamicsEnsemble(num_members=self.dyn_members)

  def __call__(self, pixels, proprio, action):
    """Touches every submodule (used for ``init``)."""
    out = self.encoder(pixels, proprio=proprio)
    q = self.q(out.fused, action)
    self.actor(out.fused)
    if self.representation_heads:
      self.predictor(out.tokens)
      self.dynamics_model(out.fused, action)
    return q

  def q_values(self, fused, action):
    """Fused state (B, d), action (B, A) -> (q1 (B,), q2 (B,))."""
    return self.q(fused, action)

  def pi(self, fused):
    """Fused state (B, d) -> (mean, log_std) (B, A) of the pre-tanh Gaussian (no gradient
    into the fused state)."""
    return self.actor(jax.lax.stop_gradient(fused))


def encoder_config(cfg: SACConfig) -> networks.EncoderConfig:
  """The critic's encoder: DrQ's conv stack (``cnn_layers`` x ``cnn_channels``, stride 2 then
  1) -> d = ``latent_dim``; mfsc fuses its views by self-attention, sac reads one view
  (fusion ``mean`` over one view: the fused state is its L2-normalised embedding)."""
  dtype = jnp.dtype(cfg.compute_dtype)
  return networks.EncoderConfig(
    view=networks.ViewEncoderConfig(
      channels=cfg.cnn_channels, num_layers=cfg.cnn_layers, embed_dim=cfg.latent_dim, dtype=dtype
    ),
    transformer=networks.FusionConfig(
      num_layers=cfg.fusion_layers,
      num_heads=cfg.fusion_heads,
      mlp_dim=2 * cfg.latent_dim,
      dtype=dtype,
    ),
    fused=networks.FusedStateConfig(dtype=dtype),
    fusion="attention" if cfg.algo == "mfsc" else "mean",
  )


def make_agent(cfg: SACConfig, action_size: int) -> SACAgent:
  return SACAgent(
    encoder_config(cfg),
    action_size,
    cfg.algo == "mfsc",
    cfg.dyn_members,
    head_config=HeadConfig(cfg.hidden_dim, cfg.hidden_layers, cfg.log_std_min, cfg.log_std_max),
  )
