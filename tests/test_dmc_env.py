"""envs/dmc against dm_control's own suite (native MuJoCo) and mujoco.Renderer.

Rewards and state observations of all six tasks are evaluated on physics states produced by
``dm_control.suite`` (its rollouts with random actions, and states moved to where the reward is
non-zero), copied into the env's model and into MJX data; the reference is dm_control's task
code on its own physics. One task (cartpole-swingup) is compiled in full (reset, step, render):
its action repeat and reward sum are checked against dm_control's task code stepping the same
(Playground) model natively, its time limit and auto-reset, and its frames against
mujoco.Renderer from the same camera (per-geom IoU of segmentations and a colour bound, as
tests/test_render.py does for Meta-World; sites hidden in the baseline, Warp draws none).
"""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")  # before mujoco is imported (no-op if set)

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

try:
  import warp as wp

  wp.config.quiet = True
except Exception:  # pragma: no cover
  pass

pytest.importorskip("mujoco_playground")
suite = pytest.importorskip("dm_control.suite")
from dm_control.mujoco import wrapper  # noqa: E402

import envs  # noqa: E402
from envs.dmc import TASKS, DMCEnv  # noqa: E402
from envs.dmc import tasks as dmc_tasks  # noqa: E402
from envs.render import BatchRenderer  # noqa: E402

B = 2
N_ROLLOUT = 12  # dm_control control steps recorded per task
COLOUR_MAD_BOUND = 20.0  # grey levels, the bound tests/test_render.py uses for Meta-World


# --------------------------------------------------------------------------- helpers
def _flat(obs, drop=()):
  return np.concatenate([np.ravel(v) for k, v in obs.items() if k not in drop])


def _dm_states(t, seed=0):
  """Physics states of dm_control's own suite with its reward and observation on each.

  Returns a list of dicts (qpos, qvel, ctrl, target_xy, reward, obs): a rollout with random
  actions (its rewards as dm_control's step returned them), then the same states moved to where
  the task's reward is non-zero (fast spinner / running / hinge velocities, reacher's target at
  the finger, the ball inside the cup), scored by dm_control's task code after
  ``physics.forward()``.
  """
  env = suite.load(t.domain, t.task, task_kwargs={"random": seed})
  rng = np.random.default_rng(seed)
  ph, task = env.physics, env.task
  spec = env.action_spec()
  out = []

  def record(reward):
    target = ph.named.model.geom_pos["target", :2].copy() if t.domain == "reacher" else None
    out.append(
      dict(
        qpos=ph.data.qpos.copy(),
        qvel=ph.data.qvel.copy(),
        ctrl=ph.data.ctrl.copy(),
        target_xy=target,
        reward=float(reward),
        obs=_flat(task.get_observation(ph)),
      )
    )

  env.reset()
  for _ in range(N_ROLLOUT):
    ts = env.step(rng.uniform(spec.minimum, spec.maximum))
    record(ts.reward)
  for s in list(out):
    with ph.reset_context():
      ph.data.qpos[:] = s["qpos"]
      ph.data.qvel[:] = rng.normal(0.0, 1.0 if t.domain == "cartpole" else 12.0, ph.model.nv)
      ph.data.ctrl[:] = s["ctrl"]
      if t.domain == "cartpole":  # the pole near upright
        ph.named.data.qpos["hinge_1"] = rng.uniform(-1.0, 1.0)
      if t.domain == "finger":  # the spinner around the spin threshold (-15 rad/s)
        ph.named.data.qvel["hinge"] = rng.uniform(-30.0, 0.0)
    if t.domain == "reacher" and rng.uniform() < 0.5:  # the finger inside the target
      ph.named.model.geom_pos["target", :2] = ph.named.data.geom_xpos["finger", :2]
    if t.domain == "ball_in_cup" and rng.uniform() < 0.5:  # the ball inside the cup
      delta = ph.named.data.site_xpos["target"] - ph.named.data.xpos["ball"]
      ph.named.data.qpos["ball_x"] += delta[0]
      ph.named.data.qpos["ball_z"] += delta[2]
    ph.forward()
    record(task.get_reward(ph))
  return out


