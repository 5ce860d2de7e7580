"""Keypoint3D (Chen, Abbeel, Pathak, ICML 2021, "Unsupervised Learning of Visual 3D Keypoints
for Control") on this project's PPO loop: ``--algo keypoint3d``.

Per view ``v`` a keypoint detector (its own CNN) maps the crop to ``K`` heatmaps and ``K`` depth
maps. Keypoint ``k`` of view ``v`` is the heatmap's expected pixel ``(u, v)`` and expected depth
``d``; unprojected through the camera's known intrinsics and extrinsics (``envs.render.rig``) it
is a 3-D point ``x_vk`` in the world (the rig frame for Ant's tracking cameras), expressed in the
env's normalised workspace (:data:`WORKSPACES`). Each view also gives every keypoint a
confidence ``s_vk`` (softmax over ``k`` of the mean heatmap logit). The fused keypoint is the
confidence-weighted mean over views, ``x_k = sum_v s_vk x_vk / sum_v s_vk``, with confidence
``s_k = mean_v s_vk``; the policy reads ``concat(x_k, 2 (K s_k - 1), proprio)`` through an MLP
(Dense 512 ReLU, Dense 64 tanh, Dense 64 tanh) whose output is the fused state of the linear
actor / critic heads (:class:`mfsc_jax.networks.ActorCritic`).

Losses added to PPO's on every minibatch (coefficients: ``kp_*`` fields of the config):

* multi-view consistency ``L_mv = mean_{b,i,j,k,c} (x_bjkc - sg(x_bikc))^2`` over views ``i, j``
  (``sg``: stop-gradient), weight 0.05;
* reconstruction ``L_ae``: the fused keypoints are projected into every view's crop, drawn as
  Gaussians of width ``0.75 mean_depth / depth`` heatmap cells scaled by ``s_k K / 2``
  ("decode attention"), and a per-view decoder maps them to the crop; mean squared error against
  the crop in [0, 1] (resized to the decoder's output size), weight 5.0;
* separation ``L_sep = mean_{b,k,l} 1 / (1000 |m_bk - m_bl|^2 + 1)`` of the views' mean points
  ``m_k = mean_v x_vk``, weight 0.0025 (0.005 in the original's Ant command).

Hyperparameters from the public code (``buoyancy99/unsup-3d-keypoints``, its Meta-World command
and ``experiments/common/parse.py``): 32 keypoints, 16 base filters, detector
Conv(4x4 s2, f) ReLU Conv(3x3 s2, 2f) ReLU Conv(4x4 s2, 4f) ReLU + 1x1 heads (logits x 5),
decoder Conv(3x3, 4f) ConvT(4 s2, 2f) ConvT(3 s2, f) ConvT(4 s2, C), mean depth 0.5 (Ant 1.7:
``--kp-mean-depth 1.7``), crop offsets passed to the geometry (``--offset_crop``).

Where this departs from that code:

* one detector per view (the original's ``--independent_pred``; its Meta-World command shares
  one CNN over the views' stacked channels) -- the issue asks for per-view encoders;
* the losses are trained jointly with PPO only (its ``-j``); the original also takes 400 extra
  keypoint-only Adam steps per update from a 10^5-observation buffer, and its keypoint net has
  its own gradient clip (one global clip here);
* no first-frame decoding (``--decode_first_frame``), no keypoint noise before decoding (it is
  only used in those extra steps), frames stacked in channels (Ant's ``--latent_stack`` is not
  implemented: ``K x frame_stack`` keypoints instead);
* heatmap cell ``j`` sits at crop pixel ``(j + 0.5) h / hs`` (the original spreads the cell
  centres over the whole crop, edge to edge) and geometry is done in pixels with the rig's
  pinhole matrices instead of OpenGL's normalised projection; the policy MLP is shared by actor
  and critic (SB3's PPO gives each its own 64-64 tanh MLP);
* pixels enter the CNN on [-1, 1] (``networks.scale_pixels``), the decoder's target on [0, 1];
* the original crops 128-px renders to 108 (a 12 x 12 heatmap, as the ``paper`` preset); the
  ``fast`` preset's 56-px crop gives a 5 x 5 heatmap (keypoints are still sub-cell expectations).

Missing views (``view_mask``, evaluation's ``missing:<view>``): a missing view gets no weight in
the fused keypoints (they come from the views present) and no part in ``L_mv``. The noisy view
has no camera, so ``--noisy-view`` is refused.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, NamedTuple, Optional, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from envs.render import image as image_ops
from mfsc_jax import distributed, networks
from mfsc_jax.config import ConfigError, TrainConfig

F32 = jnp.float32
EPS = 1e-8

# env family -> (its cameras in envs.render.rig, workspace centre (3,), workspace scale (3,)):
# keypoints are given to the policy and to L_mv / L_sep as (world - centre) / scale. Meta-World's
# numbers are the original's normalisation matrix; Ant's frame follows the torso's ground point
# (the rig frame of tracking cameras).
WORKSPACES: Dict[str, Tuple[str, Tuple[float, ...], Tuple[float, ...]]] = {
  "metaworld": ("METAWORLD_CAMERAS", (0.02, 0.66, 0.08), (0.15, 0.18, 0.3)),
  "ant": ("ANT_CAMERAS", (0.0, 0.0, 0.3), (1.0, 1.0, 0.5)),
  "toy": ("TOY_CAMERAS", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
}


def cameras_of(env: str):
  """The ``envs.render.rig`` cameras of ``env``'s family (imports mujoco)."""
  from envs.render import rig

  return getattr(rig, WORKSPACES[_family(env)][0])


