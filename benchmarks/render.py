"""Rendering throughput: MJX (Warp) batch ray tracer vs mujoco.Renderer, Meta-World drawer-close.

  python -m benchmarks.render                       # GPU: batches 1024 4096, workers 1..16
  python -m benchmarks.render --batch 8 --size 64 --steps 3 --workers 1,2 --out results.json

Both sides render the rig's three views (view1-3, textures on, shadows and reflections off) of
poses from recorded rollouts (``benchmarks.conventional.record_rollout``, ``--actions``:
metaworld's scripted expert, which grasps and moves the object, and/or random actions), every
step a new pose. World/env i shows recorded env ``i % R`` at frame ``(k + phase_i) % T`` at step
k, the phases spread over the episode, so every timed window holds the episode's mix of poses.

* MJX-Warp: a jitted ``lax.scan`` over ``--steps`` of (write qpos/mocap of the step's poses,
  ``mjx.kinematics``, ``BatchRenderer.render``: refit_bvh + render + uint8 unpack); view-images/s
  = worlds x views x steps / s. Per-world model body positions (the drawer's placement per task
  variant) stay at the model's default: the joints and the robot follow the recording.
* mujoco.Renderer: ``benchmarks.conventional`` render mode, N spawn worker processes (swept over
  ``--workers``), each with its own ``mujoco.Renderer`` (OpenGL: EGL on a GPU machine, OSMesa on
  CPU; ``MUJOCO_GL`` overrides) and ``--envs-per-worker`` envs; each vec-step sets every env's
  next recorded pose (mj_setState + mj_kinematics + mj_camlight) and renders its 3 views.

Every figure: ``--repeats`` timed calls after warm-up (compile, first render, process start-up
and env construction all outside the timers), median and min-max.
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
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import warp as wp
from mujoco import mjx

from benchmarks import conventional
from benchmarks.physics import spread
from envs.metaworld.model import xml_path
from envs.render import METAWORLD_CAMERAS, BatchRenderer, add_cameras

VIEWS = conventional.RIG_CAMERAS
TASK = "drawer-close"


def drawer_close_model() -> mujoco.MjModel:
  spec = mujoco.MjSpec.from_file(xml_path(TASK))
  add_cameras(spec, METAWORLD_CAMERAS)
  return spec.compile()


def pose_schedule(poses: dict, batch: int, steps: int) -> dict:
  """Per scan step k and world i: recorded env ``i % R``, frame ``(k + phase_i) % T`` with
  ``phase_i = conventional.stagger_phases(batch, T)``: {field: (steps, batch, ...)} float32."""
  T, R = poses["qpos"].shape[:2]
  ph = conventional.stagger_phases(batch, T)
  f = (np.arange(steps)[:, None] + ph[None, :]) % T  # (steps, batch)
  env = np.broadcast_to(np.arange(batch) % R, f.shape)
  return {k: np.asarray(v[f, env], np.float32) for k, v in poses.items()}


def bench_mjx(m, batch: int, size: int, steps: int, repeats: int, poses: dict = None) -> dict:
  """MJX-Warp batch rendering of ``batch`` worlds at ``size``², ``steps`` steps per call.

  ``poses`` ({qpos (T, R, nq), mocap_pos, mocap_quat} from ``conventional.rollout_poses``):
  every step writes the scheduled poses (:func:`pose_schedule`) and runs ``mjx.kinematics``
  before rendering; None: the reset pose, rendered again every step (no kinematics).
  ``repeats`` timed calls after one compile call; spread of images/s."""
  mx = mjx.put_model(m, impl="warp")
  data = jax.vmap(lambda _: mjx.make_data(m, impl="warp", naconmax=32 * batch, njmax=128))(
    jnp.arange(batch)
  )
  data = jax.jit(jax.vmap(mjx.forward, in_axes=(None, 0)))(mx, data)
  r = BatchRenderer(m, VIEWS, nworld=batch, height=size, width=size)
  sched = (
    None
    if poses is None
    else {k: jnp.asarray(v) for k, v in pose_schedule(poses, batch, steps).items()}
  )
  kin = jax.vmap(mjx.kinematics, in_axes=(None, 0))

  @jax.jit
  def rollout(d, sched):
    def body(d, p):
      if p is not None:
        d = kin(mx, d.replace(**p))
      d, rgb = r.render(mx, d)
      return d, jnp.sum(rgb, dtype=jnp.int32)

    return jax.lax.scan(body, d, sched, length=steps)

  t0 = time.perf_counter()
  data, chk = rollout(data, sched)
  jax.block_until_ready(chk)
  compile_s = time.perf_counter() - t0
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    data, chk = rollout(data, sched)
    jax.block_until_ready(chk)
    times.append(time.perf_counter() - t0)
  images = batch * len(VIEWS) * steps
  return dict(
    batch=batch,
    size=size,
    steps=steps,
    repeats=repeats,
    poses="rollout" if poses is not None else "reset",
    first_call_s=compile_s,
    seconds=times,
    images_per_s=spread(images / t for t in times),
    env_steps_per_s=spread(batch * steps / t for t in times),
  )


def bench_mujoco(
  rollouts: dict, size: int, workers, envs_per_worker: int, steps: int, repeats: int, warmup: int
) -> dict:
  """mujoco.Renderer in N worker processes (``conventional.sweep`` render mode) for each N of
  ``workers``, the poses of each of ``rollouts`` ({policy: Rollout}; one set of workers per N
  renders them all in turn): the sweep's result (rows with images/s spread, best per policy)."""
  return conventional.sweep(
    TASK,
    workers,
    envs_per_worker=envs_per_worker,
    mode="render",
    image_size=size,
    steps=steps,
    repeats=repeats,
    warmup=warmup,
    policies=tuple(rollouts),
    rollout=rollouts,
  )


