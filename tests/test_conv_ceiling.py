"""benchmarks/conv_ceiling.py on the CPU: the --tiny run writes every measurement, its convs-only
FLOP count is the four convolutions' forward + backward by hand, and bad arguments fail clearly
(ops/tests/test_gpu_campaign.py runs it through the campaign's `ceiling` step)."""

import json

import pytest

from benchmarks import conv_ceiling


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
  out = tmp_path_factory.mktemp("cc") / "cc.json"
  assert conv_ceiling.main(["--tiny", "--out", str(out)]) == 0
  return json.loads(out.read_text())


def _conv_flops(images, crop, c_in, channels, layers, k=3, first_stride=2):
  """Forward FLOPs of each VALID conv layer: 2 * outH * outW * Cout * Cin * k * k per image."""
  fwd, h, c = [], crop, c_in
  for i in range(layers):
    s = first_stride if i == 0 else 1
    h = (h - k) // s + 1
    fwd.append(2 * images * h * h * channels * c * k * k)
    c = channels
  return fwd


def test_tiny_run_records_every_measurement(tiny):
  assert tiny["matmul"]["ms"] > 0 and tiny["matmul"]["tflops"] > 0
  assert tiny["matmul"]["flops"] == 2 * 256**3
  assert tiny["device"] and tiny["jax"] and tiny["date"] and tiny["dtype"] == "bfloat16"
  assert [p["preset"] for p in tiny["presets"]] == ["paper", "fast"]
  for p in tiny["presets"]:
    ms = p["measurements"]
    assert set(ms) == set(conv_ceiling.MEASUREMENTS)
    for name, r in ms.items():
      assert r["ms"] > 0 and r["flops"] > 0 and r["tflops"] > 0 and r["vs_matmul"] > 0, name
      assert len(r["times_ms"]) == 2
    mb, v = p["minibatch"], p["views"]
    assert (mb, v, p["crop"], p["channels_in"]) == (4, 3, 28, 3)
    assert ms["encoder_fwd_bwd"]["images"] == 2 * mb * v == ms["convs_only_fwd_bwd"]["images"]
    assert ms["encoder_fwd"]["images"] == mb * v
    assert p["elementwise_overhead_ms"] == pytest.approx(
      ms["encoder_fwd_bwd"]["ms"] - ms["convs_only_fwd_bwd"]["ms"]
    )
    t = p["target"]
    assert t["updates_per_iteration"] == p["update_epochs"] * p["num_envs"] * p["num_steps"] // mb
    assert t["encoder_s_per_iteration"] == pytest.approx(
      t["updates_per_iteration"] * (ms["encoder_fwd_bwd"]["ms"] + ms["encoder_fwd"]["ms"]) / 1e3
    )
    assert t["encoder_s_per_iteration_at_matmul_rate"] > 0
  budgets = {p["preset"]: p["target"]["budget_s_per_iteration"] for p in tiny["presets"]}
  # paper: 6,400 env steps of 4M in 30 min; fast: 32,768 env steps at 20,000/s
  assert budgets == pytest.approx({"paper": 2.88, "fast": 1.6384})


def test_convs_only_flops_are_the_four_convs_forward_and_backward(tiny):
  for p in tiny["presets"]:
    enc = p["view_encoder"]
    assert enc["num_layers"] == 4
    fwd = _conv_flops(
      p["measurements"]["convs_only_fwd_bwd"]["images"],
      p["crop"],
      p["channels_in"],
      enc["channels"],
      enc["num_layers"],
    )
    # forward + wgrad of every layer + dgrad of layers 2..4 (not of the pixels)
    by_hand = 2 * sum(fwd) + sum(fwd[1:])
    assert p["measurements"]["convs_only_fwd_bwd"]["flops"] == pytest.approx(by_hand, rel=0.03)
    # the real encoder does at least that (plus bias, ReLU, Dense, LayerNorm)
    assert p["measurements"]["encoder_fwd_bwd"]["flops"] >= 0.97 * by_hand


@pytest.mark.parametrize(
  "argv,msg",
  [
    (
      ["--presets", "paper,nosuch"],
      "unknown preset(s) nosuch; valid presets: paper, fast, reproduction, tiny",
    ),
    (["--dtype", "float16"], "unknown dtype 'float16'; valid: float32, bfloat16"),
  ],
)
def test_bad_arguments_fail_with_a_clear_error(argv, msg, capsys, tmp_path):
  out = tmp_path / "cc.json"
  with pytest.raises(SystemExit) as e:
    conv_ceiling.main(["--tiny", "--out", str(out)] + argv)
  assert e.value.code == 2
  assert msg in capsys.readouterr().err
  assert not out.exists()  # failed before measuring anything