def _our_data(env, states):
  """The states in the env's model: native mj_forward, then stacked MJX data (N, ...).

  The JAX-impl ``mjx.put_data`` (50x faster than the Warp one here): the env's reward and
  observation functions read only public ``mjx.Data`` fields, which both impls share.
  """
  m = env.mj_model
  datas = []
  for s in states:
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.ctrl[:] = s["qpos"], s["qvel"], s["ctrl"]
    if s["target_xy"] is not None:
      d.mocap_pos[m.body("target").mocapid[0], :2] = s["target_xy"]
    mujoco.mj_forward(m, d)
    datas.append(mjx.put_data(m, d, impl="jax"))
  return jax.tree.map(lambda *x: np.stack(x), *datas)


# --------------------------------------------------------------------------- all six tasks
@pytest.fixture(scope="module", params=sorted(TASKS))
def fidelity(request):
  t = TASKS[request.param]
  env = DMCEnv(t.name, B, render=False)
  states = _dm_states(t)
  data = _our_data(env, states)
  ctrl = np.stack([s["ctrl"] for s in states]).astype(np.float32)
  reward, _ = jax.jit(env.reward)(data, ctrl)
  obs = jax.jit(env.state_obs)(data)
  return dict(t=t, env=env, states=states, reward=np.asarray(reward), obs=np.asarray(obs))


def test_reward_equals_dm_control_on_the_same_states(fidelity):
  t, states, ours = fidelity["t"], fidelity["states"], fidelity["reward"]
  ref = np.array([s["reward"] for s in states])
  print(t.name, "reward ref", np.round(ref, 4), "ours", np.round(ours, 4))
  assert (ref > 1e-3).sum() >= 3 and (ref < 1 - 1e-3).sum() >= 3, "states do not test the reward"
  np.testing.assert_allclose(ours, ref, atol=2e-5, rtol=1e-4)


def test_state_obs_equals_dm_control_flattened(fidelity):
  t, env, states, ours = fidelity["t"], fidelity["env"], fidelity["states"], fidelity["obs"]
  ref = np.stack([s["obs"] for s in states])
  assert ours.shape == ref.shape == (len(states), env.observation_spec()["state"][0][1])
  # finger's touch sensors (the last two entries, log1p of contact normal force) depend on the
  # contact solver, which Playground's model sets up differently (2 iterations, pyramidal cone)
  cols = slice(0, -2) if t.domain == "finger" else slice(None)
  np.testing.assert_allclose(ours[:, cols], ref[:, cols], atol=1e-4, rtol=1e-4)


def test_pixel_benchmark_settings(fidelity):
  t, env = fidelity["t"], fidelity["env"]
  dm = suite.load(t.domain, t.task)
  assert env.views == (dm.physics.model.id2name(0, "camera"),)  # DrQ / CURL: camera_id 0
  repeat = {"cartpole": 8, "cheetah": 4, "reacher": 4, "ball_in_cup": 4, "finger": 2, "walker": 2}
  assert env.action_repeat == repeat[t.domain]
  assert env.episode_length * env.action_repeat == 1000
  # dm_control's control timestep, and its time limit of 1000 of them
  assert env.control_dt == pytest.approx(dm.control_timestep())
  assert dm._step_limit == pytest.approx(env.time_limit) and env.time_limit == 1000
  assert env.action_size == dm.action_spec().shape[0]
  assert env.observation_spec()["pixels"] == ((B, 1, 0, 0, 3), jnp.uint8)  # render=False


