"""A task-irrelevant 4th camera stream of moving natural images (MFSC's "noisy view").

The paper adds a view of DMC-GB ``video_hard`` clips; those are not available here, so the
stream pans and zooms over natural photographs that ship inside scikit-image's wheel
(``skimage.data``: astronaut, coffee, chelsea, rocket, ... -- only files in the package, no
download; see :data:`IMAGE_NAMES`).

The picture of world ``b`` at step ``t`` of its episode ``e`` is a pure function of
``(noise_seed[b], e, t)``: which photo, where the window starts, how it pans (a Lissajous path
that keeps the window inside the photo) and how it zooms (``zoom_range``, oscillating) are drawn
from ``fold_in(fold_in(key(noise_seed), e))``; the window position and zoom at step ``t`` are
closed-form in ``t``. Nothing depends on the env's physical state or actions.

:class:`NoisyView` wraps any env of the ``docs/DESIGN.md`` contract and appends the stream as
view ``V+1`` (named ``"noise"``) to ``obs["pixels"]``, frame-stacked like the other views
(channels hold frames ``t-fs+1 .. t``, the first frame repeated at an episode's start, as the
envs do). Its bookkeeping lives in ``info``: ``noise_seed`` (uint32), ``noise_episode`` and
``noise_step`` (int32), all ``(B,)``. The inner env always sees its own ``V`` views and its own
``info`` keys.

    env = NoisyView(envs.make("metaworld/drawer-close", num_envs=64))
    env.views  # ("view1", "view2", "view3", "noise")
"""

from __future__ import annotations

import functools
from typing import Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from envs.render.image import stack_frames

# Colour photographs stored in skimage/data/ inside the scikit-image wheel (checked with
# scikit-image 0.26.0: these load without pooch / network).
IMAGE_NAMES: Tuple[str, ...] = (
  "astronaut",
  "coffee",
  "chelsea",
  "rocket",
  "hubble_deep_field",
  "immunohistochemistry",
  "retina",
  "motorcycle",
)

NOISE_VIEW = "noise"
_INFO_KEYS = ("noise_seed", "noise_episode", "noise_step")


def _load(name: str) -> np.ndarray:
  # scikit-image takes about a second to import and only the noisy view's photos need it
  from skimage import data

  if name == "motorcycle":
    img = data.stereo_motorcycle()[0]
  else:
    img = getattr(data, name)()
  img = np.asarray(img)
  if img.ndim == 2:
    img = np.repeat(img[..., None], 3, -1)
  return img[..., :3].astype(np.uint8)


@functools.lru_cache(maxsize=8)
def load_image_bank(size: int = 256, names: Tuple[str, ...] = IMAGE_NAMES) -> np.ndarray:
  """uint8 ``(N, size, size, 3)``: centre square crop of each photo, resized (PIL, bilinear)."""
  out = []
  for name in names:
    img = _load(name)
    h, w = img.shape[:2]
    s = min(h, w)
    y0, x0 = (h - s) // 2, (w - s) // 2
    sq = Image.fromarray(img[y0 : y0 + s, x0 : x0 + s])
    out.append(np.asarray(sq.resize((size, size), Image.BILINEAR), np.uint8))
  return np.stack(out)