def _family(env: str) -> str:
  return env.split("/")[0].split("-")[0]


@dataclasses.dataclass(frozen=True)
class KeypointConfig:
  """Keypoint3D's encoder for ``V`` views (matrices as nested tuples: hashable).

  Attributes:
    intrinsics: (V, 3, 3) pinhole matrices in pixels of the full ``image_size`` render.
    extrinsics: (V, 4, 4) world -> camera (``envs.render.rig``).
    centre, scale: (3,) the workspace normalisation (:data:`WORKSPACES`).
    image_size: render size H (crop offsets are relative to it).
    crop_size: network input size h (the acting crop is centred).
    channels: C per view (3 x frame_stack), the decoder's output channels.
    num_keypoints: keypoints K (per frame; x frame_stack in total).
    filters: base filters f of detector and decoder.
    mean_depth: metres; depths are ``2 mean_depth sigmoid(.)``.
    feature_dim: width of the policy MLP's first layer.
    decode_attention: scale each Gaussian by ``s_k K / 2``.
    dtype: conv / dense computation dtype (params, softmax, geometry float32).
  """

  intrinsics: Tuple
  extrinsics: Tuple
  centre: Tuple[float, float, float]
  scale: Tuple[float, float, float]
  image_size: int
  crop_size: int
  channels: int = 3
  num_keypoints: int = 32
  filters: int = 16
  mean_depth: float = 0.5
  feature_dim: int = 512
  decode_attention: bool = True
  dtype: Any = F32

  @property
  def num_views(self) -> int:
    return len(self.intrinsics)

  def make_encoder(self) -> "Keypoint3DEncoder":
    return Keypoint3DEncoder(self)


def views_of(config: TrainConfig) -> Tuple[str, ...]:
  """The views ``config`` trains on (its ``views``, else all of the env family's cameras, which
  are the envs' default views in order)."""
  if config.views is not None:
    return tuple(config.views)
  return tuple(c.name for c in cameras_of(config.env))


def check_config(cfg: TrainConfig, explicit: Tuple[str, ...] = ()) -> None:
  """ConfigError for Keypoint3D options that cannot run (called by ``config.validate``)."""
  if cfg.algo != "keypoint3d":
    bad = [f for f in explicit if f.startswith("kp_")]
    if bad:
      raise ConfigError(f"option(s) {', '.join(bad)} apply only to --algo keypoint3d")
    return
  family = _family(cfg.env)
  if family not in WORKSPACES:
    raise ConfigError(
      f"--algo keypoint3d needs the env's camera matrices; known for {', '.join(WORKSPACES)}, "
      f"not {cfg.env!r}"
    )
  if cfg.noisy_view:
    raise ConfigError("--algo keypoint3d cannot use --noisy-view: that stream has no camera")
  if detector_size(cfg.crop_size) < 1:
    raise ConfigError(f"--algo keypoint3d needs crop_size >= 22 (got {cfg.crop_size})")
  for name in ("kp_num_keypoints", "kp_filters", "kp_feature_dim"):
    if getattr(cfg, name) < 1:
      raise ConfigError(f"{name} must be >= 1 (got {getattr(cfg, name)})")
  if cfg.kp_mean_depth <= 0:
    raise ConfigError(f"kp_mean_depth must be > 0 metres (got {cfg.kp_mean_depth})")


