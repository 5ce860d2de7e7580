"""Equality guard: tiny CPU runs whose metrics and final states are stored as fixtures.

``python -m tests.golden.guard --record`` runs every case below and writes its results to
``tests/golden/<case>.npz`` (metrics, and a SHA-256 of every leaf's bytes of the final state),
plus ``tests/golden/toy_run/``: a run directory (config.json, orbax checkpoint of iteration 1)
written by the recording code. ``tests/test_equality_guard.py`` reruns the cases and asserts
bitwise equality with the fixtures, and resumes the stored checkpoint under the current code.
``python -m tests.golden.guard --record-only NAME...`` re-records the named fixtures alone, for a
deliberate change of their results whose other entries are checked to stay as recorded.

Cases: toy/reach MFSC with most training options on (two seeds, EMA target, per-episode
acting view dropout, standardised fused state, staggered episodes, target-KL stop), toy/reach
MFSC with the other branches (per-step acting dropout, separate encoder passes, mean fusion,
flat optimiser, bootstrapped truncation), toy/reach RAD and PPO, a tiny Meta-World drawer-close
MFSC run, an evaluation of the first case's params (all conditions, both modes), the analysis
helpers (feature spreads, missing-view shifts, action dependence, Grad-CAM) and one learner
update of experiments/state_ppo.py for each of its head shapes.

Bitwise equality holds only for one XLA build and flag set on one kind of CPU: the fixtures
record the jax / jaxlib / mujoco versions and XLA_FLAGS (the test suite's, tests/conftest.py),
and the test skips with that reason when they differ; they also record the CPU (:func:`cpu`).
XLA compiles for the host's microarchitecture, and another one rounds some float results
differently in their last bits (toy/reach RAD's losses ~1e-7 apart after two iterations, on an
AMD EPYC with AVX-512 against the recording machine): on another CPU the test compares the
float metrics within a tolerance, the integer ones exactly, and cannot compare the digests.
Fixtures recorded before the CPU was (no "cpu" in versions.json) are compared that way on
every CPU.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys

if __name__ == "__main__":  # the test suite's XLA flags (tests/conftest.py), before jax starts
  from tests import conftest  # noqa: F401

import jax
import jax.numpy as jnp
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
RUN_DIR = os.path.join(HERE, "toy_run")
KEY = 11


def versions() -> dict:
  import jaxlib
  import mujoco

  return {
    "jax": jax.__version__,
    "jaxlib": jaxlib.__version__,
    "mujoco": mujoco.__version__,
    "xla_flags": os.environ.get("XLA_FLAGS", ""),
  }


def cpu() -> str:
  """The host CPU as /proc/cpuinfo names it: vendor, family, model and model name ("" where
  there is no /proc/cpuinfo)."""
  fields = {}
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if not line.strip():
          break  # the first processor's block
        key, _, value = line.partition(":")
        fields[key.strip()] = value.strip()
  except OSError:
    return ""
  return " / ".join(fields.get(k, "?") for k in ("vendor_id", "cpu family", "model", "model name"))


def leaf_digests(tree) -> np.ndarray:
  """SHA-256 of each leaf's dtype, shape and bytes (typed PRNG keys as their key data)."""
  out = []
  for x in jax.tree.leaves(tree):
    if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
      x = jax.random.key_data(x)
    a = np.ascontiguousarray(np.asarray(x))
    h = hashlib.sha256(f"{a.dtype}{a.shape}".encode())
    h.update(a.tobytes())
    out.append(h.hexdigest())
  return np.asarray(out)


# --------------------------------------------------------------------------- training cases


def tiny(**kw):
  from mfsc_jax import config as config_lib

  base = dict(
    num_envs=4,
    num_steps=8,
    minibatch_size=16,
    update_epochs=2,
    target_kl=None,
    total_timesteps=64,
    image_size=24,
    crop_size=20,
    mask_grid=5,
    cnn_channels=4,
    cnn_layers=1,
    latent_dim=16,
    fusion_heads=2,
    episode_length=6,
  )
  base.update(kw)
  cfg = config_lib.preset("tiny", **base)
  config_lib.validate(cfg)
  return cfg


TRAIN_CASES = {
  "toy_mfsc": dict(
    num_seeds=2,
    momentum_target=True,
    act_view_dropout=0.4,
    act_view_dropout_unit="episode",
    standardize_fused=True,
    stagger_episodes=True,
    target_kl=0.005,
    update_epochs=3,
  ),
  "toy_mfsc_other": dict(
    act_view_dropout=0.4,
    joint_encoder_pass=False,
    fusion="mean",
    flatten_optimizer=True,
    bootstrap_truncation=True,
    rec_coef=0.5,
    normalize_rewards=False,
  ),
  "toy_rad": dict(algo="rad", num_seeds=2),
  "toy_ppo": dict(algo="ppo", normalize_advantages=False),
  "metaworld_mfsc": dict(
    env="metaworld/drawer-close",
    num_envs=2,
    num_steps=4,
    minibatch_size=8,
    update_epochs=1,
    image_size=64,
    crop_size=56,
    mask_grid=7,
    total_timesteps=8,
  ),
}
CHUNKS = {"toy_mfsc": 3, "metaworld_mfsc": 2}


