"""A run directory on disk, read in one place: ``config.json``, ``metrics.csv`` and the orbax
checkpoints (through :mod:`mfsc_jax.checkpoint`).

Layout (written by ``experiments/common.py``): ``config.json`` (``{"config": TrainConfig
fields, "env_options", "env_views", "argv", "preset"}``), ``metrics.csv`` (one row per
iteration and seed), ``checkpoints/<iteration>/`` (the whole ``ppo.TrainState``) with
``host_<iteration>.json``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import sys
from typing import Any, Dict, List, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp

import envs
from envs import noisy_view as noisy_view_lib
from mfsc_jax import agent as agent_lib
from mfsc_jax import checkpoint as ckpt_lib
from mfsc_jax import ppo
from mfsc_jax.config import TrainConfig, env_options

NOISE_VIEW = noisy_view_lib.NOISE_VIEW


def make_eval_env(config: TrainConfig, num_envs: int, noisy_view: bool = False, **overrides):
  """The training env of ``config`` with ``num_envs`` worlds (wrapped with the noisy view)."""
  env = envs.make(config.env, **{**env_options(config, num_envs), **overrides})
  return noisy_view_lib.NoisyView(env) if noisy_view else env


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
  return bool(
    cfg.get("noisy_view", meta.get("noisy_view", False))
    or NOISE_VIEW in (meta.get("env_views") or ())
  )


def read_metrics(run_dir: str) -> List[Dict[str, str]]:
  """The rows of a run's ``metrics.csv`` as written (strings; one row per iteration and seed)."""
  path = os.path.join(run_dir, "metrics.csv")
  with open(path, newline="") as f:
    return list(csv.DictReader(f))


def _init_fn(
  config: TrainConfig,
  num_views: int,
  action_size: int,
  image_size: int,
  channels: int,
  proprio_size: int,
):
  """``key -> params`` of one seed's agent (as ``ppo.make_train`` initialises)."""
  agent = agent_lib.make_agent(config, action_size)
  return lambda k: agent_lib.init_params(
    agent, config, k, num_views, image_size, channels, proprio_size
  )


def params_template(
  config: TrainConfig,
  env_views: Sequence[str],
  action_size: int,
  image_size: int,
  channels: int,
  proprio_size: int,
):
  """Abstract params ``(S, ...)`` of a run (shapes only; as ``ppo.make_train`` initialises)."""
  init = _init_fn(config, len(env_views), action_size, image_size, channels, proprio_size)
  keys = jax.ShapeDtypeStruct((config.num_seeds, 2), jnp.uint32)
  return jax.eval_shape(jax.vmap(init), keys)


def init_params(config: TrainConfig, env, keys):
  """Freshly initialised params ``(S, ...)`` for ``env``, one seed per key of ``keys (S, 2)``."""
  spec = env.observation_spec()
  init = _init_fn(
    config,
    len(env.views),
    env.action_size,
    env.image_size,
    spec["pixels"][0][-1],
    spec["proprio"][0][-1],
  )
  return jax.jit(jax.vmap(init))(keys)


def checkpoint_steps(run_dir: str) -> List[int]:
  """The checkpoint steps of a run directory (from the listing; whole or not), sorted."""
  d = os.path.join(run_dir, "checkpoints")
  return sorted(int(n) for n in os.listdir(d) if n.isdigit()) if os.path.isdir(d) else []


def load_params(run_dir: str, template, step: Optional[int] = None):
  """Params ``(S, ...)`` from a run's checkpoint -> ``(params, step)``: the step given, else
  the newest that verifies and reads (``Checkpointer.restore_newest``; each newer step skipped
  is named in one line on stderr).

  Only the params are read (``ppo.TrainState.params``, the state's leading field: see
  :meth:`mfsc_jax.checkpoint.Checkpointer.restore_leading`), so no training-sized env is
  built; each leaf is checked against ``template``'s shape.
  """
  if dataclasses.fields(ppo.TrainState)[0].name != "params":
    raise AssertionError("ppo.TrainState.params must be the state's first field")
  directory = os.path.abspath(os.path.join(run_dir, "checkpoints"))
  if not os.path.isdir(directory):
    raise FileNotFoundError(f"no checkpoint in {directory}")
  ck = ckpt_lib.Checkpointer(directory, max_to_keep=None)
  try:
    params, step, skipped = ck.newest(lambda s: ck.restore_leading(template, s), step)
  except ckpt_lib.CheckpointDamaged as e:
    raise ValueError(f"{run_dir}: {e}") from None
  except ValueError as e:
    raise ValueError(f"{run_dir}: {e}: not this config's checkpoint") from None
  finally:
    ck.close()
  for why in skipped:
    print(f"{run_dir}: skipped checkpoint {why}", file=sys.stderr)
  return params, step


def load_run(run_dir: str, step: Optional[int] = None):
  """``(config, params (S, ...), info)`` of a run dir; info: meta, step, noisy_view, env_views."""
  config, meta = load_run_config(run_dir)
  noisy = run_uses_noisy_view(meta)
  env = make_eval_env(config, 1, noisy)
  spec = env.observation_spec()
  template = params_template(
    config,
    env.views,
    env.action_size,
    env.image_size,
    spec["pixels"][0][-1],
    spec["proprio"][0][-1],
  )
  params, step = load_params(run_dir, template, step)
  return (
    config,
    params,
    {"meta": meta, "step": step, "noisy_view": noisy, "env_views": tuple(env.views)},
  )