def encoder_config(config: TrainConfig) -> KeypointConfig:
  """Keypoint3D's encoder for ``config``'s env, views and crop."""
  from envs.render import rig

  _, centre, scale = WORKSPACES[_family(config.env)]
  by_name = {c.name: c for c in cameras_of(config.env)}
  views = views_of(config)
  unknown = [v for v in views if v not in by_name]
  if unknown:
    raise ConfigError(f"keypoint3d: no camera for view(s) {', '.join(unknown)}")
  k, e = rig.camera_matrices([by_name[v] for v in views], config.image_size, config.image_size)
  as_tuple = lambda a: tuple(map(as_tuple, a)) if np.ndim(a) else float(a)  # noqa: E731
  return KeypointConfig(
    intrinsics=as_tuple(k),
    extrinsics=as_tuple(e),
    centre=tuple(map(float, centre)),
    scale=tuple(map(float, scale)),
    image_size=config.image_size,
    crop_size=config.crop_size,
    channels=3 * config.frame_stack,
    num_keypoints=config.kp_num_keypoints * config.frame_stack,
    filters=config.kp_filters,
    mean_depth=config.kp_mean_depth,
    feature_dim=config.kp_feature_dim,
    decode_attention=config.kp_decode_attention,
    dtype=jnp.dtype(config.compute_dtype),
  )


# --------------------------------------------------------------------------- geometry


def detector_size(h: int) -> int:
  """Heatmap size of an ``h`` crop: three VALID convs (4 s2, 3 s2, 4 s2)."""
  for k in (4, 3, 4):
    h = (h - k) // 2 + 1
  return h


def unproject(uv, depth, intrinsics, extrinsics):
  """Pixels ``uv (..., 2)`` of the full render and depths ``(...)`` (metres along the optical
  axis) of one camera ``K (3, 3)``, ``E (4, 4)`` -> world points ``(..., 3)``."""
  xc = (uv[..., 0] - intrinsics[0, 2]) * depth / intrinsics[0, 0]
  yc = -(uv[..., 1] - intrinsics[1, 2]) * depth / intrinsics[1, 1]
  cam = jnp.stack([xc, yc, -depth], -1)
  return (cam - extrinsics[:3, 3]) @ extrinsics[:3, :3]  # R^T (p_c - t), R = E[:3, :3]


def project(points, intrinsics, extrinsics):
  """World points ``(..., 3)`` -> (pixels ``(..., 2)``, depth ``(...)``) of one camera (the
  inverse of :func:`unproject`; ``envs.render.rig.project`` in numpy)."""
  cam = points @ extrinsics[:3, :3].T + extrinsics[:3, 3]
  depth = -cam[..., 2]
  safe = jnp.where(jnp.abs(depth) < EPS, EPS, depth)
  u = intrinsics[0, 2] + intrinsics[0, 0] * cam[..., 0] / safe
  v = intrinsics[1, 2] - intrinsics[1, 1] * cam[..., 1] / safe
  return jnp.stack([u, v], -1), depth


def cell_centres(hs: int, h: int):
  """Crop-pixel coordinate of each heatmap cell's centre, (hs,)."""
  return (jnp.arange(hs, dtype=F32) + 0.5) * (h / hs)


# --------------------------------------------------------------------------- losses


def multiview_loss(xyz, present=None):
  """``xyz (B, V, K, 3)`` per-view keypoints, ``present`` bool (B, V) -> scalar
  ``mean (x_j - sg(x_i))^2`` over the pairs of present views (i = j included, as the
  original's broadcast)."""
  b, v = xyz.shape[:2]
  present = jnp.ones((b, v), bool) if present is None else present
  diff = xyz[:, None] - jax.lax.stop_gradient(xyz)[:, :, None]  # [b, i, j] = x_j - sg(x_i)
  pair = (present[:, :, None] & present[:, None, :]).astype(F32)
  sq = jnp.mean(jnp.square(diff), axis=(-2, -1))  # (B, V, V)
  return jnp.sum(sq * pair) / jnp.maximum(jnp.sum(pair), 1.0)


