"""benchmarks.conventional on the CPU (MUJOCO_GL=osmesa): the sweep's JSON, pixels against
mujoco.Renderer, timed regions that exclude construction, worker clean-up and bad input."""

import json
import multiprocessing as mp
import os
import time

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")

import mujoco

from benchmarks import conventional as C  # noqa: E402


class FakeEnv:
  """An env whose steps cost ~nothing (no MuJoCo model: physics mode only)."""

  model = data = None

  def reset(self):
    return np.zeros(3), {}

  def step(self, action):
    return np.zeros(3), 1.0, False, False, {"success": 0.0}


class SlowFactory:
  """Builds FakeEnvs, each after ``sleep_s`` seconds; raises for index ``fail_at``."""

  def __init__(self, sleep_s: float = 0.0, fail_at: int = -1):
    self.sleep_s, self.fail_at = sleep_s, fail_at

  def __call__(self, index: int):
    if index == self.fail_at:
      raise RuntimeError(f"env {index} cannot be built")
    time.sleep(self.sleep_s)
    return FakeEnv()


def quiet(*args, **kwargs):
  pass


def _no_children():
  return [p for p in mp.active_children() if p.name.startswith("conventional-worker")] == []


def test_sweep_tiny_config_writes_the_json_fields(tmp_path, capsys):
  out = tmp_path / "conv.json"
  argv = [
    "--task",
    "drawer-close",
    "--workers",
    "1,2",
    "--total-envs",
    "2",
    "--mode",
    "full",
    "--image-size",
    "32",
    "--steps",
    "2",
    "--repeats",
    "2",
    "--warmup",
    "1",
    "--out",
    str(out),
  ]
  assert C.main(argv) == 0
  assert _no_children()
  res = json.loads(out.read_text())
  for k in ("date", "commit", "device", "mujoco_gl", "worker_environ", "config", "rows", "best"):
    assert k in res, k
  assert res["commit"] and res["commit"] != "unknown"
  assert res["mujoco_gl"] == "osmesa"
  assert res["device"]["cpu_count"] >= 1 and res["device"]["affinity"]
  for k in C.THREAD_VARS + ("LP_NUM_THREADS",):
    assert res["worker_environ"][k] == "1"
  assert [r["workers"] for r in res["rows"]] == [1, 2]
  for r in res["rows"]:
    assert r["num_envs"] == 2 and sum(r["envs_per_worker"]) == 2 and r["views"] == 3
    assert len(r["repeats_detail"]) == 2
    for key in ("env_steps_per_s", "images_per_s"):
      s = r[key]
      assert 0 < s["min"] <= s["median"] <= s["max"]
    assert r["images_per_s"]["median"] == pytest.approx(3 * r["env_steps_per_s"]["median"])
    b = r["breakdown_median"]
    assert set(b["worker_max"]) >= {"step", "pose", "render", "reply", "cpu", "busy"}
    assert set(b["parent"]) >= {"send", "wait", "assemble", "step"}
    assert b["worker_max"]["render"] > 0 and b["worker_max"]["step"] > 0
    assert "overhead" in b and "ncon_per_env_step" in b
    for w in r["worker_info"]:
      assert w["env"]["OMP_NUM_THREADS"] == "1" and w["env"]["MUJOCO_GL"] == "osmesa"
      assert w["affinity"]
  assert res["best"]["random/shm"]["workers"] in (1, 2)
  table = C.markdown(res)
  assert table.count("\n| random | shm |") == 2 and "Best N" in table
  assert "| random | shm | 1 | 2 |" in capsys.readouterr().out


def _local_images(env, size):
  """The three rig views of ``env.data`` by a mujoco.Renderer of this process: (V, H, W, 3)."""
  r = mujoco.Renderer(env.model, size, size)
  r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
  r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
  views = []
  for cam in C.RIG_CAMERAS:
    r.update_scene(env.data, camera=cam)
    views.append(r.render().copy())
  r.close()
  return np.stack(views)


