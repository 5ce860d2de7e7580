"""State-PPO envs with Meta-World v1's reward (hammer, box-close) on native metaworld v3.

``V1RewardVecEnv`` is ``experiments.state_ppo.NativeVecEnv`` with every slot's env wrapped in
:class:`V1RewardEnv`: ``step`` returns the same ``(obs (N, 39), reward (N,), done (N,),
success (N,))`` with ``reward`` = v1's reward of ``envs.metaworld.rewards_v1`` (v1's scale:
about -1 before a grasp, up to ~1e3 near the goal, not v3's 0..10) and ``success`` still
metaworld v3's ``info["success"]`` (the protocol's measure, comparable with v3 runs). After each
step ``v1_success (N,)`` (v1's own success: hammer screwDist <= 0.05 m, box-close placingDist
<= 0.08 m) and ``v3_reward (N,)`` hold the extras, of the step's state before any auto-reset.

``experiments.state_ppo --reward-version v1`` trains on it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from envs.metaworld import rewards_v1
from experiments.state_ppo import NativeVecEnv


class V1RewardEnv:
  """One native metaworld v3 env whose ``step`` reward is v1's (everything else delegated).

  ``step(action) -> (obs, v1 reward, terminated, truncated, info)``: ``info`` is metaworld's
  (v3 ``success`` kept) plus ``v3_reward`` and the v1 terms of ``rewards_v1.INFO_KEYS``
  (``success_v1`` ...), also kept in ``last_info`` until the next step.
  """

  def __init__(self, env, task: str):
    self.env = env
    self.tracker = rewards_v1.NativeV1Reward(task)
    self.last_info: dict[str, Any] = {}

  def __getattr__(self, name):
    return getattr(self.env, name)

  def reset(self, *args, **kwargs):
    out = self.env.reset(*args, **kwargs)
    self.tracker.reset(self.env)
    return out

  def step(self, action):
    obs, r3, term, trunc, info = self.env.step(action)
    r1, info1 = self.tracker.step(self.env, action)
    self.last_info = {**info, "v3_reward": float(r3), **info1}
    return obs, r1, term, trunc, self.last_info


class V1RewardVecEnv(NativeVecEnv):
  """``NativeVecEnv`` (same arguments) with v1's reward; see the module docstring."""

  def __init__(
    self, task: str, num_envs: int, seed: int = 0, episode_length: int = 200, stagger: bool = False
  ):
    rewards_v1.full_name(task)  # ValueError for a task without a v1 reward here
    super().__init__(task, num_envs, seed, episode_length, stagger)
    self.envs = [V1RewardEnv(e, self.task) for e in self.envs]
    self.v1_success = np.zeros(num_envs, np.float64)
    self.v3_reward = np.zeros(num_envs, np.float64)

  def step(self, action: np.ndarray):
    out = super().step(action)
    self.v1_success = np.array([e.last_info["success_v1"] for e in self.envs], np.float64)
    self.v3_reward = np.array([e.last_info["v3_reward"] for e in self.envs], np.float64)
    return out