def separation_loss(xyz):
  """``xyz (B, K, 3)`` -> scalar ``mean_{b,k,l} 1 / (1000 |x_k - x_l|^2 + 1)``."""
  d2 = jnp.sum(jnp.square(xyz[:, :, None] - xyz[:, None]), -1)
  return jnp.mean(1.0 / (1000.0 * d2 + 1.0))


def reconstruction_loss(decoded, target):
  """Mean squared error of decoded images and their targets (any equal shapes)."""
  return jnp.mean(jnp.square(decoded.astype(F32) - target.astype(F32)))


def gaussian_maps(uv_cells, std_cells, weight, hs: int):
  """Keypoints at heatmap-cell coordinates ``uv_cells (..., K, 2)`` (cell ``j``'s centre at
  ``j``), widths ``std_cells (..., K)`` and weights ``(..., K)`` -> maps ``(..., hs, hs, K)``,
  ``weight exp(-|g - uv|^2 / (2 std^2))``."""
  g = jnp.arange(hs, dtype=F32)
  du = jnp.square(g[None, :, None] - uv_cells[..., None, None, :, 0])  # (..., 1, hs, K): column j
  dv = jnp.square(g[:, None, None] - uv_cells[..., None, None, :, 1])  # (..., hs, 1, K): row i
  var = jnp.square(std_cells)[..., None, None, :]
  return weight[..., None, None, :] * jnp.exp(-(du + dv) / (2.0 * var))


# --------------------------------------------------------------------------- networks


class KeypointDetector(nn.Module):
  """One view's crop ``(B, h, w, C)`` in [-1, 1] -> (heatmap logits, depth logits), each
  ``(B, hs, hs, K)`` float32."""

  config: KeypointConfig

  @nn.compact
  def __call__(self, x):
    cfg, f = self.config, self.config.filters
    for i, (ch, k) in enumerate(((f, 4), (2 * f, 3), (4 * f, 4))):
      x = nn.Conv(ch, (k, k), strides=(2, 2), padding="VALID", dtype=cfg.dtype, name=f"conv{i}")(x)
      x = nn.relu(x)
    heat = nn.Conv(cfg.num_keypoints, (1, 1), dtype=cfg.dtype, name="heatmap")(x)
    z = nn.Conv(cfg.num_keypoints, (1, 1), dtype=cfg.dtype, name="depth")(x)
    return 5.0 * heat.astype(F32), z.astype(F32)


class KeypointDecoder(nn.Module):
  """One view's Gaussian maps ``(B, hs, hs, K)`` -> image ``(B, ho, ho, C)`` in [0, 1] (not
  clipped), ``ho = 8 hs + 12``."""

  config: KeypointConfig
  channels: int

  @nn.compact
  def __call__(self, x):
    cfg, f = self.config, self.config.filters
    x = nn.relu(nn.Conv(4 * f, (3, 3), padding="SAME", dtype=cfg.dtype, name="conv")(x))
    for i, (ch, k) in enumerate(((2 * f, 4), (f, 3))):
      x = nn.ConvTranspose(ch, (k, k), (2, 2), padding="VALID", dtype=cfg.dtype, name=f"up{i}")(x)
      x = nn.relu(x)
    x = nn.ConvTranspose(
      self.channels, (4, 4), (2, 2), padding="VALID", dtype=cfg.dtype, name="out"
    )(x)
    return x.astype(F32) * 0.5 + 0.5


class KeypointOutput(NamedTuple):
  """What :class:`Keypoint3DEncoder` returns (``fused`` is what the policy reads).

  Attributes:
    fused: (B, 64) policy features.
    keypoints: (B, K, 3) fused keypoints, normalised workspace coordinates.
    confidence: (B, K) fused confidence ``s_k`` (sums to 1 over K).
    view_keypoints: (B, V, K, 3) each view's keypoints (normalised).
    view_confidence: (B, V, K).
    present: bool (B, V) the views that took part.
  """

  fused: jax.Array
  keypoints: jax.Array
  confidence: jax.Array
  view_keypoints: jax.Array
  view_confidence: jax.Array
  present: jax.Array


