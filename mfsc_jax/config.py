"""Training configuration: one frozen dataclass, presets, validation.

Every field is declared with :func:`mfsc_jax.fields.field`: its meaning, unit and valid values
are the field's metadata, from which the command line (``experiments/common.py``) writes each
flag's help and :func:`validate` checks each value. ``validate`` also checks the fields against
each other and an env description BEFORE anything is compiled, raising :class:`ConfigError`
with a one-line message naming the valid choices.

Presets:

* ``paper``: the paper's Meta-World PPO setting: 16 envs x 400 steps per seed, minibatch 64,
  8 epochs, target KL 0.12, 128^2 renders centre-cropped to 108 for acting, randomly cropped
  (per view, offsets 0..20 inclusive, centred on the acting crop's 10: ``random_crop`` draws
  0..H-crop; the spec / released code say 0..19, one pixel less) in training minibatches,
  12x12 mask grid (9-px patches), lr 2e-4, 4M env steps per seed.
* ``fast``: accelerator-sized, same algorithm and budget (4M env steps per seed):
  - 1024 envs x 32 steps = 32,768 transitions per seed and iteration. The env (MJX-Warp physics,
    one batched ray-tracing call) only reaches GPU throughput with ~10^3 worlds; 32-step
    segments are ~2x GAE's effective horizon 1/(1 - gamma*lambda) ~ 17 and are bootstrapped
    (the usual Brax / PureJaxRL choice for thousands of envs).
  - minibatch 512 (64 minibatches), 4 epochs: 256 sequential Adam steps per iteration,
    ~31k over the run (the paper takes ~500k steps of 64). Each transition is still seen 4
    times; the learner's FLOPs per env step are half the paper's (4 vs 8 epochs) while
    512-sample minibatches (x 3 views x 3-4 encoder passes) keep an H100 busy. L_fus's
    all-pairs matrix is 512^2 = 262k pairs: one matmul.
  - 64^2 renders cropped to 56 (offsets 0..8, i.e. +-4 px around the centre: the DrQ / RAD
    shift strength at this resolution; crop ratio 0.875 vs the paper's 0.84): the same random
    crop code path as ``paper`` and 23% fewer conv FLOPs than 64^2. Mask grid 14 so patches
    stay square and whole (4 px = 7% of the width; paper 9 px = 8%), mask ratio 0.8 as paper.
  - 4 iterations per compiled chunk (host logging every ~130k env steps per seed).
  Both presets compute in float32; ``--compute-dtype bfloat16`` runs the encoder's convs /
  matmuls in bf16 (params, LayerNorm, softmax, L2-normalisation, heads and losses float32;
  ``mfsc_jax.networks``). bf16 is ~1.7x the env steps per second on an H100, but costs samples:
  on window-open, seeds of one key reached success 0.5 a median 0.32M env steps later in bf16
  (5 of 6 pairs; benchmarks/RESULTS.md). Keep float32 where env steps are compared.
* ``tiny``: a CPU configuration for tests and demos (toy/reach, 32^2 -> 28, small nets).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, Optional, Tuple

from mfsc_jax import fields
from mfsc_jax.fields import ConfigError, field

ALGOS = ("mfsc", "ppo", "rad", "keypoint3d", "lookcloser", "mvd")
AUGMENTS = ("crop", "none")
FUSIONS = ("attention", "mean")
DTYPES = ("float32", "bfloat16")
ACT_DROPOUT_UNITS = ("step", "episode")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  # ---- experiment
  env: str = field("metaworld/drawer-close", "environment name (envs.registered())")
  algo: str = field(
    "mfsc",
    "mfsc | ppo (views stacked in channels) | rad (ppo + crop) | keypoint3d "
    "(mfsc_jax/keypoint3d.py) | lookcloser (mfsc_jax/lookcloser.py) | mvd (mfsc_jax/mvd.py)",
    choices=ALGOS,
  )
  num_seeds: int = field(1, "agents trained in one program (folded into the world batch)", ge=1)
  seed: int = field(0, "base PRNG seed of the run")
  first_seed: int = field(
    0,
    "this program trains seeds first_seed .. first_seed + num_seeds - 1 of base key seed (agent "
    "and worlds as in one larger program), so a seed set can be split over runs; metrics.csv's "
    "seed stays the index in this program",
    ge=0,
  )
  views: Optional[Tuple[str, ...]] = field(
    None, "camera views the agent sees (comma list)", none="all views of the env"
  )
  noisy_view: bool = field(
    False,
    "append a 4th view of moving natural images (the paper's robustness run; "
    "envs/noisy_view.py, view 'noise')",
  )
  # ---- rollout
  num_envs: int = field(16, "worlds per seed", unit="worlds", ge=1)
  num_steps: int = field(400, "rollout length T per iteration", unit="env steps", ge=1)
  total_timesteps: int = field(4_000_000, "training budget", unit="env steps per seed", ge=1)
  episode_length: Optional[int] = field(
    None, "episode time limit", unit="env steps", ge=1, none="the env's default"
  )
  reward_version: str = field(
    "v3",
    "Meta-World reward: v3 (metaworld 3.0.0's) or v1 (Meta-World v1's; metaworld/box-close and "
    "metaworld/hammer only; success stays v3's)",
    choices=("v3", "v1"),
  )
  stagger_episodes: bool = field(
    False,
    "start world i's first episode at a random step in [0, episode_length) so episodes end "
    "every iteration, not all at once (those shortened first episodes are not counted)",
  )
  # ---- observation / augmentation
  image_size: int = field(128, "render size", unit="px", ge=1)
  crop_size: int = field(108, "network input size (centre crop when acting)", unit="px", ge=1)
  augment: str = field("crop", "training-minibatch augmentation for mfsc / rad", choices=AUGMENTS)
  frame_stack: int = field(1, "frames stacked per view", unit="frames", ge=1)
  # ---- PPO
  minibatch_size: int = field(64, "transitions per minibatch", unit="transitions", ge=1)
  update_epochs: int = field(8, "passes over each iteration's batch", unit="epochs", ge=1)
  target_kl: Optional[float] = field(
    0.12,
    "early-stop target: an iteration's epochs stop once the epoch's KL exceeds 1.5x this",
    ge=0,
    none="no early stop (0 too)",
  )
  lr: float = field(2e-4, "Adam learning rate", gt=0)
  adam_eps: float = field(1e-5, "Adam epsilon", gt=0)
  max_grad_norm: float = field(0.5, "global gradient-norm clip", gt=0)
  flatten_optimizer: bool = field(
    False,
    "clip + Adam on one flat vector (optax.flatten) instead of per-parameter leaves: fewer, "
    "larger kernels per update",
  )
  gamma: float = field(0.99, "discount factor", ge=0, le=1)
  gae_lambda: float = field(0.95, "GAE lambda", ge=0, le=1)
  clip_eps: float = field(0.2, "PPO ratio clip epsilon", gt=0)
  vf_coef: float = field(0.5, "value-loss coefficient", ge=0)
  ent_coef: float = field(0.0, "entropy-bonus coefficient", ge=0)
  normalize_advantages: bool = field(True, "standardise advantages per minibatch")
  normalize_rewards: bool = field(
    True, "divide rewards by the running std of the discounted return"
  )
  reward_clip: float = field(10.0, "clip of the normalised reward (+-)", gt=0)
  bootstrap_truncation: bool = field(
    False, "bootstrap the value at time limits (the paper treats them as terminal)"
  )
  # ---- MFSC
  bisim: bool = field(True, "train L_fus (false = the w/o Bis ablation)")
  mlr: bool = field(True, "train L_rec (false = the w/o MLR ablation)")
  dyn: bool = field(True, "train L_dyn, the dynamics ensemble")
  rec_coef: float = field(1.0, "lambda, the weight of L_rec", ge=0)
  fusion: str = field(
    "attention", "view fusion: attention (SAFM) | mean (w/o SAFM ablation)", choices=FUSIONS
  )
  momentum_target: bool = field(False, "EMA target encoder for the L_rec / L_dyn targets")
  momentum_tau: float = field(0.99, "EMA rate: target <- tau target + (1 - tau) online", ge=0, le=1)
  mask_grid: int = field(12, "cube-mask patch grid per side", unit="patches", ge=1)
  mask_ratio: float = field(0.8, "fraction of patches masked", ge=0, le=1)
  mask_per_sample: bool = field(True, "draw a new mask per sample (false: one per minibatch)")
  view_dropout: float = field(
    0.2, "probability a view of the masked branch becomes the mask token", ge=0, lt=1
  )
  act_view_dropout: float = field(
    0.0,
    "probability that a world acts, at a rollout step, with one (uniform) view missing (the "
    "mask token); the update sees the same mask. Not in the paper",
    ge=0,
    le=1,
  )
  act_view_dropout_unit: str = field(
    "step",
    "step: act_view_dropout is drawn again every rollout step; episode: a world draws at each "
    "episode start and keeps its mask to the episode's end",
    choices=ACT_DROPOUT_UNITS,
  )
  dyn_members: int = field(5, "dynamics-ensemble members", ge=1)
  # ---- Keypoint3D (--algo keypoint3d; values of the original code, mfsc_jax/keypoint3d.py)
  kp_num_keypoints: int = field(32, "3-D keypoints per frame (x frame_stack in total)", ge=1)
  kp_filters: int = field(16, "base filters f of the per-view detector / decoder CNNs", ge=1)
  kp_mean_depth: float = field(
    0.5,
    "keypoint depths are 2 kp_mean_depth sigmoid(.) (the original's Ant command: 1.7)",
    unit="m",
    gt=0,
  )
  kp_feature_dim: int = field(512, "first layer of the policy MLP on the keypoints", ge=1)
  kp_decode_attention: bool = field(True, "the decoder's Gaussians scaled by K x confidence / 2")
  kp_ae_coef: float = field(5.0, "weight of the reconstruction loss L_ae", ge=0)
  kp_multiview_coef: float = field(0.05, "weight of the multi-view consistency loss L_mv", ge=0)
  kp_separation_coef: float = field(
    0.0025, "weight of the separation loss L_sep (the original's Ant: 0.005)", ge=0
  )
  # ---- LookCloser (--algo lookcloser; values of the original code, mfsc_jax/lookcloser.py)
  lc_filters: int = field(32, "channels of every conv layer", ge=1)
  lc_shared_layers: int = field(11, "per-view conv layers before the cross-view attention", ge=1)
  lc_head_layers: int = field(3, "conv layers after the views are fused", ge=1)
  lc_projection_dim: int = field(
    100, "fused state width: Dense -> LayerNorm -> tanh of this size", ge=1
  )
  # ---- MVD (--algo mvd; values of the original code, mfsc_jax/mvd.py)
  mvd_filters: int = field(
    32, "channels of every conv layer of the shared / private encoders", ge=1
  )
  mvd_layers: int = field(4, "conv layers of each of the two encoders", ge=1)
  mvd_feature_dim: int = field(
    50, "width of the shared part and of the private part (fused state: twice this + proprio)", ge=1
  )
  mvd_temperature: float = field(0.1, "InfoNCE temperature of L^S and L^P", gt=0)
  mvd_coef: float = field(1.0, "weight of L_MVD = L^S + L^P", ge=0)
  mvd_target_tau: float = field(
    0.05,
    "EMA rate of the target encoders: target <- (1 - tau) target + tau online per update",
    gt=0,
    le=1,
  )
  # ---- network
  latent_dim: int = field(128, "latent (view embedding and fused state) width", ge=1)
  cnn_channels: int = field(64, "channels of each encoder conv layer", ge=1)
  cnn_layers: int = field(4, "encoder conv layers", ge=1)
  fusion_layers: int = field(2, "fusion-transformer layers", ge=0)
  fusion_heads: int = field(4, "fusion-transformer attention heads", ge=1)
  compute_dtype: str = field(
    "float32", "dtype of the encoder's convs / matmuls (params stay float32)", choices=DTYPES
  )
  standardize_fused: bool = field(
    False,
    "actor / critic read the fused state standardised per feature by running statistics (not "
    "in the paper; networks.ActorCriticConfig.standardize_input)",
  )
  joint_encoder_pass: bool = field(
    True,
    "mfsc: clean + masked minibatch in one encoder call of 2x the batch (same values, ~5% faster)",
  )
  # ---- host loop
  iters_per_chunk: int = field(
    1, "training iterations per compiled call (host logging between)", unit="iterations", ge=1
  )
  checkpoint_every: int = field(
    10,
    "checkpoint interval, rounded up to whole chunks; 0 = only at the end",
    unit="iterations",
    ge=0,
  )
  keep_checkpoints: int = field(3, "newest checkpoints kept on disk", ge=1)
  # ---- devices (mfsc_jax/distributed.py)
  devices: int = field(1, "data-parallel devices (0 = every device)", ge=0, aliases={"all": 0})

  # ---------------------------------------------------------------- derived
  @property
  def batch_size(self) -> int:
    """Transitions per seed and iteration."""
    return self.num_envs * self.num_steps

  @property
  def num_minibatches(self) -> int:
    return self.batch_size // self.minibatch_size

  @property
  def num_iterations(self) -> int:
    return max(1, self.total_timesteps // self.batch_size)

  @property
  def world_batch(self) -> int:
    return self.num_seeds * self.num_envs

  @property
  def train_augment(self) -> str:
    return "none" if self.algo == "ppo" else self.augment

  def replace(self, **kw) -> "TrainConfig":
    return dataclasses.replace(self, **kw)

  def to_dict(self) -> Dict[str, Any]:
    return dataclasses.asdict(self)


_FAST = dict(
  num_envs=1024,
  num_steps=32,
  minibatch_size=512,
  update_epochs=4,
  target_kl=0.12,
  image_size=64,
  crop_size=56,
  mask_grid=14,
  lr=2e-4,
  total_timesteps=4_000_000,
  gamma=0.99,
  gae_lambda=0.95,
  clip_eps=0.2,
  iters_per_chunk=4,
  checkpoint_every=20,
  stagger_episodes=True,
)

PRESETS: Dict[str, Dict[str, Any]] = {
  "paper": dict(
    num_envs=16,
    num_steps=400,
    minibatch_size=64,
    update_epochs=8,
    target_kl=0.12,
    image_size=128,
    crop_size=108,
    mask_grid=12,
    lr=2e-4,
    total_timesteps=4_000_000,
    gamma=0.99,
    gae_lambda=0.95,
    clip_eps=0.2,
    iters_per_chunk=1,
    checkpoint_every=10,
  ),
  "fast": _FAST,
  # The reproduction matrix's recipe (docs/REPRODUCTION.md): the fast preset at the calibration's
  # e128 shape (128 worlds x 32 steps per seed, one iteration per compiled call), with
  # standardised fused heads and bfloat16, for every task and algo.
  "reproduction": dict(
    _FAST, num_envs=128, iters_per_chunk=1, standardize_fused=True, compute_dtype="bfloat16"
  ),
  "tiny": dict(
    env="toy/reach",
    num_envs=8,
    num_steps=16,
    minibatch_size=32,
    update_epochs=2,
    target_kl=None,
    image_size=32,
    crop_size=28,
    mask_grid=7,
    total_timesteps=1024,
    cnn_channels=8,
    cnn_layers=2,
    latent_dim=32,
    fusion_layers=1,
    fusion_heads=2,
    dyn_members=2,
    iters_per_chunk=1,
    checkpoint_every=2,
  ),
}


def preset(name: str, **overrides) -> TrainConfig:
  if name not in PRESETS:
    raise ConfigError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}")
  return TrainConfig(**{**PRESETS[name], **overrides})


# the envs with Meta-World v1's reward (envs.metaworld.rewards_v1.TASKS)
V1_REWARD_ENVS = ("metaworld/box-close", "metaworld/hammer")


def env_options(cfg: TrainConfig, num_envs: Optional[int] = None) -> Dict[str, Any]:
  """``envs.make`` options of ``cfg``'s env (``num_envs`` worlds; default ``cfg.world_batch``).

  The noisy view is a wrapper, not an env option: ``envs.noisy_view.wrap(env, cfg.noisy_view)``.
  """
  opts: Dict[str, Any] = {
    "num_envs": int(cfg.world_batch if num_envs is None else num_envs),
    "image_size": cfg.image_size,
  }
  if cfg.views is not None:
    opts["views"] = tuple(cfg.views)
  if cfg.frame_stack != 1:
    opts["frame_stack"] = cfg.frame_stack
  if cfg.episode_length is not None:
    opts["episode_length"] = cfg.episode_length
  if cfg.reward_version != "v3":
    opts["reward_version"] = cfg.reward_version
  return opts


def num_views(cfg: TrainConfig) -> int:
  """Views the agent reads under ``cfg``: its ``views`` (else the envs' three) + the noisy
  view."""
  return (3 if cfg.views is None else len(cfg.views)) + int(cfg.noisy_view)


def validate(
  cfg: TrainConfig, env_views: Optional[Tuple[str, ...]] = None, explicit: Tuple[str, ...] = ()
) -> None:
  """Raises :class:`ConfigError` for inconsistent settings.

  Args:
    env_views: the env's available view names (checks ``cfg.views``).
    explicit: field names the user set explicitly; options that do not apply to the chosen
      algorithm are errors only when set explicitly (presets may carry MFSC defaults).
  """

  def err(msg):
    raise ConfigError(msg)

  fields.check(cfg)  # each field's type, finiteness, range and choices (its metadata)
  if cfg.algo != "mfsc":
    mfsc_only = {
      "bisim": "--no-bisim",
      "mlr": "--no-mlr",
      "dyn": "--no-dyn",
      "fusion": "--fusion",
      "momentum_target": "--momentum-target",
      "rec_coef": "rec_coef",
      "mask_ratio": "mask_ratio",
      "mask_grid": "mask_grid",
      "view_dropout": "view_dropout",
      "momentum_tau": "momentum_tau",
      "dyn_members": "dyn_members",
      "mask_per_sample": "mask_per_sample",
      "act_view_dropout": "act_view_dropout",
      "act_view_dropout_unit": "act_view_dropout_unit",
    }
    bad = [flag for f, flag in mfsc_only.items() if f in explicit]
    if bad:
      err(f"option(s) {', '.join(bad)} apply only to --algo mfsc, not {cfg.algo!r}")
  from mfsc_jax import keypoint3d, lookcloser, mvd  # they import this module

  keypoint3d.check_config(cfg, explicit)
  lookcloser.check_config(cfg, explicit)
  mvd.check_config(cfg, explicit)
  if cfg.algo == "ppo" and "augment" in explicit and cfg.augment != "none":
    err("--algo ppo uses no augmentation (that is --algo rad); drop augment or use rad")
  if cfg.devices > 1 and (cfg.num_envs % cfg.devices or cfg.minibatch_size % cfg.devices):
    err(
      f"devices={cfg.devices} must divide num_envs={cfg.num_envs} and "
      f"minibatch_size={cfg.minibatch_size}"
    )
  if cfg.batch_size % cfg.minibatch_size:
    err(
      f"minibatch_size={cfg.minibatch_size} must divide num_envs*num_steps="
      f"{cfg.num_envs}*{cfg.num_steps}={cfg.batch_size}"
    )
  if cfg.total_timesteps < cfg.batch_size:
    err(
      f"total_timesteps={cfg.total_timesteps} is less than one iteration "
      f"(num_envs*num_steps={cfg.batch_size})"
    )
  if cfg.reward_version != "v3" and cfg.env not in V1_REWARD_ENVS:
    err(
      f"reward_version {cfg.reward_version!r} exists for {', '.join(V1_REWARD_ENVS)} only, "
      f"not {cfg.env}"
    )
  if cfg.crop_size > cfg.image_size:
    err(f"crop_size={cfg.crop_size} must be <= image_size={cfg.image_size}")
  if cfg.algo == "mfsc" and cfg.mlr and cfg.crop_size % cfg.mask_grid:
    err(f"mask_grid={cfg.mask_grid} must divide crop_size={cfg.crop_size} (square patches)")
  if cfg.latent_dim % cfg.fusion_heads:
    err(f"fusion_heads={cfg.fusion_heads} must divide latent_dim={cfg.latent_dim}")
  if "act_view_dropout_unit" in explicit and cfg.act_view_dropout == 0:
    err("act_view_dropout_unit applies only with act_view_dropout > 0")
  if cfg.views is not None:
    if len(cfg.views) == 0:
      err("views must name at least one view")
    if len(set(cfg.views)) != len(cfg.views):
      err(f"views contain duplicates: {cfg.views}")
    if env_views is not None:
      unknown = [v for v in cfg.views if v not in env_views]
      if unknown:
        err(f"unknown view(s) {', '.join(unknown)}; valid views: {', '.join(env_views)}")
