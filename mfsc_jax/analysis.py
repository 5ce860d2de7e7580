"""Analysis of trained agents on recorded observations: what the features and actions depend
on (spreads, missing-view shifts, Grad-CAM) and the statistics of evaluation summaries.

Observations are ``pixels (N, V, H, W, C)`` uint8 and ``proprio (N, P)``, e.g.
:func:`collect_observations` flattened over (steps, worlds); they are centre-cropped as when
acting (:func:`mfsc_jax.agent.network_input`). ``params_seed``: one seed's params.
"""

from __future__ import annotations

import functools
import math
from typing import Dict, List, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from scipy import special
from scipy.spatial import distance

from mfsc_jax import losses, networks
from mfsc_jax.agent import Agent, agent_of, make_agent, network_input, policy_outputs
from mfsc_jax.config import TrainConfig

# --------------------------------------------------------------------------- statistics


def t_interval(values, confidence: float = 0.95) -> Tuple[float, float, float]:
  """``(mean, low, high)`` of a Student-t confidence interval over ``values`` (NaNs dropped).

  Uses ``scipy.special.stdtrit`` (inverse t CDF); NaN bounds for fewer than 2 values.
  """
  x = np.asarray(values, np.float64).ravel()
  x = x[~np.isnan(x)]
  if x.size == 0:
    return float("nan"), float("nan"), float("nan")
  mean = float(x.mean())
  if x.size < 2:
    return mean, float("nan"), float("nan")
  sem = float(x.std(ddof=1)) / math.sqrt(x.size)
  half = float(special.stdtrit(x.size - 1, 0.5 + confidence / 2)) * sem
  return mean, mean - half, mean + half


# --------------------------------------------------------------------------- features


def collect_observations(
  params_seed, config: TrainConfig, env, steps: int, key, deterministic: bool = True
):
  """Runs one seed's policy for ``steps`` steps on ``env``; returns (pixels, proprio) stacked
  ``(steps, B, ...)`` (the observations acted on). For attention / Grad-CAM figures."""
  agent = make_agent(config, env.action_size)

  def body(state, k):
    mean, log_std, _, _ = policy_outputs(
      agent, config, params_seed, state.obs["pixels"], state.obs["proprio"]
    )
    a = mean if deterministic else losses.gaussian_sample(k, mean, log_std)
    return env.step(state, a), (state.obs["pixels"], state.obs["proprio"])

  k_reset, k_run = jax.random.split(key)

  @jax.jit
  def go(k_reset, k_run):
    state = env.reset(k_reset)
    _, obs = jax.lax.scan(body, state, jax.random.split(k_run, steps))
    return obs

  return go(k_reset, k_run)


def action_dependence(params_seed, config: TrainConfig, pixels, proprio) -> Tuple[np.ndarray, ...]:
  """How much one seed's policy mean depends on what it sees: ``(bias (A,), spread (A,))``.

  ``pixels (N, V, H, W, C)`` uint8 and ``proprio (N, P)``: N observations, e.g. those of
  :func:`collect_observations` flattened over (steps, worlds). ``bias`` is the mean over the N
  observations of the policy mean ``mu(o)`` (action units, before clipping to [-1, 1]),
  ``spread`` its std over them. ``spread`` far below ``|bias|`` is a policy acting open-loop, the
  same action whatever it sees: what a collapsed fused state leaves it (``fused_spread`` ~ 0).
  """
  mean = np.asarray(
    _policy_mean(agent_of(params_seed, config), config, params_seed, pixels, proprio), np.float64
  )
  return mean.mean(axis=0), mean.std(axis=0)


def unit_spread(x) -> float:
  """``1 - |mean of x's rows, each scaled to unit length|^2`` for ``x (N, d)``: the mean over all
  pairs (i, j) of ``1 - cos(x_i, x_j)``. 0 when every row points the same way, ~1 for rows spread
  over the sphere. For ``x`` = fused states this is training's ``fused_spread`` metric."""
  x = np.asarray(x, np.float64)
  u = x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)
  return float(1.0 - np.sum(np.square(u.mean(axis=0))))