def test_collision_free_starts(fidelity):
  t, env = fidelity["t"], fidelity["env"]
  if not t.collision_free_start:
    assert env._starts is None  # Playground's reset
    return
  starts = np.asarray(env._starts)
  m, d = env.mj_model, mujoco.MjData(env.mj_model)
  for q in starts[:: len(starts) // 64]:
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    assert d.ncon == 0
  if t.domain == "ball_in_cup":
    bx, bz = starts[:, m.joint("ball_x").qposadr[0]], starts[:, m.joint("ball_z").qposadr[0]]
    assert -0.2 <= bx.min() < -0.19 and 0.19 < bx.max() <= 0.2
    assert 0.2 <= bz.min() < 0.21 and 0.49 < bz.max() <= 0.5
  else:
    spin = starts[:, m.joint("hinge").qposadr[0]]
    assert spin.min() < -3.0 and spin.max() > 3.0


# --------------------------------------------------------------------------- bad input
def test_bad_task_and_options_fail_before_compile():
  with pytest.raises(ValueError) as e:
    DMCEnv("cheetah-walk", B)
  msg = str(e.value)
  assert "\n" not in msg and all(name in msg for name in TASKS)
  with pytest.raises(ValueError, match="unknown environment 'dmc/cheetah-walk'.*dmc/cheetah-run"):
    envs.make("dmc/cheetah-walk")
  with pytest.raises(ValueError, match="multiple of action_repeat"):
    DMCEnv("cartpole-swingup", B, time_limit=1001)
  with pytest.raises(ValueError, match="num_envs"):
    DMCEnv("cartpole-swingup", 0)
  with pytest.raises(ValueError, match="render"):
    DMCEnv("cartpole-swingup", B, render="no")
  with pytest.raises(ValueError, match="contacts_per_world"):
    DMCEnv("cheetah-run", B, contacts_per_world=-1)


def test_registry_names():
  names = [n for n in envs.registered() if n.startswith("dmc/")]
  assert names == sorted(f"dmc/{n}" for n in TASKS)
  env = envs.make("dmc/reacher-easy", num_envs=3, render=False)
  assert isinstance(env, envs.core.Env) and env.num_envs == 3 and not env.has_success


# --------------------------------------------------------------------------- one task compiled
TIME_LIMIT = 24  # 3 env steps of cartpole (action repeat 8): the time limit is reached


@pytest.fixture(scope="module")
def cartpole():
  env = DMCEnv("cartpole-swingup", B, time_limit=TIME_LIMIT)
  reset, step = jax.jit(env.reset), jax.jit(env.step)
  s0 = reset(jax.random.PRNGKey(3))
  actions = np.array([[[0.7], [-0.4]], [[-1.0], [0.9]], [[0.3], [0.2]]], np.float32)
  states = [s0]
  for a in actions:
    states.append(step(states[-1], a))
  states = [jax.device_get(s) for s in states]
  return dict(env=env, states=states, actions=actions)


def _native_physics(env, state, world):
  """dm_control's cartpole Physics on the env's (Playground) model, at a world's state."""
  ph = type(suite.load("cartpole", "swingup").physics).from_model(wrapper.MjModel(env.mj_model))
  with ph.reset_context():
    ph.data.qpos[:] = state.data.qpos[world]
    ph.data.qvel[:] = state.data.qvel[world]
  return ph


def test_action_repeat_sums_dm_control_rewards(cartpole):
  env, states, actions = cartpole["env"], cartpole["states"], cartpole["actions"]
  task = suite.load("cartpole", "swingup").task
  assert env.action_repeat == 8 and env.n_substeps == 1
  for k in range(3):  # the episode's three env steps (the last one ends it)
    for w in range(B):
      ph = _native_physics(env, states[k], w)
      total = 0.0
      for _ in range(env.action_repeat):  # dm_control's control steps, the same action
        ph.set_control(actions[k, w])
        ph.step(env.n_substeps)
        total += task.get_reward(ph)
      nxt = states[k + 1]
      np.testing.assert_allclose(nxt.reward[w], total, rtol=1e-4, atol=1e-5)
      if k == 2:  # data and obs are the next episode's (test_time_limit_and_auto_reset)
        continue
      np.testing.assert_allclose(nxt.data.qpos[w], ph.data.qpos, atol=1e-4)
      np.testing.assert_allclose(nxt.obs["state"][w], _flat(task.get_observation(ph)), atol=1e-4)
      assert nxt.done[w] == 0 and nxt.info["steps"][w] == k + 1


def test_time_limit_and_auto_reset(cartpole):
  env, states = cartpole["env"], cartpole["states"]
  assert env.episode_length == TIME_LIMIT // 8 == 3
  last, before = states[3], states[2]
  np.testing.assert_array_equal(last.done, 1.0)
  np.testing.assert_array_equal(last.info["truncation"], 1.0)
  np.testing.assert_array_equal(last.info["termination"], 0.0)
  np.testing.assert_array_equal(last.info["steps"], 0)
  # the new episode's start: swing-up pose (pole down, cart near 0), velocities ~ 0.01
  assert np.all(np.abs(np.abs(last.data.qpos[:, 1]) - np.pi) < 0.1)
  assert np.all(np.abs(last.data.qvel) < 0.1) and np.all(np.abs(before.data.qvel) > 0.1)
  assert not np.array_equal(last.info["key"], before.info["key"])
  assert last.data.time.max() == 0.0


def test_pixels_match_mujoco_renderer(cartpole):
  env, states = cartpole["env"], cartpole["states"]
  m = env.mj_model
  data = jax.tree.map(jnp.asarray, states[2].data)
  seg_r = BatchRenderer(m, env.views, B, env.image_size, env.image_size, segmentation=True)
  _, rgb, seg = jax.jit(seg_r.render)(env.mx, data)
  ours = states[2].obs["pixels"]
  assert ours.shape == (B, 1, 84, 84, 3) and ours.dtype == np.uint8
  np.testing.assert_array_equal(ours, np.asarray(rgb))  # the env's frame is this render
  ren = mujoco.Renderer(m, env.image_size, env.image_size)
  opt = mujoco.MjvOption()
  opt.sitegroup[:] = 0  # Warp draws no sites
  ious, mads = [], []
  for w in range(B):
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = states[2].data.qpos[w], states[2].data.qvel[w]
    mujoco.mj_forward(m, d)
    ren.update_scene(d, camera=0, scene_option=opt)
    ref_rgb = ren.render().copy()
    ren.enable_segmentation_rendering()
    ren.update_scene(d, camera=0, scene_option=opt)
    s = ren.render().copy()
    ren.disable_segmentation_rendering()
    ref_seg = np.where(s[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), s[..., 0], -1)
    mine = np.asarray(seg)[w, 0]
    for g in np.union1d(np.unique(mine), np.unique(ref_seg)):
      a, r = mine == g, ref_seg == g
      if g >= 0 and (a | r).sum() >= 20:
        ious.append((a & r).sum() / (a | r).sum())
    mads.append(np.abs(ours[w, 0].astype(int) - ref_rgb.astype(int)).mean())
  ren.close()
  print("cartpole IoU", np.round(ious, 3), "colour MAD", np.round(mads, 1))
  assert len(ious) >= 4 and np.mean(ious) >= 0.9 and min(ious) >= 0.8
  assert max(mads) < COLOUR_MAD_BOUND


def test_frame_stack_and_spec():
  env = DMCEnv("walker-walk", B, frame_stack=3, render=False)
  spec = env.observation_spec()
  assert spec["pixels"] == ((B, 1, 0, 0, 9), jnp.uint8)
  assert spec["state"] == ((B, 24), jnp.float32) and spec["proprio"] == ((B, 0), jnp.float32)
  assert env.episode_length == 500 and env.views == ("side",)
  assert dmc_tasks.task("walker-walk").action_repeat == 2
