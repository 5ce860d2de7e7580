"""How far bfloat16 compute moves MFSC's fused states and gradients from float32's, set against
the minibatch noise of one PPO update.

  python -m experiments.dtype_drift --task window-open --preset fast --num-envs 32 --no-dyn \\
      --standardize-fused true --iterations 2 --out benchmarks/results/<dir>

bfloat16 runs reach window-open's success 0.5 later than float32 runs of the same seed keys
(benchmarks/RESULTS.md, bfloat16 against float32). This asks where the arithmetic differs. One
seed trains in float32. At each of its first ``--iterations`` rollouts (iteration 0 is the init),
the rollout gives two disjoint minibatches A and B of ``minibatch_size`` samples (so
``num_envs * num_steps >= 2 * minibatch_size``). On each,
the gradients are taken as ``learn`` takes them, in float32 and in bfloat16, with the same
params, batch and key:

* ``fused_err``: the median over samples of ``|z_bf16 - z_f32|`` for the fused state the heads
  read (unit vectors), divided by the median distance ``|z_i - z_j|`` between two samples'
  float32 states. Near 1, bfloat16's rounding is as large as the differences between
  observations, the signal L_fus and the policy work from.
* per parameter group (the encoder CNN, the fusion transformer, the heads, and so on) and per
  loss term (``ppo``, ``fus``, ``rec``; ``total`` is what the optimiser gets):
  ``cos_dtype`` = cos(g_bf16(A), g_f32(A)), bfloat16's gradient against float32's on the same
  batch, and ``cos_batch`` = cos(g_f32(A), g_f32(B)), float32's gradient on one minibatch
  against the other's: the noise PPO lives with anyway. A ``cos_dtype`` well above ``cos_batch``
  means bfloat16's error is small next to sampling noise. ``rel_err_*`` are the same
  comparisons as ``|g - g_f32(A)| / |g_f32(A)|``.
* ``err_consistency`` = cos(g_bf16(A) - g_f32(A), g_bf16(B) - g_f32(B)): whether bfloat16's
  error points the same way on two batches. Near 0 it is rounding noise, which averages out over
  updates like sampling noise; well above 0 it is a bias, which adds up over them.

Then float32's ``learn`` takes the rollout, and the next iteration collects with the new params.
Prints a markdown table per iteration as it is measured; ``--out`` also keeps all rows so far
in ``dtype_drift.csv``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from typing import Dict, List, Optional

import jax
import jax.numpy as jnp
import numpy as np

import envs
from experiments import common
from mfsc_jax import analysis, ppo
from mfsc_jax import config as config_lib
from mfsc_jax import learner as learner_lib

EXPERIMENT = common.Experiment(
  prog="python -m experiments.dtype_drift",
  env_prefix="metaworld/",
  default_task="window-open",
  default_preset="fast",
  description=__doc__,
)

COLUMNS = (
  "iteration",
  "term",
  "group",
  "cos_dtype",
  "cos_batch",
  "rel_err_dtype",
  "rel_err_batch",
  "err_consistency",
  "fused_err",
  "fused_spread",
)


def _cos_and_rel(a, b):
  """cos(a, b) and |a - b| / |b| of two flat float64 vectors (NaN where b is all zero)."""
  na, nb = np.linalg.norm(a), np.linalg.norm(b)
  if nb == 0 or na == 0:
    return float("nan"), float("nan")
  return float(a @ b / (na * nb)), float(np.linalg.norm(a - b) / nb)


def parameter_groups(grads) -> Dict[str, object]:
  """``{group: flat float64 vector}`` of one seed's gradient pytree: each top-level module of
  the agent (e.g. ``encoder/view_encoder``, ``encoder/fusion``, ``policy_head``), and ``all``."""
  out: Dict[str, List] = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(grads)[0]:
    names = [getattr(k, "key", str(k)) for k in path]
    names = names[1:] if names and names[0] == "params" else names
    group = "/".join(names[:2]) if names and names[0] == "encoder" else names[0]
    out.setdefault(group, []).append(np.asarray(leaf, np.float64).ravel())
  flat = {g: np.concatenate(v) for g, v in sorted(out.items())}
  flat["all"] = np.concatenate(list(flat.values()))
  return flat


def fused_error(z16, z32) -> float:
  """median |z16_i - z32_i| / median |z32_i - z32_j| (i != j) for fused states (N, d):
  ``mfsc_jax.analysis.relative_shift`` of bfloat16's states from float32's."""
  return analysis.relative_shift(z32, z16)


def _terms(cfg) -> List[str]:
  """The loss terms ``loss_terms`` computes for ``cfg``, after ``total``."""
  mfsc = cfg.algo == "mfsc"
  on = {"ppo": True, "fus": mfsc and cfg.bisim, "rec": mfsc and cfg.mlr, "dyn": mfsc and cfg.dyn}
  return ["total"] + [t for t, o in on.items() if o]


def term_gradients(trainer):
  """jitted ``(params, target_params, batch, key) -> {term: gradient pytree}`` of one seed's
  loss terms (:func:`_terms`), from one forward pass and one backward pass per term; ``total``
  is their sum with L_rec scaled by ``rec_coef``: what the optimiser follows."""
  cfg = trainer.config
  terms = _terms(cfg)[1:]
  scale = {"rec": cfg.rec_coef}

  def grads(p, tp, batch, key):
    def values(p):
      _, metrics = trainer.loss_terms(p, tp, batch, key)
      return jnp.stack([metrics[f"loss_{t}"] for t in terms])

    _, vjp = jax.vjp(values, p)
    out = {t: vjp(jnp.zeros(len(terms)).at[i].set(1.0))[0] for i, t in enumerate(terms)}
    out["total"] = jax.tree.map(
      lambda *g: sum(scale.get(t, 1.0) * x for t, x in zip(terms, g)), *out.values()
    )
    return out

  return jax.jit(grads)


def rollout_minibatches(trainer, ts, ro, rng):
  """One seed's rollout ``ro`` (of train state ``ts``) as two disjoint minibatches A and B
  (``mfsc_jax.learner.Batch``) of ``minibatch_size`` samples, as many as ``loss_terms`` draws masks
  for, with ``learn``'s GAE advantages and targets; ``rng`` (numpy Generator) draws the split."""
  cfg = trainer.config
  traj = jax.tree.map(lambda x: x[0], ro.traj)  # (T, E, ...)
  adv, target = (x[0] for x in trainer.advantages(ts.params, ro))
  T, E = traj.reward.shape
  # the next observation of step t is step t+1's (the last one's: the rollout's last); across
  # an episode end it is the reset, as in learn (L_dyn masks those samples out)
  nxt_pix = jnp.concatenate([traj.pixels[1:], ro.last_pixels[0][None]])
  nxt_prop = jnp.concatenate([traj.proprio[1:], ro.last_proprio[0][None]])
  flat = lambda x: x.reshape((T * E,) + x.shape[2:])
  order = rng.permutation(T * E)

  def batch(idx):
    pick = lambda x: flat(x)[idx]
    return learner_lib.Batch(
      pixels=pick(traj.pixels),
      next_pixels=pick(nxt_pix),
      proprio=pick(traj.proprio),
      next_proprio=pick(nxt_prop),
      action=pick(traj.action),
      log_prob=pick(traj.log_prob),
      value=pick(traj.value),
      advantage=pick(adv),
      target=pick(target),
      reward=pick(traj.reward),
      done=pick(traj.done),
    )

  mb = cfg.minibatch_size
  return batch(order[:mb]), batch(order[mb : 2 * mb])


