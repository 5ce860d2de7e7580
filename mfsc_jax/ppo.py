"""PPO with MFSC's representation losses, the whole training iteration as one XLA program.

Read top to bottom (PureJaxRL style):

  train_chunk(state)                     N iterations: lax.scan(_iteration)
    _iteration
      rollout: lax.scan over T steps     policy per seed -> world-batch env.step (renders)
      GAE                                per seed (vmap)
      update: seed after seed (lax.map) of
        lax.scan over epochs             (target-KL stop = masked updates, no Python control)
          lax.scan over minibatches      one Adam step on L_ppo + L_fus + lambda L_rec + L_dyn

Seeds: ``config.num_seeds`` agents train in one program. The env sees ONE world batch of
``num_seeds * num_envs`` worlds (MJX's renderer cannot sit under ``vmap(scan)``); learner
state (params, optimiser state, reward normaliser, PRNG key) has a leading seed axis and the
learner runs over it seed after seed (``networks.seed_map``: ``vmap`` over per-seed params
would turn each convolution into a slow grouped one); the seeds' actions are reshaped into the
world batch.

Rollout storage keeps pixels as uint8, once: ``pixels[t]`` is the observation the action of
step ``t`` was taken from; the next observation of step ``t`` is ``pixels[t + 1]`` or, for
the last step, the observation after the rollout (``last_pixels``). After an episode end the
stored next observation is the new episode's first, so the dynamics loss masks those steps.

Algorithms share this code path: ``mfsc`` (all losses), ``ppo`` (views stacked channel-wise
into one CNN, no auxiliary loss, centre crop everywhere) and ``rad`` (ppo + random crop).
"""
from __future__ import annotations

import functools
from typing import Any, Callable, Dict, NamedTuple, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs.render import image as image_ops
from mfsc_jax import distributed, losses, masking, networks, normalize
from mfsc_jax.config import TrainConfig


# --------------------------------------------------------------------------- networks


class Agent(nn.Module):
  """Encoder + actor-critic (+ prediction head and dynamics ensemble for MFSC)."""

  encoder_config: networks.EncoderConfig
  action_size: int
  aux: bool
  dyn_members: int = 5
  actor_critic_config: networks.ActorCriticConfig = networks.ActorCriticConfig()

  def setup(self):
    self.encoder = networks.MFSCEncoder(self.encoder_config)
    self.actor_critic = networks.ActorCritic(self.action_size, self.actor_critic_config)
    if self.aux:
      self.predictor = networks.PredictionHead()
      self.dynamics_model = networks.DynamicsEnsemble(num_members=self.dyn_members)

  def __call__(self, pixels, proprio, action):
    """Touches every submodule (used for ``init``)."""
    out = self.encoder(pixels, proprio=proprio)
    heads = self.actor_critic(out.fused)
    if self.aux:
      self.predictor(out.tokens)
      self.dynamics_model(out.fused, action)
    return heads

  def encode(self, pixels, view_mask=None, proprio=None):
    return self.encoder(pixels, view_mask=view_mask, proprio=proprio)

  def policy(self, fused):
    return self.actor_critic(fused)

  def predict(self, tokens):
    return self.predictor(tokens)

  def dynamics(self, z, a):
    return self.dynamics_model(z, a)


def encoder_config(config: TrainConfig) -> networks.EncoderConfig:
  """The encoder of ``config``; ``compute_dtype`` is its matmul/conv dtype (params float32)."""
  fusion = config.fusion if config.algo == "mfsc" else "mean"  # ppo/rad: one CNN, no fusion
  dtype = jnp.dtype(config.compute_dtype)
  return networks.EncoderConfig(
      view=networks.ViewEncoderConfig(channels=config.cnn_channels,
                                      num_layers=config.cnn_layers,
                                      embed_dim=config.latent_dim, dtype=dtype),
      transformer=networks.FusionConfig(num_layers=config.fusion_layers,
                                        num_heads=config.fusion_heads,
                                        mlp_dim=2 * config.latent_dim, dtype=dtype),
      fused=networks.FusedStateConfig(dtype=dtype),
      fusion=fusion)


def make_agent(config: TrainConfig, action_size: int) -> Agent:
  """The agent of ``config`` (encoder, heads, and MFSC's prediction head and dynamics)."""
  return Agent(encoder_config(config), action_size, config.algo == "mfsc", config.dyn_members,
               networks.ActorCriticConfig(standardize_input=config.standardize_fused))


# --------------------------------------------------------------------------- state


