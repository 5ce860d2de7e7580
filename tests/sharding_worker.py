"""Subprocess worker of tests/test_sharding.py (needs
XLA_FLAGS=--xla_force_host_platform_device_count=4 set before JAX starts, which the pytest process
cannot do any more).

Trains toy/reach with ``devices=1`` and ``devices=4`` (same total batch: 2 seeds x 8 envs,
minibatch 32), one chunk each from the same key, then cross-restores checkpoints (saved with 4
devices -> restored with 1, and vice versa) and, from each checkpoint, trains one more chunk with 1
and with 4 devices. Prints one JSON line of max differences per variant named on the command
line (each variant's programs are independent of the others').
"""

import json
import os
import sys
import tempfile

import jax
import numpy as np

import envs
from mfsc_jax import checkpoint, config, ppo


def diff(a, b, relative=False):
  """(max |float diff|, max |int diff|) over matching leaves; with ``relative`` each float leaf's
  difference is divided by max(1, max |leaf|)."""
  fmax, imax = 0.0, 0
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    x, y = np.asarray(x), np.asarray(y)
    assert x.shape == y.shape and x.dtype == y.dtype, (x.shape, y.shape, x.dtype, y.dtype)
    if x.size == 0:
      continue
    if x.dtype.kind == "f":
      both_nan = np.isnan(x) & np.isnan(y)
      d = float(np.max(np.where(both_nan, 0.0, np.abs(x - y))))
      fmax = max(fmax, d / max(1.0, float(np.nanmax(np.abs(x)))) if relative else d)
    else:
      imax = max(imax, int(np.max(np.abs(x.astype(np.int64) - y.astype(np.int64)))))
  return fmax, imax


def main(variant):
  assert jax.device_count() == 4, jax.devices()
  algo, _, acting = variant.partition("+")
  # "mfsc+episode-dropout": every world acts on a per-episode view mask held in the train state
  # (TrainState.act_mask, split over devices like the episode clocks) and redrawn at its dones
  extra = (
    dict(act_view_dropout=0.5, act_view_dropout_unit="episode")
    if acting == "episode-dropout"
    else {}
  )
  cfg = config.preset(
    "tiny",
    algo=algo,
    num_seeds=2,
    num_envs=8,
    num_steps=8,
    minibatch_size=32,
    update_epochs=2,
    total_timesteps=64,
    stagger_episodes=True,
    **extra,
  )  # per-device slices of the episode clocks too
  trainers = {}
  for d in (1, 4):
    env = envs.make("toy/reach", num_envs=cfg.world_batch // d, image_size=32, episode_length=5)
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
  # relative to max(1, |leaf|): with episode-held view masks grad_norm is ~16 and its two
  # reduction orders differ by 8e-5 (5e-6 of it; the params by <= 1.4e-6)
  out["chunk"] = diff(chunk[1], chunk[4], relative=True)
  out["epochs"] = float(np.asarray(chunk[1][1]["epochs"]).mean())
  # env metrics are reduced across devices: psum for means, pmax for "max_" ones
  out["env_metrics"] = sorted(k for k in chunk[4][1] if k.startswith("env_"))
  # cross restore: each checkpoint onto both device counts, then the next chunk from one
  # checkpoint with 1 and with 4 devices, compared relative to each leaf's scale: the two
  # reduction orders can land on opposite sides of a gradient kink (ReLU, |x|), so this CPU
  # (2026-12-17) saw grad_norm 9.82 differ by 1.1e-3 (1.2e-4 relative, params by 3e-5) from the
  # 4-device checkpoint and everything within 7e-7 from the 1-device one; a restore that lost or
  # misplaced state would differ by far more.
  continued = []
  for src in (1, 4):
    ck = checkpoint.Checkpointer(os.path.join(tmp, f"d{src}"))
    cont = {}
    for d, tr in trainers.items():
      ts, _ = ck.restore(jax.eval_shape(tr.init, key))
      if d != src:
        out[f"restore_{src}_on_{d}"] = diff(ts, chunk[src][0])
      ts, m = tr.train_chunk(ts)
      cont[d] = (host(ts), host(m))
    ck.close()
    continued.append(diff(cont[1], cont[4], relative=True))
  # float and int maxima separately (a max over the tuples would hide the other's int diff)
  out["continued"] = [max(c[0] for c in continued), max(c[1] for c in continued)]
  out["variant"] = variant
  print("RESULT " + json.dumps(out), flush=True)


if __name__ == "__main__":
  for v in sys.argv[1:] or ["mfsc"]:
    main(v)
