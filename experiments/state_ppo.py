"""State-based PPO on native Meta-World: a task-difficulty check without pixels.

  PYTHONPATH=. python -m experiments.state_ppo --task window-open --total-steps 1000000 \\
      --out /tmp/state_ppo/window-open

What it is for: the pixel MFSC/PPO agent (mfsc_jax/ppo.py) never learns window-open-v3 while
drawer-close learns. This entry point asks whether the TASK is learnable by PPO with the
project's PPO maths and hyperparameters at all, with pixels (and MJX, the renderer, the
encoder) taken out: the policy sees metaworld's own 39-D state observation of a native
(CPU, C MuJoCo) MT1 env.

``--heads fused`` gives it the pixel agent's head shape instead of two MLPs: a shared trunk ends
in an L2-normalised ``latent_dim`` vector read by ``mfsc_jax.networks.ActorCritic``'s linear
actor / critic (``--standardize-fused``: that vector standardised per feature by running
statistics first, ``TrainConfig.standardize_fused`` of the pixel agent, or with
``--center-fused-only`` only centred by the running mean; ``--fused-scale``: that vector
multiplied by a constant instead). It asks whether that
head shape, not the pixels, is what PPO cannot learn window-open through.

Reused from the project, not rewritten: ``mfsc_jax.losses.ppo_loss`` / ``gae`` /
``gaussian_log_prob`` / ``gaussian_entropy`` and ``mfsc_jax.normalize.update_reward_norm`` (rewards
divided by the running std of the discounted return, clipped to +-10), and the pixel learner's
update itself, ``mfsc_jax.update`` (``advantages``, ``run_epochs``): GAE with ``truncations = 0``
(time limit treated as terminal, the project default ``bootstrap_truncation=False``), ``epochs x
minibatches`` Adam steps (clip 0.5 global norm, lr 2e-4, eps 1e-5) in one ``lax.scan``, target-KL
early stop (once an epoch's mean approx_kl > 1.5 * target_kl, later epochs' updates are masked out),
advantages standardised per minibatch (``--recompute-advantages``: GAE from the current critic at
the start of every epoch instead of once from the rollout's values), actions = unclipped Gaussian
samples (their log-prob is stored and trained on) clipped to [-1, 1] only when sent to the env.

Shapes / units:
  * N envs (``--num-envs``) stepped in one process, one metaworld env object per slot; at each
    episode end a slot is reset to a uniformly random one of the 50 MT1 task configurations.
  * obs (N, 39) float: hand xyz, gripper, object poses, previous frame, goal (metres); with
    ``--obs-norm`` (default on) standardised by a running mean/std (clipped to +-10).
  * action (N, 4) in [-1, 1]: hand dx, dy, dz (mocap, scaled by metaworld's action_scale
    1/100 m per step) and gripper torque.
  * reward: metaworld v3 reward per step (0..10); episodes are ``--episode-length`` = 200 steps
    (the paper's; metaworld's own max_path_length 500 never triggers).
  * one iteration = N x T env steps (``--num-steps`` T), then the jitted learner.

Outputs in ``--out DIR``: ``config.json`` (``{"config": {"algo": "state_ppo", "env":
"metaworld/<task>", ...}}``, what ``experiments.plot`` reads) and ``metrics.csv``, one row per
iteration, written and flushed every iteration: iteration, env_steps, seed, episodes,
episode_return (mean raw undiscounted return of the episodes that ended in this iteration; NaN
if none), success_rate (fraction of them with ``info['success']`` at any step), episode_length,
step_reward (mean raw reward per env step), the learner's losses / entropy / approx_kl /
clip_fraction / epochs run, mean_action_<i> (mean clipped env action per dimension),
fused_spread (``--heads fused``: 1 - |mean fused state|^2 over the rollout, as in ppo's metrics),
std_<i> (policy std per dimension), reward_std (normaliser's return std), steps_per_s.
window_success is the success rate over the episodes that ended in the last ``--success-window``
env steps (the reproduction protocol's measure); ``--stop-at-success X`` ends the run once it
reaches X. Ctrl-C stops after the current step, keeping metrics.csv; with
``--checkpoint-every K`` a checkpoint is written every K iterations and at the end, and
``--resume`` continues from it (rows after the checkpoint are dropped; the worlds start new
episodes there, so a resumed run is not bitwise the uninterrupted one).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import signal
import sys
import time
from typing import Dict, List, Optional, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

from envs.metaworld import native as metaworld_native  # patches metaworld for mujoco 3.17 on import
from envs.metaworld import rewards_v1
from mfsc_jax import config as config_lib
from mfsc_jax import losses, networks, normalize, update

# --------------------------------------------------------------------------- host env side


def full_task_name(task: str) -> str:
  return task if task.endswith("-v3") else task + "-v3"


class EpisodeTracker:
  """Per-slot running raw return / length / success -> statistics of finished episodes.

  ``update(reward (N,), success (N,), done (N,))`` adds one step and returns the list of
  ``(return, success 0/1, length)`` of the episodes that ended at this step (then restarts
  those slots).

  ``skip_first[i]``: slot ``i``'s first episode is not reported (a first episode shortened by
  ``NativeVecEnv``'s staggered start).
  """

  def __init__(self, n: int, skip_first: Optional[np.ndarray] = None):
    self.ret = np.zeros(n, np.float64)
    self.len = np.zeros(n, np.int64)
    self.succ = np.zeros(n, bool)
    self.skip = np.zeros(n, bool) if skip_first is None else np.asarray(skip_first, bool).copy()

  def update(self, reward, success, done) -> List[Tuple[float, float, int]]:
    self.ret += np.asarray(reward, np.float64)
    self.len += 1
    self.succ |= np.asarray(success, bool)
    done = np.asarray(done, bool)
    out = [
      (float(self.ret[i]), float(self.succ[i]), int(self.len[i]))
      for i in np.flatnonzero(done)
      if not self.skip[i]
    ]
    self.ret[done], self.len[done], self.succ[done], self.skip[done] = 0.0, 0, False, False
    return out


class SuccessWindow:
  """The success rate over the episodes that ended within the last ``window`` env steps.

  ``add(env_steps, successes, episodes)`` records one iteration (its end in env steps, the
  successful and all episodes that ended in it); ``rate()`` is sum(successes) / sum(episodes)
  over the recorded iterations with ``env_steps`` in ``(last - window, last]`` (NaN when none
  ended); ``reached(level)`` is whether a full window (``last >= window``) has that rate.
  """

  def __init__(self, window: int):
    self.window = window
    self.rows: List[Tuple[int, float, int]] = []

  def add(self, env_steps: int, successes: float, episodes: int) -> None:
    self.rows.append((int(env_steps), float(successes), int(episodes)))

  def add_metrics_rows(self, rows: Sequence[Dict[str, str]]) -> None:
    """Records kept ``metrics.csv`` rows (a resumed run's window rebuilt from its metrics)."""
    for r in rows:
      n = int(float(r["episodes"]))
      self.add(int(r["env_steps"]), float(r["success_rate"]) * n if n else 0.0, n)

  def rate(self) -> float:
    if not self.rows:
      return math.nan
    last = self.rows[-1][0]
    s = sum(r[1] for r in self.rows if r[0] > last - self.window)
    n = sum(r[2] for r in self.rows if r[0] > last - self.window)
    return s / n if n else math.nan

  def reached(self, level: float) -> bool:
    rate = self.rate()
    return bool(self.rows) and self.rows[-1][0] >= self.window and rate >= level


def summarise_episodes(episodes: Sequence[Tuple[float, float, int]]) -> Dict[str, float]:
  """Mean return / success / length of finished episodes (NaN when there are none)."""
  if not episodes:
    return {
      "episodes": 0,
      "episode_return": math.nan,
      "success_rate": math.nan,
      "episode_length": math.nan,
    }
  a = np.asarray(episodes, np.float64)
  return {
    "episodes": len(episodes),
    "episode_return": float(a[:, 0].mean()),
    "success_rate": float(a[:, 1].mean()),
    "episode_length": float(a[:, 2].mean()),
  }


class NativeVecEnv:
  """N native metaworld MT1 envs of one task, stepped sequentially, own time limit.

  ``reset() -> obs (N, 39)``; ``step(action (N, 4)) -> (obs, reward, done, success, info)``:
  ``done[i]`` is 1 at the ``episode_length``-th step of slot ``i``'s episode, and then ``obs[i]``
  is already the first observation of its next episode (auto reset to a random MT1 task;
  ``task_index[i]`` tells which). ``episode_length`` must be <= metaworld's 500.

  ``stagger``: ``reset`` starts slot ``i``'s episode clock at a random step in
  ``[0, episode_length)`` (``first_offset[i]``), so its first episode is that much shorter and
  episodes end in every rollout, as ``TrainConfig.stagger_episodes`` does for the pixel agent
  (without it, N slots reset together spend each short rollout in one phase of the episode).
  """

  def __init__(
    self, task: str, num_envs: int, seed: int = 0, episode_length: int = 200, stagger: bool = False
  ):
    self.task = full_task_name(task)
    self.mt1 = metaworld_native._mt1(self.task, seed)
    self.tasks = self.mt1.train_tasks
    self.n = num_envs
    self.episode_length = episode_length
    self.rng = np.random.default_rng(seed)
    self.envs = []
    for i in range(num_envs):
      env = self.mt1.train_classes[self.task]()
      env.seed(seed * 1000 + i)
      if episode_length > env.max_path_length:
        raise ValueError(f"episode_length {episode_length} > metaworld's {env.max_path_length}")
      self.envs.append(env)
    self.task_index = np.zeros(num_envs, np.int64)
    self.steps = np.zeros(num_envs, np.int64)
    self.stagger = stagger
    self.first_offset = np.zeros(num_envs, np.int64)

  def _reset_slot(self, i: int) -> np.ndarray:
    k = int(self.rng.integers(len(self.tasks)))
    self.task_index[i] = k
    self.envs[i].set_task(self.tasks[k])
    self.steps[i] = 0
    obs, _ = self.envs[i].reset()
    return np.asarray(obs, np.float64)

  def reset(self) -> np.ndarray:
    obs = np.stack([self._reset_slot(i) for i in range(self.n)])
    if self.stagger:
      self.first_offset = self.rng.integers(0, self.episode_length, self.n)
      self.steps[:] = self.first_offset
    return obs

  def step(self, action: np.ndarray):
    obs = np.zeros((self.n, 39), np.float64)
    reward = np.zeros(self.n, np.float64)
    done = np.zeros(self.n, np.float64)
    success = np.zeros(self.n, np.float64)
    for i, env in enumerate(self.envs):
      o, r, _term, _trunc, info = env.step(np.asarray(action[i], np.float64))
      self.steps[i] += 1
      reward[i] = r
      success[i] = float(info.get("success", 0.0))
      if self.steps[i] >= self.episode_length:
        done[i] = 1.0
        o = self._reset_slot(i)
      obs[i] = o
    return obs, reward, done, success


def make_obs_norm(obs_dim: int):
  """Running per-feature standardisation of observations ``(N, D)``, with the moments update
  of the reward normaliser (``mfsc_jax.normalize.update_moments``): ``update_and_apply(stats,
  obs) -> (stats, clip((obs - mean) / sqrt(var + 1e-8), -10, 10))``."""

  @jax.jit
  def update_and_apply(stats, obs):
    stats = normalize.update_moments(*stats, obs)
    return stats, normalize.standardize(obs, stats[0], stats[1])

  return normalize.init_moments((obs_dim,)), update_and_apply


# --------------------------------------------------------------------------- config


_FAST = config_lib.preset("fast")  # the PPO hyperparameters below default to its, to stay in step


@dataclasses.dataclass(frozen=True)
class StatePPOConfig:
  task: str = "window-open"
  seed: int = 0
  # 16 x 256 env steps per iteration, minibatch 512, 4 epochs: the fast preset's Adam steps
  # per env step (its 1024 x 32 per seed and iteration)
  num_envs: int = 16
  num_steps: int = 256
  episode_length: int = 200
  stagger_episodes: bool = False  # random first-episode clocks (the fast preset's setting)
  total_steps: int = 1_000_000
  epochs: int = _FAST.update_epochs
  minibatch_size: int = _FAST.minibatch_size
  lr: float = _FAST.lr
  adam_eps: float = _FAST.adam_eps
  max_grad_norm: float = _FAST.max_grad_norm
  gamma: float = _FAST.gamma
  gae_lambda: float = _FAST.gae_lambda
  clip_eps: float = _FAST.clip_eps
  vf_coef: float = _FAST.vf_coef
  ent_coef: float = _FAST.ent_coef
  target_kl: Optional[float] = _FAST.target_kl  # 0 / None = no early stop
  normalize_rewards: bool = _FAST.normalize_rewards
  reward_clip: float = _FAST.reward_clip
  obs_norm: bool = True
  hidden: int = 256
  layers: int = 2
  log_std_init: float = 0.0
  # "mlp": separate tanh MLPs for actor and critic. "fused": the pixel agent's head shape, a
  # shared tanh MLP trunk -> Dense(latent_dim) -> L2-normalise -> mfsc_jax.networks.ActorCritic
  # (linear actor / critic on the unit-norm "fused state"), trained by PPO alone
  heads: str = "mlp"
  latent_dim: int = 128
  standardize_fused: bool = False  # heads=fused: ActorCriticConfig.standardize_input, its
  # statistics moved after each iteration (as mfsc_jax.ppo)
  fused_scale: float = 1.0  # heads=fused: the unit-norm vector times this before the
  # heads (sqrt(latent_dim): entries ~ +-1; a stateless rescale)
  center_fused_only: bool = False  # standardize_fused: subtract the running mean only, no
  # division by the std (ActorCriticConfig.standardize_scale)
  # GAE from the current critic at the start of every epoch (values of the rollout's
  # observations and of the one after it), not once from the rollout's values: a test of
  # whether stale bootstrap targets slow short-rollout, few-iteration shapes
  recompute_advantages: bool = False
  # stop once the success rate over the episodes that ended in the last ``success_window`` env
  # steps reaches this (0 = run to total_steps): a calibration run is decided by then
  stop_at_success: float = 0.0
  success_window: int = 200_000
  # write ``checkpoint.msgpack`` every this many iterations (0 = never); ``--resume`` continues
  # a run from it (the worlds start new episodes at the resume point)
  checkpoint_every: int = 0
  # "v1": Meta-World v1's reward (envs.metaworld.rewards_v1; hammer and box-close only) on v3's
  # models, success still v3's info["success"] (the protocol's --reward-version check)
  reward_version: str = "v3"

  def __post_init__(self):
    if self.reward_version not in ("v3", "v1"):
      raise ValueError(f"reward_version must be 'v3' or 'v1', got {self.reward_version!r}")
    if self.reward_version == "v1":
      rewards_v1.full_name(self.task)  # ValueError for a task without a v1 reward here
    if self.heads not in ("mlp", "fused"):
      raise ValueError(f"heads must be 'mlp' or 'fused', got {self.heads!r}")
    if (self.standardize_fused or self.fused_scale != 1.0) and self.heads != "fused":
      raise ValueError("standardize_fused / fused_scale apply to heads='fused' only")
    if self.center_fused_only and not self.standardize_fused:
      raise ValueError(
        "center_fused_only needs standardize_fused (it changes how the fused state is standardised)"
      )
    if not 0.0 <= self.stop_at_success <= 1.0:
      raise ValueError(f"stop_at_success must be in [0, 1], got {self.stop_at_success}")
    for name in (
      "num_envs",
      "num_steps",
      "total_steps",
      "epochs",
      "minibatch_size",
      "success_window",
    ):
      if getattr(self, name) < 1:
        raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
    if self.checkpoint_every < 0:
      raise ValueError(f"checkpoint_every must be >= 0, got {self.checkpoint_every}")


# --------------------------------------------------------------------------- networks + learner


def make_learner(cfg: StatePPOConfig, obs_dim: int, act_dim: int):
  class MLP(nn.Module):
    out: int
    out_scale: float

    @nn.compact
    def __call__(self, x):
      for _ in range(cfg.layers):
        x = nn.tanh(
          nn.Dense(
            cfg.hidden,
            kernel_init=nn.initializers.orthogonal(math.sqrt(2)),
            bias_init=nn.initializers.zeros,
          )(x)
        )
      return nn.Dense(
        self.out,
        kernel_init=nn.initializers.orthogonal(self.out_scale),
        bias_init=nn.initializers.zeros,
      )(x)

  class ActorCritic(nn.Module):
    """obs (B, D) -> (mean (B, A), log_std (A,), value (B,), fused (B, latent_dim) or (B, 0))."""

    @nn.compact
    def __call__(self, obs):
      if cfg.heads == "fused":
        fused = networks.l2_normalize(MLP(cfg.latent_dim, 1.0, name="trunk")(obs))
        fused = fused * cfg.fused_scale
        head_cfg = networks.ActorCriticConfig(
          log_std_init=cfg.log_std_init,
          standardize_input=cfg.standardize_fused,
          standardize_scale=not cfg.center_fused_only,
        )
        mean, log_std, value = networks.ActorCritic(act_dim, head_cfg, name="heads")(fused)
        return mean, log_std, value, fused
      mean = MLP(act_dim, 0.01, name="actor")(obs)
      log_std = self.param("log_std", nn.initializers.constant(cfg.log_std_init), (act_dim,))
      value = MLP(1, 1.0, name="critic")(obs)[..., 0]
      return mean, log_std, value, jnp.zeros(obs.shape[:-1] + (0,))

  net = ActorCritic()
  tx = optax.chain(
    optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr, eps=cfg.adam_eps)
  )
  T, N = cfg.num_steps, cfg.num_envs
  n = T * N
  mb = cfg.minibatch_size
  if n % mb:
    raise ValueError(f"num_envs*num_steps={n} not divisible by minibatch_size={mb}")

  def init(key):
    params = net.init(key, jnp.zeros((1, obs_dim)))
    return params, tx.init(params)

  @jax.jit
  def act(params, obs, key):
    """(N, D) -> unclipped action (N, A), its log-prob (N,), value (N,), fused state (N, F)
    (as ppo.policy_step; F = 0 with heads=mlp)."""
    mean, log_std, value, fused = net.apply(params, obs)
    action = losses.gaussian_sample(key, mean, log_std)
    return action, losses.gaussian_log_prob(mean, log_std, action), value, fused

  @jax.jit
  def value_fn(params, obs):
    return net.apply(params, obs)[2]

  @jax.jit
  def update_head_norm(params, fused):
    """The heads' input statistics moved by a rollout's fused states (T, N, F)."""
    return networks.update_head_norm(params, fused.reshape(-1, fused.shape[-1]))

  def log_std(params):
    p = params["params"]
    return np.asarray(p["heads"]["log_std"] if cfg.heads == "fused" else p["log_std"])

  @jax.jit
  def normalise(norm, reward, done):
    """One step of the project's reward normaliser: (N,) raw -> (norm, normalised (N,))."""
    if not cfg.normalize_rewards:
      return norm, reward.astype(jnp.float32)
    return normalize.update_reward_norm(norm, reward, done, cfg.gamma, cfg.reward_clip)

  def loss_fn(params, b):
    mean, log_std, value, _ = net.apply(params, b["obs"])
    log_prob = losses.gaussian_log_prob(mean, log_std, b["action"])
    entropy = losses.gaussian_entropy(log_std, log_prob.shape)
    return losses.ppo_loss(
      log_prob,
      b["log_prob"],
      b["adv"],
      value,
      b["target"],
      entropy,
      cfg.clip_eps,
      cfg.vf_coef,
      cfg.ent_coef,
      True,
    )

  def advantages(values, last_value, traj):
    """GAE over the rollout: (T, N) values, (N,) last value -> flat (T*N,) adv and targets
    (the time limit treated as terminal)."""
    adv, targets = update.advantages(
      traj["reward"], values, traj["done"], traj["done"], last_value, cfg.gamma, cfg.gae_lambda
    )
    return adv.reshape(n), targets.reshape(n)

  @jax.jit
  def learn(params, opt_state, traj, last_obs, key):
    """traj: dict of (T, N, ...) arrays obs/action/log_prob/value/reward (normalised)/done;
    last_obs (N, D): the observation after the rollout's last step."""
    adv, targets = advantages(traj["value"], value_fn(params, last_obs), traj)
    flat = {
      "obs": traj["obs"].reshape(n, -1),
      "action": traj["action"].reshape(n, -1),
      "log_prob": traj["log_prob"].reshape(n),
      "adv": adv,
      "target": targets,
    }

    def epoch_data(learner):  # --recompute-advantages: from the critic as this epoch starts
      values = value_fn(learner[0], flat["obs"]).reshape(T, N)
      adv_e, targets_e = advantages(values, value_fn(learner[0], last_obs), traj)
      return {**flat, "adv": adv_e, "target": targets_e}

    def update_minibatch(learner, idx, _, data):
      params, opt_state = learner
      b = jax.tree.map(lambda x: x[idx], flat if data is None else data)
      grads, metrics = jax.grad(loss_fn, has_aux=True)(params, b)
      updates, new_opt = tx.update(grads, opt_state, params)
      new_params = optax.apply_updates(params, updates)
      metrics["grad_norm"] = optax.tree.norm(grads)
      return (new_params, new_opt), metrics

    (params, opt_state), metrics = update.run_epochs(
      update_minibatch,
      (params, opt_state),
      key,
      epochs=cfg.epochs,
      num_samples=n,
      minibatch_size=mb,
      target_kl=cfg.target_kl,
      minibatch_keys=False,
      prepare_epoch=epoch_data if cfg.recompute_advantages else None,
    )
    metrics["value_mean"] = jnp.mean(traj["value"])
    metrics["adv_std_raw"] = jnp.std(adv)
    return params, opt_state, metrics

  return {
    "net": net,
    "init": init,
    "act": act,
    "value": value_fn,
    "normalise": normalise,
    "learn": learn,
    "init_norm": lambda: normalize.init_reward_norm(N),
    "update_head_norm": update_head_norm,
    "log_std": log_std,
  }