class NoiseStream:
  """Moving natural images as a pure function of ``(seed, episode, step)``.

  Args:
    image_size: output H == W.
    names: photos of the bank (:data:`IMAGE_NAMES`).
    bank_size: side of the pre-resized square photos.
    zoom_range: (min, max) magnification; 1 shows the whole photo.
    period_range: (min, max) steps of one pan oscillation (zoom oscillates at a related rate).
  """

  def __init__(
    self,
    image_size: int,
    names: Sequence[str] = IMAGE_NAMES,
    bank_size: int = 256,
    zoom_range: Tuple[float, float] = (1.2, 3.0),
    period_range: Tuple[float, float] = (60.0, 240.0),
  ):
    self.image_size = int(image_size)
    self.names = tuple(names)
    self.bank = jnp.asarray(load_image_bank(int(bank_size), self.names))  # (N, S, S, 3)
    self.zoom_range = (float(zoom_range[0]), float(zoom_range[1]))
    self.period_range = (float(period_range[0]), float(period_range[1]))

  def episode_params(self, seed: jax.Array, episode: jax.Array):
    """Per-episode motion parameters for one world (scalars in, dict of scalars out)."""
    key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(0x5EED), seed), episode)
    k_img, k_per, k_ph, k_z = jax.random.split(key, 4)
    n = self.bank.shape[0]
    lo, hi = self.period_range
    periods = jax.random.uniform(k_per, (3,), minval=lo, maxval=hi)
    return {
      "image": jax.random.randint(k_img, (), 0, n),
      "omega": 2 * jnp.pi / periods,  # (x, y, zoom)
      "phase": jax.random.uniform(k_ph, (3,), maxval=2 * jnp.pi),
      "zoom_mid": jax.random.uniform(k_z, (), minval=0.0, maxval=1.0),
    }

  def window(self, params, step):
    """Centre ``(cy, cx)`` and half-size of the view window in [0, 1] photo coordinates."""
    t = jnp.asarray(step, jnp.float32)
    zlo, zhi = self.zoom_range
    osc = 0.5 + 0.5 * jnp.sin(params["omega"] * t + params["phase"])  # (3,) in [0, 1]
    # zoom: log-uniform mix of a per-episode level and the oscillation
    u = 0.5 * params["zoom_mid"] + 0.5 * osc[2]
    zoom = jnp.exp(jnp.log(zlo) + u * (jnp.log(zhi) - jnp.log(zlo)))
    half = 0.5 / zoom
    cx = half + (1 - 2 * half) * osc[0]
    cy = half + (1 - 2 * half) * osc[1]
    return cy, cx, half

  def frame(self, seed, episode, step) -> jax.Array:
    """uint8 ``(H, W, 3)`` for one world (bilinear sample of the window)."""
    p = self.episode_params(seed, episode)
    cy, cx, half = self.window(p, step)
    size = self.bank.shape[1]
    g = (jnp.arange(self.image_size, dtype=jnp.float32) + 0.5) / self.image_size * 2 - 1
    ys = (cy + half * g) * size - 0.5
    xs = (cx + half * g) * size - 0.5
    img = self.bank[p["image"]].astype(jnp.float32)  # (S, S, 3)
    y0 = jnp.clip(jnp.floor(ys), 0, size - 2).astype(jnp.int32)
    x0 = jnp.clip(jnp.floor(xs), 0, size - 2).astype(jnp.int32)
    wy = jnp.clip(ys - y0, 0, 1)[:, None, None]
    wx = jnp.clip(xs - x0, 0, 1)[None, :, None]
    a = img[y0[:, None], x0[None, :]]
    b = img[y0[:, None], x0[None, :] + 1]
    c = img[y0[:, None] + 1, x0[None, :]]
    d = img[y0[:, None] + 1, x0[None, :] + 1]
    out = (a * (1 - wx) + b * wx) * (1 - wy) + (c * (1 - wx) + d * wx) * wy
    return jnp.clip(jnp.round(out), 0, 255).astype(jnp.uint8)

  def frames(self, seed, episode, step, frame_stack: int = 1) -> jax.Array:
    """uint8 ``(B, H, W, 3 * frame_stack)``: frames ``step-fs+1 .. step`` (clamped at 0)."""
    seed = jnp.asarray(seed, jnp.uint32)
    episode = jnp.asarray(episode, jnp.int32)
    step = jnp.asarray(step, jnp.int32)
    per = []
    for k in range(frame_stack - 1, -1, -1):  # oldest first, newest last
      per.append(jax.vmap(self.frame)(seed, episode, jnp.maximum(step - k, 0)))
    return jnp.concatenate(per, axis=-1)


