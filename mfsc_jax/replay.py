"""A device-resident replay ring of uint8 frames: each frame stored once, stacks built on read.

One ring per seed, ``E`` worlds x ``L`` slots. World ``e``'s step ``t`` (the ``t``-th batched
env step of the run, counted from 0) lives in slot ``t mod L``: the frame ``f_t`` the agent
acted on, its episode step ``k_t`` (0 for an episode's first frame), and, once the env has
stepped, the action ``a_t``, the reward ``r_t``, ``terminal_t`` (the episode ended by
termination: no bootstrap) and ``cut_t`` (it ended by the time limit: the env's auto-reset
replaced ``f_{t+1}`` by the next episode's first frame, so the transition has no next
observation and is never sampled).

An observation at ``t`` of ``V`` views of ``F`` frames reads the window of frames
``t - h .. t`` (``h = V + F - 2``), each clamped to the episode's first frame
(``max(t - o, t - k_t)``: DrQ's repeat-the-first-frame at reset). View ``v`` is frames
``v .. v + F - 1`` of the window, stacked in channels oldest first, so view ``V - 1`` is the
frame stack at ``t`` and view 0 the one at ``t - V + 1``. A frame never comes from another
world (the ring is per world) or from across an episode boundary (the clamp).

A transition at ``t`` can be sampled when ``f_{t+1}`` is stored (``t <= n - 2`` with ``n``
steps written), it is not ``cut``, and its window's oldest frame has not been overwritten
(``t - min(h, k_t) >= n - L``). Sampling is uniform over those (inverse CDF of the validity
mask, computed once per chunk of updates).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Replay:
  """One seed's ring. Leaves ``(E, L, ...)``; ``count`` () int32: batched steps written."""

  frames: jax.Array  # (E, L, H, W, 3) uint8
  ep_step: jax.Array  # (E, L) int32, k_t
  action: jax.Array  # (E, L, A) float32
  reward: jax.Array  # (E, L) float32
  terminal: jax.Array  # (E, L) float32
  cut: jax.Array  # (E, L) float32
  count: jax.Array  # () int32


class Sample(NamedTuple):
  """A sampled batch of ``N`` transitions (stacks ``(N, V, H, W, 3F)`` uint8)."""

  obs: jax.Array
  next_obs: jax.Array
  action: jax.Array  # (N, A)
  reward: jax.Array  # (N,)
  terminal: jax.Array  # (N,)
  world: jax.Array  # (N,) int32
  time: jax.Array  # (N,) int32, the step t of each transition


def init(num_envs: int, slots: int, height: int, width: int, action_size: int) -> Replay:
  e, n = num_envs, slots
  zeros = jnp.zeros((e, n), jnp.float32)
  return Replay(
    frames=jnp.zeros((e, n, height, width, 3), jnp.uint8),
    ep_step=jnp.zeros((e, n), jnp.int32),
    action=jnp.zeros((e, n, action_size), jnp.float32),
    reward=zeros,
    terminal=zeros,
    cut=zeros,
    count=jnp.zeros((), jnp.int32),
  )


def slots(r: Replay) -> int:
  return r.frames.shape[1]


def add_frame(r: Replay, frame: jax.Array, ep_step: jax.Array) -> Replay:
  """Stores step ``t = count``'s frame ``(E, H, W, 3)`` uint8 and episode step ``(E,)``."""
  j = r.count % slots(r)
  return r.replace(
    frames=r.frames.at[:, j].set(frame),
    ep_step=r.ep_step.at[:, j].set(ep_step.astype(jnp.int32)),
    count=r.count + 1,
  )


def add_step(r: Replay, action, reward, terminal, cut) -> Replay:
  """Stores what stepping from the newest frame gave: ``action (E, A)``, the rest ``(E,)``."""
  j = (r.count - 1) % slots(r)
  f32 = lambda x: jnp.asarray(x, jnp.float32)
  return r.replace(
    action=r.action.at[:, j].set(f32(action)),
    reward=r.reward.at[:, j].set(f32(reward)),
    terminal=r.terminal.at[:, j].set(f32(terminal)),
    cut=r.cut.at[:, j].set(f32(cut)),
  )


