"""MFSC (Multi-view Fusion State for Control) in JAX/Flax.

Submodules: ``networks`` (Flax Linen model), ``losses``, ``masking``, ``normalize``; the
training loop is ``mfsc_jax.ppo.make_train`` over ``agent``, ``representation``, ``rollout``,
``update`` and ``learner``; evaluation in ``evaluate``, ``run_io`` and ``analysis``
(docs/DESIGN.md has the map).
"""

from mfsc_jax.losses import (
  bisimulation_loss,
  cosine_distance_matrix,
  dynamics_loss,
  gae,
  gaussian_entropy,
  gaussian_log_prob,
  latent_reconstruction_loss,
  ppo_loss,
)
from mfsc_jax.masking import (
  apply_patch_mask,
  cube_mask,
  drop_one_view,
  intensity_augment,
  intensity_factors,
  view_dropout,
)
from mfsc_jax.networks import (
  ActorCritic,
  ActorCriticConfig,
  DynamicsConfig,
  DynamicsEnsemble,
  EncoderConfig,
  EncoderOutput,
  FusedStateConfig,
  FusedStateHead,
  FusionConfig,
  FusionTransformer,
  MeanFusion,
  MFSCEncoder,
  PredictionHead,
  PredictionHeadConfig,
  ViewEncoder,
  ViewEncoderConfig,
  l2_normalize,
  sample_member,
  scale_pixels,
)
from mfsc_jax.normalize import (
  RewardNormState,
  init_reward_norm,
  normalize_rewards,
  update_reward_norm,
  update_reward_norm_rollout,
)