def _int_list(s: str):
  return [int(x) for x in s.split(",") if x.strip() and int(x) > 0]


def main(argv=None):
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  on_gpu = jax.default_backend() == "gpu"
  p.add_argument("--batch", type=int, nargs="+", default=[1024, 4096] if on_gpu else [2, 8])
  p.add_argument("--size", type=int, nargs="+", default=[64, 128])
  p.add_argument("--steps", type=int, default=5 if on_gpu else 2, help="MJX scan length")
  p.add_argument("--repeats", type=int, default=5)
  p.add_argument(
    "--workers",
    type=_int_list,
    default=[1, 2, 4, 8, 16] if on_gpu else [1, 2],
    help="mujoco.Renderer processes: comma list of N (0: no baseline)",
  )
  p.add_argument("--envs-per-worker", type=int, default=1)
  p.add_argument("--baseline-steps", type=int, default=30, help="vec-steps per timed repeat")
  p.add_argument("--baseline-warmup", type=int, default=5)
  p.add_argument("--actions", default="scripted,random", help="rollout policies (comma list)")
  p.add_argument("--rollout-steps", type=int, default=conventional.EPISODE_LENGTH)
  p.add_argument("--static", action="store_true", help="MJX also from the reset pose")
  p.add_argument("--out", type=str, default=None, help="write JSON here")
  a = p.parse_args(argv)
  policies = [x for x in a.actions.split(",") if x]
  bad = [x for x in policies if x not in conventional.POLICIES]
  if bad or not policies:
    p.error(f"--actions: unknown {bad} (choose from {', '.join(conventional.POLICIES)})")
  if min(a.repeats, a.steps, a.envs_per_worker, a.baseline_steps) < 1:
    p.error("--repeats, --steps, --envs-per-worker and --baseline-steps must be >= 1")

  wp.config.quiet = True
  m = drawer_close_model()
  device = str(jax.devices()[0].device_kind if on_gpu else jax.devices()[0])
  try:
    warp_dev = str(wp.get_device())
    if on_gpu:
      warp_dev += f" ({wp.get_device().name})"
  except Exception:  # noqa: BLE001 (informative only)
    warp_dev = "?"
  res = dict(
    tool="benchmarks.render",
    scene=f"metaworld/{TASK}",
    views=list(VIEWS),
    jax_device=device,
    warp_device=warp_dev,
    host_device=conventional._device(),
    mujoco_gl=os.environ.get("MUJOCO_GL"),
    date=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
    commit=conventional._commit(),
    repeats=a.repeats,
    rollouts={},
    mjx=[],
    mujoco_renderer_sweeps=[],
  )

  def save():  # after every measurement: a run cut short keeps what it measured
    if a.out:
      pathlib.Path(a.out).write_text(json.dumps(res, indent=1, default=str))

  print(
    f"device: jax {device}, warp {warp_dev}, MUJOCO_GL={res['mujoco_gl']}, commit {res['commit']}"
  )
  R = max(a.workers or [1]) * a.envs_per_worker
  rollouts, poses = {}, {}
  for pol in policies:
    t0 = time.perf_counter()
    rec = rollouts[pol] = conventional.record_rollout(TASK, R, a.rollout_steps, pol)
    poses[pol] = conventional.rollout_poses(rec, m)
    res["rollouts"][pol] = {
      "envs": R,
      "steps": rec.steps,
      "ncon_mean": float(rec.ncon.mean()),
      "success_mean": float(rec.success.mean()),
      "record_s": time.perf_counter() - t0,
    }
  best = {}
  for size in a.size:
    if a.workers:
      sw = bench_mujoco(
        rollouts,
        size,
        a.workers,
        a.envs_per_worker,
        a.baseline_steps,
        a.repeats,
        a.baseline_warmup,
      )
      sw["size"] = size
      res["mujoco_renderer_sweeps"].append(sw)
      for pol in policies:
        b = sw["best"][f"{pol}/shm"]
        best[(size, pol)] = b["images_per_s"]
        print(
          f"mujoco.Renderer {size}x{size} {pol}: best N={b['workers']} "
          f"{b['images_per_s']:.1f} images/s",
          flush=True,
        )
      save()
    for b in a.batch:
      for pol in policies + (["reset"] if a.static else []):
        r = bench_mjx(m, b, size, a.steps, a.repeats, None if pol == "reset" else poses[pol])
        r["policy"] = pol
        base = best.get((size, pol))
        r["ratio_vs_mujoco_renderer_best"] = r["images_per_s"]["median"] / base if base else None
        res["mjx"].append(r)
        save()
        ratio = f" = {r['ratio_vs_mujoco_renderer_best']:.1f}x best mujoco.Renderer" if base else ""
        s = r["images_per_s"]
        print(
          f"MJX-Warp {size}x{size} batch {b:5d} {pol:8s}: {s['median']:10.1f} view-images/s "
          f"({s['min']:.1f}-{s['max']:.1f}; first call {r['first_call_s']:.1f} s){ratio}",
          flush=True,
        )
  save()
  return res


if __name__ == "__main__":
  main()