def slot_times(r: Replay) -> jax.Array:
  """``(L,)`` int32: the step ``t`` slot ``j`` holds (the latest ``t <= n - 1`` with
  ``t = j mod L``; negative where the slot was never written)."""
  n, size = r.count, slots(r)
  j = jnp.arange(size, dtype=jnp.int32)
  return (n - 1) - jnp.mod(n - 1 - j, size)


def valid(r: Replay, history: int) -> jax.Array:
  """``(E, L)`` bool: the transitions that may be sampled (module docstring)."""
  n, size = r.count, slots(r)
  t = slot_times(r)[None, :]
  oldest = t - jnp.minimum(history, r.ep_step)
  return (t >= 0) & (t <= n - 2) & (r.cut == 0) & (oldest >= jnp.maximum(0, n - size))


def window(r: Replay, world, time, ep_step, length: int) -> jax.Array:
  """Frames ``max(t - length + 1 + i, t - k)`` for ``i = 0 .. length - 1`` of each row
  (``world``, ``time``, ``ep_step`` ``(N,)``) -> ``(N, length, H, W, 3)`` uint8, oldest first.
  Times past ``t`` (``i`` with ``t - length + 1 + i > t``) are not clamped: the caller asks for
  ``t + 1`` only where it is in the episode."""
  offsets = jnp.arange(length, dtype=jnp.int32) - (length - 1)  # -(length-1) .. 0
  times = jnp.maximum(time[:, None] + offsets[None, :], (time - ep_step)[:, None])
  return r.frames[world[:, None], jnp.mod(times, slots(r))]


def stack(win: jax.Array, views: int, frame_stack: int) -> jax.Array:
  """Window ``(N, views + frame_stack - 1, H, W, 3)`` -> ``(N, views, H, W, 3 frame_stack)``:
  view ``v`` is window frames ``v .. v + frame_stack - 1``, newest last in channels."""
  n, _, h, w, c = win.shape
  idx = jnp.arange(views)[:, None] + jnp.arange(frame_stack)[None, :]  # (V, F)
  x = win[:, idx]  # (N, V, F, H, W, 3)
  return x.transpose(0, 1, 3, 4, 2, 5).reshape(n, views, h, w, frame_stack * c)


def latest_obs(r: Replay, views: int, frame_stack: int) -> jax.Array:
  """Every world's observation at its newest frame: ``(E, V, H, W, 3F)`` uint8."""
  e = r.frames.shape[0]
  t = jnp.full((e,), r.count - 1, jnp.int32)
  k = r.ep_step[:, (r.count - 1) % slots(r)]
  win = window(r, jnp.arange(e, dtype=jnp.int32), t, k, views + frame_stack - 1)
  return stack(win, views, frame_stack)


def cdf(mask: jax.Array) -> jax.Array:
  """Inverse-CDF table of a validity mask ``(E, L)``: cumulative counts ``(E * L,)`` int32."""
  return jnp.cumsum(mask.reshape(-1).astype(jnp.int32))


def sample(r: Replay, table: jax.Array, key, batch: int, views: int, frame_stack: int) -> Sample:
  """``batch`` transitions uniformly over the valid ones (``table = cdf(valid(r, h))``)."""
  size = slots(r)
  u = jax.random.randint(key, (batch,), 0, jnp.maximum(table[-1], 1))
  flat = jnp.searchsorted(table, u, side="right").astype(jnp.int32)
  flat = jnp.minimum(flat, table.shape[0] - 1)
  world, j = flat // size, flat % size
  t = slot_times(r)[j]
  k = r.ep_step[world, j]
  win = window(r, world, t + 1, k + 1, views + frame_stack)  # t - h .. t + 1
  return Sample(
    obs=stack(win[:, :-1], views, frame_stack),
    next_obs=stack(win[:, 1:], views, frame_stack),
    action=r.action[world, j],
    reward=r.reward[world, j],
    terminal=r.terminal[world, j],
    world=world,
    time=t,
  )
