"""Data parallelism (mfsc_jax/distributed.py) on CPU.

* 4 forced host devices vs 1 device, same total batch (toy/reach, mfsc with every auxiliary
  loss, 2 seeds x 8 envs, minibatch 32, one iteration; again with per-episode acting view
  masks, ``act_view_dropout_unit="episode"``): the initial states are bitwise equal,
  after the iteration float leaves agree to 1e-5 of max(1, |leaf|) (observed ~2e-6: reduction
  order of pmean / psum_scatter vs one device), integer / bool / uint8 leaves (pixels, keys,
  step counts, view masks)
  exactly; a checkpoint saved with 4 devices restores bitwise onto 1 device and vice versa, and
  the next iteration from one checkpoint with 1 and with 4 devices agrees to 1e-3 of each leaf's
  scale (observed 1.2e-4: the two reduction orders can fall on either side of a ReLU kink).
  Runs in a subprocess (tests/sharding_worker.py) because XLA_FLAGS must be set before JAX
  starts.
* MJX-Warp env state (drawer-close physics, 4 worlds) checkpointed from 2 shards restores onto
  1 device and vice versa: strict restore names the per-device contact counter whose shape
  differs, restore with ``envs.is_scratch_leaf`` gives qpos bitwise and 8 more steps that equal
  the original device count's bitwise (tests/mjx_sharding_worker.py).
* jax.distributed: two CPU processes on 127.0.0.1 (one device each, --devices all) run one
  tiny CLI iteration and report the same parameter hash.
"""

import json
import os
import socket
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TOL = 1e-5
CONTINUED_RTOL = 1e-3


DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"


def _env(devices=None):
  """This process's environment on the CPU backend, with `devices` forced host devices.

  Keeps the session's XLA flags (tests/conftest.py) but not a device count set outside.
  """
  flags = [
    f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(DEVICE_COUNT_FLAG)
  ]
  if devices:
    flags.append(f"{DEVICE_COUNT_FLAG}={devices}")
  return dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT, XLA_FLAGS=" ".join(flags))


VARIANTS = ("mfsc", "mfsc+episode-dropout")


@pytest.fixture(scope="module")
def sharded_results():
  """Both variants from one worker process (one start of JAX on 4 devices): variant -> its RESULT
  line, or the worker's output where it failed."""
  proc = subprocess.run(
    [sys.executable, "-m", "tests.sharding_worker", *VARIANTS],
    cwd=ROOT,
    capture_output=True,
    text=True,
    timeout=1800,  # a hang guard only: under load the two variants have taken over 600 s
    env=_env(devices=4),
  )
  results = [
    json.loads(line[len("RESULT ") :])
    for line in proc.stdout.splitlines()
    if line.startswith("RESULT ")
  ]
  got = {r["variant"]: r for r in results if proc.returncode == 0}
  return got, proc.stdout[-3000:] + proc.stderr[-3000:]


@pytest.mark.parametrize("variant", VARIANTS)
def test_sharded_equals_one_device_and_checkpoints_cross_restore(variant, sharded_results):
  got, output = sharded_results
  assert variant in got, output
  r = got[variant]
  assert r["init"] == [0.0, 0]
  assert r["chunk"][0] <= TOL and r["chunk"][1] == 0, r
  assert r["epochs"] == 2.0  # updates really ran
  # the metrics compared by "chunk" include env metrics reduced across devices (psum, pmax)
  assert r["env_metrics"] == ["env_distance", "env_max_distance"], r
  assert r["restore_4_on_1"] == [0.0, 0] and r["restore_1_on_4"] == [0.0, 0], r
  assert r["continued"][0] <= CONTINUED_RTOL and r["continued"][1] == 0, r


def test_mjx_state_restores_across_device_counts():
  proc = subprocess.run(
    [sys.executable, "-m", "tests.mjx_sharding_worker"],
    cwd=ROOT,
    capture_output=True,
    text=True,
    timeout=600,
    env=_env(devices=2),
  )
  lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
  assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
  r = json.loads(lines[-1][len("RESULT ") :])
  assert r["same_trajectory"] == 0.0, r  # sharding does not change the physics
  assert r["nacon_shapes"] == [[1], [2]], r  # one contact counter per device
  for d, src in ((1, 2), (2, 1)):
    assert "_impl.nacon" in r[f"strict_{src}_on_{d}"], r
    assert r[f"qpos_{src}_on_{d}"] == 0.0, r
    assert r[f"continued_{src}_on_{d}"] == 0.0 and r[f"reward_{src}_on_{d}"] == 0.0, r
  assert "unsupported" in r["cpu_sharded_render"], r


def _free_port():
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def test_two_processes_agree(tmp_path):
  port = _free_port()
  # each process compiles its own program, as a multi-host run's do (no shared XLA cache)
  env = {k: v for k, v in _env().items() if k != "JAX_COMPILATION_CACHE_DIR"}
  procs = []
  for i in range(2):
    cmd = [
      sys.executable,
      "-m",
      "experiments.ppo_metaworld",
      "--preset",
      "tiny",
      "--env",
      "toy/reach",
      "--algo",
      "ppo",
      "--devices",
      "all",
      "--num-envs",
      "8",
      "--num-steps",
      "8",
      "--minibatch-size",
      "32",
      "--update-epochs",
      "1",
      "--total-timesteps",
      "64",
      "--runs-dir",
      str(tmp_path),
      "--name",
      "mh",
      "--no-progress",
      "--coordinator",
      f"127.0.0.1:{port}",
      "--num-processes",
      "2",
      "--process-id",
      str(i),
    ]
    procs.append(
      subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
      )
    )
  outs = []
  for p in procs:
    try:
      outs.append(p.communicate(timeout=240)[0])
    except subprocess.TimeoutExpired:
      for q in procs:
        q.kill()
      pytest.fail("multi-process run timed out")
  for p, o in zip(procs, outs):
    assert p.returncode == 0, o[-4000:]
  hashes = [line.split()[-1] for o in outs for line in o.splitlines() if "params sha256" in line]
  assert len(hashes) == 2 and hashes[0] == hashes[1], outs
  assert os.path.exists(tmp_path / "mh" / "metrics.csv")  # process 0 writes the run dir
  assert os.path.exists(tmp_path / "mh" / "config.json")
