"""``toy/reach``: a cheap, pure-jnp multi-view environment for tests and CPU demos.

A point in the square [-1, 1]^2 is moved by the first two action components (scaled by
``step_size``) toward a goal. Dense reward ``-|pos - goal|``; success when the distance is
below ``success_radius``; episodes last ``episode_length`` steps (time limit only, reported as
``truncation``). Each view draws the agent and the goal as discs under a different projection
and colour scheme, so no single view is trivially the same picture as another.

It follows the batch-level contract of ``docs/DESIGN.md``: ``reset(key)``/``step(state, action)``
work on the whole world batch, auto-reset inside ``step``, uint8 pixels ``(B, V, H, W, 3·fs)``.
``reset`` also accepts per-world keys ``(num_envs, 2)`` so that worlds can be seeded
independently of the batch size (used by the seeds-in-one-program test).
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs.core import State, register, world_keys
from envs.render.image import stack_frames

# Per view: 2x2 projection of the 2-D position to image coordinates (in [-1, 1] units),
# agent colour, goal colour, background colour (RGB 0..255).
_VIEWS = {
  "view1": (((1.0, 0.0), (0.0, 1.0)), (230, 60, 40), (40, 200, 60), (20, 20, 30)),
  "view2": (((0.0, 1.0), (-1.0, 0.0)), (250, 220, 40), (60, 90, 240), (60, 30, 30)),
  "view3": (((0.7, 0.7), (-0.7, 0.7)), (240, 240, 240), (220, 40, 200), (20, 50, 40)),
}


class ToyReach:
  """Batch-level 2-D reach with multi-view pixel observations."""

  reset_accepts_world_keys = True  # reset((num_envs, 2) keys): worlds seeded individually
  renderer = None  # pixels drawn in jnp (envs.core.Env)
  has_success = True  # within success_radius of the goal

  def __init__(
    self,
    num_envs: int = 16,
    image_size: int = 32,
    views: Sequence[str] = ("view1", "view2", "view3"),
    frame_stack: int = 1,
    episode_length: int = 50,
    action_size: int = 4,
    step_size: float = 0.1,
    success_radius: float = 0.15,
    disc_radius: float = 0.18,
    render: bool = True,
  ):
    views = tuple(views)
    unknown = [v for v in views if v not in _VIEWS]
    if unknown or not views:
      raise ValueError(f"unknown views {unknown}; known: {', '.join(_VIEWS)}")
    if action_size < 2:
      raise ValueError("toy/reach needs action_size >= 2")
    self.num_envs = int(num_envs)
    self.image_size = int(image_size)
    self.views = views
    self.frame_stack = int(frame_stack)
    self.episode_length = int(episode_length)
    self.action_size = int(action_size)
    self.step_size = float(step_size)
    self.success_radius = float(success_radius)
    self.disc_radius = float(disc_radius)
    self.render_pixels = bool(render)
    proj, agent, goal, bg = zip(*(_VIEWS[v] for v in views))
    self._proj = jnp.asarray(np.array(proj, np.float32))  # (V, 2, 2)
    self._agent_rgb = jnp.asarray(np.array(agent, np.float32))  # (V, 3)
    self._goal_rgb = jnp.asarray(np.array(goal, np.float32))
    self._bg_rgb = jnp.asarray(np.array(bg, np.float32))
    c = (np.arange(self.image_size, dtype=np.float32) + 0.5) / self.image_size * 2.4 - 1.2
    self._grid = jnp.asarray(np.stack(np.meshgrid(c, -c, indexing="xy"), -1))  # (H, W, 2)

  # ---------------------------------------------------------------- contract helpers
  def observation_spec(self):
    h, v = self.image_size, len(self.views)
    return {
      "pixels": ((self.num_envs, v, h, h, 3 * self.frame_stack), jnp.uint8),
      "state": ((self.num_envs, 4), jnp.float32),
      "proprio": ((self.num_envs, 1), jnp.float32),
    }

  def render(self, pos, goal):
    """uint8 (B, V, H, W, 3): agent and goal discs under each view's projection."""
    if not self.render_pixels:
      return jnp.zeros(
        (pos.shape[0], len(self.views), self.image_size, self.image_size, 3), jnp.uint8
      )
    p = jnp.einsum("vij,bj->bvi", self._proj, pos)  # (B, V, 2)
    g = jnp.einsum("vij,bj->bvi", self._proj, goal)
    grid = self._grid[None, None]  # (1, 1, H, W, 2)
    da = jnp.sum((grid - p[:, :, None, None]) ** 2, -1)  # (B, V, H, W)
    dg = jnp.sum((grid - g[:, :, None, None]) ** 2, -1)
    r2 = self.disc_radius**2
    wa = jax.nn.sigmoid((r2 - da) * 60.0)[..., None]
    wg = jax.nn.sigmoid((r2 - dg) * 60.0)[..., None]
    img = self._bg_rgb[None, :, None, None]
    img = img * (1 - wg) + self._goal_rgb[None, :, None, None] * wg
    img = img * (1 - wa) + self._agent_rgb[None, :, None, None] * wa
    return jnp.clip(jnp.round(img), 0, 255).astype(jnp.uint8)

  def _sample(self, keys):
    def one(k):
      k1, k2 = jax.random.split(k)
      return (
        jax.random.uniform(k1, (2,), minval=-0.8, maxval=0.8),
        jax.random.uniform(k2, (2,), minval=-0.8, maxval=0.8),
      )

    return jax.vmap(one)(keys)

  def _obs(self, pos, goal, gripper, pixels):
    return {
      "pixels": pixels,
      "state": jnp.concatenate([pos, goal], -1),
      "proprio": gripper[:, None],
    }

  # ---------------------------------------------------------------- reset / step
  def reset(self, key) -> State:
    """``key``: one PRNG key, or per-world keys of shape ``(num_envs, 2)``."""
    keys = world_keys(key, self.num_envs)
    keys, sub = jax.vmap(lambda k: tuple(jax.random.split(k)))(keys)
    pos, goal = self._sample(sub)
    b = self.num_envs
    frame = self.render(pos, goal)
    pixels = jnp.tile(frame, (1, 1, 1, 1, self.frame_stack))
    zeros = jnp.zeros((b,), jnp.float32)
    info = {"truncation": zeros, "success": zeros, "steps": jnp.zeros((b,), jnp.int32), "key": keys}
    return State(
      data={"pos": pos, "goal": goal, "gripper": zeros},
      obs=self._obs(pos, goal, zeros, pixels),
      reward=zeros,
      done=zeros,
      info=info,
      metrics=self._metrics(jnp.linalg.norm(pos - goal, axis=-1)),
    )

  @staticmethod
  def _metrics(dist):
    """Logged as ``env_distance`` (rollout mean) and ``env_max_distance`` (farthest world)."""
    return {"distance": dist, "max_distance": dist}

  def step(self, state: State, action) -> State:
    action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
    pos = jnp.clip(state.data["pos"] + self.step_size * action[:, :2], -1.0, 1.0)
    goal = state.data["goal"]
    gripper = action[:, 3] if self.action_size >= 4 else jnp.zeros_like(action[:, 0])
    dist = jnp.linalg.norm(pos - goal, axis=-1)
    reward = -dist
    success = (dist < self.success_radius).astype(jnp.float32)
    steps = state.info["steps"] + 1
    done = (steps >= self.episode_length).astype(jnp.float32)
    # Auto-reset: worlds whose episode ended start a new one (new pos / goal from their key).
    keys, sub = jax.vmap(lambda k: tuple(jax.random.split(k)))(state.info["key"])
    new_pos, new_goal = self._sample(sub)
    d = done[:, None] > 0
    pos_n = jnp.where(d, new_pos, pos)
    goal_n = jnp.where(d, new_goal, goal)
    grip_n = jnp.where(done > 0, 0.0, gripper)
    frame = self.render(pos_n, goal_n)
    pixels = stack_frames(state.obs["pixels"], frame, restart=done > 0)
    info = {
      "truncation": done,
      "success": success,
      "steps": jnp.where(done > 0, 0, steps).astype(jnp.int32),
      "key": keys,
    }
    return State(
      data={"pos": pos_n, "goal": goal_n, "gripper": grip_n},
      obs=self._obs(pos_n, goal_n, grip_n, pixels),
      reward=reward,
      done=done,
      info=info,
      metrics=self._metrics(dist),
    )


register("toy/reach", lambda **options: ToyReach(**options))
