"""mfsc_jax.checkpoint: what a train state holds round-trips, mismatches fail loudly, and a real
Meta-World run (MJX-Warp ``mjx.Data`` in the state, with zero-size leaves orbax cannot save)
checkpoints and resumes through the CLI."""

import csv
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.metaworld import tasks
from experiments import ppo_metaworld
from mfsc_jax import checkpoint as ckpt_lib


def _state():
  return {
    "w": jnp.arange(6.0).reshape(2, 3),
    "empty": jnp.zeros((0, 2), jnp.int32),
    "key": jax.random.key(3),
    "raw_key": jax.random.PRNGKey(4),
    "data": {"_impl": {"nacon": jnp.array([5], jnp.int32)}},
  }


def test_round_trip_with_empty_and_key_leaves(tmp_path):
  s = _state()
  ck = ckpt_lib.Checkpointer(str(tmp_path))
  ck.save(7, s, host={"env_steps": 12})
  ck.close()
  r, host = ckpt_lib.Checkpointer(str(tmp_path)).restore(jax.eval_shape(lambda: s))
  assert host["env_steps"] == 12 and host["step"] == 7
  np.testing.assert_array_equal(r["w"], s["w"])
  assert r["empty"].shape == (0, 2) and r["empty"].dtype == jnp.int32
  np.testing.assert_array_equal(jax.random.key_data(r["key"]), jax.random.key_data(s["key"]))
  np.testing.assert_array_equal(r["raw_key"], s["raw_key"])
  np.testing.assert_array_equal(r["data"]["_impl"]["nacon"], [5])


def test_shape_mismatch_raises_unless_scratch(tmp_path):
  s = _state()
  ck = ckpt_lib.Checkpointer(str(tmp_path))
  ck.save(1, s)
  ck.close()
  other = dict(s, data={"_impl": {"nacon": jnp.zeros((2,), jnp.int32)}})
  template = jax.eval_shape(lambda: other)
  ck = ckpt_lib.Checkpointer(str(tmp_path))
  with pytest.raises(ValueError, match=r"_impl'\]\['nacon'\].*\(1,\).*\(2,\)"):
    ck.restore(template)
  r, _ = ck.restore(template, scratch=lambda path: "nacon" in path)
  np.testing.assert_array_equal(r["data"]["_impl"]["nacon"], [0, 0])  # rebuilt
  np.testing.assert_array_equal(r["w"], s["w"])
  bad = dict(s, w=jnp.zeros((3, 3)))
  with pytest.raises(ValueError, match=r"\['w'\]"):  # not scratch: still refused
    ck.restore(jax.eval_shape(lambda: bad), scratch=lambda path: "nacon" in path)


def _saved_and_reopened(path, tree):
  """A Checkpointer on ``path`` opened after ``tree`` was saved there (step 5) and closed."""
  ck = ckpt_lib.Checkpointer(str(path))
  ck.save(5, tree)
  ck.close()
  return ckpt_lib.Checkpointer(str(path))


def test_checkpoint_without_an_added_leaf_restores_it_as_zeros(tmp_path):
  """An env state saved before its info gained "success" (Ant): the other leaves are read in
  order, the added one is zeros; a checkpoint lacking any other leaf is still refused."""
  old = {
    "env_state": {
      "info": {
        "key": jnp.arange(4, dtype=jnp.uint32).reshape(2, 2),
        "steps": jnp.array([3, 4], jnp.int32),
        "truncation": jnp.array([0.0, 1.0]),
      }
    },
    "w": jnp.arange(3.0),
  }
  ck = _saved_and_reopened(tmp_path, old)
  info = dict(old["env_state"]["info"], success=jnp.ones((2,)))
  new = {"env_state": {"info": info}, "w": old["w"]}
  import envs

  r, _ = ck.restore(jax.eval_shape(lambda: new), added=envs.is_added_leaf)
  np.testing.assert_array_equal(r["env_state"]["info"]["success"], [0.0, 0.0])
  for k in ("key", "steps", "truncation"):
    np.testing.assert_array_equal(r["env_state"]["info"][k], old["env_state"]["info"][k])
  np.testing.assert_array_equal(r["w"], old["w"])
  with pytest.raises(ValueError, match="leaves"):
    ck.restore(jax.eval_shape(lambda: new))  # without added=: refused
  other = {"env_state": {"info": dict(info, extra=jnp.zeros((2,)))}, "w": old["w"]}
  with pytest.raises(ValueError, match="leaves"):
    ck.restore(jax.eval_shape(lambda: other), added=envs.is_added_leaf)
  ck.close()


