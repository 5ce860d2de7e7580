"""Evaluation of trained agents under view conditions, as ONE jitted program.

    result = evaluate(params, config, env=None, conditions="all", seeds=None, episodes=10)
    result.summary()   # rows: condition, mode, metric, mean, 95% CI over seeds, per-seed values

Layout. MJX's renderer cannot sit under ``vmap(scan)``, so every evaluated episode is a world
of ONE env batch: ``num_envs = K x S x N`` with ``K`` = (condition, mode) pairs, ``S`` seeds,
``N`` episodes run in parallel (``parallel_episodes``, default all). ``episodes > N`` runs
``R = ceil(episodes / N)`` rounds back to back in the same scan (the envs auto-reset); the scan
lasts ``R x episode_length`` steps, so every world completes at least ``R`` episodes even with
early terminations, and the first ``R`` completed episodes of each world are kept. The policy
runs seed after seed over the seeds' parameters (leading axis ``S``, as in
``ppo.TrainState.params``; ``networks.seed_map``).
Worlds of seed ``s`` and episode slot ``n`` are reset from ``fold_in(fold_in(key, s), n)``
whatever the condition when the env accepts per-world keys (toy/reach, Meta-World), so conditions are
compared on the same start states (paired evaluation).

Conditions (over the agent's input views, ``input_views``):

* ``"full"``: every input view present (for an agent trained with the noisy view, that
  includes the noise view).
* ``"missing:<view>"``: that view is missing for the whole episode. MFSC: its embedding is
  replaced by the learnt mask token (``MFSCEncoder(view_mask=...)``). Baselines without a mask
  token (ppo / rad, views stacked in channels): the view's pixels are set to 0 on the network's
  [-1, 1] scale (mid-grey; the value MFSC's masking uses for masked pixels).
* ``"missing:random"``: one task view (not the noise view), drawn per episode and fixed within
  it, is missing.
* ``"noisy"``: the task views plus the 4th view of moving natural images
  (:mod:`envs.noisy_view`); only for agents trained with it (their "full" input: the network's
  view count is fixed at training). ``"all"`` expands to ``noisy`` instead of ``full`` for them.

Modes: ``"deterministic"`` (the Gaussian's mean) and ``"stochastic"`` (a sample); both can run in
the same program. Actions are clipped by the env, as in training.

Metrics per condition, mode, seed (means over episodes): ``success`` = an episode counts as a
success if ``info["success"]`` was 1 at ANY step of it (how the Meta-World community reads
success; the paper's PPO code logs the same flag); NaN when the env reports no success.
``return`` = undiscounted sum of raw env rewards; ``length`` = steps. Summaries over seeds:
mean and a two-sided Student-t interval ``mean +- t_{(1+c)/2, n-1} sd / sqrt(n)`` (ddof 1), NaN
for fewer than 2 seeds.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import jax
import jax.numpy as jnp
import numpy as np

from envs.render import image as image_ops
from mfsc_jax import losses, networks
from mfsc_jax.config import TrainConfig, env_options

FULL = "full"
NOISY = "noisy"
RANDOM = "missing:random"
MODES = ("deterministic", "stochastic")
NOISE_VIEW = "noise"


# --------------------------------------------------------------------------- statistics


def t_interval(values, confidence: float = 0.95) -> Tuple[float, float, float]:
  """``(mean, low, high)`` of a Student-t confidence interval over ``values`` (NaNs dropped).

  Uses ``scipy.special.stdtrit`` (inverse t CDF); NaN bounds for fewer than 2 values.
  """
  from scipy import special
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


# --------------------------------------------------------------------------- conditions


def expand_conditions(spec: Union[str, Sequence[str]], input_views: Sequence[str],
                      noisy_agent: bool = False) -> Tuple[str, ...]:
  """``"all"`` / comma-separated string / list -> validated condition names (order kept)."""
  input_views = tuple(input_views)
  task_views = tuple(v for v in input_views if v != NOISE_VIEW)
  items = spec.split(",") if isinstance(spec, str) else list(spec)
  out: List[str] = []
  for item in (s.strip() for s in items):
    if not item:
      continue
    if item == "all":
      names = [NOISY if noisy_agent else FULL] + [f"missing:{v}" for v in task_views]
      names += [RANDOM] if len(task_views) > 1 else []
    elif item == NOISY:
      if not noisy_agent:
        raise ValueError("condition 'noisy' needs an agent trained with the noisy view "
                         "(its input has a fixed number of views)")
      names = [item]
    elif item in (FULL, RANDOM):
      names = [item]
    elif item.startswith("missing:"):
      v = item[len("missing:"):]
      if v not in input_views:
        raise ValueError(f"unknown view {v!r} in {item!r}; views: {', '.join(input_views)}")
      names = [item]
    else:
      raise ValueError(f"unknown condition {item!r}; valid: all, {FULL}, {NOISY}, "
                       f"{RANDOM}, " + ", ".join(f"missing:{v}" for v in input_views))
    out += [n for n in names if n not in out]
  if not out:
    raise ValueError("no condition given")
  return tuple(out)


def condition_masks(conditions: Sequence[str], input_views: Sequence[str]):
  """``(static (K, V) bool, is_random (K,) bool, random_pool (V,) bool)`` for the conditions."""
  input_views = tuple(input_views)
  v = len(input_views)
  static = np.ones((len(conditions), v), bool)
  is_random = np.zeros((len(conditions),), bool)
  for i, c in enumerate(conditions):
    if c == RANDOM:
      is_random[i] = True
    elif c.startswith("missing:"):
      static[i, input_views.index(c[len("missing:"):])] = False
  pool = np.array([name != NOISE_VIEW for name in input_views], bool)
  return static, is_random, pool


# --------------------------------------------------------------------------- agent


def make_agent(config: TrainConfig, action_size: int):
  """The :class:`mfsc_jax.ppo.Agent` a run of ``config`` trained."""
  from mfsc_jax import ppo
  return ppo.make_agent(config, action_size)


def agent_of(params_seed, config: TrainConfig):
  """The agent of one seed's ``params_seed`` (its action size read off the actor's kernel)."""
  return make_agent(config, params_seed["params"]["actor_critic"]["actor"]["kernel"].shape[-1])


def network_input(config: TrainConfig, pixels, view_mask=None):
  """Env pixels ``(B, V, H, W, C)`` + ``view_mask (B, V)`` -> ``(encoder input, encoder mask)``.

  Centre crop to ``config.crop_size`` (as when acting in training). MFSC: pixels unchanged,
  the mask goes to the encoder (mask token). ppo / rad: missing views' pixels are set to 0 on
  the [-1, 1] scale, then views are stacked channel-wise into one image (``(B, 1, h, w, V*C)``),
  encoder mask None.
  """
  if pixels.shape[2] != config.crop_size:
    pixels = image_ops.center_crop(pixels, config.crop_size)
  if config.algo == "mfsc":
    return pixels, view_mask
  x = networks.scale_pixels(pixels)
  if view_mask is not None:
    x = jnp.where(jnp.asarray(view_mask, bool)[:, :, None, None, None], x, 0.0)
  b, v, h, w, c = x.shape
  return x.transpose(0, 2, 3, 1, 4).reshape(b, 1, h, w, v * c), None


def policy_outputs(agent, config: TrainConfig, params, pixels, proprio, view_mask=None):
  """``(mean, log_std, value, EncoderOutput)`` of one seed's params on a batch."""
  from mfsc_jax import ppo
  x, m = network_input(config, pixels, view_mask)
  out = agent.apply(params, x, m, proprio, method=ppo.Agent.encode)
  mean, log_std, value = agent.apply(params, out.fused, method=ppo.Agent.policy)
  return mean, log_std, value, out


