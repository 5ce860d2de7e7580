"""experiments.matrix: the protocol's programs, what runs next, keeping a run."""

import csv
import json
import os
import shutil

import pytest

from experiments import calibration, matrix, ppo_ant, ppo_metaworld
from mfsc_jax import config as config_lib


def _pixel_run(root, name, task, algo, first_seed, steps=4_000_000, seeds=2, **cfg):
  d = os.path.join(root, name)
  os.makedirs(d)
  env = task if task.startswith("ant") else f"metaworld/{task}"
  with open(os.path.join(d, "config.json"), "w") as f:
    json.dump(
      {
        "config": {
          "env": env,
          "algo": algo,
          "seed": 0,
          "first_seed": first_seed,
          "num_envs": 128,
          "num_steps": 32,
          "dyn": False,
          **cfg,
        }
      },
      f,
    )
  with open(os.path.join(d, "metrics.csv"), "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(["iteration", "env_steps", "seed", "episodes", "success_rate", "episode_return"])
    for seed in range(seeds):
      w.writerow([1, steps, seed, 10, 0.5, 100.0])
  return d


@pytest.fixture
def with_preset(monkeypatch):
  monkeypatch.setitem(
    config_lib.PRESETS, matrix.PRESET, dict(config_lib.PRESETS["fast"], num_envs=128)
  )


def test_programs_follow_the_protocol_order_two_seed_keys_each():
  progs = matrix.programs()
  names = [p.name for p in progs]
  assert len(names) == len(set(names))
  # mfsc first on every task (window-open first), then rad, then ppo; keys 0-1 then 2-3
  assert names[:3] == [
    "window-open.mfsc.keys0-1",
    "window-open.mfsc.keys2-3",
    "drawer-close.mfsc.keys0-1",
  ]
  arms = [p.arm.name for p in progs]
  assert arms.index("RAD") == 12 and arms.index("PPO") == 24
  assert {p.task for p in progs if p.arm.name.startswith("MFSC w/o")} == {"box-close"}
  ant = [p for p in progs if p.task.startswith("ant")]
  assert len(ant) == 12 and "--total-timesteps" in ant[0].argv()
  assert ant[0].argv()[ant[0].argv().index("--total-timesteps") + 1] == "5000000"


def test_every_program_is_a_valid_command(with_preset, capsys):
  """Each program's flags pass the real CLI's validation (--dry-run: nothing is compiled)."""
  for prog in matrix.programs()[::2]:
    argv = prog.argv()
    module = ppo_ant if argv[1] == "experiments.ppo_ant" else ppo_metaworld
    assert module.main(argv[2:] + ["--dry-run", "--runs-dir", "/nonexistent"]) == 0, prog.name
  out = capsys.readouterr().out
  assert "first_seed" in out


def test_next_needs_the_recipe_then_skips_kept_and_held_back_programs(
  tmp_path, with_preset, monkeypatch
):
  runs, cal = str(tmp_path / "runs"), str(tmp_path / "cal")
  # a copy without the preset (deleting and restoring the key would reorder the real dict)
  monkeypatch.setattr(
    config_lib, "PRESETS", {k: v for k, v in config_lib.PRESETS.items() if k != matrix.PRESET}
  )
  prog, why = matrix.next_program(runs, cal)
  assert prog is None and "recipe is not chosen" in why
  monkeypatch.setitem(config_lib.PRESETS, matrix.PRESET, config_lib.PRESETS["fast"])
  assert matrix.next_program(runs, cal)[0].name == "window-open.mfsc.keys0-1"
  assert matrix.next_program(runs, cal, seeds=1)[0].name == "window-open.mfsc.keys0-0"
  # a one-seed run of key 0 leaves key 1 of that program
  _pixel_run(runs, "k0", "window-open", "mfsc", 0, seeds=1)
  prog = matrix.next_program(runs, cal)[0]
  assert (
    prog.name == "window-open.mfsc.keys1-1" and prog.argv()[prog.argv().index("--seeds") + 1] == "1"
  )
  _pixel_run(runs, "k1", "window-open", "mfsc", 1, seeds=1)
  assert matrix.next_program(runs, cal)[0].name == "window-open.mfsc.keys2-3"
  # an incomplete run still holds its keys: it is resumed, not started again
  _pixel_run(runs, "b", "window-open", "mfsc", 2, steps=1_000_000)
  # a RAD run does not fill an MFSC cell, and an L_dyn-trained run is another arm
  _pixel_run(runs, "c", "drawer-close", "rad", 0)
  _pixel_run(runs, "d", "drawer-close", "mfsc", 0, dyn=True)
  assert matrix.next_program(runs, cal)[0].name == "drawer-close.mfsc.keys0-1"
  # a task no candidate shape learns from state is held back
  monkeypatch.setattr(matrix, "held_back", lambda root: {"drawer-close": "no shape learns it"})
  assert matrix.next_program(runs, cal)[0].name == "peg-unplug-side.mfsc.keys0-1"


def test_next_programs_side_by_side_take_distinct_keys_in_order(tmp_path, with_preset, capsys):
  runs, cal = str(tmp_path / "runs"), str(tmp_path / "cal")
  _pixel_run(runs, "k0", "window-open", "mfsc", 0, seeds=1)
  progs, _ = matrix.next_programs(runs, cal, seeds=1, count=3)
  assert [p.name for p in progs] == [
    "window-open.mfsc.keys1-1",
    "window-open.mfsc.keys2-2",
    "window-open.mfsc.keys3-3",
  ]
  # without a seed cap a program takes what is left of its pair, then the next cell follows
  progs, _ = matrix.next_programs(runs, cal, count=3)
  assert [p.name for p in progs] == [
    "window-open.mfsc.keys1-1",
    "window-open.mfsc.keys2-3",
    "drawer-close.mfsc.keys0-1",
  ]
  two = ["--runs", runs, "--calibration", cal, "next", "--per-program", "2"]
  assert matrix.main(two + ["--count", "2"]) == 0
  lines = capsys.readouterr().out.splitlines()
  assert len(lines) == 2 and lines[1].endswith("--name window-open.mfsc.keys2-3")
  # the command's default is amendment 6's outcome: a fresh cell's four keys in one program
  assert matrix.main(["--runs", runs, "--calibration", cal, "next", "--count", "2"]) == 0
  assert capsys.readouterr().out.splitlines()[1].endswith("--name drawer-close.mfsc.keys0-3")
  assert matrix.main(["--runs", runs, "--calibration", cal, "next", "--count", "0"]) == 2
  assert "--count must be at least 1" in capsys.readouterr().err


def test_four_keys_a_program_keep_a_cells_remaining_keys_together(tmp_path, with_preset, capsys):
  # amendment 6: a cell may run as one 4-seed program; a cell begun in 2-seed programs finishes
  # in the keys they left, and a kept key between missing ones splits them
  assert len(matrix.programs(4)) * 2 == len(matrix.programs())
  assert matrix.programs(4)[0].name == "window-open.mfsc.keys0-3"
  with pytest.raises(ValueError, match="per_program"):
    matrix.programs(3)
  runs, cal = str(tmp_path / "runs"), str(tmp_path / "cal")
  progs, _ = matrix.next_programs(runs, cal, count=2, per_program=4)
  assert [p.name for p in progs] == ["window-open.mfsc.keys0-3", "drawer-close.mfsc.keys0-3"]
  _pixel_run(runs, "wo01", "window-open", "mfsc", 0, seeds=2)
  _pixel_run(runs, "dc0", "drawer-close", "mfsc", 0, seeds=1)
  _pixel_run(runs, "dc2", "drawer-close", "mfsc", 2, seeds=1)
  progs, _ = matrix.next_programs(runs, cal, count=4, per_program=4)
  assert [p.name for p in progs] == [
    "window-open.mfsc.keys2-3",
    "drawer-close.mfsc.keys1-1",
    "drawer-close.mfsc.keys3-3",
    "peg-unplug-side.mfsc.keys0-3",
  ]
  args = ["--runs", runs, "--calibration", cal, "next", "--per-program", "4", "--count", "4"]
  assert matrix.main(args + ["--seeds", "3"]) == 0
  assert capsys.readouterr().out.splitlines()[-1].endswith("--name peg-unplug-side.mfsc.keys0-2")
  assert (
    matrix.main(
      ["--runs", runs, "--calibration", cal, "next", "--per-program", "2", "--seeds", "3"]
    )
    == 2
  )
  assert "--seeds 3 is more than a program's 2 keys" in capsys.readouterr().err


def _bench(tmp_path, seeds, sps, device="cuda:0", env="metaworld/drawer-close"):
  """A benchmarks.train --out file: the fused piece of the reproduction preset."""
  path = tmp_path / f"s{seeds}.{sps:.0f}.{device.replace(':', '')}.json"
  row = {"preset": matrix.PRESET, "config": {"num_seeds": seeds, "env": env}, "fused_sps": sps}
  path.write_text(json.dumps({"device": device, "presets": [{"preset": "fast"}, row]}))
  return str(path)


def test_cut_applies_amendment_6s_rule_to_two_measurements(tmp_path, capsys):
  two = _bench(tmp_path, 2, 8000.0)
  assert matrix.per_program_from(
    json.load(open(two)), json.load(open(_bench(tmp_path, 4, 9200.0)))
  )[:2] == (4, 1.15)
  assert matrix.main(["cut", two, _bench(tmp_path, 4, 9100.0)]) == 0
  out = capsys.readouterr().out
  assert "(1.14x" in out and out.strip().endswith("per_program=2")
  # one machine, the right seed counts, a file that exists: else one line and exit 2
  for bad, msg in [
    (_bench(tmp_path, 4, 9500.0, device="cuda:1"), "differ in device or env"),
    (_bench(tmp_path, 2, 9500.0), "the 4-seed file measured 2 seeds"),
    (str(tmp_path / "missing.json"), "missing.json"),
  ]:
    assert matrix.main(["cut", two, bad]) == 2
    assert msg in capsys.readouterr().err


def _calibration_run(root, task, shape, seed, success):
  """A calibration run of ``task`` at ``shape`` whose windowed success is ``success`` to 4M."""
  d = os.path.join(root, calibration.run_name(task, shape, seed))
  os.makedirs(d)
  envs, steps = calibration.SHAPES[shape][:2]
  with open(os.path.join(d, "config.json"), "w") as f:
    json.dump({"config": {"num_envs": envs, "num_steps": steps, "total_steps": 4_000_000}}, f)
  with open(os.path.join(d, "metrics.csv"), "w") as f:
    f.write("iteration,env_steps,episodes,success_rate\n")
    f.write("".join(f"{i},{i * 400_000},{10 * i},{success}\n" for i in range(1, 11)))


def test_next_is_provisional_until_the_calibration_decides_and_refuses_another_recipe(
  tmp_path, capsys
):
  runs, cal = str(tmp_path / "runs"), str(tmp_path / "cal")
  assert matrix.preset_shape() == "e128"
  prog, why = matrix.next_program(runs, cal)
  assert prog.name == "window-open.mfsc.keys0-1" and why.startswith("provisional")
  assert matrix.main(["--runs", runs, "--calibration", cal, "next"]) == 0
  out, err = capsys.readouterr()
  assert "--preset reproduction" in out and "provisional" in err
  # the paper shape learns every task and e128 fails hammer: the recipe is paper, not the preset's
  for task in calibration.TASKS:
    for seed in (0, 1):
      _calibration_run(cal, task, "paper", seed, 0.9)
  for seed in (0, 1):
    _calibration_run(cal, "hammer", "e128", seed, 0.0)
  prog, why = matrix.next_program(runs, cal)
  assert prog is None and "chose paper" in why
  assert matrix.main(["--runs", runs, "--calibration", cal, "next"]) == 1


def _state_run(root, task, shape, seed, success, steps=4_000_000):
  """A state run (16 x 400) whose windowed success is ``success`` up to ``steps``."""
  d = os.path.join(root, calibration.run_name(task, shape, seed))
  os.makedirs(d, exist_ok=True)
  with open(os.path.join(d, "config.json"), "w") as f:
    json.dump({"config": {"num_envs": 16, "num_steps": 400, "total_steps": 4_000_000}}, f)
  with open(os.path.join(d, "metrics.csv"), "w") as f:
    f.write("iteration,env_steps,episodes,success_rate\n")
    n = steps // 400_000
    f.write("".join(f"{i},{i * 400_000},10,{success}\n" for i in range(1, n + 1)))


def test_held_back_until_the_sb3_and_v1_check_ends_then_by_its_outcome(tmp_path):
  root = str(tmp_path)
  for task in ("hammer", "box-close"):
    for shape in calibration.COST_ORDER:
      for s in (0, 1):
        _state_run(root, task, shape, s, 0.0)
  pending = matrix.HELD_BECAUSE["pending"]
  assert matrix.held_back(root) == {"box-close": pending, "hammer": pending}
  # SB3 fails both, v1 fails hammer on both seeds: hammer is released (its cells run on the
  # recipe and report the failure); box-close waits for its v1 pair (seed 1 still running)
  for task in ("hammer", "box-close"):
    _state_run(root, task, "sb3", 0, 0.0)
  for s in (0, 1):
    _state_run(root, "hammer", "e128v1", s, 0.0)
  _state_run(root, "box-close", "e128v1", 0, 0.0)
  _state_run(root, "box-close", "e128v1", 1, 0.3, steps=1_600_000)
  assert calibration.state_check(root, "hammer") == {"sb3": False, "v1": False, "outcome": "fails"}
  assert matrix.held_back(root) == {"box-close": pending}
  # seeds 0 and 1 disagree, seed 2 learns too: box-close's cells run on v1's reward
  _state_run(root, "box-close", "e128v1", 1, 0.6)
  assert calibration.state_check(root, "box-close")["outcome"] == "pending"
  _state_run(root, "box-close", "e128v1", 2, 0.6)
  assert matrix.held_back(root) == {} and matrix.rewards(root) == {"box-close": "v1"}
  # SB3 learning a task ours cannot holds it for another reason
  _state_run(root, "hammer", "sb3", 0, 0.7)
  assert matrix.held_back(root)["hammer"] == matrix.HELD_BECAUSE["sb3 learns"]


def test_a_task_on_v1s_reward_gets_the_flag_and_counts_only_its_v1_runs(
  tmp_path, with_preset, monkeypatch
):
  runs, cal = str(tmp_path / "runs"), str(tmp_path / "cal")
  monkeypatch.setattr(matrix, "rewards", lambda root: {"window-open": "v1"})
  prog = matrix.next_program(runs, cal)[0]
  assert prog.name == "window-open.mfsc.keys0-1" and prog.reward_version == "v1"
  argv = prog.argv()
  assert argv[argv.index("--reward-version") + 1] == "v1"
  assert "--reward-version" not in matrix.Program("hammer", matrix.MFSC, 0).argv()
  # a v3 run of that task fills nothing; a v1 run does
  _pixel_run(runs, "v3", "window-open", "mfsc", 0)
  assert matrix.next_program(runs, cal)[0].name == "window-open.mfsc.keys0-1"
  shutil.rmtree(os.path.join(runs, "v3"))
  _pixel_run(runs, "v1", "window-open", "mfsc", 0, reward_version="v1")
  assert matrix.next_program(runs, cal)[0].name == "window-open.mfsc.keys2-3"


def test_keep_copies_config_rounded_metrics_and_run_info(tmp_path):
  src = _pixel_run(str(tmp_path / "runs"), "window-open.mfsc.keys0-1", "window-open", "mfsc", 0)
  out = matrix.keep(src, str(tmp_path / "kept"), "NVIDIA H100 80GB HBM3", "abc1234", "2026-12-24")
  assert os.path.basename(out) == "window-open.mfsc.keys0-1"
  with open(os.path.join(out, "run.json")) as f:
    assert json.load(f)["device"] == "NVIDIA H100 80GB HBM3"
  assert matrix.kept_keys(str(tmp_path / "kept")) == {("window-open", "MFSC"): {0, 1}}


def _with_nefc(run_dir, peaks, env_njmax=None):
  """Rewrites a _pixel_run's metrics with one row per peak (iteration i, seed 0) and sets its
  config.json's env_njmax (None: the key is left out, as in runs written before it existed)."""
  with open(os.path.join(run_dir, "metrics.csv"), "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(["iteration", "env_steps", "seed", "episodes", "success_rate", "env_max_nefc"])
    for i, peak in enumerate(peaks, 1):
      w.writerow([i, 4_000_000 * i // len(peaks), 0, 10, 0.5, peak])
  if env_njmax is not None:
    path = os.path.join(run_dir, "config.json")
    with open(path) as f:
      cfg = json.load(f)
    with open(path, "w") as f:
      json.dump({**cfg, "env_njmax": env_njmax}, f)
  return run_dir


def test_keep_refuses_a_run_whose_worlds_overflowed_njmax(tmp_path):
  runs, kept = str(tmp_path / "runs"), str(tmp_path / "kept")
  at = _with_nefc(_pixel_run(runs, "a", "peg-unplug-side", "mfsc", 0), [88, 160, 160], 160)
  assert os.path.isdir(matrix.keep(at, kept, "d", "c", "2026-12-25"))  # at njmax: nothing dropped
  over = _with_nefc(_pixel_run(runs, "b", "peg-unplug-side", "mfsc", 0), [88, 241, 161], 160)
  with pytest.raises(SystemExit, match=r"njmax 160 in 2 of 3 .*peak 241 at iteration 2"):
    matrix.keep(over, kept, "d", "c", "2026-12-25")
  assert not os.path.exists(os.path.join(kept, "b"))


def test_check_says_whether_runs_stayed_within_njmax(tmp_path, capsys):
  runs = str(tmp_path / "runs")
  ok = _with_nefc(_pixel_run(runs, "ok", "peg-unplug-side", "mfsc", 0), [88, 150], 160)
  bad = _with_nefc(_pixel_run(runs, "bad", "peg-unplug-side", "mfsc", 0), [88, 241], 160)
  assert matrix.main(["check", ok]) == 0
  assert "ok: constraint rows within njmax 160 (peak 150)" in capsys.readouterr().out
  assert matrix.main(["check", ok, bad]) == 1
  out = capsys.readouterr().out
  assert "bad: not keepable: its worlds asked for more constraint rows than njmax 160" in out
  assert matrix.main(["check", str(tmp_path / "missing")]) == 1
  assert "missing: cannot read" in capsys.readouterr().out


def test_keep_refuses_a_run_whose_worlds_dropped_rows_or_contacts(tmp_path):
  # MJX-Warp's overflow flags see every substep (and the contact pool), env_max_nefc only the
  # last substep's rows: a flag refuses the run though every logged nefc is within njmax
  run = _with_nefc(_pixel_run(str(tmp_path / "runs"), "a", "box-close", "mfsc", 0), [88, 90], 256)
  path = os.path.join(run, "metrics.csv")
  with open(path, newline="") as f:
    rows = list(csv.DictReader(f))
  with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, [*rows[0], "env_max_dropped"])
    w.writeheader()
    w.writerows([{**r, "env_max_dropped": d} for r, d in zip(rows, (0, 1))])
  with pytest.raises(
    SystemExit, match=r"dropped constraint rows or contacts .* 1 of 2 .* iteration 2.*: NEFC \("
  ):
    matrix.keep(run, str(tmp_path / "kept"), "d", "c", "2026-12-25")
  # the value is the worst world's bitmask of buffer flags: 12 = NARROWPHASE | BROADPHASE
  with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, [*rows[0], "env_max_dropped"])
    w.writeheader()
    w.writerows([{**r, "env_max_dropped": d} for r, d in zip(rows, ("12.0", "0.0"))])
  with pytest.raises(SystemExit, match="iteration 1.*flags seen: BROADPHASE, NARROWPHASE$"):
    matrix.keep(run, str(tmp_path / "kept"), "d", "c", "2026-12-25")


def _with_column(run_dir, column, values):
  """Adds ``column`` to a run's metrics.csv, one value per row."""
  path = os.path.join(run_dir, "metrics.csv")
  with open(path, newline="") as f:
    rows = list(csv.DictReader(f))
  with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, [*rows[0], column])
    w.writeheader()
    w.writerows([{**r, column: v} for r, v in zip(rows, values)])
  return run_dir


def test_keep_refuses_an_overflowed_contact_pool(tmp_path):
  runs, kept = str(tmp_path / "runs"), str(tmp_path / "kept")
  ok = _with_nefc(_pixel_run(runs, "a", "box-close", "mfsc", 0), [88, 90], 512)
  _with_column(ok, "env_max_pool_use", ["0.41", "1.0"])  # full, not past it
  assert os.path.isdir(matrix.keep(ok, kept, "d", "c", "2026-12-25"))
  with open(os.path.join(kept, "a", "run.json")) as f:
    buffers = json.load(f)["buffers"]
  assert buffers == {
    "njmax": 512,
    "peak_nefc": 90.0,
    "peak_pool_use": 1.0,
    "epa_horizon_rows": 0,
    "rows": 2,
  }
  over = _with_nefc(_pixel_run(runs, "b", "box-close", "mfsc", 0), [88, 90], 512)
  _with_column(over, "env_max_pool_use", ["0.41", "1.07"])
  with pytest.raises(SystemExit, match=r"contact pool overflowed .* 1 of 2 .*peak 1.07x"):
    matrix.keep(over, kept, "d", "c", "2026-12-25")


def test_epa_horizon_refuses_a_run_only_past_amendment_7s_share(tmp_path, capsys):
  # EPA's fixed horizon loses one pair's contact for one substep: a run is refused when that
  # happened in more than 1% of its (iteration, seed) rows
  runs, kept = str(tmp_path / "runs"), str(tmp_path / "kept")
  assert matrix.EPA_ROW_SHARE == 0.01
  rare = _with_nefc(_pixel_run(runs, "rare", "peg-unplug-side", "mfsc", 0), [150] * 100, 384)
  _with_column(rare, "env_max_epa_horizon", ["1"] + ["0"] * 99)  # 1 of 100: at the share
  assert matrix.main(["check", rare]) == 0
  assert "EPA horizon in 1 of 100 rows" in capsys.readouterr().out
  matrix.keep(rare, kept, "d", "c", "2026-12-25")
  with open(os.path.join(kept, "rare", "run.json")) as f:
    assert json.load(f)["buffers"]["epa_horizon_rows"] == 1
  often = _with_nefc(_pixel_run(runs, "often", "peg-unplug-side", "mfsc", 0), [150] * 100, 384)
  _with_column(often, "env_max_epa_horizon", ["1", "1"] + ["0"] * 98)
  with pytest.raises(SystemExit, match=r"EPA's fixed horizon .* in 2 of 100 .* amendment 7's 1%"):
    matrix.keep(often, kept, "d", "c", "2026-12-25")


def test_keep_without_env_njmax_checks_the_tasks_current_njmax(tmp_path):
  from envs.metaworld import tasks

  njmax = tasks.spec("drawer-close").njmax
  run = _pixel_run(str(tmp_path / "runs"), "a", "drawer-close", "mfsc", 0)
  _with_nefc(run, [njmax + 1])
  with pytest.raises(SystemExit, match=f"njmax {njmax} in 1 of 1"):
    matrix.keep(run, str(tmp_path / "kept"), "d", "c", "2026-12-25")
  # a run with no env_max_nefc column (older logs) has nothing to check
  plain = _pixel_run(str(tmp_path / "runs"), "b", "drawer-close", "mfsc", 0)
  assert os.path.isdir(matrix.keep(plain, str(tmp_path / "kept"), "d", "c", "2026-12-25"))


def test_list_shows_four_key_programs_kept_once_all_their_keys_are(tmp_path, with_preset, capsys):
  runs, cal = str(tmp_path / "runs"), str(tmp_path / "cal")
  _pixel_run(runs, "a", "window-open", "mfsc", 0, seeds=2)
  assert matrix.main(["--runs", runs, "--calibration", cal, "list"]) == 0
  lines = capsys.readouterr().out.splitlines()
  assert len(lines) == len(matrix.programs(4))
  assert lines[0].split() == ["window-open.mfsc.keys0-3", "to", "run"]  # keys 2-3 are missing
  _pixel_run(runs, "b", "window-open", "mfsc", 2, seeds=2)
  assert matrix.main(["--runs", runs, "--calibration", cal, "list"]) == 0
  assert capsys.readouterr().out.splitlines()[0].split() == ["window-open.mfsc.keys0-3", "kept"]
