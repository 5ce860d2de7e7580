"""Batched, jittable Meta-World v3 envs on MuJoCo MJX (Warp backend); contract: docs/DESIGN.md.

``MetaWorldEnv(task, num_envs, ...)``: ``reset(key)`` / ``step(state, action)`` work on the whole
world batch (never vmap them). Physics = metaworld's: mocap += 0.01 * a[:3] clipped to the task's
mocap box, mocap_quat [1,0,1,0], ctrl [a3, -a3], 5 x mj_step (timestep 0.0025), then kinematics
for the observation (metaworld calls mj_forward). Reset = the settled robot state computed once
natively (model.py) + the task's placement (tasks.py); auto-reset inside ``step`` under
``lax.cond(any(done))``. Differences from metaworld: docs/METAWORLD.md.

``reward_version="v1"`` (box-close and hammer) pays Meta-World v1's reward
(``envs.metaworld.rewards_v1``) instead of v3's; success stays v3's, and v3's reward is logged
as the metric ``v3_reward``.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.core import State, buffer_metrics, clear_overflow, world_keys
from envs.metaworld import model as _model
from envs.metaworld import rewards as _rewards
from envs.metaworld import rewards_v1 as _rewards_v1
from envs.metaworld import tasks as _tasks
from envs.render.renderer import BatchRenderer

VIEWS = ("view1", "view2", "view3")
IMAGE_SIZES = (64, 128)
TASK_SAMPLING = ("mt1", "uniform")
REWARD_VERSIONS = ("v3", "v1")
_SUBSTEPS = 5  # metaworld frame_skip


class MetaWorldEnv:
  """One Meta-World task, ``num_envs`` worlds.

  Args:
    task: short name ("drawer-close") or metaworld's ("drawer-close-v3").
    num_envs: worlds B.
    image_size: 64 or 128 (H == W).
    views: camera names rendered, in order (obs["pixels"] V axis).
    episode_length: 200 (paper) or 500 (metaworld's max_path_length); any length >= 1 works.
    task_sampling: "mt1" (one of the 50 fixed MT1(task, seed) task vectors per episode,
      uniformly) or "uniform" (uniform over ``_random_reset_space`` with metaworld's rejection).
    seed: the MT1 benchmark seed of the task vectors.
    render: False -> no renderer, obs["pixels"] is an empty (B, V, 0, 0, 3) array.
    solver_iterations, ls_iterations: Newton iterations (metaworld: 50/50).
    njmax, contacts_per_world: MJX-Warp buffers, constraint rows per world and the world's share
      of the shared contact pool (``naconmax`` = this x worlds). Defaults: the task's njmax
      (tasks.py) and ``njmax // 4``, the contacts a world's rows can carry at 4 rows each
      (condim 3, pyramidal cone), so contacts alone fill the pool only where rows overflow too.
    reward_version: "v3" (metaworld 3.0.0's reward) or "v1" (Meta-World v1's, box-close and
      hammer only: v1's scale, roughly -1 before the grasp up to ~1e3 near the goal).
  """

  reset_accepts_world_keys = True  # reset((num_envs, 2) keys): worlds seeded individually
  has_success = True  # the task's own success flag (envs.core.Env)

  def __init__(
    self,
    task: str,
    num_envs: int,
    image_size: int = 64,
    views: Sequence[str] = VIEWS,
    episode_length: int = 200,
    task_sampling: str = "mt1",
    seed: int = 0,
    render: bool = True,
    solver_iterations: int = _model.DEFAULT_SOLVER_ITERATIONS,
    ls_iterations: int = _model.DEFAULT_LS_ITERATIONS,
    contacts_per_world: int | None = None,
    njmax: int | None = None,
    reward_version: str = "v3",
  ):
    spec = _tasks.spec(task)
    if reward_version not in REWARD_VERSIONS:
      raise ValueError(f"reward_version must be one of {REWARD_VERSIONS}, got {reward_version!r}")
    if reward_version == "v1" and spec.mw_name not in _rewards_v1.TASKS:
      raise ValueError(
        f"reward_version 'v1' exists for {', '.join(_rewards_v1.TASKS)} only, not {spec.mw_name}"
      )
    if int(num_envs) < 1:
      raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if image_size not in IMAGE_SIZES:
      raise ValueError(f"image_size must be one of {IMAGE_SIZES}, got {image_size}")
    views = tuple(views)
    if not views or any(v not in VIEWS for v in views) or len(set(views)) != len(views):
      raise ValueError(f"views must be distinct names from {VIEWS}, got {views}")
    if int(episode_length) < 1:
      raise ValueError(
        f"episode_length must be >= 1 (paper 200, metaworld 500), got {episode_length}"
      )
    if task_sampling not in TASK_SAMPLING:
      raise ValueError(f"task_sampling must be one of {TASK_SAMPLING}, got {task_sampling!r}")
    if int(solver_iterations) < 1 or int(ls_iterations) < 1:
      raise ValueError("solver_iterations and ls_iterations must be >= 1")

    self.task = spec.name
    self.spec = spec
    self.num_envs = int(num_envs)
    self.image_size = int(image_size)
    self.views = views
    self.frame_stack = 1
    self.episode_length = int(episode_length)
    self.action_size = 4
    self.task_sampling = task_sampling
    self.seed = int(seed)
    self.render_pixels = bool(render)
    self.njmax = int(njmax or spec.njmax)
    self.contacts_per_world = int(contacts_per_world or self.njmax // 4)

    self.model = _model.build(spec.name, solver_iterations, ls_iterations, cameras=True)
    m = self.model.mj_model
    self.mj_model = m
    self._axes = self.model.model_in_axes()
    self._rw = _rewards
    self._rw_task_name = spec.mw_name
    self._ids = self._rw.resolve_ids(self._rw_task_name, m)
    self.reward_version = reward_version
    self._v1_ids = _rewards_v1.resolve_ids(spec.mw_name, m) if reward_version == "v1" else None
    self._rand_vecs = jnp.asarray(
      _tasks.mt1_rand_vecs(spec.name, self.seed)
      if task_sampling == "mt1"
      else np.zeros((1, len(spec.rand_low))),
      jnp.float32,
    )
    self._settled_qpos = jnp.asarray(self.model.settled_qpos, jnp.float32)
    self._settled_qvel = jnp.asarray(self.model.settled_qvel, jnp.float32)
    self._settled_ctrl = jnp.asarray(self.model.settled_ctrl, jnp.float32)
    self._robot_dofs = np.arange(m.nv) < self.model.n_robot_dof
    self._renderer = None
    if self.render_pixels:
      # reset() poses cameras and lights once; a reset inside step() keeps the step's poses
      fixed = mujoco.mjtCamLight.mjCAMLIGHT_FIXED
      if any(
        m.cam_bodyid[m.camera(v).id] or m.cam_mode[m.camera(v).id] != fixed for v in views
      ) or np.any(m.light_bodyid):
        raise ValueError("metaworld env: every view camera and light must be fixed in the world")
      self._renderer = BatchRenderer(m, views, self.num_envs, self.image_size, self.image_size)

  @property
  def renderer(self):
    """The env's ``BatchRenderer`` (None with ``render=False``)."""
    return self._renderer

  # ------------------------------------------------------------------ spec
  def observation_spec(self) -> dict:
    hw = self.image_size if self.render_pixels else 0
    return {
      "pixels": ((self.num_envs, len(self.views), hw, hw, 3 * self.frame_stack), jnp.uint8),
      "state": ((self.num_envs, 39), jnp.float32),
      "proprio": ((self.num_envs, 1), jnp.float32),
    }

  # ------------------------------------------------------------------ internals
  def _make_data(self) -> mjx.Data:
    m, B = self.mj_model, self.num_envs
    return jax.vmap(
      lambda _: mjx.make_data(
        m, impl="warp", naconmax=self.contacts_per_world * B, njmax=self.njmax
      )
    )(jnp.arange(B))

  def _sample_world(self, key):
    """One world's new episode: (key, rand_vec, placement dict)."""
    key, sub = jax.random.split(key)
    if self.task_sampling == "mt1":
      rv = self._rand_vecs[jax.random.randint(sub, (), 0, self._rand_vecs.shape[0])]
    else:
      rv = _tasks.sample_uniform(self.task, sub)
    p = _tasks.placement(self.task, rv, self._settled_qpos, self.model.consts)
    return key, rv, p

  def _reset_where(self, done, d, keys, episode):
    """New episodes in worlds where ``done``; returns (data, keys, episode)."""
    B = self.num_envs
    new_keys, rv, p = jax.vmap(self._sample_world)(keys)
    w = lambda n, o: jnp.where(done.reshape((B,) + (1,) * (o.ndim - 1)), n, o)
    rob = jnp.asarray(self._robot_dofs)
    qvel = jnp.where(rob, self._settled_qvel, 0.0)  # objects at rest (docs: peg-unplug-side)
    hand = jnp.asarray(self.spec.hand_init_pos, jnp.float32)
    d = d.replace(
      qpos=w(p["qpos"], d.qpos),
      qvel=w(jnp.broadcast_to(qvel, d.qvel.shape), d.qvel),
      mocap_pos=w(jnp.broadcast_to(hand, d.mocap_pos.shape), d.mocap_pos),
      mocap_quat=w(
        jnp.broadcast_to(jnp.array([1.0, 0.0, 1.0, 0.0]), d.mocap_quat.shape), d.mocap_quat
      ),
      ctrl=w(jnp.broadcast_to(self._settled_ctrl, d.ctrl.shape), d.ctrl),
      qacc_warmstart=w(jnp.zeros_like(d.qacc_warmstart), d.qacc_warmstart),
      time=w(jnp.zeros_like(d.time), d.time),
    )
    body_pos = episode["body_pos"]
    if p["body_pos"] is not None:
      body_pos = w(p["body_pos"], body_pos)
    mxb = self.model.batched_model(body_pos)
    d = jax.vmap(mjx.kinematics, in_axes=(self._axes, 0))(mxb, d)
    if self.model.moved_body_id is not None:
      d = jax.vmap(self.model.refresh_static_geoms)(d)
    target = w(p["target_pos"], episode["target_pos"])
    init_tcp = jnp.asarray(self.model.consts["init_tcp"], jnp.float32)
    if p["obj_init_pos"] is None:  # read from the placed data (drawer handle, peg end)
      consts = jax.vmap(
        lambda dd, t: self._rw.episode_consts(
          self._rw_task_name, self._ids, dd, t, None, init_tcp=init_tcp
        )
      )(d, target)
    else:
      consts = jax.vmap(
        lambda dd, t, o: self._rw.episode_consts(
          self._rw_task_name, self._ids, dd, t, o, init_tcp=init_tcp
        )
      )(d, target, p["obj_init_pos"])
    consts = jax.tree.map(w, consts, episode["consts"]) if episode["consts"] else consts
    keys = w(new_keys, keys)
    new_episode = dict(
      body_pos=body_pos, target_pos=target, consts=consts, rand_vec=w(rv, episode["rand_vec"])
    )
    if "v1_picked" in episode:
      new_episode["v1_picked"] = episode["v1_picked"] & ~done
    return d, keys, new_episode

  def _obs(self, d, prev18, target):
    """39-D state obs per world; prev18 None -> metaworld's reset (prev = current)."""
    if prev18 is None:

      def one(dd, t):
        o = self._rw.observation(
          self._rw_task_name, self._ids, dd, jnp.zeros(18, jnp.float32), t, clip=False
        )
        return o.at[18:36].set(o[:18])

      return jax.vmap(one)(d, target)
    return jax.vmap(lambda dd, p, t: self._rw.observation(self._rw_task_name, self._ids, dd, p, t))(
      d, prev18, target
    )

  def _pixels(self, mxb, d):
    B, V = self.num_envs, len(self.views)
    if self._renderer is None:
      return d, jnp.zeros((B, V, 0, 0, 3), jnp.uint8)
    d, rgb = self._renderer.render(mxb, d, self._axes)[:2]
    return d, rgb

  def _empty_episode(self):
    B = self.num_envs
    episode = dict(
      body_pos=jnp.zeros((B, 3), jnp.float32),
      target_pos=jnp.zeros((B, 3), jnp.float32),
      consts={},
      rand_vec=jnp.zeros((B,) + self._rand_vecs.shape[1:], jnp.float32),
    )
    if self._v1_ids is not None:  # v1's pickCompleted, sticky within an episode
      episode["v1_picked"] = jnp.zeros((B,), bool)
    return episode

  def _v1_reward(self, d, action, episode):
    """v1's reward per world (B,), its terms and the new ``v1_picked`` (B,) bool."""
    mw = self._rw_task_name

    def one(dd, aa, c, picked):
      c1 = _rewards_v1.episode_consts(mw, c["target_pos"], c["obj_init_pos"], c["init_tcp"], xp=jnp)
      return _rewards_v1.reward_jax(mw, self._v1_ids, dd, aa, c1, picked)

    return jax.vmap(one)(d, action, episode["consts"], episode["v1_picked"])

  # ------------------------------------------------------------------ API
  def reset(self, key: jax.Array) -> State:
    """``key``: one PRNG key (split into the worlds' keys) or per-world keys ``(num_envs, 2)``.

    World ``b`` depends only on its own key, so ``reset(jax.random.split(key, B))`` equals
    ``reset(key)`` and a world's start does not depend on the batch it is in.
    """
    B = self.num_envs
    keys = world_keys(key, B)
    d = self._make_data()
    done = jnp.ones((B,), bool)
    d, keys, episode = self._reset_where(done, d, keys, self._empty_episode())
    mxb = self.model.batched_model(episode["body_pos"])
    # as metaworld's reset (mj_forward): kinematics alone leave fresh data's camera and light
    # poses at 0, and the first frame would be rendered from the world origin. Later resets
    # (in step) keep the poses of the step before: the rig's cameras and lights do not move.
    d = jax.vmap(mjx.forward, in_axes=(self._axes, 0))(mxb, d)
    obs_state = self._obs(d, None, episode["target_pos"]).astype(jnp.float32)
    d, pixels = self._pixels(mxb, d)
    zeros = jnp.zeros((B,), jnp.float32)
    metrics = self._metric_template(d, obs_state, episode)
    info = dict(
      success=zeros, truncation=zeros, steps=jnp.zeros((B,), jnp.int32), key=keys, episode=episode
    )
    return State(
      data=d,
      obs=dict(pixels=pixels, state=obs_state, proprio=d.ctrl[:, :1].astype(jnp.float32)),
      reward=zeros,
      done=zeros,
      info=info,
      metrics=metrics,
    )

  def _metric_template(self, d, obs, episode):
    r, rinfo = jax.vmap(
      lambda dd, o, c: self._rw.reward(
        self._rw_task_name, self._ids, dd, o, jnp.zeros(4, jnp.float32), c
      )
    )(d, obs, episode["consts"])
    template = {k: jnp.zeros_like(v, jnp.float32) for k, v in rinfo.items() if k != "success"}
    if self._v1_ids is not None:
      _, info1, _ = self._v1_reward(d, jnp.zeros((self.num_envs, 4), jnp.float32), episode)
      template.update({k: jnp.zeros_like(v) for k, v in self._v1_metrics(r, info1).items()})
    return {**template, **buffer_metrics(d)}

  @staticmethod
  def _v1_metrics(v3_reward, info1):
    """The metrics a v1-reward env adds (float32): v3's reward and v1's terms (``v1_<term>``)."""
    out = {"v3_reward": v3_reward, **{f"v1_{k}": v for k, v in info1.items()}}
    return {k: v.astype(jnp.float32) for k, v in out.items()}

  def step(self, state: State, action: jax.Array) -> State:
    B = self.num_envs
    a = jnp.clip(jnp.asarray(action, jnp.float32).reshape(B, 4), -1.0, 1.0)
    episode = state.info["episode"]
    d = clear_overflow(state.data)
    lo = jnp.asarray(self.spec.mocap_low, jnp.float32)
    hi = jnp.asarray(self.spec.mocap_high, jnp.float32)
    d = d.replace(
      mocap_pos=jnp.clip(d.mocap_pos + 0.01 * a[:, None, :3], lo, hi),
      mocap_quat=jnp.broadcast_to(jnp.array([1.0, 0.0, 1.0, 0.0]), d.mocap_quat.shape),
      ctrl=jnp.stack([a[:, 3], -a[:, 3]], axis=-1),
    )
    mxb = self.model.batched_model(episode["body_pos"])
    step = jax.vmap(mjx.step, in_axes=(self._axes, 0))
    d = jax.lax.fori_loop(0, _SUBSTEPS, lambda _, dd: step(mxb, dd), d)
    d = jax.vmap(mjx.kinematics, in_axes=(self._axes, 0))(mxb, d)
    obs = self._obs(d, state.obs["state"][:, :18], episode["target_pos"]).astype(jnp.float32)
    # Warp keeps one contact pool for all worlds, which vmap does not split: read the pads'
    # contacts (push-wall's grasp_success) per world at batch level, outside the vmap.
    touching = self._rw.touching_object_warp(self._ids, d, self._ids.main_geom)
    reward, rinfo = jax.vmap(
      lambda dd, o, aa, c, t: self._rw.reward(
        self._rw_task_name, self._ids, dd, o, aa, c, touching=t
      )
    )(d, obs, a, episode["consts"], touching)
    success = rinfo["success"].astype(jnp.float32)
    metrics = {k: v.astype(jnp.float32) for k, v in rinfo.items() if k != "success"}
    if self._v1_ids is not None:
      v3_reward = reward
      reward, info1, picked = self._v1_reward(d, a, episode)
      metrics.update(self._v1_metrics(v3_reward, info1))
      episode = {**episode, "v1_picked": picked}
    metrics.update(buffer_metrics(d))  # d: this step's physics, before any reset below
    steps = state.info["steps"] + 1
    done = steps >= self.episode_length
    keys = state.info["key"]

    def do_reset(args):
      d, keys, episode, obs = args
      d, keys, episode = self._reset_where(done, d, keys, episode)
      obs_new = self._obs(d, None, episode["target_pos"]).astype(jnp.float32)
      obs = jnp.where(done[:, None], obs_new, obs)
      return d, keys, episode, obs

    d, keys, episode, obs = jax.lax.cond(
      jnp.any(done), do_reset, lambda x: x, (d, keys, episode, obs)
    )
    steps = jnp.where(done, 0, steps)
    d, pixels = self._pixels(self.model.batched_model(episode["body_pos"]), d)
    donef = done.astype(jnp.float32)
    info = dict(
      success=success, truncation=donef, steps=steps.astype(jnp.int32), key=keys, episode=episode
    )
    return State(
      data=d,
      obs=dict(pixels=pixels, state=obs, proprio=d.ctrl[:, :1].astype(jnp.float32)),
      reward=reward.astype(jnp.float32),
      done=donef,
      info=info,
      metrics=metrics,
    )


def make(task: str, num_envs: int = 16, **options: Any) -> MetaWorldEnv:
  """``envs.make("metaworld/<task>", num_envs=..., ...)`` entry point."""
  return MetaWorldEnv(task, num_envs, **options)