def test_checkpoint_without_the_buffer_flags_restores_them_as_zeros(tmp_path):
  """An env state saved before its metrics gained the buffer flags ("max_dropped",
  "max_epa_horizon", "max_pool_use") resumes with them as zeros."""
  import envs

  added = ("max_dropped", "max_epa_horizon", "max_pool_use")
  old = {"env_state": {"metrics": {"max_nefc": jnp.array([40.0, 41.0])}}, "w": jnp.arange(3.0)}
  ck = _saved_and_reopened(tmp_path, old)
  metrics = dict(old["env_state"]["metrics"], **{m: jnp.ones((2,)) for m in added})
  new = {"env_state": {"metrics": metrics}, "w": old["w"]}
  r, _ = ck.restore(jax.eval_shape(lambda: new), added=envs.is_added_leaf)
  for m in added:
    np.testing.assert_array_equal(r["env_state"]["metrics"][m], [0.0, 0.0])
  np.testing.assert_array_equal(r["env_state"]["metrics"]["max_nefc"], [40.0, 41.0])
  ck.close()


def test_metaworld_run_checkpoints_and_resumes(tmp_path):
  """A tiny MFSC drawer-close run from the CLI: every loss finite and the env's metrics logged,
  then resumed from its checkpoint."""
  argv = [
    "--task",
    "drawer-close",
    "--preset",
    "tiny",
    "--runs-dir",
    str(tmp_path),
    "--name",
    "mw",
    "--no-progress",
    "--num-envs",
    "2",
    "--num-steps",
    "4",
    "--minibatch-size",
    "8",
    "--update-epochs",
    "1",
    "--episode-length",
    "6",
    "--image-size",
    "64",
    "--crop-size",
    "56",
    "--mask-grid",
    "7",
    "--cnn-layers",
    "1",
    "--cnn-channels",
    "4",
    "--latent-dim",
    "16",
    "--total-timesteps",
    "8",
    "--checkpoint-every",
    "1",
  ]
  assert ppo_metaworld.main(argv) == 0
  run = tmp_path / "mw"
  assert [s for s in os.listdir(run / "checkpoints") if s.isdigit()] == ["1"]
  assert ppo_metaworld.main(["--resume", str(run), "--total-timesteps", "16", "--no-progress"]) == 0
  steps = sorted(int(s) for s in os.listdir(run / "checkpoints") if s.isdigit())
  assert steps[-1] == 2, steps
  with open(run / "metrics.csv") as f:
    rows = list(csv.DictReader(f))
  assert [r["iteration"] for r in rows] == ["1", "2"], rows  # one row per iteration, no repeats
  njmax = tasks.spec("drawer-close").njmax  # the env's buffer (the CLI sets no other)
  for row in rows:
    for k in ("loss", "loss_ppo", "loss_fus", "loss_rec", "loss_dyn"):
      assert np.isfinite(float(row[k])), (k, row)
    # the constraint-row high-water mark reaches the log: the mocap weld alone gives rows; none
    # overflowed here
    assert 0 < float(row["env_max_nefc"]) <= njmax, row
    assert float(row["env_max_dropped"]) == 0, row  # nor dropped any in a substep
    assert 0 <= float(row["env_max_pool_use"]) <= 1, row  # the contact pool did not overflow
    assert float(row["env_max_epa_horizon"]) == 0, row
    assert "env_near_object" in row
  with open(run / "config.json") as f:
    cfg = json.load(f)
  assert cfg["config"]["env"] == "metaworld/drawer-close"
  assert cfg["env_njmax"] == njmax  # what `experiments.matrix keep` checks env_max_nefc against
  assert cfg["env_contacts_per_world"] == njmax // 4


def _largest_data_file(step_dir):
  files = [
    os.path.join(root, n)
    for root, _, names in os.walk(step_dir)
    for n in names
    if os.path.join("ocdbt.process_0", "d") in root
  ]
  return max(files, key=os.path.getsize)