# --------------------------------------------------------------------------- results


@dataclasses.dataclass
class EvalResult:
  """Per-episode results; arrays are ``(K, S, E)`` over (condition, mode) pairs, seeds, episodes."""

  conditions: Tuple[str, ...]   # (K,) condition of each row
  modes: Tuple[str, ...]        # (K,) mode of each row
  seeds: Tuple[int, ...]        # (S,) seed indices (into the run's seed axis)
  success: np.ndarray           # (K, S, E) 1 if the episode succeeded at any step (NaN: n/a)
  returns: np.ndarray           # (K, S, E)
  lengths: np.ndarray           # (K, S, E)

  def per_seed(self) -> Dict[str, np.ndarray]:
    """``(K, S)`` means over episodes: success_rate, episode_return, episode_length."""
    return {"success_rate": self.success.mean(-1), "episode_return": self.returns.mean(-1),
            "episode_length": self.lengths.mean(-1)}

  def summary(self, confidence: float = 0.95) -> List[Dict[str, Any]]:
    """One row per (condition, mode, metric): mean, ci_low, ci_high over seeds, per-seed values."""
    rows = []
    for metric, vals in self.per_seed().items():
      for k in range(len(self.conditions)):
        mean, lo, hi = t_interval(vals[k], confidence)
        rows.append({"condition": self.conditions[k], "mode": self.modes[k], "metric": metric,
                     "mean": mean, "ci_low": lo, "ci_high": hi, "n_seeds": len(self.seeds),
                     "episodes": self.success.shape[-1],
                     "per_seed": [float(x) for x in vals[k]]})
    return rows


