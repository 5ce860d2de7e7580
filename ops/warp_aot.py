"""Pre-build Warp's CUDA kernels for the GPU machine on a machine without a GPU.

A fresh GPU machine spends minutes compiling MJX-Warp's kernels (physics, collision, the render
megakernel) on first use. Warp can compile them ahead of time with NVRTC for a target
architecture (``wp.compile_aot_module``), and a module's cache entry depends only on its code
and options (block_dim), not on the machine. This script builds the envs on the CPU and steps
them once, so every Warp module they use exists (mujoco_warp generates per-model kernels on
first use), then compiles each of those modules for ``--arch`` (90: H100 and H200) into Warp's
kernel cache, and packs the CUDA entries as ``cache.tgz.N`` pieces (<= 15 MB) for
``ops/gpu_campaign.sh unpack`` (carry ``.warpcache``).

  python -m ops.warp_aot --out .warpcache           # six tasks, ant, ant-nocolor
  python -m ops.warp_aot --envs metaworld/drawer-close --out .warpcache

A module compiled here for sm_90 gets the same cache name as the one an H100 machine builds
itself (checked on ``mujoco_warp._src.forward``), so the GPU machine finds it in its cache.
"""

from __future__ import annotations

import argparse
import io
import os
import sys
import tarfile
import time

import jax
import jax.numpy as jnp
import warp as wp
from warp._src import context as ctx

import envs

DEFAULT_ENVS = (
  "metaworld/drawer-close",
  "metaworld/window-open",
  "metaworld/push-wall",
  "metaworld/hammer",
  "metaworld/box-close",
  "metaworld/peg-unplug-side",
  "ant",
  "ant-nocolor",
)


BLOCK_DIMS = {32, 64, 128, 256}  # the values of mujoco_warp's types.BlockDim
CHEAP_S = 10.0  # modules that build faster than this get every block_dim


def touch_envs(names, image_sizes, num_envs: int = 2) -> None:
  """Reset + step each env (with rendering) on the CPU so its Warp modules are created."""
  for name in names:
    for size in image_sizes:
      t0 = time.time()
      opts = {"num_envs": num_envs, "image_size": size}
      if name.startswith("ant"):
        opts["frame_stack"] = 2
      env = envs.make(name, **opts)
      s = jax.jit(env.reset)(jax.random.PRNGKey(0))
      s = jax.jit(env.step)(s, jnp.zeros((num_envs, env.action_size)))
      jax.block_until_ready(s.reward)
      print(f"{name} {size}x{size}: stepped on CPU in {time.time() - t0:.0f} s", flush=True)


def compile_modules(arch: int) -> list:
  """Compiles every Warp module that was loaded on some device, for ``arch``; returns the
  cache entries (directories) it wrote."""
  entries = set()
  mods = [m for m in list(ctx.user_modules.values()) if m.execs]
  print(f"{len(mods)} loaded Warp modules -> sm_{arch}", flush=True)
  for i, m in enumerate(mods):
    default = int(m.options["block_dim"])
    # mujoco_warp launches some kernels with block_dim from its BlockDim table (32..256), which
    # selects another module variant on the GPU (on the CPU it is 1): build those variants too,
    # for modules cheap enough to build several times
    extra = sorted(BLOCK_DIMS - {default})
    for bd in [default] + extra:
      m.options["block_dim"] = bd
      t0 = time.time()
      try:
        entries.update(os.path.dirname(str(x)) for x in wp.compile_aot_module(m, arch=arch))
      except Exception as e:  # noqa: BLE001 - report and go on: one module must not stop all
        print(f"  {m.name} block_dim {bd}: {type(e).__name__}: {e}", flush=True)
        break
      dt = time.time() - t0
      print(f"  [{i + 1}/{len(mods)}] {m.name} block_dim {bd}: {dt:.1f} s", flush=True)
      if bd == default and dt > CHEAP_S:
        break
    m.options["block_dim"] = default
  return sorted(entries)


def pack(entries, out: str, piece_mb: int = 15) -> list:
  """tar.gz of the cache entries, named as the device machine's Warp cache (it runs as root:
  ``/root/.cache/warp/<version>/<entry>``; gpu_campaign.sh unpacks into ``/``)."""
  buf = io.BytesIO()
  with tarfile.open(fileobj=buf, mode="w:gz") as tar:
    for e in entries:  # e = <kernel cache dir>/<entry>; the cache dir's name is Warp's version
      version = os.path.basename(os.path.dirname(e))
      tar.add(e, arcname=f"root/.cache/warp/{version}/{os.path.basename(e)}")
  data = buf.getvalue()
  os.makedirs(out, exist_ok=True)
  for f in os.listdir(out):
    if f.startswith("cache.tgz."):
      os.remove(os.path.join(out, f))
  step = piece_mb << 20
  paths = []
  for k in range(0, len(data), step):
    p = os.path.join(out, f"cache.tgz.{k // step}")
    with open(p, "wb") as f:
      f.write(data[k : k + step])
    paths.append(p)
  return paths


def main(argv=None) -> int:
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("--envs", nargs="+", default=list(DEFAULT_ENVS))
  p.add_argument("--image-sizes", nargs="+", type=int, default=[64])
  p.add_argument("--arch", type=int, default=90, help="CUDA arch (90 = Hopper: H100, H200)")
  p.add_argument("--out", default=".warpcache", help="where the cache.tgz.N pieces go")
  a = p.parse_args(argv)
  touch_envs(a.envs, a.image_sizes)
  entries = compile_modules(a.arch)
  paths = pack(entries, a.out)
  size = sum(os.path.getsize(x) for x in paths) / 2**20
  print(f"{len(entries)} CUDA cache entries -> {len(paths)} piece(s), {size:.1f} MB in {a.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
