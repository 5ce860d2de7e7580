"""Subprocess worker of tests/test_sharding.py (needs XLA_FLAGS=--xla_force_host_platform_device_count=4
set before JAX starts, which the pytest process cannot do any more).

Trains toy/reach with ``devices=1`` and ``devices=4`` (same total batch: 2 seeds x 8 envs,
minibatch 32), one chunk each from the same key, then cross-restores checkpoints (saved with 4
devices -> restored with 1, and vice versa) and trains one more chunk on each. Prints one JSON
line of max differences.
"""
import json
import os
import sys
import tempfile

import jax
import numpy as np

import envs
from mfsc_jax import checkpoint, config, ppo


def diff(a, b):
  """(max |float diff|, max |int diff|) over matching leaves."""
  fmax, imax = 0.0, 0
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    x, y = np.asarray(x), np.asarray(y)
    assert x.shape == y.shape and x.dtype == y.dtype, (x.shape, y.shape, x.dtype, y.dtype)
    if x.size == 0:
      continue
    if x.dtype.kind == "f":
      both_nan = np.isnan(x) & np.isnan(y)
      fmax = max(fmax, float(np.max(np.where(both_nan, 0.0, np.abs(x - y)))))
    else:
      imax = max(imax, int(np.max(np.abs(x.astype(np.int64) - y.astype(np.int64)))))
  return fmax, imax


def main(algo):
  assert jax.device_count() == 4, jax.devices()
  cfg = config.preset("tiny", algo=algo, num_seeds=2, num_envs=8, num_steps=8,
                      minibatch_size=32, update_epochs=2, total_timesteps=64,
                      stagger_episodes=True)  # per-device slices of the episode clocks too
  trainers = {}
  for d in (1, 4):
    env = envs.make("toy/reach", num_envs=cfg.world_batch // d, image_size=32,
                    episode_length=5)
    trainers[d] = ppo.make_train(cfg.replace(devices=d), env)
  key = jax.random.PRNGKey(3)
  host = lambda t: jax.tree.map(np.asarray, t)
  out, init, chunk = {}, {}, {}
  tmp = tempfile.mkdtemp()
  for d, tr in trainers.items():
    ts = tr.init(key)
    init[d] = host(ts)
    ts, m = tr.train_chunk(ts)
    chunk[d] = (host(ts), host(m))
    ck = checkpoint.Checkpointer(os.path.join(tmp, f"d{d}"))
    ck.save(1, ts)
    ck.close()
  out["init"] = diff(init[1], init[4])
  out["chunk"] = diff(chunk[1], chunk[4])
  out["epochs"] = float(np.asarray(chunk[1][1]["epochs"]).mean())
  # env metrics are reduced across devices: psum for means, pmax for "max_" ones
  out["env_metrics"] = sorted(k for k in chunk[4][1] if k.startswith("env_"))
  # cross restore: the 4-device checkpoint onto 1 device, the 1-device one onto 4 devices
  cont = {}
  for d, src in ((1, 4), (4, 1)):
    tr = trainers[d]
    ck = checkpoint.Checkpointer(os.path.join(tmp, f"d{src}"))
    ts, _ = ck.restore(jax.eval_shape(tr.init, key))
    ck.close()
    out[f"restore_{src}_on_{d}"] = diff(ts, chunk[src][0])
    ts, m = tr.train_chunk(ts)
    cont[d] = (host(ts), host(m))
  out["continued"] = diff(cont[1], cont[4])
  print("RESULT " + json.dumps(out), flush=True)


if __name__ == "__main__":
  main(sys.argv[1] if len(sys.argv) > 1 else "mfsc")