def _per_view(module, config, **kw):
  """``module`` with its own parameters for each view, mapped over axis 1 (views)."""
  return nn.vmap(
    module,
    variable_axes={"params": 0},
    split_rngs={"params": True},
    in_axes=1,
    out_axes=1,
    axis_size=config.num_views,
  )(config, **kw)


class Keypoint3DEncoder(nn.Module):
  """Multi-view pixels -> 3-D keypoints -> policy features (module docstring)."""

  config: KeypointConfig

  def setup(self):
    cfg = self.config
    self.detector = _per_view(KeypointDetector, cfg, name="detector")
    self.decoder = _per_view(KeypointDecoder, cfg, channels=cfg.channels, name="decoder")
    self.policy_mlp = [nn.Dense(cfg.feature_dim, dtype=cfg.dtype, name="fc0")] + [
      nn.Dense(64, dtype=cfg.dtype, name=f"fc{i}") for i in (1, 2)
    ]

  def _matrices(self):
    cfg = self.config
    return (
      jnp.asarray(cfg.intrinsics, F32),
      jnp.asarray(cfg.extrinsics, F32),
      jnp.asarray(cfg.centre, F32),
      jnp.asarray(cfg.scale, F32),
    )

  def default_offsets(self, b: int):
    """The acting crop's offsets (top, left), int32 (B, V, 2): centred as ``center_crop``."""
    off = (self.config.image_size - self.config.crop_size) // 2
    return jnp.full((b, self.config.num_views, 2), off, jnp.int32)

  def __call__(self, pixels, view_mask=None, proprio=None, crop_offsets=None) -> KeypointOutput:
    """``pixels`` (B, V, h, w, C) uint8 (or float in [-1, 1]), ``view_mask`` bool (B, V),
    ``proprio`` (B, P), ``crop_offsets`` int (B, V, 2) (top, left) of each crop in the render
    (None: centred)."""
    cfg = self.config
    b, v, h = pixels.shape[0], pixels.shape[1], pixels.shape[2]
    if v != cfg.num_views:
      raise ValueError(f"keypoint3d encoder built for {cfg.num_views} views, got {v}")
    intr, extr, centre, scale = self._matrices()
    offsets = self.default_offsets(b) if crop_offsets is None else crop_offsets
    present = jnp.ones((b, v), bool) if view_mask is None else jnp.asarray(view_mask, bool)
    logits, zlog = self.detector(networks.scale_pixels(pixels))  # (B, V, hs, hs, K)
    hs, k = logits.shape[2], logits.shape[-1]
    flat = logits.reshape(b, v, hs * hs, k)
    heat = jax.nn.softmax(flat, axis=2)
    g = cell_centres(hs, h)
    gu, gv = jnp.tile(g, hs), jnp.repeat(g, hs)  # cell (i, j) -> column g[j], row g[i]
    u = jnp.einsum("bvnk,n->bvk", heat, gu) + offsets[..., 1:2].astype(F32)
    vv = jnp.einsum("bvnk,n->bvk", heat, gv) + offsets[..., 0:1].astype(F32)
    heat_d = (heat + EPS) / jnp.sum(heat + EPS, axis=2, keepdims=True)
    depth_map = 2.0 * cfg.mean_depth * jax.nn.sigmoid(zlog.reshape(b, v, hs * hs, k))
    depth = jnp.sum(heat_d * depth_map, axis=2)  # (B, V, K)
    world = jax.vmap(unproject, in_axes=(1, 1, 0, 0), out_axes=1)(
      jnp.stack([u, vv], -1), depth, intr, extr
    )
    view_xyz = (world - centre) / scale  # (B, V, K, 3)
    view_conf = jax.nn.softmax(jnp.mean(flat, axis=2), axis=-1)  # (B, V, K)
    w = view_conf * present[..., None]
    xyz = jnp.sum(w[..., None] * view_xyz, 1) / (jnp.sum(w, 1)[..., None] + EPS)
    n_present = jnp.maximum(jnp.sum(present, 1, keepdims=True), 1).astype(F32)
    conf = jnp.sum(w, 1) / n_present
    feats = [xyz.reshape(b, -1), 2.0 * (conf * k - 1.0)]
    if proprio is not None and proprio.shape[-1] > 0:
      feats.append(proprio.astype(F32))
    x = nn.relu(self.policy_mlp[0](jnp.concatenate(feats, -1)))
    x = jnp.tanh(self.policy_mlp[2](jnp.tanh(self.policy_mlp[1](x))))
    out = KeypointOutput(x.astype(F32), xyz, conf, view_xyz, view_conf, present)
    if self.is_initializing():
      self.decode(out, offsets)
    return out

  def gaussians(self, out: KeypointOutput, crop_offsets):
    """The fused keypoints drawn in every view's crop: (B, V, hs, hs, K)."""
    cfg = self.config
    intr, extr, centre, scale = self._matrices()
    hs, h = detector_size(cfg.crop_size), cfg.crop_size
    world = out.keypoints * scale + centre  # (B, K, 3)
    uv, depth = jax.vmap(project, in_axes=(None, 0, 0), out_axes=1)(world, intr, extr)
    crop_uv = uv - crop_offsets[..., None, ::-1].astype(F32)  # (B, V, K, 2) minus (left, top)
    uv_cells = crop_uv * (hs / h) - 0.5
    std = 0.75 * cfg.mean_depth / jnp.maximum(depth, 1e-3)
    weight = jnp.ones_like(depth)
    if cfg.decode_attention:
      weight = weight * out.confidence[:, None] * out.confidence.shape[-1] / 2.0
    return gaussian_maps(uv_cells, std, weight, hs)

  def decode(self, out: KeypointOutput, crop_offsets):
    """Decoded crops (B, V, ho, ho, C) from the fused keypoints; ``crop_offsets`` as in
    :meth:`__call__` (not None)."""
    return self.decoder(self.gaussians(out, crop_offsets))