def make_trainer(cfg):
  import envs
  from mfsc_jax import config as config_lib
  from mfsc_jax import ppo

  env = envs.make(cfg.env, **config_lib.env_options(cfg))
  return ppo.make_train(cfg, env)


def train_case(name, state=None, chunks=None, start=0, trainer=None):
  """Runs case ``name`` (from ``state`` if given, else init; chunks ``start .. chunks - 1``) ->
  (trainer, final state, metrics). ``train_chunk`` donates its input: ``state`` is consumed.
  ``trainer``: one this function returned for ``name`` before (its programs are compiled)."""
  cfg = tiny(**TRAIN_CASES[name])
  trainer = make_trainer(cfg) if trainer is None else trainer
  assert trainer.config == cfg, name
  state = trainer.init(jax.random.PRNGKey(KEY)) if state is None else state
  chunks = CHUNKS.get(name, 2) if chunks is None else chunks
  metrics = []
  for _ in range(start, chunks):
    state, m = trainer.train_chunk(state)
    metrics.append(jax.tree.map(np.asarray, m))
  metrics = {k: np.concatenate([m[k] for m in metrics]) for k in metrics[0]}
  return trainer, state, metrics


def train_result(metrics, state) -> dict:
  out = {f"metric/{k}": v for k, v in metrics.items()}
  out["state_digests"] = leaf_digests(state)
  out["params_digests"] = leaf_digests(state.params)
  return out


# --------------------------------------------------------------------------- evaluation cases


def eval_result(cfg, params) -> dict:
  from mfsc_jax import evaluate as ev

  res = ev.evaluate(
    params,
    cfg,
    conditions="all",
    episodes=2,
    parallel_episodes=1,
    modes="both",
    key=jax.random.PRNGKey(5),
  )
  out = {
    "eval/success": res.success,
    "eval/returns": res.returns,
    "eval/lengths": res.lengths,
    "eval/conditions": np.asarray(res.conditions),
    "eval/modes": np.asarray(res.modes),
  }
  rows = res.summary()
  out["eval/summary_mean"] = np.asarray([r["mean"] for r in rows])
  return out


def analysis_result(cfg, params) -> dict:
  import envs
  from mfsc_jax import analysis
  from mfsc_jax import config as config_lib

  seed0 = jax.tree.map(lambda x: x[0], params)
  env = envs.make(cfg.env, **config_lib.env_options(cfg, 3))
  pixels, proprio = analysis.collect_observations(seed0, cfg, env, 5, jax.random.PRNGKey(2))
  pixels = np.asarray(pixels).reshape((-1,) + pixels.shape[2:])
  proprio = np.asarray(proprio).reshape((-1,) + proprio.shape[2:])
  out = {"analysis/pixels_digest": leaf_digests(pixels)}
  spreads = analysis.feature_spreads(seed0, cfg, pixels, proprio)
  out.update({f"analysis/spread_{k}": np.float64(v) for k, v in spreads.items()})
  for row in analysis.missing_view_shifts(seed0, cfg, pixels, proprio, env.views):
    out[f"analysis/shift_{row['view']}"] = np.asarray([row["fused_shift"], row["action_shift"]])
  bias, spread = analysis.action_dependence(seed0, cfg, pixels, proprio)
  out["analysis/action_bias"], out["analysis/action_spread"] = bias, spread
  out["analysis/fused_states"] = analysis.fused_states(seed0, cfg, pixels, proprio)
  cam, attn, feat = analysis.grad_cam(seed0, cfg, pixels[:4], proprio[:4])
  out["analysis/grad_cam"] = np.asarray(cam)
  out["analysis/attention"] = np.asarray(attn)
  out["analysis/t_interval"] = np.asarray(analysis.t_interval([0.1, 0.5, 0.7]))
  return out


# --------------------------------------------------------------------------- state_ppo's learner


STATE_PPO_CASES = {
  "mlp": dict(
    num_envs=4,
    num_steps=8,
    minibatch_size=8,
    epochs=3,
    target_kl=0.002,
    recompute_advantages=True,
    hidden=16,
  ),
  "fused": dict(
    num_envs=4,
    num_steps=8,
    minibatch_size=16,
    epochs=2,
    heads="fused",
    latent_dim=8,
    hidden=16,
    standardize_fused=True,
    fused_scale=2.0,
  ),
}