@struct.dataclass
class TrainState:
  """Everything a resumed run needs; learner leaves have a leading seed axis ``S``."""

  params: Any              # (S, ...)
  target_params: Any       # (S, ...) EMA encoder params ({} without --momentum-target)
  opt_state: Any           # (S, ...)
  norm: normalize.RewardNormState  # (S, ...) per-seed reward normaliser over its envs
  env_state: Any           # envs.State of the world batch (S * E worlds)
  key: jax.Array           # (S, 2) per-seed PRNG keys (raw uint32)
  iteration: jax.Array     # () int32, completed iterations
  ep_return: jax.Array     # (S, E) running raw return of the current episode
  ep_length: jax.Array     # (S, E)
  ep_success: jax.Array    # (S, E) 1 once the current episode has succeeded
  ep_counted: jax.Array    # (S, E) 1 if the current episode enters the episode statistics (0 for
                           # a first episode shortened by ``stagger_episodes``)
  act_mask: Any = None     # bool (S, E, V) the views each world acts on for the rest of its
                           # episode; only with act_view_dropout_unit = "episode"


class Transition(NamedTuple):
  pixels: jax.Array        # uint8 (E, V, H, W, C) observation the action was taken from
  proprio: jax.Array       # (E, P)
  action: jax.Array        # (E, A) unclipped sample
  log_prob: jax.Array      # (E,)
  value: jax.Array         # (E,)
  reward: jax.Array        # (E,) normalised reward (raw if normalize_rewards=False)
  done: jax.Array          # (E,)
  truncation: jax.Array    # (E,)
  fused: Any = None        # (E, d) fused state acted on; kept only with standardize_fused
  view_mask: Any = None    # bool (E, V) views the policy acted on; only with act_view_dropout


class Rollout(NamedTuple):
  """What ``collect`` hands to ``learn``: pixels stored once, uint8."""
  traj: Transition         # leaves (S, T, E, ...)
  last_pixels: jax.Array   # (S, E, V, H, W, C) observation after the last step
  last_proprio: jax.Array  # (S, E, P)
  stats: Dict[str, jax.Array]  # (S,) episode sums of this rollout; ``env_<name>``: env metric
                               # summed over steps and worlds (maximised: see _is_max_metric)


class Batch(NamedTuple):
  pixels: jax.Array
  next_pixels: jax.Array   # zeros-size placeholder when unused
  proprio: jax.Array
  next_proprio: jax.Array
  action: jax.Array
  log_prob: jax.Array
  value: jax.Array
  advantage: jax.Array
  target: jax.Array
  reward: jax.Array
  done: jax.Array
  view_mask: Any = None    # bool (B, V) the rollout's acting mask; None = every view


class Trainer(NamedTuple):
  """What :func:`make_train` returns.

  ``init(key)`` and ``train_chunk(state) -> (state, metrics)`` are jitted; metrics are
  ``(iters_per_chunk, S)`` arrays. ``train(key)`` runs all iterations (init + chunks).
  ``init_from_seed_keys(keys (S, 2))`` starts from explicit per-seed keys (``seed_keys``).
  ``loss_terms(params, target_params, batch, key)`` exposes the per-seed loss (tests).
  Pieces for benchmarks / external rollouts (all jitted): ``collect(state) -> (state,
  Rollout)``, ``learn(state, Rollout) -> (state, metrics)``, ``advantages(params, Rollout) ->
  (advantages, targets) (S, T, E)`` (learn's GAE), ``act(params, pixels (S, E, ...),
  proprio (S, E, P), keys (S, 2)) -> (action, log_prob, value)`` and ``normalise(norm,
  reward (S, E), done (S, E)) -> (norm, normalised reward)``.
  """

  init: Callable
  init_from_seed_keys: Callable
  train_chunk: Callable
  train: Callable
  loss_terms: Callable
  collect: Callable
  learn: Callable
  advantages: Callable
  act: Callable
  normalise: Callable
  agent: Agent
  config: TrainConfig
  env: Any


def seed_keys(key: jax.Array, num_seeds: int, first: int = 0) -> jax.Array:
  """Per-seed keys ``fold_in(key, s)`` for ``s`` in ``first .. first + num_seeds - 1``: seed ``s``
  gets the same key whatever ``num_seeds`` and whichever program it is in."""
  return jax.vmap(lambda s: jax.random.fold_in(key, s))(first + jnp.arange(num_seeds))


def _is_max_metric(name: str) -> bool:
  """Env metrics named ``max_*`` (envs/core.State.metrics) are high-water marks: the rollout
  keeps their maximum, not their sum."""
  return name.startswith("max_")


def _tree_where(pred, a, b):
  return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)


# --------------------------------------------------------------------------- make_train


