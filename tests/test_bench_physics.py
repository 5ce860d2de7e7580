"""benchmarks.physics' contact-rich action sources against native MuJoCo (metaworld), its
repeated native timings, and the conventional VecEnv's set_source, which lets one pool of
workers serve random and scripted actions without being built twice."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")

from benchmarks import conventional as C  # noqa: E402
from benchmarks import physics  # noqa: E402
from tests.bench_fake_env import BoxEnv, BoxFactory  # noqa: E402


@pytest.mark.parametrize("task", ["drawer-close"])
def test_contact_policy_touches_the_object_in_native_metaworld(task):
  # closed loop on the native env's own 39-d observation; random actions as the reference
  pol = jax.jit(physics.contact_policy)
  env = C.MetaWorldFactory(task, rig=False)(0)
  obs, _ = env.reset()
  ref = C.MetaWorldFactory(task, rig=False)(0)
  ref.reset()
  rng = np.random.default_rng(0)
  con = ref_con = 0
  for _ in range(100):
    a = np.asarray(pol(jnp.asarray(obs[None], jnp.float32)))[0]
    assert a.shape == (4,) and np.all(np.abs(a) <= 1)
    obs, *_ = env.step(a)
    con += env.data.ncon
    ref.step(rng.uniform(-1, 1, 4))
    ref_con += ref.data.ncon
  assert con > 10 * max(ref_con, 10), (con, ref_con)


def test_native_timings_are_repeated_and_scripted_replay_has_contacts():
  rec = C.record_rollout("drawer-close", 1, steps=C.EPISODE_LENGTH, policy="scripted")
  assert rec.ncon.mean() > 1  # the expert pushes the drawer for most of the episode
  s = physics.native_steps_per_s("drawer-close", 60, repeats=3, actions=rec.actions[:, 0])
  r = physics.native_steps_per_s("drawer-close", 60, repeats=3)
  for x in (s, r):
    assert x["n"] == 3 and 0 < x["min"] <= x["median"] <= x["max"]
  # steps 60-239 of the replay retrace the recording: contacts while the drawer is pushed
  assert s["ncon_per_step"] > 1 and r["ncon_per_step"] < s["ncon_per_step"]


def _box_states(actions, phases):
  """States of in-process BoxEnvs after each one's first ``phases[i]`` actions of column i."""
  out = []
  for i, p in enumerate(phases):
    e = BoxEnv(i)
    e.reset()
    for t in range(p):
      e.step(np.clip(actions[t, i], -1, 1))
    out.append(C.get_state(e))
  return np.stack(out)


def test_set_source_replaces_the_stagger_actions_of_built_workers():
  B, T = 2, 6
  rng = np.random.default_rng(1)
  a1, a2 = (rng.uniform(-1, 1, (T, B, 4)).astype(np.float32) for _ in range(2))
  venv = C.VecEnv(
    B, 2, mode="physics", task=None, factory=BoxFactory(), stagger=True, stagger_actions=a1
  )
  try:
    pids = [p.pid for p in venv.procs]
    assert venv.phases.tolist() == [0, 3]
    venv.reset()
    np.testing.assert_array_equal(venv.get_states(), _box_states(a1, venv.phases))
    venv.set_source(stagger_actions=a2)
    venv.reset()
    np.testing.assert_array_equal(venv.get_states(), _box_states(a2, venv.phases))
    assert [p.pid for p in venv.procs] == pids  # the same workers
    with pytest.raises(C.ConventionalError, match="stagger actions"):
      venv.set_source(stagger_actions=a2[:3])
  finally:
    venv.close()


def test_sweep_builds_one_pool_per_n_for_both_action_sources():
  B, T = 2, C.EPISODE_LENGTH
  acts = np.random.default_rng(2).uniform(-1, 1, (T, B, 4)).astype(np.float32)
  z = np.zeros((T, B), np.float32)
  rec = C.Rollout("box", "scripted", 0, T, np.zeros((T, B, 1)), acts, z, z, z, z.astype(np.int32))
  res = C.sweep(
    task=None,
    factory=BoxFactory(),
    workers=[1, 2],
    total_envs=B,
    mode="physics",
    steps=2,
    repeats=2,
    warmup=1,
    policies=("random", "scripted"),
    rollout=rec,
    log=lambda *a, **k: None,
  )
  rows = {(r["policy"], r["workers"]): r for r in res["rows"]}
  assert sorted(rows) == [("random", 1), ("random", 2), ("scripted", 1), ("scripted", 2)]
  for n in (1, 2):
    first, second = rows[("random", n)], rows[("scripted", n)]
    assert not first["venv_reused"] and second["venv_reused"]
    assert first["construct_s"] == second["construct_s"]  # one build, reported on both
    assert [w["pid"] for w in first["worker_info"]] == [w["pid"] for w in second["worker_info"]]
    for r in (first, second):
      for rep in r["repeats_detail"]:
        assert rep["t_start"] > max(w["built_at"] for w in r["worker_info"])
  assert set(res["best"]) == {"random/shm", "scripted/shm"}


@pytest.mark.parametrize(
  "argv, words",
  [
    (["--actions", "greedy"], "unknown --actions/--mjx-actions greedy"),
    (["--mjx-actions", "scripted"], "unknown --actions/--mjx-actions scripted"),
    (["--repeats", "0"], "must be >= 1"),
    (["--envs-per-worker", "0"], "must be >= 1"),
  ],
)
def test_bad_physics_arguments_give_one_line(argv, words, capsys):
  with pytest.raises(SystemExit) as e:
    physics.main(argv)
  assert e.value.code == 2
  err = capsys.readouterr().err
  assert words in err.strip().splitlines()[-1], err