# --------------------------------------------------------------------------- the program


def make_eval_env(config: TrainConfig, num_envs: int, noisy_view: bool = False, **overrides):
  """The training env of ``config`` with ``num_envs`` worlds (wrapped with the noisy view)."""
  import envs
  from envs import noisy_view as nv
  env = envs.make(config.env, **{**env_options(config, num_envs), **overrides})
  return nv.NoisyView(env) if noisy_view else env


def _as_pairs(conditions, modes):
  pairs = [(c, m) for m in modes for c in conditions]
  return tuple(c for c, _ in pairs), tuple(m for _, m in pairs)


def make_evaluator(config: TrainConfig, env, conditions: Sequence[str], num_seeds: int,
                   episodes: int, parallel_episodes: Optional[int] = None,
                   modes: Sequence[str] = ("deterministic",)):
  """Returns ``run(params (S, ...), key) -> dict of (K, S, E) arrays``, jitted.

  ``env`` must have ``num_envs == K * num_seeds * parallel_episodes`` worlds where ``K`` =
  ``len(conditions) * len(modes)``; ``conditions`` are already-expanded names
  (:func:`expand_conditions`) over ``env.views``.
  """
  for m in modes:
    if m not in MODES:
      raise ValueError(f"unknown mode {m!r}; valid: {', '.join(MODES)}")
  N = int(parallel_episodes or episodes)
  if N < 1 or episodes < 1:
    raise ValueError("episodes and parallel_episodes must be >= 1")
  N = min(N, episodes)
  R = -(-episodes // N)
  conds, mds = _as_pairs(tuple(conditions), tuple(modes))
  K, S = len(conds), int(num_seeds)
  W = K * S * N
  if env.num_envs != W:
    raise ValueError(f"eval env has {env.num_envs} worlds; need conditions x modes x seeds x "
                     f"parallel episodes = {len(conditions)} x {len(modes)} x {S} x {N} = {W}")
  views = tuple(env.views)
  V = len(views)
  A = env.action_size
  agent = make_agent(config, A)
  static, is_random, pool = condition_masks(conds, views)
  static, is_random = jnp.asarray(static), jnp.asarray(is_random)
  pool_idx = jnp.asarray(np.flatnonzero(pool))
  det = jnp.asarray([m == "deterministic" for m in mds])
  T = R * int(env.episode_length)

  def to_seeds(x):   # world batch (K*S*N, ...) ordered (K, S, N) -> (S, K*N, ...)
    x = x.reshape((K, S, N) + x.shape[1:])
    return jnp.swapaxes(x, 0, 1).reshape((S, K * N) + x.shape[3:])

  def to_worlds(x):  # (S, K*N, ...) -> (K*S*N, ...)
    x = x.reshape((S, K, N) + x.shape[2:])
    return jnp.swapaxes(x, 0, 1).reshape((W,) + x.shape[3:])

  k_idx = jnp.repeat(jnp.arange(K), S * N)          # condition row of each world
  sn_idx = jnp.tile(jnp.arange(S * N), K)           # (seed, slot) of each world, shared over K

  def view_masks(mask_key, ep_count):
    def one(sn, count):
      k = jax.random.fold_in(jax.random.fold_in(mask_key, sn), count)
      miss = pool_idx[jax.random.randint(k, (), 0, pool_idx.shape[0])]
      return jnp.arange(V) != miss
    rand = jax.vmap(one)(sn_idx, ep_count)
    return jnp.where(is_random[k_idx][:, None], rand, static[k_idx])

  def act(params, pixels, proprio, mask, key, det_w):
    mean, log_std, value, _ = policy_outputs(agent, config, params, pixels, proprio, mask)
    return jnp.where(det_w[:, None], mean, losses.gaussian_sample(key, mean, log_std))

  def run(params, key):
    k_env, k_mask, k_act = jax.random.split(key, 3)
    if getattr(env, "reset_accepts_world_keys", False):
      sn_keys = jax.vmap(lambda s: jax.vmap(lambda n: jax.random.fold_in(
          jax.random.fold_in(k_env, s), n))(jnp.arange(N)))(jnp.arange(S)).reshape(S * N, -1)
      state = env.reset(sn_keys[sn_idx])
    else:
      state = env.reset(k_env)
    zeros = jnp.zeros((W,), jnp.float32)
    res = jnp.full((3, W, R), jnp.nan, jnp.float32)
    has_success = "success" in state.info
    det_w = to_seeds(det[k_idx])

    def step(carry, t):
      state, ep_ret, ep_len, ep_succ, count, res = carry
      mask = view_masks(k_mask, count)
      keys = jax.random.split(jax.random.fold_in(k_act, t), S)
      action = networks.seed_map(act)(params, to_seeds(state.obs["pixels"]),
                                      to_seeds(state.obs["proprio"]), to_seeds(mask), keys,
                                      det_w)
      state = env.step(state, to_worlds(action))
      succ = state.info["success"] if has_success else jnp.full((W,), jnp.nan)
      ep_ret, ep_len = ep_ret + state.reward, ep_len + 1.0
      ep_succ = jnp.maximum(ep_succ, succ)
      done = state.done > 0
      write = done & (count < R)
      slot = jnp.minimum(count, R - 1)
      rows = jnp.arange(W)
      for i, v in enumerate((ep_succ, ep_ret, ep_len)):
        res = res.at[i, rows, slot].set(jnp.where(write, v, res[i, rows, slot]))
      keep = jnp.where(done, 0.0, 1.0)
      count = count + done.astype(jnp.int32)
      return (state, ep_ret * keep, ep_len * keep, ep_succ * keep, count, res), None

    carry = (state, zeros, zeros, zeros, jnp.zeros((W,), jnp.int32), res)
    carry, _ = jax.lax.scan(step, carry, jnp.arange(T))
    res = carry[-1].reshape(3, K, S, N, R)
    # episode index e = r * N + n
    res = jnp.swapaxes(res, 3, 4).reshape(3, K, S, R * N)[..., :episodes]
    return {"success": res[0], "returns": res[1], "lengths": res[2]}

  run_j = jax.jit(run)
  run_j.conditions, run_j.modes = conds, mds
  return run_j


def seed_indices(params, seeds=None) -> Tuple[int, ...]:
  """Seed indices into ``params``' leading seed axis: None = all, an int n = the first n (at
  most all), or the indices themselves; ValueError for an index the run does not have."""
  total = jax.tree.leaves(params)[0].shape[0]
  if seeds is None:
    seeds = tuple(range(total))
  elif isinstance(seeds, int):
    seeds = tuple(range(min(seeds, total)))
  seeds = tuple(int(s) for s in seeds)
  if any(s < 0 or s >= total for s in seeds):
    raise ValueError(f"seeds {seeds} out of range for {total} trained seeds")
  return seeds


def evaluate(params, config: TrainConfig, env=None, conditions: Union[str, Sequence[str]] = "all",
             seeds: Union[None, int, Sequence[int]] = None, episodes: int = 10,
             parallel_episodes: Optional[int] = None,
             modes: Union[str, Sequence[str]] = ("deterministic",), key=None,
             noisy_view: Optional[bool] = None) -> EvalResult:
  """Evaluates the seeds of a run's params (leading seed axis) under ``conditions``.

  Args:
    params: agent params with a leading seed axis (``TrainState.params``, :func:`load_run`).
    config: the run's :class:`TrainConfig`.
    env: an env with ``K * S * N`` worlds (see :func:`make_evaluator`), or None to build it
      from ``config`` (:func:`make_eval_env`).
    conditions: ``"all"``, names, or a comma-separated string (module docstring).
    seeds: None (all seeds of ``params``), a count (the first n), or seed indices.
    episodes: episodes per condition, mode and seed.
    parallel_episodes: episodes run side by side per (condition, mode, seed); default all.
    modes: "deterministic", "stochastic", "both", or a list.
    key: PRNG key (default ``PRNGKey(config.seed + 10_000)``, disjoint from training's).
    noisy_view: the agent was trained with the noisy view; None = ``env.views`` ends with
      "noise" when ``env`` is given, else ``config.noisy_view``.
  """
  seeds = seed_indices(params, seeds)
  if isinstance(modes, str):
    modes = MODES if modes == "both" else (modes,)
  if noisy_view is None:
    noisy_view = (tuple(env.views)[-1:] == (NOISE_VIEW,) if env is not None
                  else config.noisy_view)
  N = min(int(parallel_episodes or episodes), episodes)
  if env is None:
    import envs
    probe_views = config.views
    if probe_views is None:  # the env's default views: build a 1-world env to read them
      probe_views = tuple(make_eval_env(config, 1).views)
    views = tuple(probe_views) + ((NOISE_VIEW,) if noisy_view else ())
    conds = expand_conditions(conditions, views, noisy_view)
    env = make_eval_env(config, len(conds) * len(modes) * len(seeds) * N, noisy_view)
  else:
    conds = expand_conditions(conditions, env.views, noisy_view)
  run = make_evaluator(config, env, conds, len(seeds), episodes, N, modes)
  sel = jnp.asarray(seeds)
  p = jax.tree.map(lambda x: x[sel], params)
  key = jax.random.PRNGKey(config.seed + 10_000) if key is None else key
  out = jax.tree.map(np.asarray, run(p, key))
  return EvalResult(conditions=run.conditions, modes=run.modes, seeds=seeds,
                    success=out["success"], returns=out["returns"], lengths=out["lengths"])


# --------------------------------------------------------------------------- runs on disk


def load_run_config(run_dir: str) -> Tuple[TrainConfig, Dict[str, Any]]:
  """``(TrainConfig, the whole config.json)`` of a run directory of ``experiments.common``.

  Fields this TrainConfig does not know (written by a newer version) are dropped from the
  config and kept in the returned dict.
  """
  path = os.path.join(run_dir, "config.json")
  if not os.path.exists(path):
    raise FileNotFoundError(f"{run_dir}: no config.json (not a run directory)")
  with open(path) as f:
    meta = json.load(f)
  d = dict(meta["config"])
  known = {f.name for f in dataclasses.fields(TrainConfig)}
  d = {k: v for k, v in d.items() if k in known}
  if d.get("views") is not None:
    d["views"] = tuple(d["views"])
  return TrainConfig(**d), meta


def run_uses_noisy_view(meta: Dict[str, Any]) -> bool:
  """Whether a run's config.json says it trained with the noisy 4th view."""
  cfg = meta.get("config", {})
  return bool(cfg.get("noisy_view", meta.get("noisy_view", False))
              or NOISE_VIEW in (meta.get("env_views") or ()))


def _init_fn(config: TrainConfig, num_views: int, action_size: int, image_size: int,
             channels: int, proprio_size: int):
  """``key -> params`` of one seed's agent (as ``ppo.make_train`` initialises)."""
  agent = make_agent(config, action_size)

  def init(k):
    pix, _ = network_input(config, jnp.zeros((1, num_views, image_size, image_size, channels),
                                             jnp.uint8))
    return agent.init(k, pix, jnp.zeros((1, proprio_size)), jnp.zeros((1, action_size)))
  return init


def params_template(config: TrainConfig, env_views: Sequence[str], action_size: int,
                    image_size: int, channels: int, proprio_size: int):
  """Abstract params ``(S, ...)`` of a run (shapes only; as ``ppo.make_train`` initialises)."""
  init = _init_fn(config, len(env_views), action_size, image_size, channels, proprio_size)
  keys = jax.ShapeDtypeStruct((config.num_seeds, 2), jnp.uint32)
  return jax.eval_shape(jax.vmap(init), keys)


def init_params(config: TrainConfig, env, keys):
  """Freshly initialised params ``(S, ...)`` for ``env``, one seed per key of ``keys (S, 2)``."""
  spec = env.observation_spec()
  init = _init_fn(config, len(env.views), env.action_size, env.image_size,
                  spec["pixels"][0][-1], spec["proprio"][0][-1])
  return jax.jit(jax.vmap(init))(keys)


def load_params(run_dir: str, template, step: Optional[int] = None):
  """Params ``(S, ...)`` from a run's orbax checkpoint (``mfsc_jax.checkpoint`` layout).

  The checkpoint stores the train state's leaves flat (``leaf_00000`` ...); ``TrainState.params``
  is its first field, so its leaves are the first ones. They are read without the rest of the
  train state's structure (no training-sized env needed) and checked leaf by leaf against
  ``template``'s shapes. Returns ``(params, step)``.
  """
  import orbax.checkpoint as ocp
  directory = os.path.abspath(os.path.join(run_dir, "checkpoints"))
  mgr = ocp.CheckpointManager(directory)
  try:
    step = mgr.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint in {directory}")
    flat = mgr.restore(step, args=ocp.args.StandardRestore())
  finally:
    mgr.close()
  leaves, treedef = jax.tree.flatten(template)
  out = []
  for i, t in enumerate(leaves):
    v = flat.get(f"leaf_{i:05d}")
    if v is None or tuple(v.shape) != tuple(t.shape):
      raise ValueError(f"{run_dir}: checkpoint leaf {i} is {None if v is None else v.shape}, "
                       f"params expect {t.shape}: not this config's checkpoint, or the "
                       "TrainState layout changed (params must stay its first field)")
    out.append(jnp.asarray(v, t.dtype))
  return jax.tree.unflatten(treedef, out), step


def load_run(run_dir: str, step: Optional[int] = None):
  """``(config, params (S, ...), info)`` of a run dir; info: meta, step, noisy_view, env_views."""
  config, meta = load_run_config(run_dir)
  noisy = run_uses_noisy_view(meta)
  env = make_eval_env(config, 1, noisy)
  spec = env.observation_spec()
  template = params_template(config, env.views, env.action_size, env.image_size,
                             spec["pixels"][0][-1], spec["proprio"][0][-1])
  params, step = load_params(run_dir, template, step)
  return config, params, {"meta": meta, "step": step, "noisy_view": noisy,
                          "env_views": tuple(env.views)}


# --------------------------------------------------------------------------- plots' helpers


def collect_observations(params_seed, config: TrainConfig, env, steps: int, key,
                         deterministic: bool = True):
  """Runs one seed's policy for ``steps`` steps on ``env``; returns (pixels, proprio) stacked
  ``(steps, B, ...)`` (the observations acted on). For attention / Grad-CAM figures."""
  agent = make_agent(config, env.action_size)

  def body(state, k):
    mean, log_std, _, _ = policy_outputs(agent, config, params_seed, state.obs["pixels"],
                                         state.obs["proprio"])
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
  mean = np.asarray(_policy_mean(agent_of(params_seed, config), config, params_seed, pixels,
                                 proprio), np.float64)
  return mean.mean(axis=0), mean.std(axis=0)


def unit_spread(x) -> float:
  """``1 - |mean of x's rows, each scaled to unit length|^2`` for ``x (N, d)``: the mean over all
  pairs (i, j) of ``1 - cos(x_i, x_j)``. 0 when every row points the same way, ~1 for rows spread
  over the sphere. For ``x`` = fused states this is training's ``fused_spread`` metric."""
  x = np.asarray(x, np.float64)
  u = x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)
  return float(1.0 - np.sum(np.square(u.mean(axis=0))))


