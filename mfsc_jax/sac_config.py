"""SAC configuration (MFSC-SAC and DrQ-style SAC): one frozen dataclass, presets, validation.

Defaults follow the paper's SAC table (``sac:hparams``, DMControl column). Where the table
is silent the values are DrQ's (Kostrikov et al. 2020): Q / actor MLPs of 2 x 1024, log-std
bounded to [-10, 2], the temperature's Adam with beta1 = 0.5, random shifts of +-4 px
(edge-padded), 1000 random-action transitions before learning, target entropy ``-A``.

Steps: one env step (``env.step``) is one agent decision; action repeat happens inside the
env, so a DMC env step is ``action_repeat`` control steps of the suite. ``total_timesteps`` and
every logged ``env_steps`` count agent decisions per seed (multiply by the task's action
repeat for the frames DrQ / the paper's "1M steps" count).

Parallel worlds and updates: ``num_envs`` worlds per seed step together; after every
``chunk_steps`` batched steps (``num_envs * chunk_steps`` transitions per seed) the learner runs
``chunk_steps * updates_per_step`` gradient updates. The update-to-data ratio (gradient updates
per transition collected) is ``utd = updates_per_step / num_envs``; DrQ / the paper use 1
(one world, one update per step). It is logged with every metrics row.

Reading of the table's weights: ``L_mfsc = fus_coef L_fus + rec_coef L_rec`` (fusion weight 1,
reconstruction weight 0.5), and the representation step minimises ``mfsc_coef L_mfsc + L_dyn``
(``mfsc_coef`` = the table's general "weight of loss lambda" = 1).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any, Dict, Optional, Tuple

from mfsc_jax.config import ConfigError

ALGOS = ("mfsc", "sac")
DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class SACConfig:
  """Every option of a SAC run (``python -m experiments.sac_dmc --<field-name> VALUE``).

  Attributes:
    env: registry name (``dmc/<task>``; ``toy/reach`` for CPU demos and tests).
    algo: ``mfsc`` (MFSC's losses on the critic's encoder, ``num_views`` frame-stack views)
      or ``sac`` (DrQ-style: random shifts only, the newest view alone through the same
      encoder, its fusion the identity over one view).
    num_seeds: agents trained in one program (their worlds folded into one env batch).
    seed: base PRNG seed; seed ``s`` of a program uses ``fold_in(PRNGKey(seed), s)``.
    camera: the env view to read (None: the env's only view; toy/reach: ``view1``).
    episode_length: env time limit in env steps (None: the env's default).
    image_size: rendered frame size H = W (pixels; 84 as DrQ / CURL).
    num_envs: worlds per seed stepping together.
    chunk_steps: batched env steps per compiled chunk (then the chunk's updates).
    updates_per_step: gradient updates per batched env step; ``chunk_steps *
      updates_per_step`` must be whole.
    total_timesteps: env steps (agent decisions) per seed.
    random_transitions: transitions per seed collected with uniform random actions before
      the first update (DrQ: 1000).
    buffer_size: replay capacity in transitions per seed (split evenly over its worlds).
    batch_size: transitions per gradient update.
    frame_stack: frames per view, newest last in channels.
    num_views: MFSC's "views": the stacked observations at t - num_views + 1 .. t.
    gamma: discount.
    critic_tau: soft-update rate of the target critic (encoder + Q heads).
    target_update_every: updates between target-critic soft updates.
    actor_update_every: updates between actor (and temperature) updates.
    init_temperature: initial entropy temperature alpha.
    lr: Adam learning rate of the critic (with its encoder) and the actor.
    temperature_lr: Adam learning rate of log alpha.
    temperature_beta1: Adam beta1 of log alpha.
    latent_dim: state representation size d.
    cnn_channels: feature maps per conv layer of the view CNN.
    cnn_layers: conv layers (the first with stride 2).
    fusion_layers: self-attention fusion blocks (mfsc).
    fusion_heads: attention heads (must divide latent_dim).
    hidden_dim: width of the Q and actor MLPs.
    hidden_layers: hidden layers of the Q and actor MLPs.
    log_std_min: lower bound of the actor's log-std.
    log_std_max: upper bound of the actor's log-std.
    shift_pad: random-shift augmentation: pad by this many pixels (edge) and crop back.
    representation_lr: Adam learning rate of the representation step (encoder, prediction
      head, dynamics ensemble; mfsc).
    mfsc_coef: weight lambda of ``L_mfsc`` against ``L_dyn`` in the representation step.
    fus_coef: weight of the fusion (bisimulation) loss in ``L_mfsc``.
    rec_coef: weight of the masked latent reconstruction loss in ``L_mfsc``.
    bisim: train with L_fus (False: the w/o-Bis ablation).
    mlr: train with L_rec (False: w/o MLR).
    dyn: train the dynamics ensemble with L_dyn.
    dyn_members: dynamics models in the ensemble.
    mask_ratio: fraction of the 12 x 12 cube patches masked (shared by all views of a row).
    mask_grid: patches per side of the cube mask.
    view_dropout: probability that a view of the masked branch becomes the mask token.
    normalize_rewards: L_fus reads rewards divided by the running std of the discounted
      return (the critic always reads raw rewards).
    compute_dtype: convs / matmuls dtype of the encoder (params float32).
    checkpoint_every: chunks between checkpoints (0: only at the end and on Ctrl-C).
    keep_checkpoints: checkpoints kept (each holds the replay buffer).
  """

  # ---- experiment
  env: str = "dmc/cheetah-run"
  algo: str = "mfsc"
  num_seeds: int = 1
  seed: int = 0
  camera: Optional[str] = None
  episode_length: Optional[int] = None
  image_size: int = 84
  # ---- data collection and update schedule
  num_envs: int = 8
  chunk_steps: int = 125
  updates_per_step: float = 8.0
  total_timesteps: int = 500_000
  random_transitions: int = 1000
  # ---- SAC (paper's table)
  buffer_size: int = 100_000
  batch_size: int = 128
  frame_stack: int = 3
  num_views: int = 4
  gamma: float = 0.99
  critic_tau: float = 0.01
  target_update_every: int = 2
  actor_update_every: int = 2
  init_temperature: float = 0.1
  lr: float = 2e-4
  temperature_lr: float = 1e-4
  temperature_beta1: float = 0.5
  # ---- networks
  latent_dim: int = 50
  cnn_channels: int = 32
  cnn_layers: int = 4
  fusion_layers: int = 2
  fusion_heads: int = 2
  hidden_dim: int = 1024
  hidden_layers: int = 2
  log_std_min: float = -10.0
  log_std_max: float = 2.0
  shift_pad: int = 4
  # ---- MFSC (paper's table)
  representation_lr: float = 2e-4
  mfsc_coef: float = 1.0
  fus_coef: float = 1.0
  rec_coef: float = 0.5
  bisim: bool = True
  mlr: bool = True
  dyn: bool = True
  dyn_members: int = 5
  mask_ratio: float = 0.5
  mask_grid: int = 12
  view_dropout: float = 0.0
  normalize_rewards: bool = True
  compute_dtype: str = "float32"
  # ---- host loop
  checkpoint_every: int = 20
  keep_checkpoints: int = 2

  # ---------------------------------------------------------------- derived
  @property
  def views(self) -> int:
    """Views the encoder reads: ``num_views`` for mfsc, 1 (the newest) for sac."""
    return self.num_views if self.algo == "mfsc" else 1

  @property
  def history(self) -> int:
    """Frames before ``t`` an observation at ``t`` reads: ``views + frame_stack - 2``."""
    return self.views + self.frame_stack - 2

  @property
  def slots_per_world(self) -> int:
    """Replay slots of each world's ring (``buffer_size // num_envs``)."""
    return self.buffer_size // self.num_envs

  @property
  def updates_per_chunk(self) -> int:
    return int(round(self.chunk_steps * self.updates_per_step))

  @property
  def steps_per_chunk(self) -> int:
    """Env steps (transitions) per seed and chunk."""
    return self.num_envs * self.chunk_steps

  @property
  def num_chunks(self) -> int:
    return max(1, -(-self.total_timesteps // self.steps_per_chunk))

  @property
  def utd(self) -> float:
    """Gradient updates per transition collected (per seed)."""
    return self.updates_per_step / self.num_envs

  @property
  def world_batch(self) -> int:
    return self.num_seeds * self.num_envs

  def replace(self, **kw) -> "SACConfig":
    return dataclasses.replace(self, **kw)

  def to_dict(self) -> Dict[str, Any]:
    return dataclasses.asdict(self)


PRESETS: Dict[str, Dict[str, Any]] = {
  # the paper's table; 8 worlds per seed at the paper's update-to-data ratio of 1
  "paper": {},
  # CPU tests and demos: toy/reach at 16^2, tiny nets, UTD 1
  "tiny": dict(
    env="toy/reach",
    camera="view1",
    episode_length=20,
    image_size=16,
    num_envs=4,
    chunk_steps=10,
    updates_per_step=4.0,
    total_timesteps=80,
    random_transitions=40,
    buffer_size=400,
    batch_size=32,
    latent_dim=16,
    cnn_channels=8,
    cnn_layers=2,
    fusion_layers=1,
    hidden_dim=64,
    dyn_members=2,
    mask_grid=4,
    shift_pad=1,
    checkpoint_every=1,
  ),
}

RESUME_MUTABLE = ("total_timesteps", "checkpoint_every", "keep_checkpoints")


def field_types() -> Dict[str, str]:
  """``{field: its annotation as text}`` (the CLI parses values by these)."""
  return {f.name: str(f.type) for f in dataclasses.fields(SACConfig)}


def env_options(cfg: SACConfig, num_envs: Optional[int] = None) -> Dict[str, Any]:
  """``envs.make`` options of ``cfg``'s env (``num_envs`` worlds; default all seeds')."""
  opts: Dict[str, Any] = {
    "num_envs": int(cfg.world_batch if num_envs is None else num_envs),
    "image_size": cfg.image_size,
  }
  if cfg.camera is not None:
    opts["views"] = (cfg.camera,)
  if cfg.episode_length is not None:
    opts["episode_length"] = cfg.episode_length
  return opts


def validate(cfg: SACConfig, explicit: Tuple[str, ...] = ()) -> None:
  """Raises :class:`ConfigError` (one line naming the valid choices) for a bad config."""

  def err(msg):
    raise ConfigError(msg)

  if cfg.algo not in ALGOS:
    err(f"unknown algorithm {cfg.algo!r}; valid algorithms: {', '.join(ALGOS)}")
  if cfg.compute_dtype not in DTYPES:
    err(f"unknown compute_dtype {cfg.compute_dtype!r}; valid: {', '.join(DTYPES)}")
  if cfg.algo != "mfsc":
    mfsc_only = (
      "bisim mlr dyn dyn_members mask_ratio mask_grid view_dropout representation_lr "
      "mfsc_coef fus_coef rec_coef fusion_layers"
    ).split()
    bad = [f for f in mfsc_only if f in explicit]
    if bad:
      err(f"option(s) {', '.join(bad)} apply only to --algo mfsc, not {cfg.algo!r}")
  positive = (
    "num_seeds num_envs chunk_steps total_timesteps buffer_size batch_size frame_stack "
    "num_views target_update_every actor_update_every latent_dim cnn_channels cnn_layers "
    "fusion_heads hidden_dim hidden_layers dyn_members mask_grid image_size"
  ).split()
  for name in positive:
    if getattr(cfg, name) < 1:
      err(f"{name} must be >= 1 (got {getattr(cfg, name)})")
  for name in ("random_transitions", "shift_pad", "fusion_layers", "checkpoint_every"):
    if getattr(cfg, name) < 0:
      err(f"{name} must be >= 0 (got {getattr(cfg, name)})")
  for name in ("lr", "temperature_lr", "representation_lr", "init_temperature"):
    if not getattr(cfg, name) > 0:
      err(f"{name} must be > 0 (got {getattr(cfg, name)})")
  if cfg.updates_per_step < 0:
    err(f"updates_per_step must be >= 0 (got {cfg.updates_per_step})")
  whole = cfg.chunk_steps * cfg.updates_per_step
  if not math.isclose(whole, round(whole), abs_tol=1e-9):
    err(
      f"chunk_steps*updates_per_step={cfg.chunk_steps}*{cfg.updates_per_step} must be a "
      "whole number of updates per chunk"
    )
  if not 0.0 <= cfg.gamma <= 1.0:
    err(f"gamma must be in [0, 1] (got {cfg.gamma})")
  if not 0.0 < cfg.critic_tau <= 1.0:
    err(f"critic_tau must be in (0, 1] (got {cfg.critic_tau})")
  if not 0.0 <= cfg.mask_ratio <= 1.0:
    err(f"mask_ratio must be in [0, 1] (got {cfg.mask_ratio})")
  if not 0.0 <= cfg.view_dropout < 1.0:
    err(f"view_dropout must be in [0, 1) (got {cfg.view_dropout})")
  if cfg.log_std_min >= cfg.log_std_max:
    err(f"log_std_min={cfg.log_std_min} must be below log_std_max={cfg.log_std_max}")
  if cfg.latent_dim % cfg.fusion_heads:
    err(f"fusion_heads={cfg.fusion_heads} must divide latent_dim={cfg.latent_dim}")
  if cfg.algo == "mfsc" and cfg.mlr and cfg.image_size % cfg.mask_grid:
    err(f"mask_grid={cfg.mask_grid} must divide image_size={cfg.image_size} (square patches)")
  # each world's ring must hold a transition, its next frame and its stack's history
  need = cfg.history + 2
  if cfg.slots_per_world < need:
    err(
      f"buffer_size={cfg.buffer_size} gives {cfg.slots_per_world} slots per world "
      f"(num_envs={cfg.num_envs}); a stack of {cfg.views} view(s) x {cfg.frame_stack} frames "
      f"needs at least {need}: raise buffer_size to >= {need * cfg.num_envs}"
    )
  if cfg.episode_length is not None and cfg.episode_length < 2:
    err(f"episode_length must be >= 2 (got {cfg.episode_length})")


def save_run_config(run_dir: str, cfg: SACConfig, env_views, argv, preset: str) -> None:
  """``run_dir/config.json`` in the layout of :mod:`mfsc_jax.run_io` (``config``,
  ``env_options``, ``env_views``, ``argv``, ``preset``), plus ``learner: "sac"``."""
  with open(os.path.join(run_dir, "config.json"), "w") as f:
    json.dump(
      {
        "config": cfg.to_dict(),
        "learner": "sac",
        "env_options": env_options(cfg),
        "env_views": list(env_views),
        "argv": list(argv),
        "preset": preset,
      },
      f,
      indent=1,
      default=list,
    )


def load_run_config(run_dir: str) -> SACConfig:
  """The :class:`SACConfig` of a run directory (ConfigError if it is none or not SAC's)."""
  path = os.path.join(run_dir, "config.json")
  if not os.path.exists(path):
    raise ConfigError(f"--resume {run_dir}: no config.json there (not a run directory)")
  with open(path) as f:
    meta = json.load(f)
  if meta.get("learner") != "sac":
    raise ConfigError(f"--resume {run_dir}: not a SAC run (written by another experiment)")
  known = {f.name for f in dataclasses.fields(SACConfig)}
  return SACConfig(**{k: v for k, v in meta["config"].items() if k in known})


def field_docs() -> Dict[str, str]:
  """``{field: its one-paragraph description}`` from :class:`SACConfig`'s docstring (the
  CLI's ``--help``)."""
  docs: Dict[str, str] = {}
  name = None
  lines = (SACConfig.__doc__ or "").split("Attributes:", 1)[-1].splitlines()
  for line in lines:
    stripped = line.strip()
    indent = len(line) - len(line.lstrip())
    head = stripped.split(":", 1)
    if indent == 4 and len(head) == 2 and head[0].isidentifier():
      name = head[0]
      docs[name] = head[1].strip()
    elif name and stripped:
      docs[name] += " " + stripped
  return docs
