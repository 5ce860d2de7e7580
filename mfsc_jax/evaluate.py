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
whatever the condition when the env accepts per-world keys (toy/reach, Meta-World), so conditions
are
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
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import jax
import jax.numpy as jnp
import numpy as np

from mfsc_jax import losses, networks
from mfsc_jax.agent import make_agent, policy_outputs
from mfsc_jax.analysis import t_interval
from mfsc_jax.config import TrainConfig
from mfsc_jax.run_io import NOISE_VIEW, make_eval_env

FULL = "full"
NOISY = "noisy"
RANDOM = "missing:random"
MODES = ("deterministic", "stochastic")


# --------------------------------------------------------------------------- conditions


def expand_conditions(
  spec: Union[str, Sequence[str]], input_views: Sequence[str], noisy_agent: bool = False
) -> Tuple[str, ...]:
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
        raise ValueError(
          "condition 'noisy' needs an agent trained with the noisy view "
          "(its input has a fixed number of views)"
        )
      names = [item]
    elif item in (FULL, RANDOM):
      names = [item]
    elif item.startswith("missing:"):
      v = item[len("missing:") :]
      if v not in input_views:
        raise ValueError(f"unknown view {v!r} in {item!r}; views: {', '.join(input_views)}")
      names = [item]
    else:
      raise ValueError(
        f"unknown condition {item!r}; valid: all, {FULL}, {NOISY}, "
        f"{RANDOM}, " + ", ".join(f"missing:{v}" for v in input_views)
      )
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
      static[i, input_views.index(c[len("missing:") :])] = False
  pool = np.array([name != NOISE_VIEW for name in input_views], bool)
  return static, is_random, pool


# --------------------------------------------------------------------------- results


@dataclasses.dataclass
class EvalResult:
  """Per-episode results; arrays are ``(K, S, E)`` over (condition, mode) pairs, seeds, episodes."""

  conditions: Tuple[str, ...]  # (K,) condition of each row
  modes: Tuple[str, ...]  # (K,) mode of each row
  seeds: Tuple[int, ...]  # (S,) seed indices (into the run's seed axis)
  success: np.ndarray  # (K, S, E) 1 if the episode succeeded at any step (NaN: n/a)
  returns: np.ndarray  # (K, S, E)
  lengths: np.ndarray  # (K, S, E)

  def per_seed(self) -> Dict[str, np.ndarray]:
    """``(K, S)`` means over episodes: success_rate, episode_return, episode_length."""
    return {
      "success_rate": self.success.mean(-1),
      "episode_return": self.returns.mean(-1),
      "episode_length": self.lengths.mean(-1),
    }

  def summary(self, confidence: float = 0.95) -> List[Dict[str, Any]]:
    """One row per (condition, mode, metric): mean, ci_low, ci_high over seeds, per-seed values."""
    rows = []
    for metric, vals in self.per_seed().items():
      for k in range(len(self.conditions)):
        mean, lo, hi = t_interval(vals[k], confidence)
        rows.append(
          {
            "condition": self.conditions[k],
            "mode": self.modes[k],
            "metric": metric,
            "mean": mean,
            "ci_low": lo,
            "ci_high": hi,
            "n_seeds": len(self.seeds),
            "episodes": self.success.shape[-1],
            "per_seed": [float(x) for x in vals[k]],
          }
        )
    return rows


def _as_pairs(conditions, modes):
  pairs = [(c, m) for m in modes for c in conditions]
  return tuple(c for c, _ in pairs), tuple(m for _, m in pairs)


def make_evaluator(
  config: TrainConfig,
  env,
  conditions: Sequence[str],
  num_seeds: int,
  episodes: int,
  parallel_episodes: Optional[int] = None,
  modes: Sequence[str] = ("deterministic",),
):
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
    raise ValueError(
      f"eval env has {env.num_envs} worlds; need conditions x modes x seeds x "
      f"parallel episodes = {len(conditions)} x {len(modes)} x {S} x {N} = {W}"
    )
  views = tuple(env.views)
  V = len(views)
  A = env.action_size
  agent = make_agent(config, A)
  static, is_random, pool = condition_masks(conds, views)
  static, is_random = jnp.asarray(static), jnp.asarray(is_random)
  pool_idx = jnp.asarray(np.flatnonzero(pool))
  det = jnp.asarray([m == "deterministic" for m in mds])
  T = R * int(env.episode_length)

  def to_seeds(x):  # world batch (K*S*N, ...) ordered (K, S, N) -> (S, K*N, ...)
    x = x.reshape((K, S, N) + x.shape[1:])
    return jnp.swapaxes(x, 0, 1).reshape((S, K * N) + x.shape[3:])

  def to_worlds(x):  # (S, K*N, ...) -> (K*S*N, ...)
    x = x.reshape((S, K, N) + x.shape[2:])
    return jnp.swapaxes(x, 0, 1).reshape((W,) + x.shape[3:])

  k_idx = jnp.repeat(jnp.arange(K), S * N)  # condition row of each world
  sn_idx = jnp.tile(jnp.arange(S * N), K)  # (seed, slot) of each world, shared over K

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
    if env.reset_accepts_world_keys:
      sn_keys = jax.vmap(
        lambda s: jax.vmap(lambda n: jax.random.fold_in(jax.random.fold_in(k_env, s), n))(
          jnp.arange(N)
        )
      )(jnp.arange(S)).reshape(S * N, -1)
      state = env.reset(sn_keys[sn_idx])
    else:
      state = env.reset(k_env)
    zeros = jnp.zeros((W,), jnp.float32)
    res = jnp.full((3, W, R), jnp.nan, jnp.float32)
    has_success = env.has_success
    det_w = to_seeds(det[k_idx])

    def step(carry, t):
      state, ep_ret, ep_len, ep_succ, count, res = carry
      mask = view_masks(k_mask, count)
      keys = jax.random.split(jax.random.fold_in(k_act, t), S)
      action = networks.seed_map(act)(
        params,
        to_seeds(state.obs["pixels"]),
        to_seeds(state.obs["proprio"]),
        to_seeds(mask),
        keys,
        det_w,
      )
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


def evaluate(
  params,
  config: TrainConfig,
  env=None,
  conditions: Union[str, Sequence[str]] = "all",
  seeds: Union[None, int, Sequence[int]] = None,
  episodes: int = 10,
  parallel_episodes: Optional[int] = None,
  modes: Union[str, Sequence[str]] = ("deterministic",),
  key=None,
  noisy_view: Optional[bool] = None,
) -> EvalResult:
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
    noisy_view = tuple(env.views)[-1:] == (NOISE_VIEW,) if env is not None else config.noisy_view
  N = min(int(parallel_episodes or episodes), episodes)
  if env is None:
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
  return EvalResult(
    conditions=run.conditions,
    modes=run.modes,
    seeds=seeds,
    success=out["success"],
    returns=out["returns"],
    lengths=out["lengths"],
  )
