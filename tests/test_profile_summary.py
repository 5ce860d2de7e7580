"""benchmarks.profile_summary on a real jax.profiler trace (CPU) and on hand-made events."""

import json

import jax
import jax.numpy as jnp
import pytest

from benchmarks import profile_summary as ps
from benchmarks import train


def test_summary_of_a_real_trace_names_the_program_and_its_ops(tmp_path):
  f = jax.jit(lambda x: jnp.tanh(x @ x.T).sum())
  x = jnp.ones((128, 128))
  f(x).block_until_ready()
  with jax.profiler.trace(str(tmp_path), create_perfetto_trace=True):
    for _ in range(3):
      f(x).block_until_ready()
  path = ps.find_trace(str(tmp_path))
  summary = ps.summarise(ps.load_events(path), device_only=False)
  names = {n for s in summary.values() for n in s["ops"]}
  assert any("PjitFunction" in n for n in names), sorted(names)[:20]
  assert any(n.startswith(("dot", "ynn_fusion", "fusion")) for n in names), sorted(names)[:20]
  for s in summary.values():  # ops and their suffix-free groups share one total
    assert abs(sum(s["ops"].values()) - s["busy_us"]) < 1e-6 * max(s["busy_us"], 1)
    assert abs(sum(s["groups"].values()) - s["busy_us"]) < 1e-6 * max(s["busy_us"], 1)
  assert "PjitFunction" in ps.report(summary)


def test_device_threads_are_kept_and_numbered_ops_grouped():
  ev = [
    {"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
    {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/device:GPU:0"}},
    {"ph": "M", "pid": 2, "tid": 7, "name": "thread_name", "args": {"name": "Stream #7"}},
    {"ph": "X", "pid": 1, "tid": 1, "ts": 0, "dur": 1000, "name": "host work"},
    {"ph": "X", "pid": 2, "tid": 7, "ts": 0, "dur": 30, "name": "fusion.12"},
    {"ph": "X", "pid": 2, "tid": 7, "ts": 40, "dur": 50, "name": "fusion.3"},
    {"ph": "X", "pid": 2, "tid": 7, "ts": 100, "dur": 20, "name": "render_megakernel"},
  ]
  s = ps.summarise(ev)
  assert list(s) == [("/device:GPU:0", "Stream #7")]
  t = s[("/device:GPU:0", "Stream #7")]
  assert t["busy_us"] == 100 and t["span_us"] == 120
  assert t["groups"]["fusion"] == 80 and t["groups"]["render_megakernel"] == 20
  assert len(ps.summarise(ev, device_only=False)) == 2
  rows = [r.split(",") for r in ps.ops_csv(s).strip().split("\n")]
  assert rows[0] == ["process", "thread", "group", "op", "calls", "ms"]
  assert [r[2:5] for r in rows[1:]] == [
    ["fusion", "fusion.3", "1"],
    ["fusion", "fusion.12", "1"],
    ["render_megakernel", "render_megakernel", "1"],
  ]
  assert sum(float(r[5]) for r in rows[1:]) == pytest.approx(0.1)  # ms: every op is there


def test_train_benchmark_profiles_the_fused_loop_and_keeps_partial_results(tmp_path):
  out = tmp_path / "b.json"
  assert (
    train.main(
      [
        "--env",
        "toy/reach",
        "--presets",
        "tiny",
        "--tiny",
        "--repeats",
        "1",
        "--pieces",
        "fused",
        "--profile",
        str(tmp_path / "prof"),
        "--out",
        str(out),
      ]
    )
    == 0
  )
  r = json.loads(out.read_text())["presets"][0]
  assert r["fused_sps"] > 0 and r["fused_first_s"] > 0
  assert "physics_s" not in r and "learn_s" not in r  # only the pieces asked for
  # XLA's count of one update is at least the encoder convolutions' multiply-adds, counted by
  # hand: the tiny preset's 2 convs (3x3, 8 channels, VALID; stride 2 then 1) on 28^2 crops,
  # for the 2B clean + masked images with gradients (forward + 2 backward) and B next
  # observations without (forward, for L_dyn's target), B = minibatch 4 x 3 views
  h1 = (28 - 3) // 2 + 1
  h2 = h1 - 2
  conv_fwd = 2 * 9 * (h1 * h1 * 3 * 8 + h2 * h2 * 8 * 8)
  images = 4 * 3
  assert r["update_gflop"] * 1e9 >= conv_fwd * images * (2 * 3 + 1)
  assert r["updates_per_iteration"] == 2  # --tiny: 2 worlds x 4 steps in minibatches of 4, 1 epoch
  assert r["learn_tflop_per_iteration"] == pytest.approx(2 * r["update_gflop"] * 1e-3)
  assert r["fused_tflops"] == pytest.approx(r["learn_tflop_per_iteration"] / r["fused_s"])
  text = (tmp_path / "prof" / "tiny" / "summary.txt").read_text()
  assert "busy" in text and "top ops" in text
  ops = (tmp_path / "prof" / "tiny" / "ops.csv").read_text().strip().split("\n")
  assert ops[0] == "process,thread,group,op,calls,ms" and len(ops) > 2


def test_train_benchmark_keeps_its_timings_when_the_flop_count_fails(tmp_path, monkeypatch):
  # The FLOP count is bookkeeping: on a GPU machine its first version raised (no pre-compile
  # cost analysis there) and took the timings of three runs with it.

  def no_count(trainer):
    raise RuntimeError("XLA gave no cost analysis (None)")

  monkeypatch.setattr(train, "update_flops", no_count)
  out = tmp_path / "b.json"
  assert (
    train.main(
      [
        "--env",
        "toy/reach",
        "--presets",
        "tiny",
        "--tiny",
        "--repeats",
        "1",
        "--pieces",
        "learn",
        "--out",
        str(out),
      ]
    )
    == 0
  )
  r = json.loads(out.read_text())["presets"][0]
  assert r["learn_sps"] > 0
  assert "no cost analysis" in r["update_flops_error"] and "learn_tflops" not in r
