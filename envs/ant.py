"""``ant`` / ``ant-nocolor``: PyBullet-style Ant locomotion on MJX (Warp), three tracking views.

The paper's Ant is PyBullet's ``AntBulletEnv``. This module rebuilds it on MuJoCo MJX's Warp
backend (physics and the batch renderer inside ``jit``), following ``docs/DESIGN.md``'s
batch-level contract: ``reset(key)`` / ``step(state, action)`` act on the whole world batch,
auto-reset happens inside ``step``. ``docs/ANT.md`` lists every modelling choice.

Model (PyBullet ``pybullet_data/mjcf/ant.xml`` proportions): torso sphere r = 0.25, four legs of
three capsules (r = 0.08) of lengths 0.28 / 0.28 / 0.57 m along the diagonals; hips +-40 deg,
ankles 30..100 deg; gear 150, ctrl in [-1, 1]; friction 1.5; density 5. Every link collides with
the floor (not with each other), as in PyBullet (brax's ant.xml lets only foot spheres touch).
Control step 16.5 ms = 4 substeps of 4.125 ms (PyBullet: frame_skip 4 x 0.0165/4).

Reward (PyBullet's WalkerBase, per step):
  alive          +1 if torso z > 0.26 else -1 (and the episode terminates)
  progress       potential(t) - potential(t-1), potential = -|target - torso_xy| / dt,
                 target = (1000, 0), dt = 0.0165
  electricity    -2.0 * mean_j |a_j * joint_speed_j|   (joint_speed = 0.1 * rad/s, as PyBullet)
  stall_torque   -0.1 * mean_j a_j^2
  joints_at_limit -0.1 * #{j : |normalised joint position_j| > 0.99}
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.core import State, buffer_metrics, clear_overflow, register, world_keys
from envs.render import ANT_CAMERAS, BatchRenderer, add_cameras, pinned_z, stack_frames

__all__ = ["Ant", "ANT_VIEWS", "NOCOLOR_RGBA", "LIMB_COLORS", "make_ant_xml"]

ANT_VIEWS = ("top", "side", "front")
NOCOLOR_RGBA = (0.8, 0.6, 0.4, 1.0)

# Link colours for the coloured Ant: each leg its own hue, three shades along the leg (hip segment
# dark, thigh medium, shin light), torso white: every pair of touching links differs.
TORSO_RGBA = (0.92, 0.92, 0.92, 1.0)
LIMB_COLORS = {
  # leg: (aux (torso->hip), thigh (hip->knee), shin (knee->foot))
  1: ((0.55, 0.05, 0.05, 1), (0.90, 0.15, 0.10, 1), (1.00, 0.55, 0.45, 1)),  # front-left: reds
  2: ((0.05, 0.40, 0.05, 1), (0.15, 0.80, 0.15, 1), (0.60, 1.00, 0.50, 1)),  # front-right: greens
  3: ((0.05, 0.10, 0.55, 1), (0.15, 0.35, 0.95, 1), (0.55, 0.70, 1.00, 1)),  # back-left: blues
  4: ((0.55, 0.45, 0.00, 1), (0.95, 0.80, 0.05, 1), (1.00, 1.00, 0.55, 1)),  # back-right: yellows
}

# (leg, direction of the leg in the xy plane, ankle range in degrees). Leg numbering, joint
# axes and ranges follow PyBullet's ant.xml (hip_i then ankle_i, i = 1..4).
_LEGS = (
  (1, (1, 1), (0.0, 1.0), (-1, 1, 0), (30, 100)),
  (2, (-1, 1), (0.0, -1.0), (1, 1, 0), (-100, -30)),
  (3, (-1, -1), (0.0, -1.0), (-1, 1, 0), (-100, -30)),
  (4, (1, -1), (0.0, 1.0), (1, 1, 0), (30, 100)),
)
# Initial joint angles (radians, hip_i, ankle_i): legs bent down by 1 rad, the standing pose of
# gym/brax's Ant; PyBullet starts the joints at 0 +- 0.1, which is outside the ankles' ranges.
_INIT_JOINTS = (0.0, 1.0, 0.0, -1.0, 0.0, -1.0, 0.0, 1.0)
_INIT_Z = 0.55
TARGET = (1000.0, 0.0)
CONTROL_DT = 0.0165


def _rgba(c) -> str:
  return " ".join(f"{float(v):.4g}" for v in c)


def make_ant_xml(colored: bool = True, substeps: int = 4, floor_size: float = 200.0) -> str:
  """MJCF of the Ant scene (floor with a checker texture, light, the quadruped)."""
  legs = []
  for leg, (sx, sy), _, ankle_axis, ankle_range in _LEGS:
    cols = LIMB_COLORS[leg] if colored else (NOCOLOR_RGBA,) * 3
    a, b = 0.2 * sx, 0.2 * sy
    legs.append(f"""
      <body name="leg_{leg}" pos="0 0 0">
        <geom name="aux_{leg}_geom" type="capsule" size="0.08" fromto="0 0 0 {a} {b} 0" rgba="{_rgba(cols[0])}"/>
        <body name="thigh_{leg}" pos="{a} {b} 0">
          <joint name="hip_{leg}" type="hinge" axis="0 0 1" range="-40 40"/>
          <geom name="thigh_{leg}_geom" type="capsule" size="0.08" fromto="0 0 0 {a} {b} 0" rgba="{_rgba(cols[1])}"/>
          <body name="shin_{leg}" pos="{a} {b} 0">
            <joint name="ankle_{leg}" type="hinge" axis="{ankle_axis[0]} {ankle_axis[1]} {ankle_axis[2]}" range="{ankle_range[0]} {ankle_range[1]}"/>
            <geom name="shin_{leg}_geom" type="capsule" size="0.08" fromto="0 0 0 {2 * a} {2 * b} 0" rgba="{_rgba(cols[2])}"/>
          </body>
        </body>
      </body>""")
  motors = "\n".join(
    f'    <motor name="{j}_{leg}" joint="{j}_{leg}" gear="150" ctrllimited="true" ctrlrange="-1 1"/>'
    for leg in (1, 2, 3, 4)
    for j in ("hip", "ankle")
  )
  torso_rgba = TORSO_RGBA if colored else NOCOLOR_RGBA
  return f"""<mujoco model="ant">
  <compiler angle="degree" inertiafromgeom="true" autolimits="true"/>
  <option timestep="{CONTROL_DT / substeps:.9g}"/>
  <default>
    <joint armature="1" damping="1" limited="true"/>
    <geom contype="1" conaffinity="0" condim="3" density="5.0" friction="1.5 0.1 0.1" margin="0.01"/>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="64" height="64" rgb1="0.15 0.15 0.15" rgb2="0.55 0.55 0.55"/>
    <material name="floor" texture="grid" texrepeat="1 1" texuniform="true"/>
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 5" dir="0 0 -1" diffuse="0.8 0.8 0.8" specular="0.1 0.1 0.1"/>
    <geom name="floor" type="plane" size="{floor_size} {floor_size} 0.1" material="floor" contype="1" conaffinity="1"/>
    <body name="torso" pos="0 0 {_INIT_Z}">
      <freejoint name="root"/>
      <geom name="torso_geom" type="sphere" size="0.25" rgba="{_rgba(torso_rgba)}"/>{"".join(legs)}
    </body>
  </worldbody>
  <actuator>
{motors}
  </actuator>