def _cut(path):
  with open(path, "r+b") as f:
    f.truncate(os.path.getsize(path) // 2)


def _flip(path):
  with open(path, "r+b") as f:
    f.seek(os.path.getsize(path) // 2)
    b = f.read(8)
    f.seek(os.path.getsize(path) // 2)
    f.write(bytes(x ^ 0xFF for x in b))


DAMAGE = {  # the damage of a newest checkpoint (step 2) -> what the skip reason must name
  "data file cut in half": (lambda d: _cut(_largest_data_file(d / "2")), "truncated"),
  "data bytes flipped": (lambda d: _flip(_largest_data_file(d / "2")), "damaged bytes"),
  "_METADATA emptied": (
    lambda d: open(d / "2" / "default" / "_METADATA", "w").close(),
    "_METADATA",
  ),
  "host file truncated": (lambda d: _cut(d / "host_2.json"), "host_2.json is unreadable"),
  "host file missing": (lambda d: os.remove(d / "host_2.json"), "host_2.json is missing"),
  "per-process manifest truncated": (
    lambda d: _cut(d / "2" / "default" / "ocdbt.process_0" / "manifest.ocdbt"),
    "ocdbt.process_0/manifest.ocdbt has",
  ),
}


def _w(step):  # incompressible, so that its data file is the largest
  return jnp.asarray(np.random.default_rng(step).standard_normal((64, 64)), jnp.float32)


@pytest.fixture(scope="module")
def two_steps(tmp_path_factory):
  """A checkpoint directory with steps 1 and 2 of a state (its arrays differ per step)."""
  d = tmp_path_factory.mktemp("two_steps")
  ck = ckpt_lib.Checkpointer(str(d))
  for step in (1, 2):
    ck.save(step, dict(_state(), w=_w(step)), host={"env_steps": step})
  ck.close()
  return d


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_damaged_newest_checkpoint_falls_back_and_names_the_damage(two_steps, tmp_path, damage):
  """orbax restores a flipped data file or a truncated per-process manifest without complaint;
  the file sizes and CRCs in host_<N>.json catch them, and restore falls back to step 1."""
  import shutil

  d = tmp_path / "ck"
  shutil.copytree(two_steps, d)
  hurt, reason = DAMAGE[damage]
  hurt(d)
  template = jax.eval_shape(lambda: dict(_state(), w=jnp.zeros((64, 64))))
  ck = ckpt_lib.Checkpointer(str(d))
  assert ck.verify(1) is None and reason in ck.verify(2), ck.verify(2)
  state, host, step, skipped = ck.restore_newest(template)
  assert step == 1 and host["env_steps"] == 1
  np.testing.assert_array_equal(state["w"], _w(1))
  assert len(skipped) == 1 and skipped[0].startswith("step 2: ") and reason in skipped[0]
  with pytest.raises(ckpt_lib.CheckpointDamaged, match=reason.split(" ")[0]):
    ck.restore_newest(template, step=2)  # asked for by number: refused, not replaced
  with pytest.raises(FileNotFoundError, match=r"no checkpoint at step 5 .*\(steps: 1, 2\)"):
    ck.restore_newest(template, step=5)
  ck.close()


def test_damage_that_only_orbax_sees_falls_back_too(two_steps, tmp_path):
  """A host file without the file list (written before it listed files): structural checks
  pass a cut data file, orbax's read fails, and restore still falls back to step 1."""
  import shutil

  d = tmp_path / "ck"
  shutil.copytree(two_steps, d)
  for step in (1, 2):
    host = json.load(open(d / f"host_{step}.json"))
    del host["files"]
    json.dump(host, open(d / f"host_{step}.json", "w"))
  _cut(_largest_data_file(d / "2"))
  ck = ckpt_lib.Checkpointer(str(d))
  assert ck.verify(2) is None  # nothing recorded to compare with
  state, _, step, skipped = ck.restore_newest(
    jax.eval_shape(lambda: dict(_state(), w=jnp.zeros((64, 64))))
  )
  assert step == 1 and "orbax cannot read" in skipped[0]
  np.testing.assert_array_equal(state["w"], _w(1))
  open(d / "1" / "default" / "_METADATA", "w").close()
  assert "_METADATA is empty" in ck.verify(1)
  ck.close()


def test_rotation_keeps_the_newest_complete_steps(tmp_path):
  """max_to_keep counts complete steps; a background write is completed by close()."""
  ck = ckpt_lib.Checkpointer(str(tmp_path), max_to_keep=2)
  for step in (1, 2, 3):
    ck.save(step, _state())
  ck.save(4, _state(), wait=False)
  ck.close()
  assert sorted(n for n in os.listdir(tmp_path) if not n.isdigit()) == [
    "host_3.json",
    "host_4.json",
  ]
  ck = ckpt_lib.Checkpointer(str(tmp_path))
  assert ck.all_steps() == [3, 4] and ck.verify(4) is None
  ck.close()
