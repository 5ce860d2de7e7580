"""ops/gpu_campaign.sh and ops/pack_wheels.sh without a GPU: which compute dtype a learning run
gets (`pickdtype`), the analysis of a learning run packed for $OUT (`analyse`), the learner-only
and conv-ceiling benchmarks (`learnab`, `ceiling`), the wheel pieces, a run shipped to another
machine and resumed (`ship`, `stow`, `land`), background learning across calls (`learnbg`,
`follow`, `stopbg`) and the rerun check (`rerun`).

Background runs are checked through /proc (a zombie is not running) and waited for by polling a
file with a generous deadline, so nothing here depends on the machine's speed or on whether an
init process reaps orphans."""

import csv
import io
import json
import lzma
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import tarfile
import time
import uuid

import pytest

from experiments import ppo_metaworld

ROOT = pathlib.Path(__file__).resolve().parents[2]
CAMPAIGN = str(ROOT / "ops" / "gpu_campaign.sh")


def _pick(tmp_path, f32=None, bf16=None, **env):
  for name, s in (("train_s2.json", f32), ("train_s2bf16.json", bf16)):
    if s is not None:
      (tmp_path / name).write_text(json.dumps({"presets": [{"fused_s": s}]}))
  flags = tmp_path / "learn_flags"
  flags.unlink(missing_ok=True)
  r = subprocess.run(
    ["bash", CAMPAIGN, "pickdtype"],
    cwd=tmp_path,
    env={
      **os.environ,
      "OUT": str(tmp_path),
      "LEARN_FLAGS": "--iters-per-chunk 1",
      "LEARN_FLAGS_FILE": str(flags),
      **env,
    },
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert r.returncode == 0, r.stderr
  return flags.read_text().split(), r.stderr


@pytest.mark.parametrize("f32,bf16,picked", [(10.0, 7.0, True), (10.0, 9.0, False)])
def test_bfloat16_only_when_at_least_15_percent_faster(tmp_path, f32, bf16, picked):
  flags, log = _pick(tmp_path, f32, bf16)
  assert flags[:2] == ["--iters-per-chunk", "1"]  # the caller's flags are kept
  assert ("--compute-dtype" in flags) == picked
  assert f"float32 {f32:.2f} s, bfloat16 {bf16:.2f} s" in log


def test_pick_f32_s_stands_in_for_a_missing_float32_benchmark(tmp_path):
  flags, log = _pick(tmp_path, None, 7.0, PICK_F32_S="10.0")
  assert flags[-2:] == ["--compute-dtype", "bfloat16"]
  flags, log = _pick(tmp_path, None, 7.0)  # neither: float32, and it says why
  assert "--compute-dtype" not in flags and "FileNotFoundError" in log


def test_analyse_brings_back_interpretation_and_eval_of_each_learning_run(tmp_path, trained_run):
  # `analyse` runs the real experiments.plot interpret, eval_sweep and fused_spread CLIs on the
  # learn step's runs/gpu_<run> and packs their outputs into one file per run for $OUT, named
  # with only [A-Za-z0-9._-] (the device tool leaves other names behind: "=" -> "-").
  (tmp_path / "runs").mkdir()
  (tmp_path / "runs" / "gpu_e2e.lr=1").symlink_to(trained_run)
  out = tmp_path / "out"
  r = subprocess.run(
    ["bash", CAMPAIGN, "analyse"],
    cwd=tmp_path,
    env={
      **os.environ,
      "OUT": str(out),
      "ANALYSE_RUNS": "e2e.lr=1 missing",
      "PYTHON": sys.executable,
      "EVAL_EPISODES": "2",
      "JAX_PLATFORMS": "cpu",
      "SPREAD_WORLDS": "2",
      "SPREAD_STEPS": "2",
    },
    capture_output=True,
    text=True,
    timeout=600,
  )
  assert r.returncode == 0, r.stdout + r.stderr
  assert "analyse: missing: no checkpoint in runs/gpu_missing" in r.stdout
  assert sorted(p.name for p in out.iterdir()) == ["analysis_e2e.lr-1.tgz"]
  with tarfile.open(out / "analysis_e2e.lr-1.tgz") as tar:
    names = {os.path.basename(n) for n in tar.getnames()}
    assert {
      "attention_gpu_e2e.lr=1.png",
      "gradcam_gpu_e2e.lr=1.png",
      "policy_gpu_e2e.lr=1.png",
      "eval_gpu_e2e.lr=1.csv",
      "eval_gpu_e2e.lr=1.md",
      "fused_spread.csv",
    } <= names, (names, r.stdout, r.stderr)
    csv_member = next(m for m in tar.getmembers() if m.name.endswith("eval_gpu_e2e.lr=1.csv"))
    f = tar.extractfile(csv_member)
    rows = list(csv.DictReader(line.decode() for line in f))
  assert {row["condition"] for row in rows} == {
    "full",
    "missing:view1",
    "missing:view2",
    "missing:view3",
    "missing:random",
  }
  assert {row["episodes"] for row in rows} == {"2"} and {row["n_seeds"] for row in rows} == {"2"}


def test_analyse_cut_off_midway_still_brings_back_the_steps_that_finished(tmp_path, trained_run):
  # The device call's time limit kills the script during the interpretation PNGs (the last and
  # slowest step): the run's tgz in $OUT must already hold fused_spread's and eval_sweep's files.
  (tmp_path / "runs").mkdir()
  (tmp_path / "runs" / "gpu_e2e").symlink_to(trained_run)
  pidfile, out = tmp_path / "campaign.pid", tmp_path / "out"
  wrapper = tmp_path / "py"
  wrapper.write_text(
    "#!/bin/bash\n"
    'if [ "$2" = experiments.plot ]; then\n'
    f"  while [ ! -s {pidfile} ]; do sleep 0.1; done\n"
    f'  kill -9 "$(cat {pidfile})"; exit 1\n'
    "fi\n"
    f'exec {sys.executable} "$@"\n'
  )
  wrapper.chmod(0o755)
  p = subprocess.Popen(
    ["bash", CAMPAIGN, "analyse"],
    cwd=tmp_path,
    env={
      **os.environ,
      "OUT": str(out),
      "ANALYSE_RUNS": "e2e",
      "PYTHON": str(wrapper),
      "EVAL_EPISODES": "1",
      "JAX_PLATFORMS": "cpu",
      "SPREAD_WORLDS": "2",
      "SPREAD_STEPS": "2",
      "PYTHONPATH": str(ROOT),
    },
    stdout=subprocess.PIPE,
    stderr=subprocess.STDOUT,
    text=True,
  )
  pidfile.write_text(str(p.pid))
  log, _ = p.communicate(timeout=600)
  assert p.returncode == -9, log  # killed, as by the limit
  assert sorted(x.name for x in out.iterdir()) == ["analysis_e2e.tgz"], log
  with tarfile.open(out / "analysis_e2e.tgz") as tar:
    names = {os.path.basename(n) for n in tar.getnames()}
  assert {"fused_spread.csv", "eval_gpu_e2e.csv", "eval_gpu_e2e.md"} <= names, (names, log)
  assert not any(n.endswith(".png") for n in names), names  # interpret never finished


_WITHOUT_MUJOCO = """
import importlib.abc, sys
class Absent(importlib.abc.MetaPathFinder):
  def find_spec(self, name, path, target=None):
    if name.split('.')[0] in ('mujoco', 'warp', 'metaworld', 'brax', 'dm_control'):
      raise ModuleNotFoundError(f'No module named {name!r}', name=name)
sys.meta_path.insert(0, Absent())
import envs
from mfsc_jax import ppo
from benchmarks import conv_ceiling, train
env = envs.make('toy/reach', num_envs=2, image_size=32)
print(type(env).__name__, sorted(m for m in sys.modules if m.split('.')[0] == 'mujoco'))
"""


def test_learner_and_toy_env_import_where_mujoco_is_absent():
  # The campaign's wheel-free steps (learnab: benchmarks.train on toy/reach; ceiling:
  # benchmarks.conv_ceiling) run on a device machine that has jax but none of mujoco, warp or
  # metaworld until their wheels arrive.
  r = subprocess.run(
    [sys.executable, "-c", _WITHOUT_MUJOCO],
    cwd=ROOT,
    capture_output=True,
    text=True,
    env={**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"},
    timeout=300,
  )
  assert r.returncode == 0, r.stderr[-3000:]
  assert r.stdout.split() == ["ToyReach", "[]"]


def _learnab(tmp_path, variants):
  return subprocess.run(
    ["bash", CAMPAIGN, "learnab"],
    cwd=ROOT,
    env={
      **os.environ,
      "OUT": str(tmp_path),
      "PYTHON": sys.executable,
      "JAX_PLATFORMS": "cpu",
      "LEARNAB_PRESET": "tiny",
      "TRAIN_SET": "--tiny",
      "LEARNAB_VARIANTS": variants,
    },
    capture_output=True,
    text=True,
    timeout=300,
  )


def test_learnab_times_the_learner_with_each_variants_setting(tmp_path):
  r = _learnab(tmp_path, "flat")
  assert r.returncode == 0, r.stderr[-3000:]
  bench = json.loads((tmp_path / "learn_ab_flat.json").read_text())
  argv = " ".join(bench["argv"])
  assert "flatten_optimizer=true" in argv and "compute_dtype=bfloat16" in argv
  assert "toy/reach" in argv
  assert bench["presets"][0]["learn_s"] > 0
  r = _learnab(tmp_path, "fast")
  assert r.returncode == 2 and "unknown variant fast" in r.stdout


def test_ceiling_step_measures_the_encoder_against_a_matmul(tmp_path):
  r = subprocess.run(
    ["bash", CAMPAIGN, "ceiling"],
    cwd=ROOT,
    env={
      **os.environ,
      "OUT": str(tmp_path),
      "PYTHON": sys.executable,
      "JAX_PLATFORMS": "cpu",
      "CEILING_ARGS": "--tiny --presets tiny --matmul-n 64 --repeats 1",
    },
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert r.returncode == 0, r.stdout + r.stderr
  assert "| tiny | convs_only_fwd_bwd |" in r.stdout
  res = json.loads((tmp_path / "conv_ceiling.json").read_text())
  assert [p["preset"] for p in res["presets"]] == ["tiny"]
  assert res["presets"][0]["target"]["budget_s_per_iteration"] is None  # tiny has no target


def test_pack_wheels_repacks_its_pieces_without_what_the_device_never_runs(tmp_path):
  # ops/pack_wheels.sh on .carry's own xz pieces (no download): drops MuJoCo's Studio viewer
  # and MJX's test models, keeps the rest, and splits into pieces that concatenate back to one
  # xz tar (what gpu_campaign.sh's unpack step reads).
  repo = tmp_path / "repo"
  (repo / "ops").mkdir(parents=True)
  (repo / "ops/pack_wheels.sh").write_bytes((ROOT / "ops/pack_wheels.sh").read_bytes())
  subprocess.run(["git", "init", "-q", str(repo)], check=True)
  site = tmp_path / "site"
  keep = ["mujoco/__init__.py", "mujoco/mjx/__init__.py", "warp/bin/warp.so", "metaworld/x.xml"]
  drop = ["mujoco/experimental/studio/web.wasm", "mujoco/mjx/test_data/a.xml", "warp/examples/e.py"]
  for name in keep + drop:
    (site / name).parent.mkdir(parents=True, exist_ok=True)
    (site / name).write_bytes(os.urandom(300_000))  # incompressible: 2.1 MB of xz
  buf = io.BytesIO()
  with tarfile.open(fileobj=buf, mode="w") as t:
    t.add(site, arcname=".")
  (repo / ".carry/1").mkdir(parents=True)
  (repo / ".carry/1/piece.0").write_bytes(lzma.compress(buf.getvalue()))
  (repo / ".gl").mkdir()
  (repo / ".warpcache").mkdir()
  r = subprocess.run(
    ["bash", "ops/pack_wheels.sh"],
    cwd=repo,
    capture_output=True,
    text=True,
    env={**os.environ, "PIECE_MIB": "1"},
    timeout=300,
  )
  assert r.returncode == 0, r.stdout + r.stderr
  pieces = sorted(repo.glob(".carry/*/piece.*"), key=lambda p: int(p.parent.name))
  assert len(pieces) == 2 and "2 pieces (xz)" in r.stdout  # 1.2 MB of xz in 1 MiB pieces
  xz = b"".join(p.read_bytes() for p in pieces)
  with tarfile.open(fileobj=io.BytesIO(lzma.decompress(xz))) as t:
    names = {n[2:] for n in t.getnames()}
  assert set(keep) <= names and not any(n in names for n in drop)
  assert "call 1 carries" in r.stdout


def test_pack_wheels_sizes_its_pieces_so_each_call_fits(tmp_path):
  # Without PIECE_MIB the script picks the fewest calls of at most CALL_MIB each (working tree
  # included) and leaves the last piece room for .gl and .warpcache, which travel with it.
  repo = tmp_path / "repo"
  (repo / "ops").mkdir(parents=True)
  (repo / "ops/pack_wheels.sh").write_bytes((ROOT / "ops/pack_wheels.sh").read_bytes())
  subprocess.run(["git", "init", "-q", str(repo)], check=True)
  (repo / ".gitignore").write_text(".carry/\n.gl/\n.warpcache/\n")  # as the repo's: not the tree
  buf = io.BytesIO()
  with tarfile.open(fileobj=buf, mode="w") as t:
    data = os.urandom(1_500_000)
    info = tarfile.TarInfo("warp/bin/warp.so")
    info.size = len(data)
    t.addfile(info, io.BytesIO(data))
  (repo / ".carry/1").mkdir(parents=True)
  (repo / ".carry/1/piece.0").write_bytes(lzma.compress(buf.getvalue()))
  (repo / ".gl").mkdir()
  (repo / ".warpcache").mkdir()
  (repo / ".warpcache/k.bin").write_bytes(os.urandom(1_000_000))
  env = {k: v for k, v in os.environ.items() if k != "PIECE_MIB"}
  r = subprocess.run(
    ["bash", "ops/pack_wheels.sh"],
    cwd=repo,
    capture_output=True,
    text=True,
    env={**env, "CALL_MIB": "2"},
    timeout=300,
  )
  assert r.returncode == 0, r.stdout + r.stderr
  pieces = sorted(repo.glob(".carry/*/piece.*"), key=lambda p: int(p.parent.name))
  sizes = [p.stat().st_size for p in pieces]
  extra = 1_000_000 + 2 * 4096  # .warpcache's file and the two folders
  assert len(pieces) == 2  # 1.5 MB of xz + 1 MB of extra in 2 MiB calls
  assert sizes[0] <= 2 * 2**20 and sizes[1] + extra <= 2 * 2**20
  assert sizes[1] < sizes[0]  # the last piece leaves the cache its room
  r = subprocess.run(
    ["bash", "ops/pack_wheels.sh"],
    cwd=repo,
    capture_output=True,
    text=True,
    env={**env, "CALL_MIB": "2", "PIECE_MIB": "2"},
    timeout=300,
  )
  assert r.returncode == 1 and "would pass 2 MiB" in r.stdout  # a forced size is still checked


def _campaign(steps, cwd, timeout=300, **env):
  """The campaign script's steps in ``cwd``; ``timeout`` only guards against a hang."""
  return subprocess.run(
    ["bash", CAMPAIGN, *steps],
    cwd=cwd,
    env={**os.environ, "PYTHON": sys.executable, **env},
    capture_output=True,
    text=True,
    timeout=timeout,
  )


def test_stow_groups_as_many_pieces_as_fit_one_call_beside_the_working_tree(tmp_path):
  # a checkout whose tree holds 40 MiB (an untracked, not ignored file counts): pieces of 10 MiB
  # go 2 to a group, (63 - 40) // 10, so a group and the tree fit one 64-MiB call
  here = tmp_path / "checkout"
  here.mkdir()
  subprocess.run(["git", "init", "-q"], cwd=here, check=True)
  with open(here / "data.bin", "wb") as f:
    f.truncate(40 * 1024 * 1024)
  back = tmp_path / "ship"
  back.mkdir()
  for i in range(5):
    with open(back / f"ship.tar.{i:02d}", "wb") as f:
      f.truncate(10 * 1024 * 1024)
  subprocess.run(
    "sha256sum ship.tar.* > ship.sha256", shell=True, cwd=back, check=True, capture_output=True
  )
  r = _campaign(["stow"], here, STOW_FROM=str(back))
  assert r.returncode == 0, r.stdout + r.stderr
  groups = sorted((here / ".ckpt").iterdir())
  assert [len(list(g.glob("ship.tar.*"))) for g in groups] == [2, 2, 1]
  assert all((g / "ship.sha256").exists() for g in groups)


def test_ship_stow_land_carry_a_run_to_another_machine_where_it_resumes(tmp_path, trained_run):
  # `ship` brings a run's newest checkpoint back in pieces, a few per device call (the tool returns
  # 8 files of <= 16 MiB); `stow` (here) checks them and regroups them into .ckpt/NN/ to carry one
  # group per call; `land` on the next machine checks and unpacks them, and the run resumes there.
  src = tmp_path / "gpu1"
  run = src / "runs" / "gpu_e2e.lr=1"
  shutil.copytree(trained_run, run)
  ck = run / "checkpoints"
  shutil.copytree(ck / "1", ck / "0")  # an older checkpoint: left behind
  shutil.copy(ck / "host_1.json", ck / "host_0.json")
  ship = dict(SHIP_RUNS="e2e.lr=1 missing", SHIP_SIZE="256k", SHIP_PER_CALL="2")
  backs, call, calls = [], 0, None
  while calls is None or call < calls:
    out = tmp_path / f"out{call}"
    r = _campaign(["ship"], src, OUT=str(out), SHIP_CALL=str(call), **ship)
    assert r.returncode == 0, r.stdout + r.stderr
    if call == 0:
      assert "ship: missing: no checkpoint" in r.stdout and "checkpoint 1," in r.stdout, r.stdout
      calls = int(r.stdout.split("call 0 of ")[1].split()[0])
      pieces = len((out / "ship" / "ship.sha256").read_text().splitlines())
      assert calls == -(-pieces // 2) and calls > 1, r.stdout
    got = sorted(p.name for p in (out / "ship").iterdir())
    assert got == ["ship.sha256"] + [
      f"ship.tar.{i:02d}" for i in range(2 * call, min(2 * call + 2, pieces))
    ], got
    assert max(p.stat().st_size for p in (out / "ship").iterdir()) <= 256 * 1024
    backs.append(str(out / "ship"))
    call += 1
  r = _campaign(["ship"], src, OUT=str(tmp_path / "outx"), SHIP_CALL=str(calls), **ship)
  assert r.returncode == 4 and "no pieces left" in r.stdout
  # stow, here: all pieces checked, 3 to a carry group; a call that did not come back is named
  here = tmp_path / "checkout"
  here.mkdir()
  r = _campaign(["stow"], here, STOW_FROM=" ".join(backs[:-1]))
  assert r.returncode == 4 and "is in none of" in r.stdout and not (here / "out").exists()
  # by default as many pieces to a group as one call carries beside the (here empty) tree
  r = _campaign(["stow"], here, STOW_FROM=" ".join(backs))
  assert r.returncode == 0, r.stdout + r.stderr
  assert [len(list(g.glob("ship.tar.*"))) for g in (here / ".ckpt").iterdir()] == [pieces]
  r = _campaign(["stow"], here, STOW_FROM=" ".join(backs), STOW_PER_CALL="3")
  assert r.returncode == 0, r.stdout + r.stderr
  groups = sorted((here / ".ckpt").iterdir())
  assert [len(list(g.glob("ship.tar.*"))) for g in groups] == [3] * (pieces // 3) + (
    [pieces % 3] if pieces % 3 else []
  )
  landing = tmp_path / "landing"  # each group's call: cp .ckpt/NN/* there
  landing.mkdir()
  for g in groups:
    for p in g.iterdir():
      shutil.copy(p, landing / p.name)
  # a piece lost on the way: nothing is unpacked, and the call stops before `learn`
  dst = tmp_path / "gpu2"
  dst.mkdir()
  partial = tmp_path / "partial"
  shutil.copytree(landing, partial)
  (partial / "ship.tar.01").unlink()
  r = _campaign(["land", "learn"], dst, LAND_DIR=str(partial), LEARN_TASK="e2e.lr=1")
  assert r.returncode == 4 and "nothing unpacked" in r.stdout and not (dst / "runs").exists()
  r = _campaign(["land"], dst, LAND_DIR=str(landing))
  assert r.returncode == 0 and "runs/gpu_e2e.lr=1" in r.stdout, r.stdout + r.stderr
  got = dst / "runs" / "gpu_e2e.lr=1"
  assert sorted(p.name for p in (got / "checkpoints").iterdir()) == ["1", "host_1.json"]
  for f in ["config.json", "metrics.csv", "checkpoints/1/_CHECKPOINT_METADATA"]:
    assert (got / f).read_bytes() == (run / f).read_bytes(), f
  assert ppo_metaworld.main(["--resume", str(got), "--total-timesteps", "32", "--no-progress"]) == 0
  rows = (got / "metrics.csv").read_text().splitlines()
  assert rows[-1].split(",")[0] == "2" and (got / "checkpoints" / "2").is_dir()


def test_ship_without_the_learn_prefix_carries_a_lease_matrix_run(tmp_path):
  # ops/lease.sh's matrix runs live in runs/<name>, not runs/gpu_<name>: SHIP_PREFIX= ships them
  src, dst = tmp_path / "gpu1", tmp_path / "gpu2"
  ck = src / "runs" / "wo.keys1-1" / "checkpoints"
  for step in ("3", "5"):
    (ck / step).mkdir(parents=True)
    (ck / step / "data").write_bytes(os.urandom(1000) * int(step))
  for f in ("config.json", "metrics.csv"):
    (ck.parent / f).write_text(f)
  out = tmp_path / "out"
  r = _campaign(["ship"], src, OUT=str(out), SHIP_RUNS="wo.keys1-1", SHIP_PREFIX="")
  assert r.returncode == 0 and "checkpoint 5," in r.stdout, r.stdout + r.stderr
  dst.mkdir()
  r = _campaign(["land"], dst, LAND_DIR=str(out / "ship"))
  assert r.returncode == 0 and "runs/wo.keys1-1" in r.stdout, r.stdout + r.stderr
  got = dst / "runs" / "wo.keys1-1"
  assert sorted(p.name for p in (got / "checkpoints").iterdir()) == ["5"]
  assert (got / "checkpoints" / "5" / "data").read_bytes() == (ck / "5" / "data").read_bytes()
  assert (got / "metrics.csv").read_text() == "metrics.csv"
  assert "error" not in r.stdout


def test_ship_refuses_when_out_and_its_pieces_pass_what_a_call_brings_back(tmp_path):
  # lease.sh's stop leaves each run's config + metrics in $OUT: four pieces more would pass 8
  src = tmp_path / "gpu1"
  ck = src / "runs" / "wo.keys1-1" / "checkpoints" / "5"
  ck.mkdir(parents=True)
  (ck / "data").write_bytes(os.urandom(5000))
  for f in ("config.json", "metrics.csv"):
    (ck.parent.parent / f).write_text(f)
  out = tmp_path / "out"
  for i in range(4):
    (out / "runs" / f"r{i}").mkdir(parents=True)
    (out / "runs" / f"r{i}" / "metrics.csv").write_text("x")
  env = dict(
    OUT=str(out),
    SHIP_RUNS="wo.keys1-1",
    SHIP_PREFIX="",
    SHIP_SIZE="1k",
    SHIP_DIR=str(tmp_path / "pieces"),
  )
  r = _campaign(["ship"], src, **env)
  assert r.returncode != 0, r.stdout + r.stderr
  assert "error: " + str(out) + " already holds 4 files" in r.stdout, r.stdout
  assert not (out / "ship").exists()  # nothing copied: no piece is left behind unnoticed
  r = _campaign(["ship"], src, **env, CALL_FILES="9")
  assert r.returncode == 0 and "error" not in r.stdout, r.stdout
  assert len(list((out / "ship").iterdir())) == 5  # ship.sha256 and pieces 0-3
  # the bytes count too: 9 files fit, but not within a (test-sized) 0 MiB a call
  shutil.rmtree(out / "ship")
  r = _campaign(["ship"], src, **env, CALL_FILES="9", CALL_OUT_MIB="0")
  assert r.returncode != 0 and "(9 files, 0 MiB): nothing copied" in r.stdout, r.stdout
  assert not (out / "ship").exists()


FAKE_LEARNER = r"""
import json, os, signal, sys, time
args = sys.argv[1:]
name = args[args.index("--name") + 1] if "--name" in args else None
run = os.path.join("runs", name) if name else args[args.index("--resume") + 1]
os.makedirs(run, exist_ok=True)
json.dump({"argv": args}, open(os.path.join(run, "config.json"), "w"))
interrupts = []
signal.signal(signal.SIGINT, lambda *_: interrupts.append(1))
with open(os.path.join(run, "metrics.csv"), "w") as f:
  f.write("iteration,env_steps,seed\n")
  for i in range(1, int(os.environ["FAKE_ROWS"]) + 1):
    f.write(f"{i},{i * 64},0\n"); f.flush()
    if interrupts:
      break
    time.sleep(0.1)
time.sleep(0.3)   # a second SIGINT (learn's "abort without saving") would arrive in here
print(f"saved checkpoint after {len(interrupts)} SIGINT" if interrupts else "done", flush=True)
"""


def _proc_stat(pid):
  """(state, start time) of process ``pid`` (fields 3 and 22 of /proc/<pid>/stat), or None once
  it is gone."""
  try:
    with open(f"/proc/{pid}/stat") as f:
      fields = f.read().rsplit(")", 1)[1].split()  # after "(comm)", which may hold spaces
  except OSError:
    return None
  return fields[0], fields[19]


def _running(pid, started):
  """Whether the process ``pid`` that started at ``started`` (its /proc start time) still runs.
  An exited process that nobody has reaped (where no init reaps orphans, it stays so) is a
  zombie that still answers kill(pid, 0), so its state is read instead; the start time tells a
  reused pid apart."""
  stat = _proc_stat(pid)
  return stat is not None and stat[1] == started and stat[0] not in ("Z", "X")


def _lines(path):
  return len(path.read_text().splitlines()) if path.exists() else 0


def _wait_for(condition, what, timeout=300):
  """Polls ``condition`` until it holds; ``timeout`` seconds only guard against a hang."""
  deadline = time.monotonic() + timeout
  while not condition():
    assert time.monotonic() < deadline, f"no {what} within {timeout} s"
    time.sleep(0.1)


@pytest.fixture()
def bg(tmp_path):
  """A stand-in learner (rows of metrics every 0.1 s; on SIGINT it stops and says how many it
  got) behind a PYTHON wrapper, and a run name of its own (/tmp holds learnbg's pid and log).
  Afterwards, a background run still going is killed (its process group, which setsid made) and
  its /tmp files are removed, so a failed test leaves nothing behind for the next one."""
  (tmp_path / "fake_learner.py").write_text(FAKE_LEARNER)
  wrapper = tmp_path / "py"
  wrapper.write_text(
    "#!/bin/bash\n"
    'if [ "$2" = experiments.ppo_metaworld ]; then shift 2\n'
    f'  exec {sys.executable} {tmp_path / "fake_learner.py"} "$@"; fi\n'
    f'exec {sys.executable} "$@"\n'
  )
  wrapper.chmod(0o755)
  run = "bg" + uuid.uuid4().hex[:8]
  yield str(wrapper), run
  pidfile = pathlib.Path(f"/tmp/learnbg_{run}.pid")
  if pidfile.exists():
    pid = int(pidfile.read_text())
    try:
      if os.getpgid(pid) == pid:  # still the group setsid made, not a reused pid's
        os.killpg(pid, signal.SIGKILL)
    except ProcessLookupError:
      pass
    pidfile.unlink()
  for log in pathlib.Path("/tmp").glob(f"log_{run}*.txt"):
    log.unlink()


def test_learnbg_trains_on_after_its_call_and_follow_and_stopbg_report_it(tmp_path, bg):
  py, run = bg
  env = dict(
    PYTHON=py,
    LEARN_TASK=run,
    FAKE_ROWS="100000",
    LEARN_GRACE="60",
    FOLLOW_EVERY="0.2",
    T_LEARN_BG="600",
  )
  r = _campaign(["learnbg"], tmp_path, OUT=str(tmp_path / "o1"), **env)
  assert r.returncode == 0 and f"learnbg: {run} started (pid" in r.stdout, r.stdout + r.stderr
  pid = int(open(f"/tmp/learnbg_{run}.pid").read())
  stat = _proc_stat(pid)
  assert stat is not None, r.stdout
  started = stat[1]
  assert os.getsid(pid) == pid != os.getsid(0)  # a session of its own, as setsid makes
  _wait_for(lambda: _lines(tmp_path / "runs" / f"gpu_{run}" / "metrics.csv") > 5, "5 rows")
  assert _running(pid, started)  # still running after the script returned
  r = _campaign(["learnbg"], tmp_path, OUT=str(tmp_path / "o2"), **env)
  assert "is already running" in r.stdout, r.stdout  # a second call does not start another
  r = _campaign(["follow"], tmp_path, OUT=str(tmp_path / "o3"), FOLLOW_UNTIL="1", **env)
  assert f"follow: {run} still running" in r.stdout, r.stdout + r.stderr
  rows = _lines(tmp_path / "o3" / "runs" / run / "metrics.csv")
  assert rows > 5 and "--no-progress" in (tmp_path / "o3/runs" / run / "config.json").read_text()
  # stopbg follows the run until it has ended, LEARN_GRACE + 30 s at most
  r = _campaign(["stopbg"], tmp_path, OUT=str(tmp_path / "o4"), **env)
  assert f"stopbg: {run}: SIGINT" in r.stdout and f"follow: {run} has ended" in r.stdout, r.stdout
  assert "saved checkpoint after 1 SIGINT" in r.stdout, r.stdout  # exactly one reached it
  assert _lines(tmp_path / "o4" / "runs" / run / "metrics.csv") > rows  # a row after the SIGINT
  assert not _running(pid, started)


def test_follow_returns_when_the_run_ends_before_its_deadline(tmp_path, bg):
  py, run = bg
  env = dict(PYTHON=py, LEARN_TASK=run, FAKE_ROWS="10", FOLLOW_EVERY="0.2")
  assert _campaign(["learnbg"], tmp_path, OUT=str(tmp_path / "o1"), **env).returncode == 0
  # a deadline far past _campaign's timeout: follow must return because the run ended
  r = _campaign(["follow"], tmp_path, OUT=str(tmp_path / "o2"), FOLLOW_UNTIL="100000", **env)
  assert f"follow: {run} has ended" in r.stdout, r.stdout
  assert "done" in r.stdout
  assert _lines(tmp_path / "o2/runs" / run / "metrics.csv") == 11
  r = _campaign(
    ["follow"],
    tmp_path,
    OUT=str(tmp_path / "o3"),
    LEARN_TASK="nosuchrun",
    PYTHON=py,
    FOLLOW_UNTIL="1",
  )
  assert "follow: nosuchrun was not started by learnbg here" in r.stdout, r.stdout
  assert "has ended" not in r.stdout and "No such file" not in r.stdout + r.stderr, r.stdout


def test_a_zombie_learner_counts_as_ended(tmp_path, bg):
  # Where no init reaps orphans, a background run that has exited stays a zombie, which still
  # answers kill(pid, 0). Here the zombie is a child of this test process, left unwaited.
  py, run = bg
  child = subprocess.Popen(["true"])
  _wait_for(lambda: (_proc_stat(child.pid) or ("Z",))[0] == "Z", "zombie")
  assert not _running(child.pid, _proc_stat(child.pid)[1])
  pathlib.Path(f"/tmp/learnbg_{run}.pid").write_text(str(child.pid))
  r = _campaign(
    ["follow"], tmp_path, OUT=str(tmp_path / "o"), PYTHON=py, LEARN_TASK=run, FOLLOW_UNTIL="100000"
  )
  assert f"follow: {run} has ended" in r.stdout, r.stdout + r.stderr
  r = _campaign(
    ["learnbg"], tmp_path, OUT=str(tmp_path / "o2"), PYTHON=py, LEARN_TASK=run, FAKE_ROWS="3"
  )
  assert f"learnbg: {run} started" in r.stdout, r.stdout + r.stderr  # not "already running"
  child.wait()


def test_learn_runs_each_task_with_its_flags_and_brings_back_its_metrics(tmp_path, bg):
  py, run = bg
  # "task.flag1.flag2=v": --flag1 --flag2=v, named after all; a dot in a number stays in it
  task = f"{run}.no-dyn.seeds=4.act-view-dropout=0.25"
  r = _campaign(
    ["learn"],
    tmp_path,
    OUT=str(tmp_path / "o"),
    PYTHON=py,
    LEARN_TASK=task,
    FAKE_ROWS="3",
    T_LEARN="240",
  )
  assert r.returncode == 0 and f"== {task}" in r.stdout and "done" in r.stdout, r.stdout + r.stderr
  kept = tmp_path / "o/runs" / f"{run}.no-dyn.seeds-4.act-view-dropout-0.25"
  argv = json.loads((kept / "config.json").read_text())["argv"]
  assert argv == [
    "--task",
    run,
    "--preset",
    "fast",
    "--seeds",
    "2",
    "--no-dyn",
    "--seeds=4",
    "--act-view-dropout=0.25",
    "--name",
    f"gpu_{task}",
    "--no-progress",
  ], argv


def test_rerun_runs_the_program_twice_as_it_is_and_with_deterministic_ops(tmp_path):
  r = subprocess.run(
    ["bash", CAMPAIGN, "rerun"],
    cwd=ROOT,
    env={
      **os.environ,
      "OUT": str(tmp_path),
      "PYTHON": sys.executable,
      "JAX_PLATFORMS": "cpu",
      "RERUN_ITERS": "1",
      "RERUN_ARGS": "--env toy/reach --preset tiny --num-envs 4 --num-steps 8 "
      "--set minibatch_size=16 --set update_epochs=1",
    },
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert r.returncode == 0, r.stderr[-3000:]
  for v in ("plain", "det"):
    rows = (tmp_path / f"rerun_{v}" / "rerun_check.csv").read_text().splitlines()
    assert rows[0].startswith("iteration,repeat,identical") and len(rows) == 2
  assert r.stdout.count("bitwise identical through iteration 1") == 2
  assert "XLA_FLAGS=--xla_gpu_deterministic_ops=true" in r.stdout
