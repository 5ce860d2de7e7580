"""The view encoder's attainable rate on this device: can kernel work alone meet the targets?

What it measures, in ONE process on one device (the default JAX device), for each preset of
``--presets`` at compute dtype ``--dtype``:

  matmul            an n x n @ n x n matmul in the same dtype (n = ``--matmul-n``, 8192):
                    the chip's attainable dense rate, measured here rather than quoted
                    (2 n^3 FLOPs)
  encoder_fwd_bwd   the real ``networks.ViewEncoder`` (its config from the preset's TrainConfig
                    through ``agent.encoder_config``: params float32, convs / Dense in the compute
                    dtype) forward + gradient wrt its params (not wrt the pixels) of a scalar,
                    ``sum(embeddings * w)`` with a fixed random ``w``, on the joint pass of one
                    PPO minibatch update: 2 x minibatch x V images (clean + masked branch, one
                    encoder call, ``joint_encoder_pass``)
  encoder_fwd       forward only on minibatch x V images (the next-observation pass of L_dyn)
  convs_only_fwd_bwd  the same convolutions as plain ``jax.lax.conv_general_dilated`` (NHWC /
                    HWIO, same strides, VALID, same dtype; no bias, ReLU, Dense or LayerNorm),
                    forward + VJP wrt every kernel, which takes the VJP wrt every layer's input
                    but the first's (what backprop computes): the floor of the conv part
  convs_relu_fwd_bwd  the same with a ReLU after each conv (still no bias, Dense or LayerNorm):
                    what the activations' elementwise passes add to the bare convs

Each: median ms per call of ``--repeats`` calls after a warm-up call (compile + one run, kept
as ``first_s``), timed with ``jax.block_until_ready``; every output (embeddings, all gradients,
the last conv's output) is returned, so XLA can drop none of the work, and inputs are call
arguments, so nothing is hoisted. FLOPs are XLA's count (``cost_analysis`` of the same function
lowered for the CPU backend from ShapeDtypeStructs, ``benchmarks.train.xla_flops``:
GPU plugins give none before compiling); TFLOP/s = FLOPs / median time, and ``vs_matmul`` = that
rate / the matmul's. Per preset also ``elementwise_overhead`` = encoder_fwd_bwd ms - convs_only
ms (bias, ReLU, their gradients, flatten + Dense + LayerNorm, the float32 param casts).

"What the target asks", per preset and ONE seed: updates per iteration = update_epochs x
num_envs * num_steps / minibatch (all epochs: target-KL early stopping only lowers it), and the
encoder's seconds per iteration = updates x (encoder_fwd_bwd + encoder_fwd) at the measured
times, at the convs-only rate (the encoder's FLOPs / convs_only's TFLOP/s) and at the matmul's
rate (the kernel-work-alone bound), next to the target budget per iteration:
  paper  4M env steps in 30 min  -> 6,400 env steps per iteration -> 2.88 s per iteration
  fast   20,000 env steps/s      -> 32,768 env steps per iteration -> 1.638 s per iteration
Not counted there: the rollout's acting forward passes (num_envs x V images per env step), the
fusion transformer, heads, losses, optimiser and the rest of the update.

Shapes (V = ``--views``, 3: Meta-World's cameras; C = 3 x frame_stack; H = W = crop_size, the
training minibatch's random crop; float32 pixels in [-1, 1], as ``MFSCEncoder`` hands them on):
  paper  minibatch 64, crop 108: encoder_fwd_bwd (384, 108, 108, 3), encoder_fwd (192, ...)
  fast   minibatch 512, crop 56: encoder_fwd_bwd (3072, 56, 56, 3), encoder_fwd (1536, ...)
  convs (4 layers, 64 channels, 3x3, strides 2,1,1,1, VALID): 108 -> 53 -> 51 -> 49 -> 47;
  56 -> 27 -> 25 -> 23 -> 21.

  python -m benchmarks.conv_ceiling --out conv_ceiling.json              # GPU: paper,fast bf16
  python -m benchmarks.conv_ceiling --dtype float32 --presets fast --repeats 50
  python -m benchmarks.conv_ceiling --tiny --out /tmp/cc.json            # CPU smoke run

``--tiny`` shrinks every preset (minibatch 4, crop 28, 8 channels, latent 32; layers kept),
the matmul (n = 256) and the repeats (2), so it runs in seconds on a CPU; its numbers are a
smoke test only. The JSON (``--out``) is rewritten after every measurement, so a run stopped by
a time limit keeps what it measured. Imports only jax / flax / optax (mfsc_jax.ppo's imports
include no mujoco or warp): no wheels needed on a device machine.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import subprocess
import sys
from typing import Any, Callable, Dict, List, Optional

import flax
import jax
import jax.numpy as jnp

from benchmarks.train import timed_calls, xla_flops
from mfsc_jax import agent as agent_lib
from mfsc_jax import config as config_lib
from mfsc_jax import networks

MEASUREMENTS = ("encoder_fwd_bwd", "encoder_fwd", "convs_only_fwd_bwd", "convs_relu_fwd_bwd")
# the target's env steps per second per seed: paper 4M env steps in 30 min, fast 20k/s
TARGET_ENV_STEPS_PER_S = {"paper": 4_000_000 / 1800.0, "fast": 20_000.0}
TARGET_TEXT = {"paper": "4M env steps in 30 min", "fast": "20,000 env steps/s"}
TINY = dict(
  minibatch_size=4,
  image_size=32,
  crop_size=28,
  mask_grid=7,
  cnn_channels=8,
  latent_dim=32,
  fusion_heads=2,
)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _git_commit() -> Optional[str]:
  try:
    r = subprocess.run(
      ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=10
    )
    return r.stdout.strip() or None if r.returncode == 0 else None
  except (OSError, subprocess.SubprocessError):
    return None


def time_call(fn: Callable[[], Any], repeats: int) -> Dict[str, Any]:
  """``benchmarks.train.timed_calls`` -> {"ms": median, "times_ms": all, "first_s": the first
  call (compile + one run)}."""
  first, ts = timed_calls(fn, repeats)
  ts = [t * 1e3 for t in ts]
  return {"ms": statistics.median(ts), "times_ms": ts, "first_s": first}


def conv_shapes(view_cfg, height: int, channels_in: int) -> List[Dict[str, Any]]:
  """Each conv layer of ``view_cfg`` on ``height x height x channels_in`` inputs (VALID)."""
  layers, h, c = [], height, channels_in
  for i in range(view_cfg.num_layers):
    s = view_cfg.first_stride if i == 0 else 1
    oh = (h - view_cfg.kernel_size) // s + 1
    if oh < 1:
      raise config_lib.ConfigError(
        f"crop {height} is too small for {view_cfg.num_layers} "
        f"{view_cfg.kernel_size}x{view_cfg.kernel_size} VALID convs"
      )
    layers.append({"in": [h, h, c], "out": [oh, oh, view_cfg.channels], "stride": s})
    h, c = oh, view_cfg.channels
  return layers


def make_config(name: str, dtype: str, tiny: bool) -> config_lib.TrainConfig:
  over: Dict[str, Any] = {"compute_dtype": dtype}
  if tiny:
    over.update(TINY)
  cfg = config_lib.preset(name, **over)
  config_lib.validate(cfg)
  return cfg


def bench_preset(
  name: str, args, out: Dict[str, Any], matmul_tflops: Optional[float], save: Callable[[], None]
) -> Dict[str, Any]:
  """Measures ``MEASUREMENTS`` of preset ``name`` into ``out``; ``save()`` after each."""
  cfg = make_config(name, args.dtype, args.tiny)
  dtype = jnp.dtype(cfg.compute_dtype)
  view_cfg = agent_lib.encoder_config(cfg).view
  V, mb, H, C = args.views, cfg.minibatch_size, cfg.crop_size, 3 * cfg.frame_stack
  n_joint, n_next = 2 * mb * V, mb * V
  layers = conv_shapes(view_cfg, H, C)
  out.update(
    {
      "preset": name,
      "minibatch": mb,
      "views": V,
      "crop": H,
      "channels_in": C,
      "view_encoder": {
        "channels": view_cfg.channels,
        "num_layers": view_cfg.num_layers,
        "kernel_size": view_cfg.kernel_size,
        "first_stride": view_cfg.first_stride,
        "embed_dim": view_cfg.embed_dim,
        "dtype": str(dtype),
      },
      "conv_layers": layers,
      "update_epochs": cfg.update_epochs,
      "num_envs": cfg.num_envs,
      "num_steps": cfg.num_steps,
      "dyn": cfg.dyn,
      "measurements": {},
    }
  )

  enc = networks.ViewEncoder(view_cfg)
  key = jax.random.PRNGKey(0)
  k_par, k_x, k_xn, k_w, k_k, k_ct = jax.random.split(key, 6)
  x = jax.random.uniform(k_x, (n_joint, H, H, C), jnp.float32, -1.0, 1.0)
  xn = jax.random.uniform(k_xn, (n_next, H, H, C), jnp.float32, -1.0, 1.0)
  w = jax.random.normal(k_w, (n_joint, view_cfg.embed_dim), jnp.float32)
  params = jax.jit(enc.init)(k_par, xn[:1])

  def enc_fwd_bwd(params, x, w):  # d/dparams of sum(embeddings * w); pixels not differentiated
    loss, grads = jax.value_and_grad(lambda p: jnp.sum(enc.apply(p, x) * w))(params)
    return loss, grads

  def enc_fwd(params, x):
    return enc.apply(params, x)

  kernels = []
  for lay, kk in zip(layers, jax.random.split(k_k, len(layers))):
    cin, cout = lay["in"][2], lay["out"][2]
    shape = (view_cfg.kernel_size, view_cfg.kernel_size, cin, cout)
    kernels.append(
      (jax.random.normal(kk, shape, jnp.float32) / (view_cfg.kernel_size * cin**0.5)).astype(dtype)
    )
  strides = [lay["stride"] for lay in layers]
  oh = layers[-1]["out"]
  ct = jax.random.normal(k_ct, (n_joint, oh[0], oh[1], oh[2]), jnp.float32).astype(dtype)
  xc = x.astype(dtype)

  def convs(ks, x, relu=False):
    for k, s in zip(ks, strides):
      x = jax.lax.conv_general_dilated(
        x, k, (s, s), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
      )
      x = jax.nn.relu(x) if relu else x
    return x

  def convs_fwd_bwd(ks, x, ct, relu=False):  # forward + VJP wrt the kernels (and so every
    y, vjp = jax.vjp(lambda ks: convs(ks, x, relu), ks)  # layer's input but x's)
    return y, vjp(ct)[0]

  cases = {
    "encoder_fwd_bwd": (enc_fwd_bwd, (params, x, w), n_joint),
    "encoder_fwd": (enc_fwd, (params, xn), n_next),
    "convs_only_fwd_bwd": (convs_fwd_bwd, (kernels, xc, ct), n_joint),
    "convs_relu_fwd_bwd": (
      lambda ks, x, ct: convs_fwd_bwd(ks, x, ct, relu=True),
      (kernels, xc, ct),
      n_joint,
    ),
  }
  for m in MEASUREMENTS:
    fn, fargs, images = cases[m]
    r: Dict[str, Any] = {
      "images": images,
      "shape": [images, H, H, C],
      "input_dtype": str(fargs[1].dtype),
    }
    try:
      r["flops"] = xla_flops(fn, *fargs)
    except Exception as e:  # noqa: BLE001 -- timing still counts without a FLOP count
      r["flops"], r["flops_error"] = None, f"{type(e).__name__}: {e}"
    jitted = jax.jit(fn)
    r.update(time_call(lambda: jitted(*fargs), args.repeats))
    r["tflops"] = r["flops"] / (r["ms"] * 1e-3) / 1e12 if r["flops"] else None
    r["vs_matmul"] = r["tflops"] / matmul_tflops if r["tflops"] and matmul_tflops else None
    out["measurements"][m] = r
    save()

  ms = out["measurements"]
  over = ms["encoder_fwd_bwd"]["ms"] - ms["convs_only_fwd_bwd"]["ms"]
  out["elementwise_overhead_ms"] = over
  out["elementwise_overhead_pct"] = 100.0 * over / ms["encoder_fwd_bwd"]["ms"]

  updates = cfg.update_epochs * cfg.num_minibatches
  fb, fw = ms["encoder_fwd_bwd"], ms["encoder_fwd"]
  per_update_s = (fb["ms"] + (fw["ms"] if cfg.dyn else 0.0)) * 1e-3
  flops_known = fb["flops"] and (fw["flops"] or not cfg.dyn)
  per_update_flops = (fb["flops"] + (fw["flops"] if cfg.dyn else 0.0)) if flops_known else None
  rate = lambda tflops: (
    updates * per_update_flops / (tflops * 1e12) if per_update_flops and tflops else None
  )
  target_sps = TARGET_ENV_STEPS_PER_S.get(name)
  budget = cfg.batch_size / target_sps if target_sps else None
  enc_s = updates * per_update_s
  out["target"] = {
    "target": TARGET_TEXT.get(name),
    "env_steps_per_iteration": cfg.batch_size,
    "updates_per_iteration": updates,
    "budget_s_per_iteration": budget,
    "encoder_s_per_iteration": enc_s,
    "encoder_s_per_iteration_at_convs_only_rate": rate(ms["convs_only_fwd_bwd"]["tflops"]),
    "encoder_s_per_iteration_at_matmul_rate": rate(matmul_tflops),
    "encoder_fraction_of_budget": enc_s / budget if budget else None,
  }
  save()
  return out


def bench_matmul(n: int, dtype: str, repeats: int) -> Dict[str, Any]:
  ka, kb = jax.random.split(jax.random.PRNGKey(1))
  a = jax.random.normal(ka, (n, n), jnp.float32).astype(dtype)
  b = jax.random.normal(kb, (n, n), jnp.float32).astype(dtype)
  mm = jax.jit(jnp.matmul)
  r: Dict[str, Any] = {"n": n, "dtype": dtype, "flops": 2.0 * n**3}
  r.update(time_call(lambda: mm(a, b), repeats))
  r["tflops"] = r["flops"] / (r["ms"] * 1e-3) / 1e12
  return r


def _f(x, fmt: str) -> str:
  return "-" if x is None else format(x, fmt)


def table(results: Dict[str, Any]) -> str:
  mm = results.get("matmul") or {}
  lines = [
    f"device: {results['device']}  (jax {results['jax']}, {results['dtype']})",
    "",
    "| preset | measurement | images | ms | GFLOP | TFLOP/s | vs matmul |",
    "|---|---|---:|---:|---:|---:|---:|",
  ]
  if mm:
    lines.append(
      f"| - | matmul {mm['n']}^3 | - | {mm['ms']:.3f} | {mm['flops'] / 1e9:.4g} "
      f"| {mm['tflops']:.2f} | 1.00 |"
    )
  for p in results["presets"]:
    for m, r in p.get("measurements", {}).items():
      lines.append(
        f"| {p['preset']} | {m} | {r['images']} | {r['ms']:.3f} "
        f"| {_f(r['flops'] and r['flops'] / 1e9, '.4g')} | {_f(r['tflops'], '.2f')} "
        f"| {_f(r['vs_matmul'], '.3f')} |"
      )
  lines.append("")
  for p in results["presets"]:
    if "elementwise_overhead_ms" in p:
      lines.append(
        f"{p['preset']}: elementwise overhead = encoder_fwd_bwd - convs_only_fwd_bwd "
        f"= {p['elementwise_overhead_ms']:.3f} ms "
        f"({p['elementwise_overhead_pct']:.1f}% of encoder_fwd_bwd)"
      )
  lines += [
    "",
    "What the target asks (one seed; encoder = updates x (fwd_bwd + fwd)):",
    "",
    "| preset | target | env steps/iter | updates/iter | encoder s/iter measured "
    "| at convs-only rate | at matmul rate | budget s/iter | measured / budget |",
    "|---|---|---:|---:|---:|---:|---:|---:|---:|",
  ]
  for p in results["presets"]:
    t = p.get("target")
    if t:
      lines.append(
        f"| {p['preset']} | {t['target'] or '-'} | {t['env_steps_per_iteration']} "
        f"| {t['updates_per_iteration']} | {t['encoder_s_per_iteration']:.3f} "
        f"| {_f(t['encoder_s_per_iteration_at_convs_only_rate'], '.3f')} "
        f"| {_f(t['encoder_s_per_iteration_at_matmul_rate'], '.3f')} "
        f"| {_f(t['budget_s_per_iteration'], '.3f')} "
        f"| {_f(t['encoder_fraction_of_budget'], '.2f')} |"
      )
  return "\n".join(lines)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(
    prog="python -m benchmarks.conv_ceiling",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  p.add_argument(
    "--presets",
    default="paper,fast",
    help=f"comma list of presets, from {', '.join(config_lib.PRESETS)}",
  )
  p.add_argument(
    "--dtype", default="bfloat16", help=f"compute dtype, one of {', '.join(config_lib.DTYPES)}"
  )
  p.add_argument("--views", type=int, default=3, help="views per sample (Meta-World: 3)")
  p.add_argument(
    "--matmul-n", type=int, default=None, help="baseline matmul size (8192; --tiny: 256)"
  )
  p.add_argument("--repeats", type=int, default=None, help="timed calls each (20; --tiny: 2)")
  p.add_argument("--tiny", action="store_true", help="shrink everything (CPU smoke run)")
  p.add_argument("--out", default=None, help="write results JSON here (after every measurement)")
  args = p.parse_args(argv)
  presets = [x for x in args.presets.split(",") if x]
  bad = [x for x in presets if x not in config_lib.PRESETS]
  if bad or not presets:
    p.error(
      f"--presets: unknown preset(s) {', '.join(bad) or '(none given)'}; valid presets: "
      f"{', '.join(config_lib.PRESETS)}"
    )
  if args.dtype not in config_lib.DTYPES:
    p.error(f"--dtype: unknown dtype {args.dtype!r}; valid: {', '.join(config_lib.DTYPES)}")
  if args.views < 1:
    p.error(f"--views must be >= 1 (got {args.views})")
  args.matmul_n = args.matmul_n or (256 if args.tiny else 8192)
  args.repeats = args.repeats or (2 if args.tiny else 20)
  try:  # config errors (e.g. a crop too small for the convs) before anything compiles
    for name in presets:
      cfg = make_config(name, args.dtype, args.tiny)
      conv_shapes(agent_lib.encoder_config(cfg).view, cfg.crop_size, 3 * cfg.frame_stack)
  except config_lib.ConfigError as e:
    p.error(str(e))

  dev = jax.devices()[0]
  results: Dict[str, Any] = {
    "benchmark": "conv_ceiling",
    "device": dev.device_kind,
    "platform": dev.platform,
    "jax": jax.__version__,
    "flax": flax.__version__,
    "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    "git_commit": _git_commit(),
    "argv": sys.argv if argv is None else list(argv),
    "dtype": args.dtype,
    "tiny": args.tiny,
    "repeats": args.repeats,
    "matmul": None,
    "presets": [],
  }

  def save():
    if args.out:
      tmp = args.out + ".part"
      with open(tmp, "w") as f:
        json.dump(results, f, indent=1, default=str)
      os.replace(tmp, args.out)

  results["matmul"] = bench_matmul(args.matmul_n, args.dtype, args.repeats)
  save()
  print(
    f"matmul {args.matmul_n}: {results['matmul']['ms']:.3f} ms, "
    f"{results['matmul']['tflops']:.2f} TFLOP/s",
    flush=True,
  )
  for name in presets:
    r: Dict[str, Any] = {}
    results["presets"].append(r)
    bench_preset(name, args, r, results["matmul"]["tflops"], save)
    print(
      f"{name}: " + ", ".join(f"{m} {v['ms']:.3f} ms" for m, v in r["measurements"].items()),
      flush=True,
    )
  print(table(results), flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