def test_worker_pixels_equal_mujoco_renderer_of_the_same_state():
  B, T, size = 2, 3, 32
  rec = C.record_rollout("drawer-close", B, steps=T, policy="scripted")
  ph = C.stagger_phases(B, T)
  assert ph.tolist() == [0, 1]
  fac = C.MetaWorldFactory("drawer-close")
  ix = np.arange(B)

  # full mode, envs staggered: env i replays its first ph[i] recorded actions, then the rest
  with C.VecEnv(B, 1, mode="full", image_size=size, rollout=rec, stagger=True) as venv:
    venv.reset()
    for k in range(2):
      res = venv.step(rec.actions[(ph + k) % T, ix])
    pixels = np.array(res.pixels)
    states = venv.get_states()
  assert pixels.shape == (B, 3, size, size, 3) and pixels.dtype == np.uint8
  assert res.proprio.shape == (B, 1) and res.reward.shape == (B,)
  for i in range(B):
    last = ph[i] + 1
    np.testing.assert_array_equal(states[i], rec.states[last, i])  # the replay retraces
    env = fac(i)
    env.reset()
    for t in range(last + 1):
      env.step(np.clip(rec.actions[t, i], -1, 1))
    assert res.proprio[i, 0] == np.float32(env.data.ctrl[0])
    np.testing.assert_array_equal(pixels[i], _local_images(env, size))

  # render mode: env i shows recorded frame (k + ph[i]) % T
  with C.VecEnv(
    B, 1, mode="render", image_size=size, rollout=rec, stagger=True, transport="pipe"
  ) as venv:
    venv.reset()
    for _ in range(2):
      res = venv.step(None)
  for i in range(B):
    env = fac(i)
    env.reset()
    f = (2 + ph[i]) % T
    C.set_pose(env, rec.states[f, i])
    np.testing.assert_array_equal(res.pixels[i], _local_images(env, size))
    assert res.reward[i] == rec.reward[f, i]
  assert _no_children()


def test_timed_region_excludes_construction():
  B, S = 2, 3
  res = C.sweep(
    task=None,
    factory=SlowFactory(sleep_s=1.0),
    workers=[1],
    total_envs=B,
    mode="physics",
    steps=S,
    repeats=2,
    warmup=1,
    log=quiet,
  )
  row = res["rows"][0]
  w = row["worker_info"][0]
  assert w["built_at"] - w["spawned_at"] >= 2 * 1.0  # the worker slept while building
  assert row["construct_s"] >= 2 * 1.0
  for rep in row["repeats_detail"]:
    assert rep["t_start"] > w["built_at"]
    assert min(rep["first_cmd_at"]) >= rep["t_start"]
    assert max(rep["last_done_at"]) <= rep["t_end"]
    assert rep["env_steps_per_s"] == pytest.approx(B * S / (rep["t_end"] - rep["t_start"]))
  assert _no_children()


def test_workers_are_cleaned_up():
  venv = C.VecEnv(2, 2, mode="physics", task=None, factory=SlowFactory())
  procs = list(venv.procs)
  assert len(procs) == 2 and all(p.is_alive() for p in procs)
  venv.step(np.zeros((2, 4), np.float32))
  venv.close()
  assert all(not p.is_alive() and p.exitcode == 0 for p in procs)
  venv.close()  # idempotent

  venv = C.VecEnv(2, 2, mode="physics", task=None, factory=SlowFactory())
  procs = list(venv.procs)
  procs[1].kill()
  procs[1].join()
  with pytest.raises(RuntimeError, match="worker 1 died"):
    venv.step(np.zeros((2, 4), np.float32))
  venv.close()
  assert all(not p.is_alive() for p in procs)

  with pytest.raises(RuntimeError, match="env 1 cannot be built"):
    C.VecEnv(2, 2, mode="physics", task=None, factory=SlowFactory(fail_at=1))
  assert _no_children()


@pytest.mark.parametrize(
  "argv, words",
  [
    (["--workers", "0"], "workers must be >= 1"),
    (["--workers", "1,x"], "comma list"),
    (["--task", "nope"], "unknown task 'nope'"),
    (["--mode", "nope"], "unknown mode 'nope'"),
    (["--workers", "3", "--total-envs", "2"], "3 workers for 2 envs"),
    (["--actions", "greedy"], "unknown actions"),
  ],
)
def test_bad_input_gives_one_line(argv, words, capsys):
  with pytest.raises(SystemExit) as e:
    C.main(argv)
  assert e.value.code == 2
  err = capsys.readouterr().err
  assert err.count("\n") == 1 and "error:" in err and words in err, err
  assert _no_children()


def test_bad_vecenv_arguments_raise_before_spawning():
  with pytest.raises(C.ConventionalError, match="workers must be >= 1"):
    C.VecEnv(2, 0, mode="physics", task=None, factory=SlowFactory())
  with pytest.raises(C.ConventionalError, match="render mode needs a rollout"):
    C.VecEnv(2, 1, mode="render")
  assert _no_children()