def state_ppo_result() -> dict:
  from experiments import state_ppo

  out = {}
  for name, kw in STATE_PPO_CASES.items():
    cfg = state_ppo.StatePPOConfig(**kw)
    learner = state_ppo.make_learner(cfg, 39, 4)
    params, opt_state = learner["init"](jax.random.PRNGKey(1))
    rng = np.random.default_rng(0)
    T, N = cfg.num_steps, cfg.num_envs
    obs = jnp.asarray(rng.normal(size=(T, N, 39)), jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(2), T)
    acts = [learner["act"](params, obs[t], keys[t]) for t in range(T)]
    traj = {
      "obs": obs,
      "action": jnp.stack([a[0] for a in acts]),
      "log_prob": jnp.stack([a[1] for a in acts]),
      "value": jnp.stack([a[2] for a in acts]),
      "reward": jnp.asarray(rng.normal(size=(T, N)), jnp.float32),
      "done": jnp.asarray(rng.random((T, N)) < 0.1, jnp.float32),
    }
    last = jnp.asarray(rng.normal(size=(N, 39)), jnp.float32)
    params, opt_state, metrics = learner["learn"](
      params, opt_state, traj, last, jax.random.PRNGKey(3)
    )
    if cfg.heads == "fused":
      params = learner["update_head_norm"](params, jnp.stack([a[3] for a in acts]))
    out[f"state_ppo_{name}/digests"] = leaf_digests((params, opt_state))
    out.update({f"state_ppo_{name}/{k}": np.asarray(v) for k, v in metrics.items()})
  return out


# --------------------------------------------------------------------------- all


def compute(name: str) -> dict:
  """The results of fixture ``name`` (a TRAIN_CASES key, "eval_analysis" or "state_ppo")."""
  if name in TRAIN_CASES:
    _, state, metrics = train_case(name)
    return train_result(metrics, state)
  if name == "eval_analysis":
    _, state, _ = train_case("toy_mfsc")
    cfg = tiny(**TRAIN_CASES["toy_mfsc"])
    return {**eval_result(cfg, state.params), **analysis_result(cfg, state.params)}
  if name == "state_ppo":
    return state_ppo_result()
  raise KeyError(name)


FIXTURES = tuple(TRAIN_CASES) + ("eval_analysis", "state_ppo")


def write_run_dir():
  """``toy_run/``: toy_mfsc's config.json (as experiments/common.py writes it) and its orbax
  checkpoint after iteration 1, written by the recording code."""
  import envs
  from mfsc_jax import checkpoint as ckpt_lib
  from mfsc_jax import config as config_lib

  cfg = tiny(**TRAIN_CASES["toy_mfsc"])
  trainer, state, _ = train_case("toy_mfsc", chunks=1)
  shutil.rmtree(RUN_DIR, ignore_errors=True)
  os.makedirs(RUN_DIR)
  env = envs.make(cfg.env, **config_lib.env_options(cfg))
  with open(os.path.join(RUN_DIR, "config.json"), "w") as f:
    json.dump(
      {
        "config": cfg.to_dict(),
        "env_options": config_lib.env_options(cfg),
        "env_views": list(env.views),
        "argv": ["tests/golden/guard.py"],
        "preset": "tiny",
      },
      f,
      indent=1,
      default=list,
    )
  ck = ckpt_lib.Checkpointer(os.path.join(RUN_DIR, "checkpoints"), 1)
  ck.save(int(state.iteration), state, host={"wall_time": 0.0, "env_steps": 32})
  ck.close()


def recorded_versions() -> dict:
  """versions.json: what the fixtures were recorded under."""
  with open(os.path.join(HERE, "versions.json")) as f:
    return json.load(f)


def record_only(names) -> int:
  """Re-records the fixtures ``names`` alone, beside the others: for a deliberate change of
  those cases' results (e.g. a metric added) checked to leave the rest of them as they were.
  Refused unless this is the versions (and CPU, where recorded) of versions.json, which stays."""
  recorded = recorded_versions()
  here = {**versions(), **({"cpu": cpu()} if "cpu" in recorded else {})}
  if recorded != here:
    print(f"error: fixtures recorded under {recorded}, this is {here}: record them all")
    return 2
  unknown = [n for n in names if n not in FIXTURES]
  if unknown:
    print(f"error: unknown fixtures {unknown}; valid: {', '.join(FIXTURES)}")
    return 2
  write_fixtures(names)
  return 0


def write_fixtures(names) -> None:
  """``<name>.npz`` of each fixture in ``names``, from :func:`compute`."""
  for name in names:
    res = compute(name)
    np.savez(os.path.join(HERE, f"{name}.npz"), **res)
    print(name, len(res), "entries", flush=True)


def main(argv) -> int:
  if argv[:1] == ["--record-only"] and argv[1:]:
    return record_only(argv[1:])
  if argv != ["--record"]:
    print(__doc__)
    return 2
  meta = {**versions(), "cpu": cpu()}
  write_fixtures(FIXTURES)
  write_run_dir()
  with open(os.path.join(HERE, "versions.json"), "w") as f:
    json.dump(meta, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main(sys.argv[1:]))