def world_seeds(key, num_envs: int) -> jax.Array:
  """uint32 ``(num_envs,)`` noise seeds from one key or per-world keys ``(num_envs, 2)``."""
  key = jnp.asarray(key)
  keys = key if key.ndim == 2 else jax.random.split(key, num_envs)
  return jax.vmap(lambda k: jax.random.bits(jax.random.fold_in(k, 0x4E01), (), jnp.uint32))(keys)


class NoisyView:
  """Wraps an env: ``obs["pixels"]`` gains a last view of moving natural images.

  Same contract as the wrapped env (docs/DESIGN.md); ``views`` = ``env.views + (name,)``.
  ``reset(key)`` accepts what the inner env accepts; the noise seeds are derived from ``key``
  (per-world keys give per-world seeds that do not depend on the batch size).
  """

  def __init__(self, env, name: str = NOISE_VIEW, **stream_options):
    if name in env.views:
      raise ValueError(f"view name {name!r} already used by the env ({env.views})")
    self.env = env
    self.name = name
    self.num_envs = env.num_envs
    self.action_size = env.action_size
    self.image_size = env.image_size
    self.frame_stack = getattr(env, "frame_stack", 1)
    self.episode_length = env.episode_length
    self.views = tuple(env.views) + (name,)
    self.task_views = tuple(env.views)
    self.reset_accepts_world_keys = env.reset_accepts_world_keys
    self.stream = NoiseStream(self.image_size, **stream_options)

  def __getattr__(self, item):  # renderer, has_success, task, spec, ... of the inner env
    if item == "env":
      raise AttributeError(item)
    return getattr(self.env, item)

  def observation_spec(self):
    spec = dict(self.env.observation_spec())
    (shape, dtype) = spec["pixels"]
    spec["pixels"] = (shape[:1] + (shape[1] + 1,) + tuple(shape[2:]), dtype)
    return spec

  def _append(self, state, seed, episode, step, noise):
    """``noise``: uint8 (B, H, W, C) frame stack of the noise view."""
    pixels = jnp.concatenate([state.obs["pixels"], noise[:, None]], axis=1)
    info = {**state.info, "noise_seed": seed, "noise_episode": episode, "noise_step": step}
    return state.replace(obs={**state.obs, "pixels": pixels}, info=info)

  def _inner(self, state):
    obs = {**state.obs, "pixels": state.obs["pixels"][:, :-1]}
    info = {k: v for k, v in state.info.items() if k not in _INFO_KEYS}
    return state.replace(obs=obs, info=info)

  def reset(self, key):
    state = self.env.reset(key)
    b = self.num_envs
    seed = world_seeds(key, b)
    zeros = jnp.zeros((b,), jnp.int32)
    return self._append(
      state, seed, zeros, zeros, self.stream.frames(seed, zeros, zeros, self.frame_stack)
    )

  def step(self, state, action):
    new = self.env.step(self._inner(state), action)
    done = new.done > 0
    seed = state.info["noise_seed"]
    episode = jnp.where(done, state.info["noise_episode"] + 1, state.info["noise_episode"]).astype(
      jnp.int32
    )
    step = jnp.where(done, 0, state.info["noise_step"] + 1).astype(jnp.int32)
    # Only the newest frame is drawn; the older ones are the previous stack's (the stream is a
    # pure function of (seed, episode, step), so this equals stream.frames(..., frame_stack)).
    frame = self.stream.frames(seed, episode, step)  # (B, H, W, 3)
    noise = stack_frames(state.obs["pixels"][:, -1], frame, restart=done)
    return self._append(new, seed, episode, step, noise)


def wrap(env, noisy_view: bool = True, **options):
  """``NoisyView(env)`` if ``noisy_view`` else ``env`` (for ``--noisy-view`` flags)."""
  return NoisyView(env, **options) if noisy_view else env
