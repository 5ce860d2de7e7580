"""benchmarks.render's rollout poses: the recorded states read back as MjData fields equal the
native env's after replaying the same actions, the MJX schedule spreads worlds over the episode,
and a render-mode VecEnv given new poses (set_source) renders them as mujoco.Renderer does."""

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")

import mujoco  # noqa: E402

from benchmarks import conventional as C  # noqa: E402
from benchmarks import render  # noqa: E402
from tests.bench_fake_env import BoxEnv, BoxFactory  # noqa: E402


def test_rollout_poses_equal_the_native_replay():
  B, T = 2, 4
  rec = C.record_rollout("drawer-close", B, steps=T, policy="scripted")
  env = C.MetaWorldFactory("drawer-close")(0)
  poses = C.rollout_poses(rec, env.model)
  assert poses["qpos"].shape == (T, B, env.model.nq)
  assert poses["mocap_pos"].shape == (T, B, env.model.nmocap, 3)
  for b in range(B):
    e = C.MetaWorldFactory("drawer-close")(b)
    e.reset()
    for t in range(T):
      e.step(np.clip(rec.actions[t, b], -1, 1))
      np.testing.assert_array_equal(poses["qpos"][t, b], e.data.qpos)
      np.testing.assert_array_equal(poses["mocap_pos"][t, b], e.data.mocap_pos)
      np.testing.assert_array_equal(poses["mocap_quat"][t, b], e.data.mocap_quat)
  with pytest.raises(C.ConventionalError, match="state size"):
    C.rollout_poses(rec, BoxEnv(0).model)


def test_pose_schedule_spreads_worlds_over_the_episode():
  T, R, batch, steps = 8, 2, 4, 3
  qpos = np.arange(T * R, dtype=np.float64).reshape(T, R, 1)  # value = frame * R + env
  s = render.pose_schedule({"qpos": qpos}, batch, steps)["qpos"][..., 0]
  assert s.shape == (steps, batch) and s.dtype == np.float32
  phases = C.stagger_phases(batch, T)
  assert phases.tolist() == [0, 2, 4, 6]
  for k in range(steps):
    for i in range(batch):
      assert s[k, i] == ((k + phases[i]) % T) * R + i % R


def _box_rollout(actions):
  """A Rollout of BoxEnvs stepped with ``actions`` (T, B, A), recorded in this process."""
  T, B = actions.shape[:2]
  envs = [BoxEnv(i) for i in range(B)]
  for e in envs:
    e.reset()
  states = np.empty((T, B, C.get_state(envs[0]).size))
  for t in range(T):
    for i, e in enumerate(envs):
      e.step(actions[t, i])
      states[t, i] = C.get_state(e)
  z = np.zeros((T, B), np.float32)
  return C.Rollout("box", "scripted", 0, T, states, actions, z, z, z, z.astype(np.int32))


def _render(state, size):
  e = BoxEnv(0)
  C.set_pose(e, state)
  r = mujoco.Renderer(e.model, size, size)
  r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
  r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
  out = []
  for cam in C.RIG_CAMERAS:
    r.update_scene(e.data, camera=cam)
    out.append(r.render().copy())
  r.close()
  return np.stack(out)


def test_set_source_gives_a_render_worker_new_poses():
  B, T, size = 1, 4, 24
  rng = np.random.default_rng(3)
  r1 = _box_rollout(rng.uniform(-1, 1, (T, B, 4)).astype(np.float32))
  r2 = _box_rollout(np.ones((T, B, 4), np.float32))
  assert not np.array_equal(r1.states, r2.states)
  venv = C.VecEnv(B, 1, mode="render", image_size=size, task=None, factory=BoxFactory(), rollout=r1)
  try:
    venv.reset()
    px = venv.step(None).pixels
    np.testing.assert_array_equal(px[0], _render(r1.states[1, 0], size))
    venv.set_source(rollout=r2)
    venv.reset()
    for k in (1, 2):
      px = venv.step(None).pixels
      np.testing.assert_array_equal(px[0], _render(r2.states[k, 0], size))
    with pytest.raises(C.ConventionalError, match="rollout of >= 1 envs x 4 steps"):
      venv.set_source(rollout=_box_rollout(np.ones((2, 1, 4), np.float32)))
  finally:
    venv.close()


@pytest.mark.parametrize(
  "argv, words",
  [(["--actions", "greedy"], "unknown ['greedy']"), (["--baseline-steps", "0"], "must be >= 1")],
)
def test_bad_render_arguments_give_one_line(argv, words, capsys):
  with pytest.raises(SystemExit) as e:
    render.main(argv)
  assert e.value.code == 2
  assert words in capsys.readouterr().err.strip().splitlines()[-1]
