"""experiments.view_visibility against metaworld's own envs: the object it counts is what
metaworld's observation tracks, the copied state is metaworld's, the table is well formed."""

import mujoco
import numpy as np
import pytest

from envs.metaworld import native, tasks
from envs.metaworld.model import build_mj_model
from experiments import common
from experiments import view_visibility as vv


def _stepped(task, steps=10):
  """A native env of ``task`` (MT1 vector 3) after ``steps`` scripted steps, and its obs."""
  sp = tasks.spec(task)
  env = native.make_native(sp.mw_name, seed=0, task_index=3)
  policy = native.scripted_policy(sp.mw_name)
  obs, _ = env.reset()
  for _ in range(steps):
    obs, *_ = env.step(policy.get_action(obs))
  return env, obs


@pytest.mark.parametrize("task", tasks.TASKS)
def test_state_copy_and_object_follow_metaworld(task):
  sp = tasks.spec(task)
  env, obs = _stepped(task)
  m = build_mj_model(task)
  d = mujoco.MjData(m)
  vv.copy_state(env, m, d, sp.moved_body)
  # every geom where C MuJoCo's metaworld env has it (cameras add no geoms)
  assert m.ngeom == env.model.ngeom
  np.testing.assert_allclose(d.geom_xpos, env.data.geom_xpos, atol=1e-9)
  # metaworld's observation [4:7] is its first object's position: a geom of the counted object
  # sits within 6 cm of it, and closer than any geom outside the object
  obj = vv.body_sets(m)["object"]
  dist = np.linalg.norm(d.geom_xpos - obs[4:7], axis=1)
  in_obj = np.array([int(m.geom_bodyid[g]) in obj for g in range(m.ngeom)])
  assert dist[in_obj].min() < 0.06
  assert dist[in_obj].min() < dist[~in_obj].min()
  # the gripper is the hand's subtree: both fingers' pads are in it, no arm link is
  grip = {m.body(b).name for b in vv.body_sets(m)["gripper"]}
  assert {"hand", "leftpad", "rightpad"} <= grip and not any(n.startswith("right_l") for n in grip)


def test_measure_rows():
  rows = vv.measure("peg-unplug-side", episodes=1, steps=4, size=16)
  assert [r["view"] for r in rows] == ["view1", "view2", "view3"]
  for r in rows:
    assert r["steps"] == 4 and r["episodes"] == 1
    assert 0.0 <= r["object_px"] <= r["object_seen"] <= 1.0
    assert 0.0 <= r["gripper_px"] <= r["gripper_seen"] <= 1.0
    assert r["object_px"] + r["gripper_px"] <= 1.0
    # the net shift of the object's centroid is at most its path, which is at most
    # (steps - 1) jumps across the image's diagonal
    assert 0.0 <= r["object_shift"] <= r["object_travel"] + 1e-9 <= 3 * 16 * 2**0.5
  # the three cameras see the scene from different places: their object coverage differs
  assert len({round(r["object_px"], 6) for r in rows}) == 3
  table = "\n".join(common.markdown_rows(rows, vv.COLUMNS))
  assert table.count("\n") == 4 and "| view2 |" in table


@pytest.mark.parametrize(
  "argv, msg",
  [
    (["--task", "reach"], "unknown task 'reach'"),
    (["--task", "hammer", "--episodes", "0"], "--episodes 0 is out of range"),
    (["--task", "hammer", "--size", "4"], "--size 4 is out of range"),
  ],
)
def test_bad_input(argv, msg, capsys):
  with pytest.raises(SystemExit) as e:
    vv.main(argv)
  assert e.value.code == 2
  err = capsys.readouterr().err
  assert msg in err and err.count("\n") == 1