# --------------------------------------------------------------------------- checkpoints

CHECKPOINT = "checkpoint.msgpack"


def save_checkpoint(path: str, learner_state: Dict, host: Dict) -> None:
  """``learner_state`` (a pytree: params, optimiser, normalisers, key) and ``host`` (JSON:
  iteration, env steps, the vec env's RNG state) to ``path``, atomically (write, then rename)."""
  blob = serialization.msgpack_serialize(
    {"learner": serialization.to_state_dict(learner_state), "host": json.dumps(host)}
  )
  with open(path + ".tmp", "wb") as f:
    f.write(blob)
  os.replace(path + ".tmp", path)


def load_checkpoint(path: str, template: Dict) -> Tuple[Dict, Dict]:
  """``(learner_state shaped like template, host dict)`` written by :func:`save_checkpoint`."""
  with open(path, "rb") as f:
    d = serialization.msgpack_restore(f.read())
  return serialization.from_state_dict(template, d["learner"]), json.loads(d["host"])


def read_metrics(path: str, up_to_iteration: int) -> List[Dict[str, str]]:
  """The rows of a ``metrics.csv`` up to and including ``up_to_iteration``."""
  with open(path, newline="") as f:
    return [r for r in csv.DictReader(f) if int(r["iteration"]) <= up_to_iteration]


