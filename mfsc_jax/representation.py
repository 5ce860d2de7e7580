"""MFSC's representation losses on an encoder's outputs: L_fus, L_rec, L_dyn.

Any learner that encodes a minibatch with :class:`mfsc_jax.agent.Agent` can add these terms
to its own loss (PPO here, :mod:`mfsc_jax.learner`). Per minibatch of ``B`` rows (this device's
rows; shape letters in :mod:`mfsc_jax.agent`):

* ``L_fus`` (bisimulation, ``config.bisim``): fused states ``z (B, d)``, rewards ``(B,)`` and a
  member of the dynamics ensemble's prediction of the next fused state (no gradient) ->
  ``losses.bisimulation_loss`` over all pairs of the (global) minibatch.
* ``L_rec`` (masked latent reconstruction, ``config.mlr``): the minibatch's pixels with a cube
  mask, intensity jitter and some views dropped are encoded; the prediction head maps their
  tokens ``(B, V + 1, d)`` to the clean input's tokens (no gradient; the EMA target encoder's
  with ``momentum_target``). Weighted by ``config.rec_coef``.
* ``L_dyn`` (``config.dyn``): the dynamics ensemble's prediction from ``(z, action)`` against
  the encoding of the next observation (no gradient; EMA target encoder with
  ``momentum_target``), masked where the stored next observation is a reset.

Randomness is drawn at the global minibatch size (``dp.draw``), so masks and crops of a row do
not depend on the device count (:mod:`mfsc_jax.distributed`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, Optional, Tuple

import jax
import jax.numpy as jnp

from mfsc_jax import agent as agent_lib
from mfsc_jax import distributed, losses, masking, networks
from mfsc_jax.agent import Agent
from mfsc_jax.config import TrainConfig


def fused_spread(z, dp=distributed.Local()):
  """``1 - |mean z|^2`` of unit rows ``z (B, d)`` over the whole (all devices') batch, no
  gradient: the mean over all pairs of ``G(z_i, z_j)``; near 0 = the states collapsed."""
  zbar = dp.pmean(jnp.mean(jax.lax.stop_gradient(z).astype(jnp.float32), axis=0))
  return 1.0 - jnp.sum(jnp.square(zbar))


@dataclasses.dataclass(frozen=True)
class RepresentationLosses:
  """The representation terms of ``config`` for ``agent``; ``rows``: this device's rows of a
  minibatch; ``dp``: :class:`distributed.Local` or ``Sharded``."""

  config: TrainConfig
  agent: Agent
  rows: int
  dp: Any = distributed.Local()

  @property
  def enabled(self) -> bool:
    """MFSC only: ppo / rad train the encoder by the PPO loss alone."""
    return self.config.algo == "mfsc"

  @property
  def fusion_loss(self) -> bool:
    return self.enabled and self.config.bisim

  @property
  def reconstruction_loss(self) -> bool:
    return self.enabled and self.config.mlr

  @property
  def dynamics_loss(self) -> bool:
    return self.enabled and self.config.dyn

  @property
  def target_encoder(self) -> bool:
    """An EMA copy of the encoder gives L_rec's / L_dyn's targets (``momentum_target``)."""
    return (
      self.enabled
      and self.config.momentum_target
      and (self.reconstruction_loss or self.dynamics_loss)
    )

  # ------------------------------------------------------------------ encoding
  def augment(self, key, pixels):
    """A minibatch's pixels uint8 (B, V, H, W, C) -> the encoder's input
    (:func:`mfsc_jax.agent.augmented_input`)."""
    return agent_lib.augmented_input(self.config, key, pixels, self.dp.draw)

  def masked_input(self, x, acting_mask, k_mask, k_intensity, k_views):
    """L_rec's input from the clean encoder input ``x`` float (B, V, h, w, C) in [-1, 1] ->
    ``(masked pixels, views present bool (B, V))``: a cube mask over (views x patches),
    intensity jitter, each view dropped with prob. ``view_dropout``. With an acting mask
    ``acting_mask`` (B, V), a view the policy lacked is missing here too, but never all of
    them: then only the acting ones are present."""
    cfg, dp, rows = self.config, self.dp, self.rows
    xm = masking.apply_patch_mask(
      x,
      dp.draw(
        lambda k, n: masking.cube_mask(k, n, cfg.mask_grid, cfg.mask_ratio, cfg.mask_per_sample),
        k_mask,
        rows,
      ),
    )
    xm = xm * dp.draw(
      lambda k, n: masking.intensity_factors(k, n, xm.ndim, dtype=xm.dtype), k_intensity, rows
    )
    present = dp.draw(
      lambda k, n: masking.view_dropout(k, n, x.shape[1], cfg.view_dropout), k_views, rows
    )
    if acting_mask is not None:
      both = present & acting_mask
      present = jnp.where(jnp.any(both, axis=-1, keepdims=True), both, acting_mask)
    return xm, present

  def encode_clean_and_masked(self, params, x, xm, masked_views, proprio, clean_views=None):
    """The clean and masked minibatch (B, V, h, w, C) -> (clean EncoderOutput, masked
    EncoderOutput); ``clean_views`` bool (B, V): the clean branch's views (None: all). With
    ``joint_encoder_pass`` both go through ONE encoder call of 2B rows: the same values as two
    calls (every layer acts per row), one convolution per layer over twice the batch."""
    agent = self.agent
    if not self.config.joint_encoder_pass:
      return (
        agent.apply(params, x, clean_views, proprio, method=Agent.encode),
        agent.apply(params, xm, masked_views, proprio, method=Agent.encode),
      )
    b = x.shape[0]
    clean_views = jnp.ones_like(masked_views) if clean_views is None else clean_views
    both = agent.apply(
      params,
      jnp.concatenate([x, xm]),
      jnp.concatenate([clean_views, masked_views]),
      None if proprio is None else jnp.concatenate([proprio, proprio]),
      method=Agent.encode,
    )
    return jax.tree.map(lambda a: a[:b], both), jax.tree.map(lambda a: a[b:], both)

  def encode(self, params, x, proprio, acting_mask, k_mask, k_intensity, k_views):
    """Encoder input ``x`` (B, V, h, w, C) -> (clean EncoderOutput, masked EncoderOutput or
    None without L_rec, the clean input as the target encoder reads it)."""
    if not self.reconstruction_loss:
      out = self.agent.apply(params, x, acting_mask, proprio, method=Agent.encode)
      return out, None, x
    x = networks.scale_pixels(x)  # uint8 -> [-1, 1], as the encoder would
    xm, present = self.masked_input(x, acting_mask, k_mask, k_intensity, k_views)
    out, out_masked = self.encode_clean_and_masked(params, x, xm, present, proprio, acting_mask)
    return out, out_masked, x

  # ------------------------------------------------------------------ terms
  def terms(
    self, params, target_params, out, out_masked, x, batch, k_crop_next, k_member
  ) -> Tuple[Dict[str, jax.Array], Dict[str, jax.Array]]:
    """-> ``({"fus", "rec", "dyn"}: the enabled terms, metrics)`` of one minibatch.

    Args:
      out, out_masked, x: :meth:`encode`'s outputs.
      batch: rows with ``reward (B,)``, ``action (B, A)``, ``done (B,)``, ``proprio (B, P)``,
        ``next_pixels`` uint8 (B, V, H, W, C) and ``next_proprio (B, P)`` (read by L_dyn).
      target_params: the EMA encoder's ``{"params": {"encoder": ...}}`` (with
        ``momentum_target``; else unused).
    """
    agent, dp, cfg = self.agent, self.dp, self.config
    terms, metrics = {}, {}
    if not self.enabled:
      return terms, metrics
    metrics["fused_spread"] = fused_spread(out.fused, dp)
    if self.fusion_loss or self.dynamics_loss:
      preds = agent.apply(params, out.fused, batch.action, method=Agent.dynamics)  # (K, B, d)
    if self.fusion_loss:
      next_pred = jax.lax.stop_gradient(networks.sample_member(k_member, preds))
      # the spread of L_fus's transition term: ~0 with a ~0 fused_spread is the fixed point a
      # trained ensemble can hold (nothing in L_fus's target keeps the states apart)
      metrics["transition_spread"] = fused_spread(next_pred, dp)
      columns = (
        None if dp.n == 1 else tuple(map(dp.all_gather, (out.fused, batch.reward, next_pred)))
      )
      terms["fus"] = losses.bisimulation_loss(
        out.fused, batch.reward, next_pred, cfg.gamma, columns=columns
      )
    target = target_params if self.target_encoder else params
    if self.reconstruction_loss:
      pred = agent.apply(params, out_masked.tokens, method=Agent.predict)
      if self.target_encoder:
        target_tokens = agent.apply(target, x, None, batch.proprio, method=Agent.encode).tokens
      else:  # with act_view_dropout, under the acting mask (a dropped view's is the mask token's)
        target_tokens = out.tokens
      terms["rec"] = losses.latent_reconstruction_loss(pred, jax.lax.stop_gradient(target_tokens))
    if self.dynamics_loss:
      x_next = agent_lib.augmented_input(cfg, k_crop_next, batch.next_pixels, dp.draw)
      z_next = agent.apply(target, x_next, None, batch.next_proprio, method=Agent.encode).fused
      z_next = jax.lax.stop_gradient(z_next)
      per_row = jax.vmap(lambda p, t: losses.dynamics_loss(p[:, None], t[None]), in_axes=(1, 0))(
        preds, z_next
      )
      valid = 1.0 - batch.done  # the stored next obs after an episode end is a reset
      terms["dyn"] = dp.ratio(jnp.sum(per_row * valid), jnp.sum(valid))
    return terms, metrics

  def total(self, ppo_loss, terms: Dict[str, jax.Array]) -> jax.Array:
    """``ppo_loss + L_fus + rec_coef L_rec + L_dyn`` (the terms that are enabled)."""
    return (
      ppo_loss
      + terms.get("fus", 0.0)
      + self.config.rec_coef * terms.get("rec", 0.0)
      + terms.get("dyn", 0.0)
    )

  def target_update(self, target_params, params):
    """The EMA target encoder after an update of ``params``: ``tau target + (1 - tau) online``."""
    if not self.target_encoder:
      return target_params
    tau = self.config.momentum_tau
    return jax.tree.map(
      lambda t, o: tau * t + (1.0 - tau) * o,
      target_params,
      {"params": {"encoder": params["params"]["encoder"]}},
    )

  def initial_target(self, params) -> Optional[Dict]:
    """The EMA encoder's start: a copy of the encoder ({} without ``momentum_target``)."""
    return {"params": {"encoder": params["params"]["encoder"]}} if self.target_encoder else {}