def rows_for_rollout(
  grads32, grads16, cfg32, cfg16, params, target_params, a, b, key, iteration: int
) -> List[Dict]:
  """The table rows of one seed's minibatches ``a`` and ``b`` (:func:`rollout_minibatches`) at
  ``params``: see the module docstring. ``grads32`` / ``grads16``: :func:`term_gradients` of
  the float32 and bfloat16 trainers (configs ``cfg32`` / ``cfg16``, else equal)."""
  g32a = grads32(params, target_params, a, key)
  g32b = grads32(params, target_params, b, key)
  g16a = grads16(params, target_params, a, key)
  g16b = grads16(params, target_params, b, key)
  z32 = analysis.fused_states(params, cfg32, a.pixels, a.proprio)
  z16 = analysis.fused_states(params, cfg16, a.pixels, a.proprio)
  f_err, spread = fused_error(z16, z32), analysis.unit_spread(z32)
  rows = []
  for term in g32a:
    ref, other, low, low_b = (parameter_groups(g[term]) for g in (g32a, g32b, g16a, g16b))
    for group, g in ref.items():
      if not g.any():  # a term that does not reach this group
        continue
      cd, rd = _cos_and_rel(low[group], g)
      cb, rb = _cos_and_rel(other[group], g)
      consistency, _ = _cos_and_rel(low[group] - g, low_b[group] - other[group])
      rows.append(
        {
          "iteration": iteration,
          "term": term,
          "group": group,
          "cos_dtype": cd,
          "cos_batch": cb,
          "rel_err_dtype": rd,
          "rel_err_batch": rb,
          "err_consistency": consistency,
          "fused_err": f_err,
          "fused_spread": spread,
        }
      )
  return rows