# --------------------------------------------------------------------------- main loop


RESUME_MAY_CHANGE = ("total_steps",)


def parse_args(argv=None) -> Tuple[StatePPOConfig, str, bool]:
  """``(config, run directory, resume)``. With ``--resume`` the config is the run's saved one;
  flags given with it may only extend ``total_steps`` (anything else is a ValueError)."""
  p = argparse.ArgumentParser(
    prog="python -m experiments.state_ppo",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
    argument_default=argparse.SUPPRESS,
  )
  defaults = StatePPOConfig()
  for f in dataclasses.fields(StatePPOConfig):
    flag = "--" + f.name.replace("_", "-")
    d = getattr(defaults, f.name)
    if isinstance(d, bool):
      p.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction)
    elif f.name == "target_kl":
      p.add_argument(flag, dest=f.name, type=float, help="0 = no early stop")
    else:
      p.add_argument(flag, dest=f.name, type=type(d), help=f"default {d}")
  p.add_argument("--out", required=True, help="run directory (config.json, metrics.csv)")
  p.add_argument(
    "--resume",
    action="store_true",
    default=False,
    help=f"continue the run in --out from its {CHECKPOINT}, with its saved config "
    "(only --total-steps may be given, to extend it)",
  )
  given = vars(p.parse_args(argv))
  out, resume = given.pop("out"), given.pop("resume")
  try:
    if not resume:
      return StatePPOConfig(**given), out, False
    if not os.path.exists(os.path.join(out, CHECKPOINT)):
      raise ValueError(f"--resume: no {CHECKPOINT} in {out}")
    with open(os.path.join(out, "config.json")) as f:
      saved = json.load(f)["config"]
    names = {f.name for f in dataclasses.fields(StatePPOConfig)}
    cfg = StatePPOConfig(**{k: v for k, v in saved.items() if k in names})
    differ = [k for k, v in given.items() if k not in RESUME_MAY_CHANGE and v != getattr(cfg, k)]
    if differ:
      raise ValueError(
        f"--resume: {out} was run with "
        + ", ".join(f"{k}={getattr(cfg, k)!r}" for k in differ)
        + f"; only {', '.join(RESUME_MAY_CHANGE)} may change on resume"
      )
    return dataclasses.replace(cfg, **given), out, True
  except ValueError as e:
    p.error(str(e))