# --------------------------------------------------------------------------- training


@dataclasses.dataclass(frozen=True)
class KeypointLosses:
  """Keypoint3D's terms for the learner (the interface of
  :class:`mfsc_jax.representation.RepresentationLosses`)."""

  config: TrainConfig
  agent: Any
  rows: int
  dp: Any = distributed.Local()

  dynamics_loss = False

  def augment(self, key, pixels):
    """Minibatch pixels uint8 (B, V, H, W, C) -> (crops (B, V, h, w, C), offsets (B, V, 2)):
    random per-view crops (``train_augment == "crop"``) or centred ones."""
    cfg = self.config
    b, v, h, w, _ = pixels.shape
    if cfg.train_augment == "crop":
      offsets = self.dp.draw(
        lambda k, n: image_ops.crop_offsets(k, n, v, h, w, cfg.crop_size), key, b
      )
    else:
      offsets = jnp.full((b, v, 2), (h - cfg.crop_size) // 2, jnp.int32)
    return image_ops.crop_at(pixels, offsets, cfg.crop_size), offsets

  def encode(self, params, x, proprio, acting_mask, *_keys):
    pixels, offsets = x
    out = self.agent.apply(
      params, pixels, acting_mask, proprio, offsets, method=lambda m, *a: m.encoder(*a)
    )
    return out, None, x

  def terms(self, params, target_params, out, out_masked, x, batch, *_keys):
    cfg = self.config
    pixels, offsets = x
    decoded = self.agent.apply(params, out, offsets, method=lambda m, *a: m.encoder.decode(*a))
    target = jax.image.resize(
      pixels.astype(F32) / 255.0, pixels.shape[:2] + decoded.shape[2:], "nearest"
    )
    terms = {
      "ae": reconstruction_loss(decoded, target),
      "mv": multiview_loss(out.view_keypoints, out.present),
      "sep": separation_loss(jnp.mean(out.view_keypoints, 1)),
    }
    metrics = {"keypoint_confidence_max": jnp.mean(jnp.max(out.confidence, -1))}
    del target_params, out_masked, batch, cfg
    return terms, metrics

  def total(self, ppo_loss, terms):
    cfg = self.config
    return (
      ppo_loss
      + cfg.kp_ae_coef * terms["ae"]
      + cfg.kp_multiview_coef * terms["mv"]
      + cfg.kp_separation_coef * terms["sep"]
    )

  def target_update(self, target_params, params):
    return target_params

  def initial_target(self, params) -> Optional[Dict]:
    return {}