def feature_spreads(
  params_seed, config: TrainConfig, pixels, proprio, key=None
) -> Dict[str, float]:
  """Where along the encoder the observations' features draw together: ``unit_spread`` of

  * ``views``: the per-view CNN embeddings ``(N, V, d)``, all views pooled (N*V rows),
  * ``per_view``: the same, per view, averaged over the V views,
  * ``state_token``: the fusion's [state] token ``(N, d)`` (before the fused-state head),
  * ``fused``: the fused state ``(N, d)`` the heads read (L2-normalised),
  * ``transition``: the dynamics ensemble's predictions ``P_k(z, a) (K, N, d)``, per member,
    averaged over the K members: the mean over pairs of ``G(P(z_i, a_i), P(z_j, a_j))``, L_fus's
    transition term before its ``c_t``, with actions ``a`` sampled from the policy (``key``;
    default ``PRNGKey(0)``), as in the rollouts L_fus trains on. NaN without an ensemble
    (ppo / rad). Near 0 alongside a near-0 ``fused``, L_fus's target has nothing left to keep
    the fused states apart (a trained ensemble that predicts one point); an untrained one, fed
    the same collapsed states, still spreads its predictions by their actions.

  ``pixels (N, V, H, W, C)`` uint8 and ``proprio (N, P)``: e.g. :func:`collect_observations`
  flattened over (steps, worlds); centre-cropped as when acting. ppo / rad stack the views into
  one image, so their V is 1.
  """
  key = jax.random.PRNGKey(0) if key is None else key
  views, tokens, fused, preds = _encoder_features(
    agent_of(params_seed, config), config, params_seed, pixels, proprio, key
  )
  views = np.asarray(views)
  transition = (
    float(np.mean([unit_spread(p) for p in np.asarray(preds)]))
    if preds is not None
    else float("nan")
  )
  return {
    "views": unit_spread(views.reshape(-1, views.shape[-1])),
    "per_view": float(np.mean([unit_spread(views[:, i]) for i in range(views.shape[1])])),
    "state_token": unit_spread(tokens[:, 0]),
    "fused": unit_spread(fused),
    "transition": transition,
  }


