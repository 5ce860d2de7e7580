"""Batch-level DMC env on MJX-Warp: Playground's port of one task, our camera render and stepping.

``DMCEnv(task, num_envs, ...)``: ``reset(key)`` / ``step(state, action)`` act on the whole world
batch (never vmap them; envs.core.Env). One env step = ``action_repeat`` control steps of the
suite with the same action; each control step = ``n_substeps`` physics steps of the Playground
model followed by ``mjx.forward``, and its reward is the Playground port's reward of that
forwarded state (as dm_control reads its reward after ``mj_step1``, on quantities in sync with
qpos/qvel). The env step's reward is the sum over its control steps (DrQ's ActionRepeatWrapper).
An episode is ``time_limit`` control steps (1000: dm_control's time limit divided by its control
timestep), so ``episode_length = time_limit / action_repeat`` env steps; it ends as a truncation,
or as a termination where the physics is no longer finite.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.core import State, buffer_metrics, clear_overflow, world_keys
from envs.dmc import tasks as _tasks
from envs.render.image import stack_frames
from envs.render.renderer import BatchRenderer

TIME_LIMIT = 1000  # control steps per episode in every task of the suite used here
N_STARTS = 8192  # size of the native table of collision-free starts (finger, ball_in_cup)
# fields a new episode replaces in the ended worlds' data; mjx.forward recomputes the rest
_RESET_FIELDS = ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "qacc_warmstart", "time")


class DMCEnv:
  """One DMC task, ``num_envs`` worlds, pixels from camera 0 (the pixel benchmarks' camera).

  Args:
    task: registry name after ``dmc/`` (``"cheetah-run"``; see ``envs.dmc.TASKS``).
    num_envs: worlds B.
    image_size: H == W of the rendered frame (84 in DrQ / CURL).
    frame_stack: frames packed in channels (C = 3 x frame_stack, newest last); 1 leaves stacking
      to the learner (a replay buffer stores each frame once).
    action_repeat: control steps per env step; None: the task's benchmark value.
    time_limit: control steps per episode (1000); must be a multiple of ``action_repeat``.
    render: False skips the renderer (``obs["pixels"]`` is then (B, 1, 0, 0, 3)).
    contacts_per_world, njmax: MJX-Warp buffer sizes (default: the task table's).
  """

  reset_accepts_world_keys = True  # reset((num_envs, 2) keys): worlds seeded individually
  has_success = False  # the suite's tasks have no success criterion (envs.core.Env)

  def __init__(
    self,
    task: str,
    num_envs: int = 16,
    image_size: int = 84,
    frame_stack: int = 1,
    action_repeat: int | None = None,
    time_limit: int = TIME_LIMIT,
    render: bool = True,
    contacts_per_world: int | None = None,
    njmax: int | None = None,
  ):
    t = _tasks.task(task)
    action_repeat = t.action_repeat if action_repeat is None else action_repeat
    contacts_per_world = t.contacts_per_world if contacts_per_world is None else contacts_per_world
    njmax = t.njmax if njmax is None else njmax
    for name, val, lo in (
      ("num_envs", num_envs, 1),
      ("image_size", image_size, 8),
      ("frame_stack", frame_stack, 1),
      ("action_repeat", action_repeat, 1),
      ("time_limit", time_limit, 1),
      ("contacts_per_world", contacts_per_world, 0),
      ("njmax", njmax, 0),
    ):
      if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {val!r}")
    if time_limit % action_repeat:
      raise ValueError(
        f"time_limit ({time_limit}) must be a multiple of action_repeat ({action_repeat})"
      )
    if not isinstance(render, (bool, np.bool_)):
      raise ValueError(f"render must be True or False, got {render!r}")

    self.task = t.name
    self.spec = t
    self.num_envs = int(num_envs)
    self.image_size = int(image_size)
    self.frame_stack = int(frame_stack)
    self.action_repeat = int(action_repeat)
    self.time_limit = int(time_limit)
    self.episode_length = self.time_limit // self.action_repeat
    self.render_pixels = bool(render)
    self.contacts_per_world = int(contacts_per_world)
    self.njmax = int(njmax)

    self.playground = _tasks.load_playground(t, self.num_envs, self.contacts_per_world, self.njmax)
    pg = self.playground
    self.mj_model = pg.mj_model
    self.mx = pg.mjx_model
    m = self.mj_model
    self.n_substeps = int(pg.n_substeps)
    self.control_dt = float(pg.dt)
    self.action_size = int(m.nu)
    self.views = (m.camera(0).name,)
    self._starts = None
    if t.collision_free_start:
      self._starts = jnp.asarray(_tasks.collision_free_starts(t, m, N_STARTS))
    if t.domain == "walker":
      self._torso = m.body("torso").id
    host = mjx.put_data(m, mujoco.MjData(m), impl="jax")
    self._state_size = int(jax.eval_shape(self._state_obs_one, host).shape[0])
    self.renderer = None
    if self.render_pixels:
      self.renderer = BatchRenderer(m, self.views, self.num_envs, self.image_size, self.image_size)

  # ------------------------------------------------------------------ spec
  def observation_spec(self) -> dict:
    b, hw = self.num_envs, self.image_size if self.render_pixels else 0
    return {
      "pixels": ((b, 1, hw, hw, 3 * self.frame_stack), jnp.uint8),
      "state": ((b, self._state_size), jnp.float32),
      "proprio": ((b, 0), jnp.float32),
    }

  # ------------------------------------------------------------------ task functions
  def _state_obs_one(self, d) -> jax.Array:
    """The suite's state observation of one world, flattened in dm_control's key order."""
    if self.spec.domain == "walker":
      # orientations, height, velocity; Playground's port reads the torso's upright (xmat zz)
      # where dm_control's height is the torso's z
      return jnp.concatenate(
        [d.xmat[1:, 0, jnp.array([0, 2])].ravel(), d.xpos[self._torso, 2:3], d.qvel]
      )
    return self.playground._get_obs(d, {})

  def state_obs(self, data) -> jax.Array:
    """float32 (B, S): the suite's flattened state observation of every world."""
    return jax.vmap(self._state_obs_one)(data).astype(jnp.float32)

  def reward(self, data, action):
    """``(reward (B,), components {name: (B,)})``: the task's reward of one control step on
    forwarded data (kinematics and sensors in sync with qpos/qvel), action (B, A)."""

    def one(d, a):
      parts = {}
      r = self.playground._get_reward(d, a, {}, parts)
      return jnp.asarray(r, jnp.float32), parts

    r, parts = jax.vmap(one)(data, action)
    return r, {k.split("/")[-1]: v.astype(jnp.float32) for k, v in parts.items()}

  # ------------------------------------------------------------------ internals
  def _forward(self, d):
    return jax.vmap(mjx.forward, in_axes=(None, 0))(self.mx, d)

  def _new_episodes(self, keys):
    """Fresh data of a new episode in every world: ``(keys, data)``."""
    keys, sub, pick = jax.vmap(lambda k: tuple(jax.random.split(k, 3)))(keys)
    d = jax.vmap(self.playground.reset)(sub).data
    if self._starts is not None:
      idx = jax.vmap(lambda k: jax.random.randint(k, (), 0, self._starts.shape[0]))(pick)
      d = d.replace(qpos=self._starts[idx], qvel=jnp.zeros_like(d.qvel))
      d = self._forward(d)
    return keys, d

  def _pixels(self, d):
    if self.renderer is None:
      return d, jnp.zeros((self.num_envs, 1, 0, 0, 3), jnp.uint8)
    return self.renderer.render(self.mx, d)

  def _obs(self, d, pixels):
    return {
      "pixels": pixels,
      "state": self.state_obs(d),
      "proprio": jnp.zeros((self.num_envs, 0), jnp.float32),
    }

  def _zero_metrics(self, d):
    zeros = jnp.zeros((self.num_envs, self.action_size), jnp.float32)
    _, parts = self.reward(d, zeros)
    return {**{k: jnp.zeros_like(v) for k, v in parts.items()}, **buffer_metrics(d)}

  # ------------------------------------------------------------------ API
  def reset(self, key: jax.Array) -> State:
    """``key``: one PRNG key (split into the worlds' keys) or per-world keys ``(num_envs, 2)``;
    world ``b``'s episode depends only on its own key."""
    b = self.num_envs
    keys, d = self._new_episodes(world_keys(key, b))
    d, frame = self._pixels(d)
    zeros = jnp.zeros((b,), jnp.float32)
    info = {
      "truncation": zeros,
      "termination": zeros,
      "success": zeros,
      "steps": jnp.zeros((b,), jnp.int32),
      "key": keys,
    }
    pixels = jnp.tile(frame, (1, 1, 1, 1, self.frame_stack))
    return State(
      data=d,
      obs=self._obs(d, pixels),
      reward=zeros,
      done=zeros,
      info=info,
      metrics=self._zero_metrics(d),
    )

  def step(self, state: State, action: jax.Array) -> State:
    b = self.num_envs
    a = jnp.clip(jnp.asarray(action, jnp.float32).reshape(b, self.action_size), -1.0, 1.0)
    physics_step = jax.vmap(mjx.step, in_axes=(None, 0))

    def control_step(_, carry):
      d, total = carry
      d = jax.lax.fori_loop(0, self.n_substeps, lambda _, x: physics_step(self.mx, x), d)
      d = self._forward(d)
      return d, total + self.reward(d, a)[0]

    d = clear_overflow(state.data).replace(ctrl=a)
    d, reward = jax.lax.fori_loop(
      0, self.action_repeat, control_step, (d, jnp.zeros((b,), jnp.float32))
    )
    _, parts = self.reward(d, a)  # components of the last control step
    metrics = {**parts, **buffer_metrics(d)}
    finite = jnp.all(jnp.isfinite(d.qpos), -1) & jnp.all(jnp.isfinite(d.qvel), -1)
    reward = jnp.where(finite, reward, 0.0)
    steps = state.info["steps"] + 1
    terminated = ~finite
    truncated = (steps >= self.episode_length) & finite
    done = terminated | truncated
    obs_state = self.state_obs(d)

    def new_episodes(args):
      d, keys, obs_state = args
      new_keys, fresh = self._new_episodes(keys)
      w = lambda n, o: jnp.where(done.reshape((b,) + (1,) * (o.ndim - 1)), n, o)
      d = d.replace(**{f: w(getattr(fresh, f), getattr(d, f)) for f in _RESET_FIELDS})
      d = self._forward(d)
      return d, w(new_keys, keys), w(self.state_obs(d), obs_state)

    d, keys, obs_state = jax.lax.cond(
      jnp.any(done), new_episodes, lambda x: x, (d, state.info["key"], obs_state)
    )
    d, frame = self._pixels(d)
    pixels = stack_frames(state.obs["pixels"], frame, restart=done)
    f = lambda x: x.astype(jnp.float32)
    info = {
      "truncation": f(truncated),
      "termination": f(terminated),
      "success": jnp.zeros((b,), jnp.float32),
      "steps": jnp.where(done, 0, steps).astype(jnp.int32),
      "key": keys,
    }
    obs = {
      "pixels": pixels,
      "state": obs_state,
      "proprio": jnp.zeros((b, 0), jnp.float32),
    }
    return State(data=d, obs=obs, reward=reward, done=f(done), info=info, metrics=metrics)
