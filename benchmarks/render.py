"""Rendering throughput: MJX (Warp) batch ray tracer vs mujoco.Renderer, Meta-World drawer-close.

  python -m benchmarks.render                       # GPU: batches 256 1024 4096; CPU: 2 8
  python -m benchmarks.render --batch 8 --size 64 --steps 3 --out results.json

Measures view-images/s (worlds x views x steps / seconds) of a jitted ``lax.scan`` over
``--steps`` of (refit_bvh + render + uint8 unpack) through ``envs.render.BatchRenderer``, after
a warm-up call that compiles; physics is not stepped (poses stay at the reset pose). Next to it,
in the same process, ``mujoco.Renderer`` (OpenGL: EGL on a GPU machine, OSMesa on CPU; set
``MUJOCO_GL`` to override) renders the same three views one image at a time from host MjData.
"""

from __future__ import annotations

import argparse
import os
import shutil

_HAS_GPU = shutil.which("nvidia-smi") is not None
os.environ.setdefault("MUJOCO_GL", "egl" if _HAS_GPU else "osmesa")  # before mujoco is imported

import datetime
import json
import pathlib
import subprocess
import time

import jax
import jax.numpy as jnp
import mujoco
import warp as wp
from mujoco import mjx

from envs.metaworld.model import xml_path
from envs.render import METAWORLD_CAMERAS, BatchRenderer, add_cameras

VIEWS = ("view1", "view2", "view3")


def drawer_close_model() -> mujoco.MjModel:
  spec = mujoco.MjSpec.from_file(xml_path("drawer-close"))
  add_cameras(spec, METAWORLD_CAMERAS)
  return spec.compile()


def bench_mjx(m, batch: int, size: int, steps: int, repeats: int) -> dict:
  mx = mjx.put_model(m, impl="warp")
  data = jax.vmap(lambda _: mjx.make_data(m, impl="warp", naconmax=32 * batch, njmax=128))(
    jnp.arange(batch)
  )
  data = jax.jit(jax.vmap(mjx.forward, in_axes=(None, 0)))(mx, data)
  r = BatchRenderer(m, VIEWS, nworld=batch, height=size, width=size)

  @jax.jit
  def rollout(d):
    def body(d, _):
      d, rgb = r.render(mx, d)
      return d, jnp.sum(rgb, dtype=jnp.int32)

    return jax.lax.scan(body, d, None, length=steps)

  t0 = time.perf_counter()
  data, chk = rollout(data)
  jax.block_until_ready(chk)
  compile_s = time.perf_counter() - t0
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    data, chk = rollout(data)
    jax.block_until_ready(chk)
    times.append(time.perf_counter() - t0)
  best = min(times)
  images = batch * len(VIEWS) * steps
  return dict(
    batch=batch,
    size=size,
    steps=steps,
    first_call_s=compile_s,
    best_s=best,
    images_per_s=images / best,
    env_steps_per_s=batch * steps / best,
  )


def bench_mujoco(m, size: int, n_images: int) -> dict:
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  ren = mujoco.Renderer(m, size, size)
  for v in VIEWS:  # warm-up
    ren.update_scene(d, camera=v)
    ren.render()
  t0 = time.perf_counter()
  for i in range(n_images):
    ren.update_scene(d, camera=VIEWS[i % len(VIEWS)])
    ren.render()
  dt = time.perf_counter() - t0
  ren.close()
  return dict(size=size, images=n_images, seconds=dt, images_per_s=n_images / dt)


def _commit() -> str:
  try:
    return subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], text=True).strip()
  except Exception:
    return "unknown"


def main(argv=None):
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  on_gpu = jax.default_backend() == "gpu"
  p.add_argument("--batch", type=int, nargs="+", default=[256, 1024, 4096] if on_gpu else [2, 8])
  p.add_argument("--size", type=int, nargs="+", default=[64, 128])
  p.add_argument("--steps", type=int, default=5 if on_gpu else 2, help="scan length")
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument("--baseline-images", type=int, default=300 if on_gpu else 30)
  p.add_argument("--out", type=str, default=None, help="write JSON here")
  a = p.parse_args(argv)

  wp.config.quiet = True
  m = drawer_close_model()
  device = str(jax.devices()[0].device_kind if on_gpu else jax.devices()[0])
  try:
    warp_dev = str(wp.get_device())
    if on_gpu:
      warp_dev += f" ({wp.get_device().name})"
  except Exception:
    warp_dev = "?"
  res = dict(
    scene="metaworld/drawer-close",
    views=list(VIEWS),
    jax_device=device,
    warp_device=warp_dev,
    mujoco_gl=os.environ.get("MUJOCO_GL"),
    date=datetime.date.today().isoformat(),
    commit=_commit(),
    mjx=[],
    mujoco_renderer=[],
  )
  print(
    f"device: jax {device}, warp {warp_dev}, MUJOCO_GL={res['mujoco_gl']}, commit {res['commit']}"
  )
  for size in a.size:
    base = bench_mujoco(m, size, a.baseline_images)
    res["mujoco_renderer"].append(base)
    print(f"mujoco.Renderer {size}x{size}: {base['images_per_s']:.1f} images/s")
    for b in a.batch:
      r = bench_mjx(m, b, size, a.steps, a.repeats)
      r["ratio_vs_mujoco_renderer"] = r["images_per_s"] / base["images_per_s"]
      res["mjx"].append(r)
      print(
        f"MJX-Warp {size}x{size} batch {b:5d}: {r['images_per_s']:10.1f} view-images/s "
        f"({r['env_steps_per_s']:.1f} world-steps/s; "
        f"first call {r['first_call_s']:.1f} s) "
        f"= {r['ratio_vs_mujoco_renderer']:.2f}x mujoco.Renderer",
        flush=True,
      )
      if a.out:  # after every measurement: a run cut short keeps what it measured
        pathlib.Path(a.out).write_text(json.dumps(res, indent=2))
  return res


if __name__ == "__main__":
  main()