def feature_spreads(params_seed, config: TrainConfig, pixels, proprio,
                    key=None) -> Dict[str, float]:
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
  views, tokens, fused, preds = _encoder_features(agent_of(params_seed, config), config,
                                                  params_seed, pixels, proprio, key)
  views = np.asarray(views)
  transition = (float(np.mean([unit_spread(p) for p in np.asarray(preds)]))
                if preds is not None else float("nan"))
  return {"views": unit_spread(views.reshape(-1, views.shape[-1])),
          "per_view": float(np.mean([unit_spread(views[:, i]) for i in range(views.shape[1])])),
          "state_token": unit_spread(tokens[:, 0]), "fused": unit_spread(fused),
          "transition": transition}


def relative_shift(a, b) -> float:
  """How far ``b (N, k)`` moved from ``a (N, k)``, row by row, in units of ``a``'s own
  differences: the median over rows of ``|a_i - b_i|`` divided by the median over pairs
  ``i < j`` of ``|a_i - a_j|``. ~0: b is a; ~1: each row moved as far as one observation is from
  another. NaN with fewer than 2 rows or all rows of ``a`` equal."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  n = a.shape[0]
  if n < 2:
    return float("nan")
  from scipy.spatial import distance
  scale = np.median(distance.pdist(a))          # the N(N-1)/2 distances, no (pairs, k) temporary
  if scale == 0:
    return float("nan")
  return float(np.median(np.linalg.norm(a - b, axis=-1)) / scale)


def missing_view_shifts(params_seed, config: TrainConfig, pixels, proprio,
                        views: Sequence[str]) -> List[Dict[str, float]]:
  """What losing one view does to what the heads read, one row per view in ``views`` (the
  agent's input views, in order): the view is missing as in :func:`make_evaluator`'s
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
  full_mean, full_z = _mean_and_fused(agent, config, params_seed, pixels, proprio,
                                      np.ones((n, v), bool))
  rows = []
  for k, name in enumerate(views):
    mask = np.ones((n, v), bool)
    mask[:, k] = False
    mean, z = _mean_and_fused(agent, config, params_seed, pixels, proprio, mask)
    rows.append({"view": name, "fused_shift": relative_shift(full_z, z),
                 "action_shift": relative_shift(full_mean, mean)})
  return rows


@functools.partial(jax.jit, static_argnums=(0, 1))
def _mean_and_fused(agent, config: TrainConfig, params_seed, pixels, proprio, view_mask):
  mean, _, _, out = policy_outputs(agent, config, params_seed, pixels, proprio, view_mask)
  return mean, out.fused


def fused_states(params_seed, config: TrainConfig, pixels, proprio) -> np.ndarray:
  """The fused states ``(N, d)`` the heads read, in ``config``'s compute dtype, for ``pixels
  (N, V, H, W, C)`` uint8 (centre-cropped as when acting) and ``proprio (N, P)``."""
  _, _, fused, _ = _encoder_features(agent_of(params_seed, config), config, params_seed, pixels,
                                     proprio, jax.random.PRNGKey(0))
  return np.asarray(fused)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _encoder_features(agent, config: TrainConfig, params_seed, pixels, proprio, key):
  from mfsc_jax import ppo
  x, m = network_input(config, pixels)
  out, inter = agent.apply(params_seed, x, m, proprio, method=ppo.Agent.encode,
                           capture_intermediates=lambda mdl, _: mdl.name == "view_encoder",
                           mutable=["intermediates"])
  views = inter["intermediates"]["encoder"]["view_encoder"]["__call__"][0]   # (N, V, d)
  preds = None
  if agent.aux:
    mean, log_std, _ = agent.apply(params_seed, out.fused, method=ppo.Agent.policy)
    action = losses.gaussian_sample(key, mean, log_std)
    preds = agent.apply(params_seed, out.fused, action, method=ppo.Agent.dynamics)  # (K, N, d)
  return views, out.tokens, out.fused, preds


@functools.partial(jax.jit, static_argnums=(0, 1))
def _policy_mean(agent, config: TrainConfig, params_seed, pixels, proprio):
  return policy_outputs(agent, config, params_seed, pixels, proprio)[0]


def grad_cam(params_seed, config: TrainConfig, pixels, proprio, target: str = "value",
             view_mask=None):
  """Grad-CAM per view of an MFSC agent: ``(cams (B, V, h, w) in [0, 1], attention, features)``.

  The last conv feature map ``A`` of each view (post-ReLU, ``(B, V, h, w, c)``) is the input of
  the view encoder's ``proj`` Dense; it is captured there with ``flax.linen.intercept_methods``
  and the gradient of ``target`` -- ``"value"`` or ``"action:<i>"`` (action mean component),
  summed over the batch -- is taken w.r.t. it. ``cam = relu(sum_c mean_hw(dy/dA_c) A_c)``,
  normalised per (sample, view) by its max. ``h, w`` is the feature map size (upsample for
  overlays). ``attention`` is the encoder's last-block attention ``(B, heads, V+1, V+1)``.
  """
  import flax.linen as nn
  if config.algo != "mfsc":
    raise ValueError("grad_cam needs an MFSC agent (per-view CNN); ppo/rad stack views")
  agent = agent_of(params_seed, config)
  x, m = network_input(config, pixels, view_mask)
  b, v = x.shape[:2]
  from mfsc_jax import ppo

  # shapes of the flattened features at proj's input
  def features_shape():
    captured = {}

    def spy(next_fun, args, kwargs, context):
      if context.module.name == "proj" and context.method_name == "__call__" and \
          isinstance(context.module.parent, networks.ViewEncoder):
        captured["shape"] = args[0].shape
      return next_fun(*args, **kwargs)

    def f():
      with nn.intercept_methods(spy):
        agent.apply(params_seed, x, m, proprio, method=ppo.Agent.encode)
      return captured["shape"]
    return f()

  flat_shape = features_shape()
  c = config.cnn_channels
  hw = flat_shape[-1] // c
  h = int(round(math.sqrt(hw)))

  def forward(delta):
    store = {}

    def inject(next_fun, args, kwargs, context):
      if context.module.name == "proj" and context.method_name == "__call__" and \
          isinstance(context.module.parent, networks.ViewEncoder):
        store["A"] = args[0]
        return next_fun(args[0] + delta, *args[1:], **kwargs)
      return next_fun(*args, **kwargs)

    with nn.intercept_methods(inject):
      out = agent.apply(params_seed, x, m, proprio, method=ppo.Agent.encode)
    mean, _, value = agent.apply(params_seed, out.fused, method=ppo.Agent.policy)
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

