"""Stable-Baselines3's PPO on native Meta-World v3 state: the reproduction protocol's check of
whether a task no state-PPO shape of ours learns is learnable by a PPO no one here wrote.

  python -m experiments.sb3_ppo --task hammer --out runs/sb3/hammer.seed0

Needs the optional ``check`` extra (``pip install -e '.[check]'``: torch, stable-baselines3).
Settings (docs/REPRODUCTION.md, the Keypoint3D PPO setting the paper used): 16 envs x 400 steps
per update, minibatch 64, 8 epochs, target KL 0.12 (SB3 stops an update's epochs once a
minibatch's KL exceeds 1.5 x target), lr 2e-4, clip 0.2, gamma 0.99, GAE lambda 0.95, value
coefficient 0.5, entropy 0, gradient clip 0.5, 2 x 256 tanh actor and critic (separate), and
SB3's VecNormalize for observations (running mean / std, clip 10) and rewards (divided by the
running std of the discounted return, clip 10: Keypoint3D's normalisation). The envs are
metaworld's MT1 envs of one task, a uniformly random one of the 50 task configurations per
episode, 200-step episodes that end as terminal (the paper's time limit; SB3 does not bootstrap
them), stepped in this process (one CPU core; torch limited to one thread).

Writes ``--out/config.json`` (``{"config": {"algo": "sb3_ppo", "env": "metaworld/<task>", ...}}``)
and ``metrics.csv``, one row per update (``iteration, env_steps, seed, episodes, success_rate,
episode_return, window_success, steps_per_s, wall_s``), the columns the reproduction report and
``experiments.calibration`` read: success is metaworld's ``info["success"]`` at any step of the
episode, window_success the success rate over the episodes that ended in the last 200k env steps.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import shutil
import sys
import time

import gymnasium as gym
import numpy as np

from envs.metaworld import native as metaworld_native  # patches metaworld for mujoco 3.17 on import
from experiments import calibration, state_ppo


@dataclasses.dataclass(frozen=True)
class SB3Config:
  task: str = "hammer"
  seed: int = 0
  num_envs: int = 16
  num_steps: int = 400
  minibatch_size: int = 64
  epochs: int = 8
  target_kl: float = 0.12
  lr: float = 2e-4
  clip_eps: float = 0.2
  gamma: float = 0.99
  gae_lambda: float = 0.95
  vf_coef: float = 0.5
  ent_coef: float = 0.0
  max_grad_norm: float = 0.5
  hidden: int = 256
  episode_length: int = 200
  total_steps: int = 4_000_000
  success_window: int = 200_000
  # save the model, its optimiser and VecNormalize's statistics into ``checkpoint/`` every this
  # many updates (0 = never; 25 updates of the paper's 16 x 400 shape = 160k env steps, ~20 min on
  # one loaded core); ``--resume`` continues from there
  checkpoint_every: int = 25


CHECKPOINT = "checkpoint"
METRICS_FIELDS = [
  "iteration",
  "env_steps",
  "seed",
  "episodes",
  "success_rate",
  "episode_return",
  "window_success",
  "steps_per_s",
  "wall_s",
]


def save_checkpoint(out: str, model, venv, iteration: int, wall_s: float) -> None:
  """``out/checkpoint/``: model.zip (params + optimiser), vecnormalize.pkl, state.json
  (iteration, env_steps, wall_s), written beside and swapped in, so an interrupted write leaves
  the previous checkpoint whole."""
  final, tmp, old = (os.path.join(out, CHECKPOINT + sfx) for sfx in ("", ".tmp", ".old"))
  shutil.rmtree(tmp, ignore_errors=True)
  os.makedirs(tmp)
  model.save(os.path.join(tmp, "model.zip"))
  venv.save(os.path.join(tmp, "vecnormalize.pkl"))
  with open(os.path.join(tmp, "state.json"), "w") as f:
    json.dump({"iteration": iteration, "env_steps": int(model.num_timesteps), "wall_s": wall_s}, f)
  shutil.rmtree(old, ignore_errors=True)
  if os.path.exists(final):
    os.rename(final, old)
  os.rename(tmp, final)
  shutil.rmtree(old, ignore_errors=True)


def checkpoint_dir(out: str):
  """The whole checkpoint directory of ``out`` (the previous one if a swap was cut short)."""
  for sfx in ("", ".old"):
    d = os.path.join(out, CHECKPOINT + sfx)
    if os.path.exists(os.path.join(d, "state.json")):
      return d
  return None


def make_env_class():
  class MT1Env(gym.Env):
    """One metaworld v3 env of ``task``: each episode a random MT1 task configuration, ending
    (terminated) after ``episode_length`` steps; ``info["success"]`` as metaworld reports it."""

    def __init__(self, task: str, seed: int, index: int, episode_length: int):
      name = state_ppo.full_task_name(task)
      self.mt1 = metaworld_native._mt1(name, seed)
      self.env = self.mt1.train_classes[name]()
      self.env.seed(seed * 1000 + index)
      self.rng = np.random.default_rng([seed, index])
      self.episode_length = episode_length
      self.observation_space = gym.spaces.Box(-np.inf, np.inf, (39,), np.float64)
      self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
      self.t = 0

    def reset(self, *, seed=None, options=None):
      task = self.mt1.train_tasks[int(self.rng.integers(len(self.mt1.train_tasks)))]
      self.env.set_task(task)
      self.t = 0
      obs, _ = self.env.reset()
      return np.asarray(obs, np.float64), {}

    def step(self, action):
      obs, reward, _, _, info = self.env.step(np.clip(action, -1.0, 1.0).astype(np.float64))
      self.t += 1
      return (
        np.asarray(obs, np.float64),
        float(reward),
        self.t >= self.episode_length,
        False,
        {"success": float(info.get("success", 0.0))},
      )

  return MT1Env


def train(cfg: SB3Config, out: str, resume: bool = False) -> int:
  # torch and stable-baselines3 are the optional [check] extra: imported only when this check runs
  import torch
  from stable_baselines3 import PPO
  from stable_baselines3.common.callbacks import BaseCallback
  from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

  torch.set_num_threads(1)
  os.makedirs(out, exist_ok=True)
  env_cls = make_env_class()
  venv = DummyVecEnv(
    [lambda i=i: env_cls(cfg.task, cfg.seed, i, cfg.episode_length) for i in range(cfg.num_envs)]
  )
  window = state_ppo.SuccessWindow(cfg.success_window)
  csv_path = os.path.join(out, "metrics.csv")
  start_iteration, wall_before, rows = 0, 0.0, []
  if resume:
    ckpt = checkpoint_dir(out)
    with open(os.path.join(ckpt, "state.json")) as f:
      state = json.load(f)
    start_iteration, wall_before = state["iteration"], state["wall_s"]
    venv = VecNormalize.load(os.path.join(ckpt, "vecnormalize.pkl"), venv)
    model = PPO.load(os.path.join(ckpt, "model.zip"), env=venv, device="cpu")
    # the rows up to the checkpoint; the window is rebuilt from them
    rows = state_ppo.read_metrics(csv_path, start_iteration)
    window.add_metrics_rows(rows)
    print(
      f"resumed {out} at update {start_iteration}, {model.num_timesteps:,} env steps", flush=True
    )
  else:
    with open(os.path.join(out, "config.json"), "w") as f:
      json.dump(
        {"config": {**dataclasses.asdict(cfg), "algo": "sb3_ppo", "env": f"metaworld/{cfg.task}"}},
        f,
        indent=1,
      )
    venv = VecNormalize(
      venv, norm_obs=True, norm_reward=True, clip_obs=10.0, clip_reward=10.0, gamma=cfg.gamma
    )
    model = PPO(
      "MlpPolicy",
      venv,
      learning_rate=cfg.lr,
      n_steps=cfg.num_steps,
      batch_size=cfg.minibatch_size,
      n_epochs=cfg.epochs,
      gamma=cfg.gamma,
      gae_lambda=cfg.gae_lambda,
      clip_range=cfg.clip_eps,
      ent_coef=cfg.ent_coef,
      vf_coef=cfg.vf_coef,
      max_grad_norm=cfg.max_grad_norm,
      target_kl=cfg.target_kl,
      policy_kwargs={
        "net_arch": {"pi": [cfg.hidden] * 2, "vf": [cfg.hidden] * 2},
        "activation_fn": torch.nn.Tanh,
      },
      seed=cfg.seed,
      device="cpu",
      verbose=0,
    )
  f_csv = open(csv_path, "w", newline="")
  writer = csv.DictWriter(f_csv, fieldnames=METRICS_FIELDS)
  writer.writeheader()
  writer.writerows(rows)
  f_csv.flush()
  t_start = time.time() - wall_before

  class Log(BaseCallback):
    """Per update: the episodes that ended during its rollout, from the raw (unnormalised)
    rewards VecNormalize keeps; the checkpoint at the start of a rollout (after the previous
    update), so a resumed run repeats no update and no logged rollout."""

    def _on_training_start(self):
      self.ret = np.zeros(cfg.num_envs)
      self.succ = np.zeros(cfg.num_envs, bool)
      self.episodes, self.t0, self.iteration = [], time.time(), start_iteration
      self.saved = start_iteration

    def _on_rollout_start(self):
      if (
        cfg.checkpoint_every
        and self.iteration != self.saved
        and self.iteration % cfg.checkpoint_every == 0
      ):
        save_checkpoint(out, self.model, self.training_env, self.iteration, time.time() - t_start)
        self.saved = self.iteration
      self.t0 = time.time()

    def _on_step(self):
      raw = self.training_env.get_original_reward()
      self.ret += raw
      self.succ |= np.array([i["success"] > 0 for i in self.locals["infos"]])
      for k in np.flatnonzero(self.locals["dones"]):
        self.episodes.append((self.ret[k], float(self.succ[k])))
        self.ret[k], self.succ[k] = 0.0, False
      return True

    def _on_rollout_end(self):
      self.iteration += 1
      n = len(self.episodes)
      success = float(np.mean([e[1] for e in self.episodes])) if n else float("nan")
      ret = float(np.mean([e[0] for e in self.episodes])) if n else float("nan")
      window.add(self.num_timesteps, sum(e[1] for e in self.episodes), n)
      writer.writerow(
        {
          "iteration": self.iteration,
          "env_steps": self.num_timesteps,
          "seed": cfg.seed,
          "episodes": n,
          "success_rate": success,
          "episode_return": ret,
          "window_success": window.rate(),
          "steps_per_s": cfg.num_envs * cfg.num_steps / (time.time() - self.t0),
          "wall_s": time.time() - t_start,
        }
      )
      f_csv.flush()
      print(
        f"update {self.iteration:4d} steps {self.num_timesteps:8d} | episodes {n} "
        f"return {ret:7.1f} success {success:.2f} window {window.rate():.2f}",
        flush=True,
      )
      self.episodes = []

  try:
    model.learn(
      total_timesteps=cfg.total_steps - model.num_timesteps,
      callback=Log(),
      reset_num_timesteps=not resume,
    )
    if cfg.checkpoint_every:
      save_checkpoint(
        out, model, venv, cfg.total_steps // (cfg.num_envs * cfg.num_steps), time.time() - t_start
      )
  except KeyboardInterrupt:
    print(
      "interrupted; metrics.csv kept"
      + (", --resume continues from the last checkpoint" if cfg.checkpoint_every else ""),
      flush=True,
    )
    return 130
  finally:
    f_csv.close()
  return 0


def main(argv=None) -> int:
  p = argparse.ArgumentParser(
    prog="python -m experiments.sb3_ppo", description=__doc__.split("\n\n")[0]
  )
  for f in dataclasses.fields(SB3Config):
    p.add_argument(
      "--" + f.name.replace("_", "-"),
      dest=f.name,
      type=type(f.default),
      default=f.default,
      help=f"default {f.default}",
    )
  p.add_argument("--out", required=True, help="run directory (config.json, metrics.csv)")
  p.add_argument(
    "--resume",
    action="store_true",
    help="continue the run in --out from its checkpoint, with its saved config",
  )
  a = vars(p.parse_args(argv))
  out, resume = a.pop("out"), a.pop("resume")
  cfg = SB3Config(**a)
  if resume:
    if checkpoint_dir(out) is None:
      p.error(f"--resume: no {CHECKPOINT}/ in {out}")
    with open(os.path.join(out, "config.json")) as f:
      saved = json.load(f)["config"]
    names = {f.name for f in dataclasses.fields(SB3Config)}
    cfg = SB3Config(**{k: v for k, v in saved.items() if k in names})
  if cfg.task not in state_ppo_tasks():
    p.error(f"unknown task {cfg.task!r}; valid: {', '.join(state_ppo_tasks())}")
  for name in ("num_envs", "num_steps", "minibatch_size", "epochs", "total_steps"):
    if getattr(cfg, name) < 1:
      p.error(f"{name} must be >= 1, got {getattr(cfg, name)}")
  try:
    import stable_baselines3  # noqa: F401
  except ImportError:
    p.error("stable-baselines3 is not installed: pip install -e '.[check]'")
  return train(cfg, out, resume)


def state_ppo_tasks():
  return calibration.TASKS


if __name__ == "__main__":
  sys.exit(main())
