"""Test-session setup: XLA's CPU backend compiles at its cheapest optimisation level.

The suite is compile-bound: each tiny training program is compiled once and run for a few
iterations, so XLA's optimisation passes cost more than they save. Level 0 took
tests/test_ppo.py from 222 s to 156 s on a 2-core CPU machine (2026-12-17). It changes fusion
and float summation order, not what is computed: tests compare against references within
tolerances, or one program against itself bitwise. MJX-Warp's kernels are Warp's own (not XLA's)
and are unaffected. Benchmarks and training runs keep XLA's default.

Programs compiled more than once in a session (the same tiny training program built by several
modules, each CLI run a test starts in a subprocess, each pytest-xdist worker's copy of a
session fixture) are compiled once: JAX's persistent compilation cache is on, in one directory
per session that xdist's workers and every subprocess share through the environment. A cached
executable is the one XLA compiled for the same HLO, flags and devices, so it computes exactly
what a fresh compile would. The directory is removed when the process that made it exits.

Runs before any test module imports JAX, so the flags are in place when the backend starts, and
subprocesses started by tests inherit them through the environment.
"""

import atexit
import os
import shutil
import tempfile

import pytest

FAST_COMPILE = "--xla_backend_optimization_level=0"
# ppo_metaworld flags of a toy/reach run that trains one iteration in seconds (tiny nets, 16^2)
TINY_TOY_RUN = (
  "--num-envs 2 --num-steps 8 --minibatch-size 16 --update-epochs 1 --episode-length 4 "
  "--image-size 16 --crop-size 16 --mask-grid 4 --cnn-layers 1 --cnn-channels 4 --latent-dim 16 "
  "--total-timesteps 16"
).split()

if FAST_COMPILE not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE}".strip()
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # else: set by the xdist controller, or by hand
  _xla_cache = tempfile.mkdtemp(prefix="mfsc-jax-xla-cache-")
  atexit.register(shutil.rmtree, _xla_cache, ignore_errors=True)
  os.environ["JAX_COMPILATION_CACHE_DIR"] = _xla_cache
# programs that compile in under half a second are cheaper to compile again than to store
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory):
  """A 2-seed toy/reach MFSC run trained for one iteration by the real CLI."""
  from experiments import ppo_metaworld  # imports JAX: after XLA_FLAGS is set above

  runs = tmp_path_factory.mktemp("runs")
  argv = [
    "--env",
    "toy/reach",
    "--preset",
    "tiny",
    "--seeds",
    "2",
    "--runs-dir",
    str(runs),
    "--name",
    "e2e",
    "--no-progress",
    *TINY_TOY_RUN,
  ]
  assert ppo_metaworld.main(argv) == 0
  return os.path.join(str(runs), "e2e")


# Test files, most CPU time first (CPU seconds of each file alone on a loaded 2-core machine,
# cold Warp kernel cache); files not named here follow in collection order. pytest-xdist hands
# whole files to its two workers in this order (its reorder by test count is switched off
# below), so the long files start first and the short ones fill in at the end: longest first
# keeps either worker from being left with one long file while the other is idle.
HEAVIEST_FIRST = ()


def pytest_configure(config):
  if hasattr(config.option, "loadscopereorder"):  # pytest-xdist's --dist loadfile
    config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
  rank = {path: i for i, path in enumerate(HEAVIEST_FIRST)}
  items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))
