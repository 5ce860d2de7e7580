"""benchmarks.sweep_tables (through results_tables --sweep): a sweep's files become RESULTS.md's
section and the README's ratios, each figure median (min-max), "not measured" where a file or a
benchmark is missing, and --write replaces only the marked section."""

import json

import pytest

from benchmarks import results_tables as rt
from benchmarks import sweep_tables as st


def _s(med, lo, hi):
  return {"median": med, "min": lo, "max": hi, "n": 5}


def _row(policy, n, key, s, ncon=0.0, speedup=1.0):
  return {
    "policy": policy,
    "workers": n,
    "num_envs": n,
    key: s,
    "speedup_vs_first": speedup,
    "breakdown_median": {"ncon_per_env_step": ncon},
  }


RENDER = {
  "tool": "benchmarks.render",
  "views": ["view1", "view2", "view3"],
  "jax_device": "NVIDIA H100",
  "host_device": {"cpu_count": 16},
  "mujoco_gl": "egl",
  "date": "2026-12-25 10:00 UTC",
  "commit": "abc1234",
  "repeats": 5,
  "mjx": [
    {
      "size": 64,
      "batch": 4096,
      "policy": "scripted",
      "first_call_s": 1.25,
      "images_per_s": _s(200000.0, 190000.0, 210000.0),
    }
  ],
  "mujoco_renderer_sweeps": [
    {
      "size": 64,
      "best": {"scripted/shm": {"workers": 8, "images_per_s": 4000.0}},
      "rows": [
        _row("scripted", 1, "images_per_s", _s(500.0, 480.0, 510.0), 7.0),
        _row("scripted", 8, "images_per_s", _s(4000.0, 3900.0, 4100.0), 7.0, 8.0),
      ],
    }
  ],
}

PHYSICS = {
  "tool": "benchmarks.physics",
  "device": "gpu:NVIDIA H100",
  "host_device": {"cpu_count": 16},
  "date": "2026-12-25 10:05 UTC",
  "commit": "abc1234",
  "repeats": 5,
  "tasks": {
    "drawer-close": {
      "native": {"random": _s(2400.0, 2300.0, 2500.0), "scripted": _s(2000.0, 1900.0, 2100.0)},
      "native_physics": _s(5000.0, 4900.0, 5100.0),
      "pool_best": {
        "random/shm": {"workers": 16, "env_steps_per_s": 30000.0},
        "scripted/shm": {"workers": 16, "env_steps_per_s": 25000.0},
      },
      "pool_sweep": {
        "config": {"envs_per_worker": 4},
        "rows": [_row("random", 1, "env_steps_per_s", _s(2300.0, 2200.0, 2400.0))],
      },
      "mjx": {
        "4096": {
          "random": {**_s(400000.0, 390000.0, 410000.0), "contacts_per_world_step": 0.5},
          "contact": {**_s(300000.0, 290000.0, 310000.0), "contacts_per_world_step": 6.0},
        }
      },
    }
  },
}

TRAIN = {
  "device": "cuda:0",
  "date": "2026-12-25 10:10 UTC",
  "commit": "abc1234",
  "repeats": 5,
  "presets": [
    {
      "preset": "paper",
      "world_batch": 16,
      "rollout_steps": 400,
      "config": {"num_seeds": 1},
      "fused_sps": 1200.0,
      "fused_sps_spread": _s(1200.0, 1150.0, 1250.0),
      "fused_s_spread": _s(5.33, 5.12, 5.57),
      "baseline": {
        "image_size": 128,
        "mujoco_gl": "egl",
        "best": {"workers": 16, "sps": 600.0, "iteration_s": 10.7},
        "rows": [
          {
            "workers": 16,
            "iteration": "composed",
            "sps": _s(600.0, 580.0, 620.0),
            "collect_sps": _s(1000.0, 950.0, 1050.0),
            "iteration_s": _s(10.7, 10.3, 11.0),
            "worker_render_ms": _s(9.5, 9.0, 10.25),
          }
        ],
      },
    }
  ],
}


def _cells(line):
  return [c.strip() for c in line.strip("|").split("|")]


