"""Training configuration: one frozen dataclass, presets, validation.

Every field can be overridden from the command line (``experiments/common.py``). ``validate``
checks a config against an env description BEFORE anything is compiled and raises
:class:`ConfigError` with a message naming the valid choices.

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

ALGOS = ("mfsc", "ppo", "rad", "keypoint3d", "lookcloser")
AUGMENTS = ("crop", "none")
FUSIONS = ("attention", "mean")
DTYPES = ("float32", "bfloat16")
ACT_DROPOUT_UNITS = ("step", "episode")


class ConfigError(ValueError):
  """A user-facing configuration error (printed without traceback by the CLI)."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  # ---- experiment
  env: str = "metaworld/drawer-close"
  algo: str = "mfsc"  # mfsc | ppo (views stacked in channels) | rad (ppo + crop) |
  # keypoint3d (mfsc_jax/keypoint3d.py) | lookcloser (mfsc_jax/lookcloser.py)
  num_seeds: int = 1  # agents trained in one program (folded into the world batch)
  seed: int = 0
  first_seed: int = 0  # this program's seeds are seeds first_seed ..
  # first_seed + num_seeds - 1 of base key ``seed`` (agent and
  # worlds as in one larger program), so a seed set can be
  # split over runs; metrics.csv's "seed" stays the index in
  # this program
  views: Optional[Tuple[str, ...]] = None  # None = all views of the env
  noisy_view: bool = False  # append the 4th view of moving natural images (paper's
  # robustness run; envs/noisy_view.py, view "noise")
  # ---- rollout
  num_envs: int = 16  # worlds per seed
  num_steps: int = 400  # rollout length T per iteration
  total_timesteps: int = 4_000_000  # env steps per seed
  episode_length: Optional[int] = None  # None = env default
  stagger_episodes: bool = False  # start world i's first episode at a random step in
  # [0, episode_length) so episodes end every iteration, not
  # all at once; those shortened first episodes are not
  # counted in the episode statistics
  # ---- observation / augmentation
  image_size: int = 128  # render size
  crop_size: int = 108  # network input size (centre crop when acting)
  augment: str = "crop"  # training-minibatch augmentation for mfsc/rad: crop | none
  frame_stack: int = 1
  # ---- PPO
  minibatch_size: int = 64
  update_epochs: int = 8
  target_kl: Optional[float] = 0.12  # None/0 = no early stop; stop once epoch KL > 1.5 target
  lr: float = 2e-4
  adam_eps: float = 1e-5
  max_grad_norm: float = 0.5
  flatten_optimizer: bool = False  # clip + Adam on one flat vector (optax.flatten) instead of
  # per-parameter leaves: fewer, larger kernels per update
  gamma: float = 0.99
  gae_lambda: float = 0.95
  clip_eps: float = 0.2
  vf_coef: float = 0.5
  ent_coef: float = 0.0
  normalize_advantages: bool = True
  normalize_rewards: bool = True
  reward_clip: float = 10.0
  bootstrap_truncation: bool = False  # paper: time limit treated as terminal
  # ---- MFSC
  bisim: bool = True  # L_fus (False = w/o Bis ablation)
  mlr: bool = True  # L_rec (False = w/o MLR ablation)
  dyn: bool = True  # L_dyn (train the dynamics ensemble)
  rec_coef: float = 1.0  # lambda
  fusion: str = "attention"  # attention | mean (w/o SAFM ablation)
  momentum_target: bool = False  # EMA target encoder for L_rec / L_dyn targets
  momentum_tau: float = 0.99  # target <- tau target + (1 - tau) online
  mask_grid: int = 12
  mask_ratio: float = 0.8
  mask_per_sample: bool = True
  view_dropout: float = 0.2  # prob. a view of the masked branch -> mask token
  act_view_dropout: float = 0.0  # prob. that a world acts, at a rollout step, with one view
  # (uniform) missing (mask token); the update sees the same
  # mask. Not in the paper (it trains the policy on full views)
  act_view_dropout_unit: str = "step"  # step: the draw is redone every rollout step; episode: a
  # world draws at each episode start and keeps its mask
  # to the episode's end (the test-time missing view's shape)
  dyn_members: int = 5
  # ---- Keypoint3D (--algo keypoint3d; values of the original code, mfsc_jax/keypoint3d.py)
  kp_num_keypoints: int = 32  # 3-D keypoints per frame (x frame_stack in total)
  kp_filters: int = 16  # base filters f of the per-view detector / decoder CNNs
  kp_mean_depth: float = 0.5  # metres; keypoint depths are 2 kp_mean_depth sigmoid(.)
  # (the original's Ant command: 1.7)
  kp_feature_dim: int = 512  # first layer of the policy MLP on the keypoints
  kp_decode_attention: bool = True  # the decoder's Gaussians scaled by K x confidence / 2
  kp_ae_coef: float = 5.0  # weight of the reconstruction loss L_ae
  kp_multiview_coef: float = 0.05  # weight of the multi-view consistency loss L_mv
  kp_separation_coef: float = 0.0025  # weight of the separation loss L_sep (Ant: 0.005)
  # ---- LookCloser (--algo lookcloser; values of the original code, mfsc_jax/lookcloser.py)
  lc_filters: int = 32  # channels of every conv layer
  lc_shared_layers: int = 11  # per-view conv layers before the cross-view attention
  lc_head_layers: int = 3  # conv layers after the views are fused
  lc_projection_dim: int = 100  # fused state: Dense -> LayerNorm -> tanh of this size
  # ---- network
  latent_dim: int = 128
  cnn_channels: int = 64
  cnn_layers: int = 4
  fusion_layers: int = 2
  fusion_heads: int = 4
  compute_dtype: str = "float32"  # float32 | bfloat16 (encoder convs/matmuls; params f32)
  standardize_fused: bool = False  # actor/critic read the fused state standardised per
  # feature by running statistics (not in the paper;
  # networks.ActorCriticConfig.standardize_input)
  joint_encoder_pass: bool = True  # mfsc: clean + masked minibatch in one encoder call of 2x
  # the batch (same values, ~5% faster: benchmarks/RESULTS.md)
  # ---- host loop
  iters_per_chunk: int = 1  # training iterations per compiled call
  checkpoint_every: int = 10  # iterations (rounded up to whole chunks); 0 = only at end
  keep_checkpoints: int = 3
  # ---- devices (mfsc_jax/distributed.py)
  devices: int = 1  # data-parallel devices; 0 = all (CLI: --devices all)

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
  return opts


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

  if cfg.algo not in ALGOS:
    err(f"unknown algorithm {cfg.algo!r}; valid algorithms: {', '.join(ALGOS)}")
  if cfg.augment not in AUGMENTS:
    err(f"unknown augment {cfg.augment!r}; valid: {', '.join(AUGMENTS)}")
  if cfg.fusion not in FUSIONS:
    err(f"unknown fusion {cfg.fusion!r}; valid: {', '.join(FUSIONS)}")
  if cfg.compute_dtype not in DTYPES:
    err(f"unknown compute_dtype {cfg.compute_dtype!r}; valid: {', '.join(DTYPES)}")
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
  from mfsc_jax import keypoint3d, lookcloser  # they import this module

  keypoint3d.check_config(cfg, explicit)
  lookcloser.check_config(cfg, explicit)
  if cfg.algo == "ppo" and "augment" in explicit and cfg.augment != "none":
    err("--algo ppo uses no augmentation (that is --algo rad); drop augment or use rad")
  for name in (
    "num_seeds",
    "num_envs",
    "num_steps",
    "minibatch_size",
    "update_epochs",
    "image_size",
    "crop_size",
    "frame_stack",
    "iters_per_chunk",
    "latent_dim",
    "cnn_channels",
    "cnn_layers",
    "dyn_members",
    "mask_grid",
    "fusion_heads",
  ):
    if getattr(cfg, name) < 1:
      err(f"{name} must be >= 1 (got {getattr(cfg, name)})")
  if cfg.first_seed < 0:
    err(f"first_seed must be >= 0 (got {cfg.first_seed})")
  if cfg.devices < 0:
    err(f"devices must be >= 1, or 0 / 'all' for every device (got {cfg.devices})")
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
  if cfg.crop_size > cfg.image_size:
    err(f"crop_size={cfg.crop_size} must be <= image_size={cfg.image_size}")
  if cfg.algo == "mfsc" and cfg.mlr and cfg.crop_size % cfg.mask_grid:
    err(f"mask_grid={cfg.mask_grid} must divide crop_size={cfg.crop_size} (square patches)")
  if cfg.latent_dim % cfg.fusion_heads:
    err(f"fusion_heads={cfg.fusion_heads} must divide latent_dim={cfg.latent_dim}")
  if not 0.0 <= cfg.mask_ratio <= 1.0:
    err(f"mask_ratio must be in [0, 1] (got {cfg.mask_ratio})")
  if not 0.0 <= cfg.view_dropout < 1.0:
    err(f"view_dropout must be in [0, 1) (got {cfg.view_dropout})")
  if not 0.0 <= cfg.act_view_dropout <= 1.0:
    err(f"act_view_dropout must be in [0, 1] (got {cfg.act_view_dropout})")
  if cfg.act_view_dropout_unit not in ACT_DROPOUT_UNITS:
    err(
      f"unknown act_view_dropout_unit {cfg.act_view_dropout_unit!r}; valid: "
      f"{', '.join(ACT_DROPOUT_UNITS)}"
    )
  if "act_view_dropout_unit" in explicit and cfg.act_view_dropout == 0:
    err("act_view_dropout_unit applies only with act_view_dropout > 0")
  if not 0.0 <= cfg.momentum_tau <= 1.0:
    err(f"momentum_tau must be in [0, 1] (got {cfg.momentum_tau})")
  if cfg.target_kl is not None and cfg.target_kl < 0:
    err(f"target_kl must be >= 0 or None (got {cfg.target_kl})")
  if cfg.views is not None:
    if len(cfg.views) == 0:
      err("views must name at least one view")
    if len(set(cfg.views)) != len(cfg.views):
      err(f"views contain duplicates: {cfg.views}")
    if env_views is not None:
      unknown = [v for v in cfg.views if v not in env_views]
      if unknown:
        err(f"unknown view(s) {', '.join(unknown)}; valid views: {', '.join(env_views)}")
