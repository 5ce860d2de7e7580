"""Side-by-side picture: MJX (Warp) renderer vs mujoco.Renderer, drawer-close, the paper's 3 views.

python -m benchmarks.render_compare --out docs/render_side_by_side.png --size 128
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "osmesa")

import jax
import jax.numpy as jnp
import matplotlib
import matplotlib.pyplot as plt
import mujoco
import numpy as np
import warp as wp
from mujoco import mjx

from benchmarks.render import VIEWS, drawer_close_model
from envs.render import BatchRenderer


def main(argv=None):
  p = argparse.ArgumentParser()
  p.add_argument("--out", default="docs/render_side_by_side.png")
  p.add_argument("--size", type=int, default=128)
  a = p.parse_args(argv)

  wp.config.quiet = True
  m = drawer_close_model()
  mx = mjx.put_model(m, impl="warp")
  data = jax.vmap(lambda _: mjx.make_data(m, impl="warp", naconmax=32, njmax=128))(jnp.arange(1))
  data = jax.jit(jax.vmap(mjx.forward, in_axes=(None, 0)))(mx, data)
  r = BatchRenderer(m, VIEWS, nworld=1, height=a.size, width=a.size)
  ours = np.asarray(jax.jit(r.render)(mx, data)[1][0])

  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  ren = mujoco.Renderer(m, a.size, a.size)
  opt = mujoco.MjvOption()
  opt.sitegroup[:] = 0  # Warp draws no sites: hide them for a like-for-like picture
  ref = []
  for v in VIEWS:
    ren.update_scene(d, camera=v, scene_option=opt)
    ref.append(ren.render().copy())

  matplotlib.use("Agg")

  fig, ax = plt.subplots(2, len(VIEWS), figsize=(3 * len(VIEWS), 6.3))
  for j, v in enumerate(VIEWS):
    mad = np.abs(ours[j].astype(int) - ref[j].astype(int)).mean()
    ax[0, j].imshow(ours[j])
    ax[0, j].set_title(f"MJX-Warp {v}")
    ax[1, j].imshow(ref[j])
    ax[1, j].set_title(f"mujoco.Renderer {v}\nmean |diff| {mad:.1f}/255", fontsize=9)
  for x in ax.ravel():
    x.set_xticks([]), x.set_yticks([])
  fig.suptitle(f"drawer-close, {a.size}x{a.size}, sites hidden in mujoco.Renderer", fontsize=10)
  fig.tight_layout()
  fig.savefig(a.out, dpi=100)
  print("wrote", a.out)


if __name__ == "__main__":
  main()
