"""PPO with MFSC's representation losses, the whole training iteration as one XLA program.

:func:`make_train` assembles the pieces, each a module of its own:

  train_chunk(state)                   N iterations: lax.scan(iteration)
    iteration
      collect   (rollout.py)           lax.scan over T steps: policy per seed -> env.step of
                                       the world batch (physics + renders)
      learn     (learner.py)           GAE per seed, then seed after seed (lax.map):
        run_epochs (update.py)         lax.scan over epochs (target-KL stop = masked updates)
          lax.scan over minibatches    one Adam step on L_ppo + L_fus + lambda L_rec + L_dyn
                                       (representation.py), on the agent of agent.py

Seeds: ``config.num_seeds`` agents train in one program. The env sees ONE world batch of
``num_seeds * num_envs`` worlds (MJX's renderer cannot sit under ``vmap(scan)``); learner
state (params, optimiser state, reward normaliser, PRNG key) has a leading seed axis and the
learner runs over it seed after seed (``networks.seed_map``: ``vmap`` over per-seed params
would turn each convolution into a slow grouped one); the seeds' actions are reshaped into the
world batch.

Data parallelism (``config.devices = D``, :mod:`mfsc_jax.distributed`): each device holds
``E / D`` worlds of every seed and ``env`` is one device's env; ``dp`` holds the collectives,
no-ops for ``D = 1``.

Algorithms share this code path: ``mfsc`` (all losses), ``ppo`` (views stacked channel-wise
into one CNN, no representation loss, centre crop everywhere) and ``rad`` (ppo + random crop).
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

import envs
from mfsc_jax import agent as agent_lib
from mfsc_jax import distributed, networks, normalize
from mfsc_jax import learner as learner_lib
from mfsc_jax import rollout as rollout_lib
from mfsc_jax.agent import Agent
from mfsc_jax.config import TrainConfig


@struct.dataclass
class TrainState:
  """Everything a resumed run needs; learner leaves have a leading seed axis ``S``.

  Checkpoints store the leaves in this order (:mod:`mfsc_jax.checkpoint`): adding, removing or
  reordering fields changes the checkpoint format. Fields with ``world_axis`` metadata hold
  per-world data, split over devices along that axis (:func:`distributed.partition_specs`).
  """

  params: Any  # (S, ...)
  target_params: Any  # (S, ...) EMA encoder params ({} without --momentum-target)
  opt_state: Any  # (S, ...)
  norm: normalize.RewardNormState = struct.field(metadata=distributed.world_axis(1))
  # (S, ...) per-seed reward normaliser; returns (S, E) per world
  env_state: envs.State = struct.field(metadata=distributed.world_axis(0))
  # the world batch (S * E worlds)
  key: jax.Array  # (S, 2) per-seed PRNG keys (raw uint32)
  iteration: jax.Array  # () int32, completed iterations
  ep_return: jax.Array = struct.field(metadata=distributed.world_axis(1))
  # (S, E) running raw return of the current episode
  ep_length: jax.Array = struct.field(metadata=distributed.world_axis(1))  # (S, E)
  ep_success: jax.Array = struct.field(metadata=distributed.world_axis(1))
  # (S, E) 1 once the current episode has succeeded
  ep_counted: jax.Array = struct.field(metadata=distributed.world_axis(1))
  # (S, E) 1 if the current episode enters the episode statistics (0 for
  # a first episode shortened by ``stagger_episodes``)
  act_mask: Any = struct.field(default=None, metadata=distributed.world_axis(1))
  # bool (S, E, V) the views each world acts on for the rest of its
  # episode; only with act_view_dropout_unit = "episode"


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


# --------------------------------------------------------------------------- make_train


def make_train(config: TrainConfig, env: envs.Env) -> Trainer:
  """The trainer of ``config`` on ``env`` (one device's env: ``num_seeds * num_envs / D``
  worlds)."""
  cfg = config
  S, E = cfg.num_seeds, cfg.num_envs
  D = 1 if cfg.devices == 1 else distributed.resolve_devices(cfg.devices)
  dp = distributed.make(D)
  E_local = E // D
  if E % D or cfg.minibatch_size % D:
    raise ValueError(
      f"devices={D} must divide num_envs={E} and minibatch_size={cfg.minibatch_size}"
    )
  if D > 1 and env.renderer is not None and all(d.platform == "cpu" for d in jax.devices()):
    # MJX finds a render context by Warp device; JAX's CPU devices all map to Warp's one CPU
    # device, so D shards would render concurrently into one context's buffers (corrupt pixels).
    # On GPUs each device has its own context (envs.render.renderer).
    raise ValueError(
      f"devices={D} on CPU: MJX's renderer has one render context for all CPU "
      "devices, so sharded rendering is unsupported there; use GPUs or devices=1"
    )
  if env.num_envs != S * E_local:
    raise ValueError(
      f"env has {env.num_envs} worlds, expected num_seeds*num_envs/devices={S * E_local}"
    )
  A, V = env.action_size, len(env.views)
  obs_spec = env.observation_spec()
  C, P = obs_spec["pixels"][0][-1], obs_spec["proprio"][0][-1]

  agent = agent_lib.make_agent(cfg, A)
  tx = learner_lib.make_optimizer(cfg)
  learner = learner_lib.make_learner(cfg, agent, tx, E_local, dp)
  collect = rollout_lib.make_collect(cfg, env, agent, E_local, dp)
  normalise = rollout_lib.make_normaliser(cfg, dp)
  per_episode_mask = rollout_lib.acting_dropout(cfg) == "episode"

  def init_from_seed_keys(keys):
    assert keys.shape[0] == S, keys.shape

    def init_seed(k):
      k_param, k_env, k_run = jax.random.split(k, 3)
      params = agent_lib.init_params(agent, cfg, k_param, V, env.image_size, C, P)
      return params, tx.init(params), dp.draw(jax.random.split, k_env, E_local), k_run

    params, opt_state, world_keys, run_keys = jax.vmap(init_seed)(keys)
    target = learner.representation.initial_target(params)
    world_keys = world_keys.reshape((S * E_local,) + world_keys.shape[2:])
    env_state = _reset(env, world_keys, keys, dp)
    zeros = jnp.zeros((S, E_local), jnp.float32)
    counted = jnp.ones((S, E_local), jnp.float32)
    if cfg.stagger_episodes:
      env_state, counted = _stagger(env, env_state, keys, E_local, dp)
    act_mask = None
    if per_episode_mask:  # the first episodes' masks, from a stream apart from the run keys'
      act_mask = jax.vmap(
        lambda k: rollout_lib.acting_views(cfg, jax.random.fold_in(k, 0xA5C7), V, E_local, dp)
      )(keys)
    return TrainState(
      params=params,
      target_params=target,
      opt_state=opt_state,
      norm=jax.vmap(lambda _: normalize.init_reward_norm(E_local))(jnp.arange(S)),
      env_state=env_state,
      key=run_keys,
      iteration=jnp.zeros((), jnp.int32),
      ep_return=zeros,
      ep_length=zeros,
      ep_success=zeros,
      ep_counted=counted,
      act_mask=act_mask,
    )

  def iteration(ts: TrainState, _):
    ts, rollout = collect(ts)
    return learner.learn(ts, rollout)

  def train_chunk(ts: TrainState):
    return jax.lax.scan(iteration, ts, None, length=cfg.iters_per_chunk)

  # Committed to the device a checkpoint restores onto: jit keys its cache on committedness, so
  # uncommitted init states would make a restored state compile train_chunk again.
  home = distributed.home_sharding()
  init_j = jax.jit(init_from_seed_keys, out_shardings=home)
  init = jax.jit(
    lambda key: init_from_seed_keys(seed_keys(key, S, cfg.first_seed)), out_shardings=home
  )
  chunk_j = jax.jit(train_chunk, donate_argnums=0)
  if D > 1:  # shard_map over the device mesh; states keep the one-device layout
    init_j, init, chunk_j = distributed.shard_trainer(
      init_from_seed_keys, train_chunk, functools.partial(seed_keys, first=cfg.first_seed), S, D
    )

  def train(key):
    ts = init(key)
    num_chunks = -(-cfg.num_iterations // cfg.iters_per_chunk)
    all_metrics = []
    for _ in range(num_chunks):
      ts, m = chunk_j(ts)
      all_metrics.append(m)
    return ts, jax.tree.map(lambda *xs: jnp.concatenate(xs), *all_metrics)

  def act(params, pixels, proprio, key):
    """Every view present (benchmarks' host-driven loop)."""
    return agent_lib.sample_action(agent, cfg, params, pixels, proprio, key, None, dp.draw)[:3]

  return Trainer(
    init=init,
    init_from_seed_keys=init_j,
    train_chunk=chunk_j,
    train=train,
    loss_terms=learner.loss,
    collect=jax.jit(collect),
    learn=jax.jit(learner.learn),
    advantages=jax.jit(learner.advantages),
    act=jax.jit(networks.seed_map(act)),
    normalise=jax.jit(normalise),
    agent=agent,
    config=cfg,
    env=env,
  )


def _stagger(env, env_state, seed_keys_, n_local, dp=distributed.Local()):
  """Moves each world's episode clock to a random step in ``[0, episode_length)`` (drawn per
  seed from its key, so independent of the number of seeds) -> (env_state, counted (S, E)).

  A world batch reset at once ends all its episodes in the same iteration (1024 worlds, 200-step
  episodes, 32-step rollouts: episode statistics in one iteration of every ~6, and every rollout
  holds one phase of the episode). With the clocks spread, ~1/episode_length of the worlds finish
  per
  step. Worlds started past step 0 have a shortened first episode: ``counted`` is 0 for them.
  """
  length = int(env.episode_length)
  offsets = jax.vmap(
    lambda k: dp.draw(
      lambda kk, n: jax.random.randint(kk, (n,), 0, length), jax.random.fold_in(k, 0x57A6), n_local
    )
  )(seed_keys_)  # (S, E_l)
  info = dict(env_state.info, steps=offsets.reshape(-1).astype(env_state.info["steps"].dtype))
  return env_state.replace(info=info), (offsets == 0).astype(jnp.float32)


def _reset(env, world_keys, seed_keys_, dp=distributed.Local()):
  """Resets the world batch from per-world keys when the env accepts them (toy/reach and
  any env whose ``reset`` takes ``(num_envs, 2)`` keys), so seed ``s``'s worlds do not depend on
  the number of seeds; otherwise from one key derived from all seed keys."""
  if env.reset_accepts_world_keys:
    return env.reset(world_keys)
  key = jax.random.fold_in(seed_keys_[0], seed_keys_.shape[0])
  return env.reset(key if dp.n == 1 else jax.random.fold_in(key, 1000 + dp.index()))