def _write(d, **docs):
  for name, doc in docs.items():
    (d / f"{name}.json").write_text(json.dumps(doc))


def test_tables_and_ratios_from_a_sweep_directory(tmp_path):
  _write(tmp_path, render=RENDER, physics=PHYSICS, train=TRAIN)
  out = st.section(str(tmp_path))
  lines = out["section"]
  assert lines[0] == st.BEGIN and lines[-1] == st.END
  text = "\n".join(lines)
  assert st.NOT_MEASURED not in text
  assert "NVIDIA H100" in text and "2026-12-25 10:00 UTC" in text and "commit abc1234" in text
  mjx = next(line for line in lines if line.startswith("| 64² | scripted | 4096"))
  assert _cells(mjx) == [
    "64²",
    "scripted",
    "4096",
    "200,000.0 (190,000.0-210,000.0)",
    "1.2",
    "8",
    "4,000.0",
    "50.0x",
  ]
  sweep = next(line for line in lines if line.startswith("| scripted | 8 |"))
  assert _cells(sweep) == ["scripted", "8", "8", "4,000.0 (3,900.0-4,100.0)", "8.00x", "7.00"]
  phys = next(line for line in lines if line.startswith("| drawer-close |"))
  c = _cells(phys)
  assert c[1] == "2,400 (2,300-2,500)" and c[4] == "30,000 (N=16)" and c[6] == "4096"
  assert c[9] == "0.50 / 6.00" and c[10:] == ["13.3x", "12.0x"]
  conv = next(line for line in lines if line.startswith("| conventional | 16 |"))
  assert _cells(conv) == [
    "conventional",
    "16",
    "composed",
    "600.0 (580.0-620.0)",
    "1,000.0 (950.0-1,050.0)",
    "10.70 (10.30-11.00)",
    "1.9 h",
    "9.50 (9.00-10.25)",
  ]
  fused = next(line for line in lines if line.startswith("| fused train_chunk |"))
  assert _cells(fused)[3:] == ["1,200 (1,150-1,250)", "-", "5.33 (5.12-5.57)", "55.6 min", "-"]
  r = "\n".join(out["ratios"])
  assert "50.0x `mujoco.Renderer` at its best N (8 processes" in r
  assert "13.3x the native pool at its best N (16 processes, random" in r
  assert "12.0x the native pool" in r and "2.0x the conventional pipeline at its best N" in r


def test_missing_files_say_not_measured(tmp_path):
  _write(tmp_path, physics=PHYSICS)
  out = st.section(str(tmp_path))
  text = "\n".join(out["section"])
  assert text.count(st.NOT_MEASURED) == 2  # rendering and training; physics is there
  assert "| drawer-close |" in text
  ratios = "\n".join(out["ratios"])
  assert "Rendering ratio: not measured" in ratios and "Training ratio: not measured" in ratios
  # an old-format render file (no sweep) is not a sweep measurement either
  _write(tmp_path, render={"mjx": [], "mujoco_renderer": []})
  assert "\n".join(st.section(str(tmp_path))["section"]).count(st.NOT_MEASURED) == 2


def test_write_replaces_only_the_marked_section(tmp_path, capsys):
  _write(tmp_path, render=RENDER)
  md = tmp_path / "RESULTS.md"
  md.write_text("# Results\n\nkept above\n")
  assert rt.main(["--sweep", str(tmp_path), "--write", str(md)]) == 0
  first = md.read_text()
  assert first.startswith("# Results\n\nkept above\n\n" + st.BEGIN)
  assert first.endswith(st.END + "\n")
  md.write_text(first + "\nkept below\n")
  _write(tmp_path, train=TRAIN)
  assert rt.main(["--sweep", str(tmp_path), "--write", str(md)]) == 0
  second = md.read_text()
  assert second.count(st.BEGIN) == 1 and second.endswith("\nkept below\n")
  assert "| conventional | 16 |" in second and "kept above" in second
  assert "README ratios:" in capsys.readouterr().out
  with pytest.raises(SystemExit):
    rt.main(["--write", str(md), str(tmp_path / "render.json")])