</mujoco>
"""


_OPTIONS = (
  "num_envs",
  "image_size",
  "render",
  "frame_stack",
  "episode_length",
  "colored",
  "views",
  "substeps",
  "joint_speed_scale",
  "reset_noise",
  "naconmax_per_world",
  "njmax",
)


class Ant:
  """Batch-level PyBullet-style Ant with three torso-tracking cameras.

  Args:
    num_envs: worlds in the batch (B).
    image_size: H == W of each view (128 in the paper).
    render: False skips the renderer (``obs["pixels"]`` is then all zeros) for state-based runs.
    frame_stack: frames packed per view in channels (C = 3 * frame_stack, newest last).
    episode_length: time limit in control steps (1000).
    colored: True: adjacent links in distinct colours; False ("Ant No Color"): every link
      RGBA (0.8, 0.6, 0.4, 1).
    views: subset/order of ``("top", "side", "front")``.
    substeps: physics steps per 16.5 ms control step (timestep = 0.0165 / substeps).
    joint_speed_scale: factor on joint velocities (rad/s) in the electricity cost; 0.1 is
      PyBullet's (its "joint speed" is 0.1 x rad/s).
    reset_noise: half-width of the uniform noise on the 8 joint angles at reset (radians).
    naconmax_per_world, njmax: MJX-Warp contact / constraint buffer sizes.
  """

  reset_accepts_world_keys = True  # reset((num_envs, 2) keys): worlds seeded individually
  # Running forward has no success criterion: info["success"] is always 0 (envs.core.Env) and
  # evaluation reports success as NaN.
  has_success = False

  def __init__(
    self,
    num_envs: int = 16,
    image_size: int = 128,
    render: bool = True,
    frame_stack: int = 2,
    episode_length: int = 1000,
    colored: bool = True,
    views: Sequence[str] = ANT_VIEWS,
    substeps: int = 4,
    joint_speed_scale: float = 0.1,
    reset_noise: float = 0.1,
    naconmax_per_world: int = 40,
    njmax: int = 192,
  ):
    _check_int("num_envs", num_envs, 1)
    _check_int("image_size", image_size, 8)
    _check_int("frame_stack", frame_stack, 1)
    _check_int("episode_length", episode_length, 1)
    _check_int("substeps", substeps, 1)
    _check_int("naconmax_per_world", naconmax_per_world, 1)
    _check_int("njmax", njmax, 1)
    for name, val in (("render", render), ("colored", colored)):
      if not isinstance(val, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {val!r}")
    views = (views,) if isinstance(views, str) else tuple(views)
    bad = [v for v in views if v not in ANT_VIEWS]
    if bad or not views or len(set(views)) != len(views):
      raise ValueError(f"views must be distinct names from {ANT_VIEWS}, got {views}")
    if not float(joint_speed_scale) >= 0 or not float(reset_noise) >= 0:
      raise ValueError("joint_speed_scale and reset_noise must be >= 0")

    self.num_envs = int(num_envs)
    self.image_size = int(image_size)
    self.render_pixels = bool(render)
    self.frame_stack = int(frame_stack)
    self.episode_length = int(episode_length)
    self.colored = bool(colored)
    self.views = views
    self.substeps = int(substeps)
    self.joint_speed_scale = float(joint_speed_scale)
    self.reset_noise = float(reset_noise)
    self.dt = CONTROL_DT
    self.target = TARGET

    spec = mujoco.MjSpec.from_string(make_ant_xml(self.colored, self.substeps))
    cams = [c for c in ANT_CAMERAS if c.name in views]
    names = {c.name for c in ANT_CAMERAS}
    if not set(views) <= names:
      raise ValueError(f"envs.render.rig.ANT_CAMERAS lacks views {set(views) - names}")
    add_cameras(spec, cams)
    self.mj_model = spec.compile()
    m = self.mj_model
    self.action_size = int(m.nu)  # 8: (hip_1, ankle_1, ..., hip_4, ankle_4) = qpos[7:]
    assert m.nq == 15 and m.nv == 14 and m.nu == 8
    self.mx = mjx.put_model(m, impl="warp")
    self._naconmax = int(naconmax_per_world) * self.num_envs
    self.njmax = int(njmax)  # constraint rows per world
    self.torso_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "torso")
    self.floor_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    rng = m.jnt_range[1:]  # 8 hinge joints, radians
    self._jnt_lo = jnp.asarray(rng[:, 0], jnp.float32)
    self._jnt_hi = jnp.asarray(rng[:, 1], jnp.float32)
    self._shin_geoms = np.array(
      [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"shin_{i}_geom") for i in (1, 2, 3, 4)]
    )
    qpos0 = np.zeros(m.nq, np.float32)
    qpos0[2], qpos0[3] = _INIT_Z, 1.0
    qpos0[7:] = _INIT_JOINTS
    self._qpos0 = jnp.asarray(qpos0)

    self.renderer = None
    if self.render_pixels:
      self.renderer = BatchRenderer(
        m,
        camera_names=self.views,
        nworld=self.num_envs,
        height=self.image_size,
        width=self.image_size,
        pinned_z=pinned_z(cams),
      )

  # ---------------------------------------------------------------- contract helpers
  def observation_spec(self):
    b, v, h = self.num_envs, len(self.views), self.image_size
    return {
      "pixels": ((b, v, h, h, 3 * self.frame_stack), jnp.uint8),
      "state": ((b, 28), jnp.float32),
      "proprio": ((b, 0), jnp.float32),
    }

  def render(self, data):
    """``(data, uint8 (B, V, H, W, 3))`` of the current kinematics (batch level)."""
    if self.renderer is None:
      b, v, h = self.num_envs, len(self.views), self.image_size
      return data, jnp.zeros((b, v, h, h, 3), jnp.uint8)
    return self.renderer.render(self.mx, data)

  def _make_data(self):
    m = self.mj_model
    return jax.vmap(
      lambda _: mjx.make_data(m, impl="warp", naconmax=self._naconmax, njmax=self.njmax)
    )(jnp.arange(self.num_envs))

  def _initial_qpos(self, keys):
    def one(k):
      noise = jax.random.uniform(k, (8,), minval=-self.reset_noise, maxval=self.reset_noise)
      return self._qpos0.at[7:].add(noise)

    return jax.vmap(one)(keys)

  def _forward(self, data):
    return jax.vmap(mjx.forward, in_axes=(None, 0))(self.mx, data)

  # ---------------------------------------------------------------- quantities
  def potential(self, qpos):
    """-distance(torso xy, target) / dt, (B,)."""
    d = jnp.stack([self.target[0] - qpos[:, 0], self.target[1] - qpos[:, 1]], -1)
    return -jnp.linalg.norm(d, axis=-1) / self.dt

  def progress(self, qpos_prev, qpos):
    """potential(qpos) - potential(qpos_prev), (B,), without float32 cancellation.

    The potentials are ~6e4 (1000 m / 16.5 ms), so their float32 difference would carry errors of
    ~1e-2; (d0 - d1) = (d0^2 - d1^2) / (d0 + d1) = dp . (2 t - p0 - p1) / (d0 + d1) does not.
    """
    t = jnp.asarray(self.target, jnp.float32)
    p0, p1 = qpos_prev[:, :2], qpos[:, :2]
    d0 = jnp.linalg.norm(t - p0, axis=-1)
    d1 = jnp.linalg.norm(t - p1, axis=-1)
    return jnp.sum((p1 - p0) * (2 * t - p0 - p1), axis=-1) / (d0 + d1) / self.dt

  def normalized_joints(self, qpos):
    """Joint angles mapped to [-1, 1] over their ranges (PyBullet's relative position), (B, 8)."""
    mid = 0.5 * (self._jnt_lo + self._jnt_hi)
    return 2.0 * (qpos[:, 7:] - mid) / (self._jnt_hi - self._jnt_lo)

  def reward_terms(self, qpos_prev, qpos, qvel, action):
    """Dict of the five (B,) reward terms of one control step (PyBullet's WalkerBase)."""
    z = qpos[:, 2]
    alive = jnp.where(z > 0.26, 1.0, -1.0)
    progress = self.progress(qpos_prev, qpos)
    speed = self.joint_speed_scale * qvel[:, 6:]
    electricity = -2.0 * jnp.mean(jnp.abs(action * speed), axis=-1)
    stall = -0.1 * jnp.mean(action**2, axis=-1)
    at_limit = jnp.sum(jnp.abs(self.normalized_joints(qpos)) > 0.99, axis=-1)
    joints_at_limit = -0.1 * at_limit.astype(jnp.float32)
    return {
      "alive": alive,
      "progress": progress,
      "electricity": electricity,
      "stall_torque": stall,
      "joints_at_limit": joints_at_limit,
    }

  def _state_obs(self, data):
    """PyBullet-like 28-D proprioceptive state (for state-based sanity runs)."""
    qpos, qvel = data.qpos, data.qvel
    w, x, y, z = (qpos[:, 3 + i] for i in range(4))
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    to_target = jnp.arctan2(self.target[1] - qpos[:, 1], self.target[0] - qpos[:, 0]) - yaw
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    vx, vy, vz = qvel[:, 0], qvel[:, 1], qvel[:, 2]
    v_local = jnp.stack([c * vx + s * vy, -s * vx + c * vy, vz], -1)
    # foot contact: lowest point of each shin capsule within 2 cm of the floor
    gx = data.geom_xpos[:, self._shin_geoms]  # (B, 4, 3)
    axis_z = data.geom_xmat[:, self._shin_geoms, 2, 2]  # z component of the capsule axis
    half = float(self.mj_model.geom_size[self._shin_geoms[0], 1])
    low = gx[..., 2] - jnp.abs(axis_z) * half - 0.08
    feet = (low < 0.02).astype(jnp.float32)
    obs = jnp.concatenate(
      [
        (qpos[:, 2] - _INIT_Z)[:, None],
        jnp.sin(to_target)[:, None],
        jnp.cos(to_target)[:, None],
        0.3 * v_local,
        roll[:, None],
        pitch[:, None],
        self.normalized_joints(qpos),
        0.1 * qvel[:, 6:],
        feet,
      ],
      axis=-1,
    )
    return jnp.clip(obs, -5.0, 5.0).astype(jnp.float32)

  def _metrics(self, data, terms):
    m = {k: v.astype(jnp.float32) for k, v in terms.items()}
    m["x_position"] = data.qpos[:, 0]
    m["y_position"] = data.qpos[:, 1]
    m["forward_velocity"] = data.qvel[:, 0]
    m["speed"] = jnp.linalg.norm(data.qvel[:, :2], axis=-1)
    return {**m, **buffer_metrics(data)}

  def _obs(self, data, pixels):
    return {
      "pixels": pixels,
      "state": self._state_obs(data),
      "proprio": jnp.zeros((self.num_envs, 0), jnp.float32),
    }

  # ---------------------------------------------------------------- reset / step
  def reset(self, key) -> State:
    """``key``: one PRNG key, or per-world keys of shape ``(num_envs, 2)``."""
    keys = world_keys(key, self.num_envs)
    keys, sub = jax.vmap(lambda k: tuple(jax.random.split(k)))(keys)
    data = self._make_data()
    data = data.replace(qpos=self._initial_qpos(sub))
    data = self._forward(data)
    data, frame = self.render(data)
    pixels = jnp.tile(frame, (1, 1, 1, 1, self.frame_stack))
    b = self.num_envs
    zeros = jnp.zeros((b,), jnp.float32)
    terms = {
      k: zeros for k in ("alive", "progress", "electricity", "stall_torque", "joints_at_limit")
    }
    info = {
      "truncation": zeros,
      "termination": zeros,
      "success": zeros,
      "steps": jnp.zeros((b,), jnp.int32),
      "key": keys,
    }
    return State(
      data=data,
      obs=self._obs(data, pixels),
      reward=zeros,
      done=zeros,
      info=info,
      metrics=self._metrics(data, terms),
    )

  def step(self, state: State, action) -> State:
    action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
    data0 = state.data
    data = clear_overflow(data0).replace(ctrl=action)
    batched_step = jax.vmap(mjx.step, in_axes=(None, 0))
    data = jax.lax.fori_loop(0, self.substeps, lambda _, d: batched_step(self.mx, d), data)
    qpos, qvel = data.qpos, data.qvel
    terms = self.reward_terms(data0.qpos, qpos, qvel, action)
    finite = jnp.all(jnp.isfinite(qpos), -1) & jnp.all(jnp.isfinite(qvel), -1)
    terminated = (terms["alive"] < 0) | ~finite
    reward = sum(terms.values())
    reward = jnp.where(finite, reward, -1.0)
    steps = state.info["steps"] + 1
    truncated = (steps >= self.episode_length) & ~terminated
    done = terminated | truncated
    metrics = self._metrics(data, terms)  # post-step, before the reset below

    # Auto-reset: worlds whose episode ended restart from a fresh initial pose.
    keys, sub = jax.vmap(lambda k: tuple(jax.random.split(k)))(state.info["key"])
    d1 = done[:, None]
    qpos_n = jnp.where(d1, self._initial_qpos(sub), qpos)
    qvel_n = jnp.where(d1, 0.0, qvel)
    data = data.replace(
      qpos=qpos_n,
      qvel=qvel_n,
      ctrl=jnp.where(d1, 0.0, data.ctrl),
      qacc_warmstart=jnp.where(d1, 0.0, data.qacc_warmstart),
      time=jnp.where(done, 0.0, data.time),
    )
    data = self._forward(data)  # kinematics of the state shown (mjx.step leaves them stale)
    data, frame = self.render(data)
    pixels = stack_frames(state.obs["pixels"], frame, restart=done)
    f = lambda x: x.astype(jnp.float32)
    info = {
      "truncation": f(truncated),
      "termination": f(terminated),
      "success": jnp.zeros_like(f(done)),
      "steps": jnp.where(done, 0, steps).astype(jnp.int32),
      "key": keys,
    }
    return State(
      data=data,
      obs=self._obs(data, pixels),
      reward=f(reward),
      done=f(done),
      info=info,
      metrics=metrics,
    )


def _check_int(name, val, lo):
  if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
    raise ValueError(f"{name} must be an integer >= {lo}, got {val!r}")


def _factory(forced=None):
  forced = dict(forced or {})

  def make(**options):
    valid = [o for o in _OPTIONS if o not in forced]
    bad = sorted(set(options) - set(valid))
    if bad:
      raise ValueError(f"unknown option(s) {bad}; valid options: {', '.join(valid)}")
    return Ant(**options, **forced)

  return make


register("ant", _factory())
register("ant-nocolor", _factory({"colored": False}))