def make_train(config: TrainConfig, env) -> Trainer:
  cfg = config
  S, E, T = cfg.num_seeds, cfg.num_envs, cfg.num_steps
  # Data parallel (mfsc_jax/distributed.py): each of D devices holds E_l = E / D envs of every
  # seed, and ``env`` is one device's env (S * E_l worlds); dp's collectives are no-ops for D=1.
  D = 1 if cfg.devices == 1 else distributed.resolve_devices(cfg.devices)
  dp = distributed.make(D)
  E_l = E // D
  if E % D or cfg.minibatch_size % D:
    raise ValueError(f"devices={D} must divide num_envs={E} and minibatch_size="
                     f"{cfg.minibatch_size}")
  if D > 1 and getattr(env, "renderer", None) is not None and all(
      d.platform == "cpu" for d in jax.devices()):
    # MJX finds a render context by Warp device; JAX's CPU devices all map to Warp's one CPU
    # device, so D shards would render concurrently into one context's buffers (corrupt pixels,
    # seen in tests). On GPUs each device has its own context (envs.render.renderer).
    raise ValueError(f"devices={D} on CPU: MJX's renderer has one render context for all CPU "
                     "devices, so sharded rendering is unsupported there; use GPUs or devices=1")
  if env.num_envs != S * E_l:
    raise ValueError(f"env has {env.num_envs} worlds, expected num_seeds*num_envs/devices="
                     f"{S * E_l}")
  A = env.action_size
  V = len(env.views)
  obs_spec = env.observation_spec()
  H = env.image_size
  C = obs_spec["pixels"][0][-1]
  P = obs_spec["proprio"][0][-1]
  crop = cfg.crop_size
  aux = cfg.algo == "mfsc"
  use_bisim, use_mlr, use_dyn = aux and cfg.bisim, aux and cfg.mlr, aux and cfg.dyn
  use_target = aux and cfg.momentum_target and (use_mlr or use_dyn)
  act_drop = aux and cfg.act_view_dropout > 0
  per_episode = act_drop and cfg.act_view_dropout_unit == "episode"
  mb = cfg.minibatch_size
  mb_l = mb // D                  # this device's rows of each minibatch
  num_mb = cfg.num_minibatches
  kl_limit = 1.5 * cfg.target_kl if cfg.target_kl else jnp.inf

  agent = make_agent(cfg, A)
  tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                   optax.adam(cfg.lr, eps=cfg.adam_eps))
  if cfg.flatten_optimizer:
    tx = optax.flatten(tx)

  # ---- observation preprocessing (uint8 in, uint8 out: the encoder scales to [-1, 1])
  def to_network(pixels):
    """(B, V, h, w, C) -> network layout; ppo/rad stack the views channel-wise (one CNN)."""
    if aux:
      return pixels
    b, v, h, w, c = pixels.shape
    return pixels.transpose(0, 2, 3, 1, 4).reshape(b, 1, h, w, v * c)

  def act_view(pixels):
    return to_network(image_ops.center_crop(pixels, crop) if crop != H else pixels)

  def train_view(key, pixels):
    if cfg.train_augment == "crop":
      b, v, h, w, _ = pixels.shape
      offsets = dp.draw(lambda k, n: image_ops.crop_offsets(k, n, v, h, w, crop), key, b)
      return to_network(image_ops.crop_at(pixels, offsets, crop))
    return act_view(pixels)

  # ---- acting
  def sample_action(params, pixels, proprio, key, view_mask=None):
    """-> (unclipped action, its log-prob, value, fused state)."""
    out = agent.apply(params, act_view(pixels), view_mask, proprio, method=Agent.encode)
    mean, log_std, value = agent.apply(params, out.fused, method=Agent.policy)
    noise = dp.draw(lambda k, n: jax.random.normal(k, (n,) + mean.shape[1:]), key, mean.shape[0])
    action = mean + jnp.exp(log_std) * noise
    return action, losses.gaussian_log_prob(mean, log_std, action), value, out.fused

  def draw_act_mask(key):
    """-> bool (E_l, V): each of this device's worlds, with prob. ``act_view_dropout``, lacks
    one view (uniform)."""
    return dp.draw(lambda k, n: masking.sometimes_one_view_missing(k, n, V, cfg.act_view_dropout),
                   key, E_l)

  def policy_step(params, pixels, proprio, key, episode_mask=None):
    """The rollout's step -> (action, log-prob, value, fused state, acting view mask or None):
    with ``act_view_dropout``, some worlds act with one view missing: drawn here per step, or
    ``episode_mask`` (E_l, V), held over each world's episode (``act_view_dropout_unit``)."""
    if not act_drop:
      return (*sample_action(params, pixels, proprio, key), None)
    if per_episode:
      mask = episode_mask
    else:
      key, k_view = jax.random.split(key)
      mask = draw_act_mask(k_view)
    return (*sample_action(params, pixels, proprio, key, mask), mask)

  def act(params, pixels, proprio, key):
    """Every view present (benchmarks' host-driven loop)."""
    return sample_action(params, pixels, proprio, key)[:3]

  def value_fn(params, pixels, proprio):
    out = agent.apply(params, act_view(pixels), None, proprio, method=Agent.encode)
    return agent.apply(params, out.fused, method=Agent.policy)[2]

  def per_seed(x):  # world batch (S*E_l, ...) -> (S, E_l, ...)
    return x.reshape((S, E_l) + x.shape[1:])

  def normalise(norm, reward, done):
    """Per-seed running reward normalisation: (S, E) rewards -> (norm, normalised)."""
    if not cfg.normalize_rewards:
      return norm, reward
    return jax.vmap(lambda s_, r, d: normalize.update_reward_norm(
        s_, r, d, cfg.gamma, cfg.reward_clip, axis_name=dp.axis_name))(norm, reward, done)

  def empty_stats(env_metrics):
    stats = {k: jnp.zeros((S,), jnp.float32) for k in
             ("episodes", "return_sum", "success_sum", "length_sum", "reward_sum")}
    for k in env_metrics:
      stats[f"env_{k}"] = jnp.full((S,), -jnp.inf if _is_max_metric(k) else 0.0, jnp.float32)
    return stats

  def add_env_metrics(stats, env_metrics):
    """Per-step env metrics (envs/core.State.metrics, (S*E_l,)) added to the rollout's (S,)
    ``env_<name>`` sums or maxima -> the updated ``env_*`` entries."""
    out = {}
    for k, v in env_metrics.items():
      v, acc = per_seed(v.astype(jnp.float32)), stats[f"env_{k}"]
      out[f"env_{k}"] = jnp.maximum(acc, v.max(-1)) if _is_max_metric(k) else acc + v.sum(-1)
    return out

  # ---- init
  def init_from_seed_keys(keys):
    assert keys.shape[0] == S, keys.shape

    def init_seed(k):
      k_param, k_env, k_run = jax.random.split(k, 3)
      dummy_pix = act_view(jnp.zeros((1, V, H, H, C), jnp.uint8))
      params = agent.init(k_param, dummy_pix, jnp.zeros((1, P)), jnp.zeros((1, A)))
      return params, tx.init(params), dp.draw(jax.random.split, k_env, E_l), k_run

    params, opt_state, world_keys, run_keys = jax.vmap(init_seed)(keys)
    target = ({"params": {"encoder": params["params"]["encoder"]}} if use_target else {})
    world_keys = world_keys.reshape((S * E_l,) + world_keys.shape[2:])
    env_state = _reset(env, world_keys, keys, dp)
    zeros = jnp.zeros((S, E_l), jnp.float32)
    counted = jnp.ones((S, E_l), jnp.float32)
    if cfg.stagger_episodes:
      env_state, counted = _stagger(env, env_state, keys, E_l, dp)
    act_mask = None
    if per_episode:  # the first episodes' masks, from a stream apart from the run keys'
      act_mask = jax.vmap(lambda k: draw_act_mask(jax.random.fold_in(k, 0xA5C7)))(keys)
    return TrainState(params=params, target_params=target, opt_state=opt_state,
                      norm=jax.vmap(lambda _: normalize.init_reward_norm(E_l))(jnp.arange(S)),
                      env_state=env_state, key=run_keys, iteration=jnp.zeros((), jnp.int32),
                      ep_return=zeros, ep_length=zeros, ep_success=zeros, ep_counted=counted,
                      act_mask=act_mask)

  # ---- losses (one seed, one minibatch)
  def encode_clean_and_masked(params, x, xm, vmask, proprio, clean_mask=None):
    """The clean (B, V, h, w, C) and masked (B, V, h, w, C) minibatch -> (clean EncoderOutput,
    masked EncoderOutput); ``clean_mask`` (B, V): the clean branch's views (None: all). With
    ``joint_encoder_pass`` both go through ONE encoder call of 2B samples: the same values as
    two calls (every layer acts per sample), one convolution per layer over twice the batch
    instead of two (a throughput knob, benchmarks/train.py)."""
    if not cfg.joint_encoder_pass:
      return (agent.apply(params, x, clean_mask, proprio, method=Agent.encode),
              agent.apply(params, xm, vmask, proprio, method=Agent.encode))
    b = x.shape[0]
    clean_mask = jnp.ones_like(vmask) if clean_mask is None else clean_mask
    both = agent.apply(
        params, jnp.concatenate([x, xm]), jnp.concatenate([clean_mask, vmask]),
        None if proprio is None else jnp.concatenate([proprio, proprio]), method=Agent.encode)
    return jax.tree.map(lambda a: a[:b], both), jax.tree.map(lambda a: a[b:], both)

  def spread(z):  # (B, d) unit rows -> 1 - |mean z|^2 over the whole (all devices') batch, no grad
    zbar = dp.pmean(jnp.mean(jax.lax.stop_gradient(z).astype(jnp.float32), axis=0))
    return 1.0 - jnp.sum(jnp.square(zbar))

  def loss_terms(params, target_params, batch: Batch, key):
    k_crop, k_crop_next, k_mask, k_int, k_drop, k_member = jax.random.split(key, 6)
    x = train_view(k_crop, batch.pixels)
    if use_mlr:  # L_rec's input: masked, intensity-jittered pixels, some views dropped
      x = networks.scale_pixels(x)  # uint8 -> [-1, 1], as the encoder would
      xm = masking.apply_patch_mask(x, dp.draw(
          lambda k, n: masking.cube_mask(k, n, cfg.mask_grid, cfg.mask_ratio,
                                         cfg.mask_per_sample), k_mask, mb_l))
      xm = xm * dp.draw(lambda k, n: masking.intensity_factors(k, n, xm.ndim, dtype=xm.dtype),
                        k_int, mb_l)
      vmask = dp.draw(lambda k, n: masking.view_dropout(k, n, x.shape[1], cfg.view_dropout),
                      k_drop, mb_l)
      if batch.view_mask is not None:  # a view the policy lacked is missing here too, but never
        both = vmask & batch.view_mask  # all of them: then only the acting one is
        vmask = jnp.where(jnp.any(both, axis=-1, keepdims=True), both, batch.view_mask)
      out, out_m = encode_clean_and_masked(params, x, xm, vmask, batch.proprio, batch.view_mask)
    else:
      out = agent.apply(params, x, batch.view_mask, batch.proprio, method=Agent.encode)
    mean, log_std, value = agent.apply(params, out.fused, method=Agent.policy)
    log_prob = losses.gaussian_log_prob(mean, log_std, batch.action)
    entropy = losses.gaussian_entropy(log_std, log_prob.shape)
    adv, norm_adv = batch.advantage, cfg.normalize_advantages
    if norm_adv and D > 1:  # standardise over the whole (all devices') minibatch
      adv, norm_adv = dp.standardise(adv), False
    l_ppo, metrics = losses.ppo_loss(log_prob, batch.log_prob, adv, value,
                                     batch.target, entropy, cfg.clip_eps, cfg.vf_coef,
                                     cfg.ent_coef, norm_adv)
    terms = {"ppo": l_ppo}
    if aux:  # mean G(z_i, z_j) over all pairs = 1 - |mean z|^2: near 0 = fused states collapsed
      metrics = {**metrics, "fused_spread": spread(out.fused)}
    if use_bisim or use_dyn:
      preds = agent.apply(params, out.fused, batch.action, method=Agent.dynamics)  # (K, B, d)
    if use_bisim:
      next_pred = jax.lax.stop_gradient(networks.sample_member(k_member, preds))
      # the same spread of L_fus's transition term: ~0 with a ~0 fused_spread is the fixed
      # point a trained ensemble can hold (nothing in L_fus's target keeps the states apart)
      metrics = {**metrics, "transition_spread": spread(next_pred)}
      cols = None if D == 1 else tuple(map(dp.all_gather, (out.fused, batch.reward, next_pred)))
      terms["fus"] = losses.bisimulation_loss(out.fused, batch.reward, next_pred, cfg.gamma,
                                              columns=cols)
    if use_mlr or use_dyn:
      tgt_params = target_params if use_target else params
    if use_mlr:
      pred = agent.apply(params, out_m.tokens, method=Agent.predict)
      if use_target:
        target_tokens = agent.apply(tgt_params, x, None, batch.proprio,
                                    method=Agent.encode).tokens
      else:  # with act_view_dropout, under the acting mask (a dropped view's is the mask token's)
        target_tokens = out.tokens
      terms["rec"] = losses.latent_reconstruction_loss(pred, jax.lax.stop_gradient(target_tokens))
    if use_dyn:
      xn = train_view(k_crop_next, batch.next_pixels)
      z_next = agent.apply(tgt_params, xn, None, batch.next_proprio, method=Agent.encode).fused
      z_next = jax.lax.stop_gradient(z_next)
      per_sample = jax.vmap(lambda p, t: losses.dynamics_loss(p[:, None], t[None]),
                            in_axes=(1, 0))(preds, z_next)
      valid = 1.0 - batch.done  # the stored next obs after an episode end is a reset
      terms["dyn"] = dp.ratio(jnp.sum(per_sample * valid), jnp.sum(valid))
    total = (terms["ppo"] + terms.get("fus", 0.0) + cfg.rec_coef * terms.get("rec", 0.0)
             + terms.get("dyn", 0.0))
    metrics = {**metrics, **{f"loss_{k}": v for k, v in terms.items()}, "loss": total}
    return total, metrics

  # ---- update (one seed)
  def update_seed(params, target_params, opt_state, traj: Transition, last_pixels,
                  last_proprio, advantages, targets, key):
    n = T * E

    def gather(idx):  # idx: (t * E + e), e a global env index; read from this device's envs
      t, e = idx // E, idx % E
      if D > 1:  # rows of other devices' envs are dropped by dp.exchange
        e = jnp.clip(e - dp.index() * E_l, 0, E_l - 1)
      tn = jnp.minimum(t + 1, T - 1)
      is_last = t == T - 1
      if use_dyn:
        nxt = jnp.where(is_last[:, None, None, None, None], last_pixels[e],
                        traj.pixels[tn, e])
        nxt_p = jnp.where(is_last[:, None], last_proprio[e], traj.proprio[tn, e])
      else:
        nxt, nxt_p = jnp.zeros((0,), jnp.uint8), jnp.zeros((0,))
      return Batch(pixels=traj.pixels[t, e], next_pixels=nxt, proprio=traj.proprio[t, e],
                   next_proprio=nxt_p, action=traj.action[t, e],
                   log_prob=traj.log_prob[t, e], value=traj.value[t, e],
                   advantage=advantages[t, e], target=targets[t, e],
                   reward=traj.reward[t, e], done=traj.done[t, e],
                   view_mask=None if traj.view_mask is None else traj.view_mask[t, e])

    def minibatch_step(carry, xs):
      params, target_params, opt_state, active = carry
      idx, k = xs
      batch = dp.exchange(gather, idx, E)  # this device's mb_l rows of the minibatch
      grads, metrics = jax.grad(loss_terms, has_aux=True)(params, target_params, batch, k)
      grads, metrics = dp.pmean((grads, metrics))
      updates, new_opt = tx.update(grads, opt_state, params)
      new_params = optax.apply_updates(params, updates)
      new_target = target_params
      if use_target:
        new_target = jax.tree.map(
            lambda t_, o: cfg.momentum_tau * t_ + (1.0 - cfg.momentum_tau) * o,
            target_params, {"params": {"encoder": new_params["params"]["encoder"]}})
      metrics["grad_norm"] = optax.tree.norm(grads)
      carry = (_tree_where(active, new_params, params),
               _tree_where(active, new_target, target_params),
               _tree_where(active, new_opt, opt_state), active)
      return carry, metrics

    def epoch_step(carry, k):
      k_perm, k_mb = jax.random.split(k)
      perm = jax.random.permutation(k_perm, n).reshape(num_mb, mb)
      carry, metrics = jax.lax.scan(minibatch_step, carry, (perm, jax.random.split(k_mb, num_mb)))
      params, target_params, opt_state, active = carry
      metrics = jax.tree.map(jnp.mean, metrics)
      metrics["active"] = active.astype(jnp.float32)
      # Target-KL early stop: once an epoch's mean KL exceeds the limit, later epochs' updates
      # are masked out (the computation still runs; no Python control flow).
      active = active & (metrics["approx_kl"] <= kl_limit)
      return (params, target_params, opt_state, active), metrics

    carry = (params, target_params, opt_state, jnp.ones((), bool))
    carry, metrics = jax.lax.scan(epoch_step, carry, jax.random.split(key, cfg.update_epochs))
    params, target_params, opt_state, _ = carry
    w = metrics.pop("active")
    metrics = jax.tree.map(lambda m: jnp.sum(m * w) / jnp.maximum(jnp.sum(w), 1.0), metrics)
    metrics["epochs"] = jnp.sum(w)
    return params, target_params, opt_state, metrics

  # ---- one iteration = collect (rollout) + learn (GAE + epochs of minibatch updates)
  def collect(ts: TrainState):
    """T env steps of the world batch with each seed's policy -> (ts, Rollout)."""
    def env_step(carry, _):
      env_state, norm, keys, ep_ret, ep_len, ep_succ, ep_cnt, act_mask, stats = carry
      keys, k_act = jax.vmap(lambda k: tuple(jax.random.split(k)))(keys)
      pixels = per_seed(env_state.obs["pixels"])
      proprio = per_seed(env_state.obs["proprio"])
      if per_episode:
        k_act, k_mask = jax.vmap(lambda k: tuple(jax.random.split(k)))(k_act)
      action, log_prob, value, fused, view_mask = networks.seed_map(policy_step)(
          ts.params, pixels, proprio, k_act, act_mask)   # act_mask: None but per episode
      env_state = env.step(env_state, action.reshape(S * E_l, A))
      reward = per_seed(env_state.reward)
      done = per_seed(env_state.done)
      trunc = per_seed(env_state.info["truncation"])
      success = per_seed(env_state.info.get("success", jnp.zeros_like(env_state.reward)))
      norm, train_reward = normalise(norm, reward, done)
      ep_ret, ep_len = ep_ret + reward, ep_len + 1.0
      ep_succ = jnp.maximum(ep_succ, success)
      ended = done * ep_cnt  # episodes that enter the statistics
      stats = {"episodes": stats["episodes"] + ended.sum(-1),
               "return_sum": stats["return_sum"] + (ep_ret * ended).sum(-1),
               "success_sum": stats["success_sum"] + (ep_succ * ended).sum(-1),
               "length_sum": stats["length_sum"] + (ep_len * ended).sum(-1),
               "reward_sum": stats["reward_sum"] + reward.sum(-1),
               **add_env_metrics(stats, env_state.metrics)}
      keep = 1.0 - done
      if per_episode:  # a world whose episode ended acts on its next one with a fresh draw
        act_mask = jnp.where(done[..., None] > 0, jax.vmap(draw_act_mask)(k_mask), act_mask)
      carry = (env_state, norm, keys, ep_ret * keep, ep_len * keep, ep_succ * keep,
               jnp.maximum(ep_cnt, done), act_mask, stats)
      trans = Transition(pixels=pixels, proprio=proprio, action=action, log_prob=log_prob,
                         value=value, reward=train_reward, done=done, truncation=trunc,
                         fused=fused if cfg.standardize_fused else None, view_mask=view_mask)
      return carry, trans

    carry = (ts.env_state, ts.norm, ts.key, ts.ep_return, ts.ep_length, ts.ep_success,
             ts.ep_counted, ts.act_mask, empty_stats(ts.env_state.metrics))
    carry, traj = jax.lax.scan(env_step, carry, None, length=T)
    env_state, norm, keys, ep_ret, ep_len, ep_succ, ep_cnt, act_mask, stats = carry
    # traj leaves: (T, S, E, ...) -> learner layout (S, T, E, ...)
    traj = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), traj)
    ro = Rollout(traj=traj, last_pixels=per_seed(env_state.obs["pixels"]),
                 last_proprio=per_seed(env_state.obs["proprio"]), stats=stats)
    ts = ts.replace(env_state=env_state, norm=norm, key=keys, ep_return=ep_ret,
                    ep_length=ep_len, ep_success=ep_succ, ep_counted=ep_cnt, act_mask=act_mask)
    return ts, ro

  def advantages_of(params, ro: "Rollout"):
    """GAE of a rollout under each seed's ``params`` -> (advantages, value targets), (S, T, E)."""
    traj = ro.traj
    last_value = networks.seed_map(value_fn)(params, ro.last_pixels, ro.last_proprio)
    truncs = traj.truncation if cfg.bootstrap_truncation else jnp.zeros_like(traj.truncation)
    return jax.vmap(
        lambda r, v, d, tr, lv: losses.gae(r, v, d, tr, lv, cfg.gamma, cfg.gae_lambda)
    )(traj.reward, traj.value, traj.done, truncs, last_value)

  def learn(ts: TrainState, ro: "Rollout"):
    """GAE + epochs of minibatch updates, seed after seed -> (ts, metrics (S,))."""
    traj = ro.traj
    advantages, targets = advantages_of(ts.params, ro)
    keys, k_upd = jax.vmap(lambda k: tuple(jax.random.split(k)))(ts.key)
    params, target_params, opt_state, metrics = networks.seed_map(update_seed)(
        ts.params, ts.target_params, ts.opt_state, traj, ro.last_pixels, ro.last_proprio,
        advantages, targets, k_upd)
    if cfg.standardize_fused:
      # The heads' input statistics move only here, between iterations: the rollout's log-probs
      # and the update's ratios see the same standardisation.
      if traj.fused is None:
        raise ValueError("standardize_fused needs the rollout's fused states (Transition.fused)")
      params = jax.vmap(lambda p, z: networks.update_head_norm(
          p, z.reshape(-1, z.shape[-1]), dp.axis_name))(params, traj.fused)
    maxima = {k: v for k, v in ro.stats.items()
              if k.startswith("env_") and _is_max_metric(k[len("env_"):])}
    stats = {**dp.psum({k: v for k, v in ro.stats.items() if k not in maxima}),
             **dp.pmax(maxima)}
    n_ep = stats["episodes"]
    per_ep = lambda x: jnp.where(n_ep > 0, x / jnp.maximum(n_ep, 1), jnp.nan)
    metrics.update({
        "episodes": n_ep,
        "episode_return": per_ep(stats["return_sum"]),
        "success_rate": per_ep(stats["success_sum"]),
        "episode_length": per_ep(stats["length_sum"]),
        "step_reward": stats["reward_sum"] / (T * E),
        "reward_std": jnp.sqrt(ts.norm.var),
        "value_mean": dp.pmean(traj.value.mean((1, 2))),
    })
    metrics.update({k: v if k in maxima else v / (T * E) for k, v in stats.items()
                    if k.startswith("env_")})
    ts = ts.replace(params=params, target_params=target_params, opt_state=opt_state, key=keys,
                    iteration=ts.iteration + 1)
    return ts, metrics

  def iteration(ts: TrainState, _):
    ts, ro = collect(ts)
    return learn(ts, ro)

  def train_chunk(ts: TrainState):
    return jax.lax.scan(iteration, ts, None, length=cfg.iters_per_chunk)

  # Committed to the device a checkpoint restores onto: jit keys its cache on committedness, so
  # uncommitted init states would make a restored state compile train_chunk again.
  home = distributed.home_sharding()
  init_j = jax.jit(init_from_seed_keys, out_shardings=home)
  init = jax.jit(lambda key: init_from_seed_keys(seed_keys(key, S, cfg.first_seed)),
                 out_shardings=home)
  chunk_j = jax.jit(train_chunk, donate_argnums=0)
  if D > 1:  # shard_map over the device mesh; states keep the one-device layout
    init_j, init, chunk_j = distributed.shard_trainer(
        init_from_seed_keys, train_chunk, functools.partial(seed_keys, first=cfg.first_seed),
        TrainState, normalize.RewardNormState, S, D)

  def train(key):
    ts = init(key)
    num_chunks = -(-cfg.num_iterations // cfg.iters_per_chunk)
    all_metrics = []
    for _ in range(num_chunks):
      ts, m = chunk_j(ts)
      all_metrics.append(m)
    return ts, jax.tree.map(lambda *xs: jnp.concatenate(xs), *all_metrics)

  return Trainer(init=init, init_from_seed_keys=init_j, train_chunk=chunk_j, train=train,
                 loss_terms=loss_terms, collect=jax.jit(collect), learn=jax.jit(learn),
                 advantages=jax.jit(advantages_of),
                 act=jax.jit(networks.seed_map(act)), normalise=jax.jit(normalise),
                 agent=agent, config=cfg, env=env)


def _stagger(env, env_state, seed_keys_, n_local, dp=distributed.Local()):
  """Moves each world's episode clock to a random step in ``[0, episode_length)`` (drawn per
  seed from its key, so independent of the number of seeds) -> (env_state, counted (S, E)).

  A world batch reset at once ends all its episodes in the same iteration (1024 worlds, 200-step
  episodes, 32-step rollouts: episode statistics in one iteration of every ~6, and every rollout
  holds one phase of the episode). With the clocks spread, ~1/episode_length of the worlds finish per
  step. Worlds started past step 0 have a shortened first episode: ``counted`` is 0 for them.
  """
  length = int(env.episode_length)
  offsets = jax.vmap(lambda k: dp.draw(
      lambda kk, n: jax.random.randint(kk, (n,), 0, length), jax.random.fold_in(k, 0x57A6),
      n_local))(seed_keys_)                                      # (S, E_l)
  info = dict(env_state.info, steps=offsets.reshape(-1).astype(env_state.info["steps"].dtype))
  return env_state.replace(info=info), (offsets == 0).astype(jnp.float32)


def _reset(env, world_keys, seed_keys_, dp=distributed.Local()):
  """Resets the world batch from per-world keys when the env accepts them (toy/reach and
  any env whose ``reset`` takes ``(num_envs, 2)`` keys), so seed ``s``'s worlds do not depend on
  the number of seeds; otherwise from one key derived from all seed keys."""
  if getattr(env, "reset_accepts_world_keys", False):
    return env.reset(world_keys)
  key = jax.random.fold_in(seed_keys_[0], seed_keys_.shape[0])
  return env.reset(key if dp.n == 1 else jax.random.fold_in(key, 1000 + dp.index()))