def relative_shift(a, b) -> float:
  """How far ``b (N, k)`` moved from ``a (N, k)``, row by row, in units of ``a``'s own
  differences: the median over rows of ``|a_i - b_i|`` divided by the median over pairs
  ``i < j`` of ``|a_i - a_j|``. ~0: b is a; ~1: each row moved as far as one observation is from
  another. NaN with fewer than 2 rows or all rows of ``a`` equal."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  n = a.shape[0]
  if n < 2:
    return float("nan")
  scale = np.median(distance.pdist(a))  # the N(N-1)/2 distances, no (pairs, k) temporary
  if scale == 0:
    return float("nan")
  return float(np.median(np.linalg.norm(a - b, axis=-1)) / scale)


def missing_view_shifts(
  params_seed, config: TrainConfig, pixels, proprio, views: Sequence[str]
) -> List[Dict[str, float]]:
  """What losing one view does to what the heads read, one row per view in ``views`` (the
  agent's input views, in order): the view is missing as in
  :func:`mfsc_jax.evaluate.make_evaluator`'s
  ``missing:<view>`` (MFSC: its embedding -> the learnt mask token; ppo / rad: its pixels -> 0),
  and :func:`relative_shift` measures, against the full views,

  * ``fused_shift``: the fused state ``(N, d)`` (the encoder output for ppo / rad),
  * ``action_shift``: the policy's mean action ``(N, A)``.

  Near 0, the mask token stands in for the view (what L_rec's masked branch trains it to do);
  near 1 or above, losing that view moves the state as far as another observation would.
  ``pixels (N, V, H, W, C)`` uint8 and ``proprio (N, P)``, e.g. :func:`collect_observations`
  flattened over (steps, worlds)."""
  agent = agent_of(params_seed, config)
  n, v = pixels.shape[:2]
  if len(views) != v:
    raise ValueError(f"{len(views)} view names for {v} views in the pixels")
  full_mean, full_z = _mean_and_fused(
    agent, config, params_seed, pixels, proprio, np.ones((n, v), bool)
  )
  rows = []
  for k, name in enumerate(views):
    mask = np.ones((n, v), bool)
    mask[:, k] = False
    mean, z = _mean_and_fused(agent, config, params_seed, pixels, proprio, mask)
    rows.append(
      {
        "view": name,
        "fused_shift": relative_shift(full_z, z),
        "action_shift": relative_shift(full_mean, mean),
      }
    )
  return rows


@functools.partial(jax.jit, static_argnums=(0, 1))
def _mean_and_fused(agent, config: TrainConfig, params_seed, pixels, proprio, view_mask):
  mean, _, _, out = policy_outputs(agent, config, params_seed, pixels, proprio, view_mask)
  return mean, out.fused


def fused_states(params_seed, config: TrainConfig, pixels, proprio) -> np.ndarray:
  """The fused states ``(N, d)`` the heads read, in ``config``'s compute dtype, for ``pixels
  (N, V, H, W, C)`` uint8 (centre-cropped as when acting) and ``proprio (N, P)``."""
  _, _, fused, _ = _encoder_features(
    agent_of(params_seed, config), config, params_seed, pixels, proprio, jax.random.PRNGKey(0)
  )
  return np.asarray(fused)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _encoder_features(agent, config: TrainConfig, params_seed, pixels, proprio, key):
  x, m = network_input(config, pixels)
  out, inter = agent.apply(
    params_seed,
    x,
    m,
    proprio,
    method=Agent.encode,
    capture_intermediates=lambda mdl, _: mdl.name == "view_encoder",
    mutable=["intermediates"],
  )
  views = inter["intermediates"]["encoder"]["view_encoder"]["__call__"][0]  # (N, V, d)
  preds = None
  if agent.representation_heads:
    mean, log_std, _ = agent.apply(params_seed, out.fused, method=Agent.policy)
    action = losses.gaussian_sample(key, mean, log_std)
    preds = agent.apply(params_seed, out.fused, action, method=Agent.dynamics)  # (K, N, d)
  return views, out.tokens, out.fused, preds


@functools.partial(jax.jit, static_argnums=(0, 1))
def _policy_mean(agent, config: TrainConfig, params_seed, pixels, proprio):
  return policy_outputs(agent, config, params_seed, pixels, proprio)[0]


def grad_cam(
  params_seed, config: TrainConfig, pixels, proprio, target: str = "value", view_mask=None
):
  """Grad-CAM per view of an MFSC agent: ``(cams (B, V, h, w) in [0, 1], attention, features)``.

  The last conv feature map ``A`` of each view (post-ReLU, ``(B, V, h, w, c)``) is the input of
  the view encoder's ``proj`` Dense; it is captured there with ``flax.linen.intercept_methods``
  and the gradient of ``target`` -- ``"value"`` or ``"action:<i>"`` (action mean component),
  summed over the batch -- is taken w.r.t. it. ``cam = relu(sum_c mean_hw(dy/dA_c) A_c)``,
  normalised per (sample, view) by its max. ``h, w`` is the feature map size (upsample for
  overlays). ``attention`` is the encoder's last-block attention ``(B, heads, V+1, V+1)``.
  """
  if config.algo != "mfsc":
    raise ValueError("grad_cam needs an MFSC agent (per-view CNN); ppo/rad stack views")
  agent = agent_of(params_seed, config)
  x, m = network_input(config, pixels, view_mask)
  b, v = x.shape[:2]

  # shapes of the flattened features at proj's input
  def features_shape():
    captured = {}

    def spy(next_fun, args, kwargs, context):
      if (
        context.module.name == "proj"
        and context.method_name == "__call__"
        and isinstance(context.module.parent, networks.ViewEncoder)
      ):
        captured["shape"] = args[0].shape
      return next_fun(*args, **kwargs)

    def f():
      with nn.intercept_methods(spy):
        agent.apply(params_seed, x, m, proprio, method=Agent.encode)
      return captured["shape"]

    return f()

  flat_shape = features_shape()
  c = config.cnn_channels
  hw = flat_shape[-1] // c
  h = int(round(math.sqrt(hw)))

  def forward(delta):
    store = {}

    def inject(next_fun, args, kwargs, context):
      if (
        context.module.name == "proj"
        and context.method_name == "__call__"
        and isinstance(context.module.parent, networks.ViewEncoder)
      ):
        store["A"] = args[0]
        return next_fun(args[0] + delta, *args[1:], **kwargs)
      return next_fun(*args, **kwargs)

    with nn.intercept_methods(inject):
      out = agent.apply(params_seed, x, m, proprio, method=Agent.encode)
    mean, _, value = agent.apply(params_seed, out.fused, method=Agent.policy)
    if target == "value":
      y = value.sum()
    elif target.startswith("action:"):
      y = mean[:, int(target.split(":")[1])].sum()
    else:
      raise ValueError(f"target must be 'value' or 'action:<i>', got {target!r}")
    return y, (store["A"], out.attention)

  grads, (feat, attn) = jax.grad(forward, has_aux=True)(jnp.zeros(flat_shape, jnp.float32))
  feat = feat.reshape(b, v, h, h, c)
  grads = grads.reshape(b, v, h, h, c)
  alpha = grads.mean(axis=(2, 3), keepdims=True)
  cam = jax.nn.relu((alpha * feat).sum(-1))
  cam = cam / jnp.maximum(cam.max(axis=(2, 3), keepdims=True), 1e-12)
  return cam, attn, feat