def build_parser() -> argparse.ArgumentParser:
  p = common.build_parser(EXPERIMENT)
  p.add_argument(
    "--iterations",
    type=int,
    default=2,
    help="rollouts to measure: the init's, then after each float32 update",
  )
  p.add_argument("--out", default=None, help="directory for dtype_drift.csv")
  return p


def main(argv: Optional[List[str]] = None) -> int:
  args = build_parser().parse_args(argv)
  try:
    cfg, _ = common.resolve_config(EXPERIMENT, args)
    if args.iterations < 1:
      raise common.ConfigError(f"--iterations must be >= 1, got {args.iterations}")
    if cfg.algo != "mfsc":
      raise common.ConfigError(f"dtype_drift measures MFSC's fused state; got --algo {cfg.algo}")
    cfg = dataclasses.replace(cfg, num_seeds=1, compute_dtype="float32")
    config_lib.validate(cfg)
    common.check_env(EXPERIMENT, cfg)
  except common.ConfigError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if cfg.num_envs * cfg.num_steps < 2 * cfg.minibatch_size:
    print(
      f"error: a rollout of num_envs * num_steps = {cfg.num_envs * cfg.num_steps} samples "
      f"cannot give two minibatches of minibatch_size {cfg.minibatch_size}",
      file=sys.stderr,
    )
    return 2
  cfg16 = dataclasses.replace(cfg, compute_dtype="bfloat16")
  env = envs.make(cfg.env, **common.env_options(cfg))
  t32, t16 = ppo.make_train(cfg, env), ppo.make_train(cfg16, env)
  grads32, grads16 = term_gradients(t32), term_gradients(t16)
  ts = t32.init(jax.random.PRNGKey(cfg.seed))
  rng = np.random.default_rng(cfg.seed)
  rows: List[Dict] = []
  for it in range(args.iterations):
    ts, ro = t32.collect(ts)
    a, b = rollout_minibatches(t32, ts, ro, rng)
    one = lambda t: jax.tree.map(lambda x: x[0], t)
    new = rows_for_rollout(
      grads32,
      grads16,
      cfg,
      cfg16,
      one(ts.params),
      one(ts.target_params),
      a,
      b,
      jax.random.fold_in(jax.random.PRNGKey(cfg.seed), it),
      it,
    )
    rows += new
    # each iteration's table as soon as it is measured (on CPU at the fast preset, ~20 min
    # apart), and the CSV rewritten with all rows so far: an interrupted run keeps them
    print(
      f"iteration {it}: fused_err {new[0]['fused_err']:.4f}, fused_spread "
      f"{new[0]['fused_spread']:.4f}",
      flush=True,
    )
    print("\n".join(common.markdown_rows(new, COLUMNS)))
    if args.out:
      common.write_rows_csv(rows, COLUMNS, os.path.join(args.out, "dtype_drift.csv"))
    sys.stdout.flush()
    if it + 1 < args.iterations:
      ts, _ = t32.learn(ts, ro)
  return 0


if __name__ == "__main__":
  sys.exit(main())