def main(argv=None) -> int:
  cfg, out, resume = parse_args(argv)
  # a background job of a shell starts with SIGINT ignored; Ctrl-C / kill -INT must stop it
  signal.signal(signal.SIGINT, signal.default_int_handler)

  os.makedirs(out, exist_ok=True)
  task = full_task_name(cfg.task)
  with open(os.path.join(out, "config.json"), "w") as f:
    json.dump(
      {
        "config": {
          **dataclasses.asdict(cfg),
          "algo": "state_ppo",
          "env": f"metaworld/{cfg.task.removesuffix('-v3')}",
        }
      },
      f,
      indent=1,
    )
  vec_env = NativeVecEnv
  if cfg.reward_version == "v1":
    # local: experiments.v1_reward_env builds on this module's NativeVecEnv
    from experiments.v1_reward_env import V1RewardVecEnv

    vec_env = V1RewardVecEnv
  envs = vec_env(task, cfg.num_envs, cfg.seed, cfg.episode_length, cfg.stagger_episodes)
  obs_dim, act_dim = 39, 4
  L = make_learner(cfg, obs_dim, act_dim)
  key = jax.random.PRNGKey(cfg.seed)
  key, k_init = jax.random.split(key)
  params, opt_state = L["init"](k_init)
  obs_stats, update_obs_norm = make_obs_norm(obs_dim)
  learner = {
    "params": params,
    "opt_state": opt_state,
    "norm": L["init_norm"](),
    "obs_stats": obs_stats,
    "key": key,
  }
  T, N = cfg.num_steps, cfg.num_envs
  iters = max(1, cfg.total_steps // (T * N))
  ckpt_path = os.path.join(out, CHECKPOINT)
  csv_path = os.path.join(out, "metrics.csv")
  window = SuccessWindow(cfg.success_window)
  start_it, env_steps, wall_before, kept_rows = 1, 0, 0.0, []
  if resume:
    learner, host = load_checkpoint(ckpt_path, learner)
    start_it, env_steps, wall_before = host["iteration"] + 1, host["env_steps"], host["wall_s"]
    envs.rng.bit_generator.state = host["env_rng"]
    # the worlds restart their episodes here, so the running discounted returns restart too
    learner["norm"] = learner["norm"].replace(returns=jnp.zeros_like(learner["norm"].returns))
    kept_rows = read_metrics(csv_path, host["iteration"])
    window.add_metrics_rows(kept_rows)
  obs = envs.reset()
  tracker = EpisodeTracker(cfg.num_envs, skip_first=envs.first_offset > 0)

  def prep(o):
    if cfg.obs_norm:
      learner["obs_stats"], o = update_obs_norm(learner["obs_stats"], jnp.asarray(o, jnp.float32))
    return np.asarray(o, np.float32)

  f_csv, writer = open(csv_path, "w", newline=""), None
  if kept_rows:
    writer = csv.DictWriter(f_csv, fieldnames=list(kept_rows[0]))
    writer.writeheader()
    writer.writerows(kept_rows)
    f_csv.flush()
  obs_n = prep(obs)
  t_start = time.time() - wall_before
  print(
    f"state_ppo {task}: {N} envs x {T} steps, {iters} iterations, obs {obs_dim}-D, "
    f"out {out}" + (f", resumed at iteration {start_it}" if resume else ""),
    flush=True,
  )

  def snapshot(it):
    """The state after iteration ``it`` (jax arrays are immutable: a shallow copy holds it)."""
    return (
      dict(learner),
      {
        "iteration": it,
        "env_steps": env_steps,
        "wall_s": time.time() - t_start,
        "env_rng": envs.rng.bit_generator.state,
      },
    )

  last = snapshot(start_it - 1)
  try:
    for it in range(start_it, iters + 1):
      if cfg.stop_at_success > 0 and window.reached(cfg.stop_at_success):
        break
      t0 = time.time()
      buf = {
        k: np.zeros((T, N) + s, np.float32)
        for k, s in (
          ("obs", (obs_dim,)),
          ("action", (act_dim,)),
          ("log_prob", ()),
          ("value", ()),
          ("reward", ()),
          ("done", ()),
        )
      }
      episodes, raw_sum, act_sum, fused_buf = [], 0.0, np.zeros(act_dim), []
      params = learner["params"]
      for t in range(T):
        learner["key"], k = jax.random.split(learner["key"])
        action, log_prob, value, fused = L["act"](params, jnp.asarray(obs_n), k)
        fused_buf.append(fused)
        action = np.asarray(action)
        env_action = np.clip(action, -1.0, 1.0)
        obs, reward, done, success = envs.step(env_action)
        learner["norm"], r_norm = L["normalise"](
          learner["norm"], jnp.asarray(reward, jnp.float32), jnp.asarray(done, jnp.float32)
        )
        episodes += tracker.update(reward, success, done)
        buf["obs"][t], buf["action"][t] = obs_n, action
        buf["log_prob"][t], buf["value"][t] = np.asarray(log_prob), np.asarray(value)
        buf["reward"][t], buf["done"][t] = np.asarray(r_norm), done
        raw_sum += reward.sum()
        act_sum += env_action.sum(0)
        obs_n = prep(obs)
      env_steps += T * N
      t_roll = time.time() - t0
      learner["key"], k = jax.random.split(learner["key"])
      params, learner["opt_state"], m = L["learn"](
        params,
        learner["opt_state"],
        {k_: jnp.asarray(v) for k_, v in buf.items()},
        jnp.asarray(obs_n),
        k,
      )
      extra = {}
      if cfg.heads == "fused":
        fused = jnp.stack(fused_buf)  # (T, N, latent_dim)
        # mean G(z_i, z_j) over the rollout, as ppo's fused_spread
        zbar = np.asarray(fused.reshape(-1, cfg.latent_dim).mean(0)) / cfg.fused_scale
        extra["fused_spread"] = 1.0 - float(np.sum(zbar**2))
        if cfg.standardize_fused:  # after the update, as mfsc_jax.ppo's learn
          params = L["update_head_norm"](params, fused)
      learner["params"] = params
      m = {k_: float(v) for k_, v in m.items()}
      dt = time.time() - t0
      log_std = L["log_std"](params)
      summary = summarise_episodes(episodes)
      window.add(env_steps, sum(e[1] for e in episodes), len(episodes))
      row = {
        "iteration": it,
        "env_steps": env_steps,
        "seed": cfg.seed,
        **summary,
        "step_reward": raw_sum / (T * N),
        **m,
        **extra,
        **{f"mean_action_{i}": act_sum[i] / (T * N) for i in range(act_dim)},
        **{f"std_{i}": float(np.exp(log_std[i])) for i in range(act_dim)},
        "reward_std": float(np.sqrt(learner["norm"].var)),
        "steps_per_s": T * N / dt,
        "rollout_steps_per_s": T * N / t_roll,
        "wall_s": time.time() - t_start,
        "window_success": window.rate(),
      }
      if writer is None:
        writer = csv.DictWriter(f_csv, fieldnames=list(row))
        writer.writeheader()
      writer.writerow({k_: row.get(k_, "") for k_ in writer.fieldnames})
      f_csv.flush()
      print(
        f"it {it:4d} steps {env_steps:8d} | ret {row['episode_return']:7.1f} "
        f"succ {row['success_rate']:.2f} (n={row['episodes']}) "
        f"window {row['window_success']:.2f} | ent {m['entropy']:.2f} "
        f"kl {m['approx_kl']:.4f} ep {m['epochs']:.0f} vloss {m['value_loss']:.3f} | act "
        + " ".join(f"{row[f'mean_action_{i}']:+.2f}" for i in range(act_dim))
        + f" | {row['steps_per_s']:.0f} sps",
        flush=True,
      )
      last = snapshot(it)
      if cfg.checkpoint_every and it % cfg.checkpoint_every == 0:
        save_checkpoint(ckpt_path, *last)
  except KeyboardInterrupt:
    print(
      f"interrupted at {env_steps} env steps; {csv_path} kept"
      + (f", {CHECKPOINT} at iteration {last[1]['iteration']}" if cfg.checkpoint_every else ""),
      flush=True,
    )
  finally:
    f_csv.close()
  if cfg.checkpoint_every:  # the last whole iteration's state (an interrupted one is dropped)
    save_checkpoint(ckpt_path, *last)
  if cfg.stop_at_success > 0 and window.reached(cfg.stop_at_success):
    print(
      f"stopped: success over the last {cfg.success_window:,} env steps "
      f"{window.rate():.2f} >= {cfg.stop_at_success} at {env_steps:,} env steps",
      flush=True,
    )
  return 0


if __name__ == "__main__":
  sys.exit(main())
