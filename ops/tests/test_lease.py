"""ops/lease.sh without a GPU or real training: a stand-in interpreter plays the calibration
queue, the matrix programs and the eval, so the tests check only the script's own work: runs
started in sessions of their own that outlive the call, follow's copies into $OUT, SIGINT on
stop (and the checkpoint the stand-in writes for it), resume of a checkpointed program, eval's
refusal while training, and collect's pieces.

Liveness is read from /proc (a zombie is not running) and everything is waited for by polling
with a generous deadline, so nothing depends on the machine's speed or on how orphans are
reaped."""

import io
import json
import os
import pathlib
import signal
import subprocess
import sys
import tarfile
import time

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
LEASE = str(ROOT / "ops" / "lease.sh")

# `python -m <module> args...` for the modules lease.sh runs; each long-running one waits for
# SIGINT (set to a handler even though a background job starts with it ignored) and then writes
# what the real one would: a checkpoint step dir, or an "interrupted" line
STUB = r"""
import json, os, signal, sys, time
module, args = sys.argv[2], sys.argv[3:]
with open(os.environ["STUB_LOG"], "a") as f:
  f.write(json.dumps([module] + args) + "\n")
def wait_for_int(on_int):
  signal.signal(signal.SIGINT, lambda *a: (on_int(), sys.exit(130)))
  while True:
    time.sleep(0.05)
if module == "experiments.calibration":
  root = args[1]
  if args[0] == "status":
    print(f"| status of {root} |")
    sys.exit(0)
  run = os.path.join(root, "hammer.e128.seed0")
  os.makedirs(run, exist_ok=True)
  open(os.path.join(run, "metrics.csv"), "w").write("iteration\n1\n")
  print("calibration: 1 runs to go", flush=True)
  wait_for_int(lambda: print("calibration: interrupted", flush=True))
elif module == "benchmarks.train":
  json.dump({"seeds": args[args.index("--seeds") + 1]}, open(args[args.index("--out") + 1], "w"))
  print("reproduction {}")
elif module == "experiments.matrix" and args[0] == "cut":
  print("amendment 6: ... per_program=4")
elif module == "experiments.matrix" and args[0] == "check":
  name = os.path.basename(args[1])
  if os.environ.get("STUB_DROPPED"):
    print(f"{name}: not keepable: its worlds dropped constraint rows")
    sys.exit(1)
  print(f"{name}: constraint rows within njmax")
elif module == "experiments.matrix":
  for k in range(int(args[args.index("--count") + 1])):
    print(f"python -m experiments.ppo_metaworld --task window-open --seeds 1 --name wo.keys{k}-{k}")
elif module == "experiments.ppo_metaworld":
  name = args[args.index("--name") + 1] if "--name" in args else \
      os.path.basename(args[args.index("--resume") + 1])
  run = os.path.join("runs", name)
  os.makedirs(run, exist_ok=True)
  json.dump({"config": {}}, open(os.path.join(run, "config.json"), "w"))
  open(os.path.join(run, "metrics.csv"), "w").write("iteration,env_steps\n1,4096\n")
  frac = os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION", "-")
  open(os.path.join(run, "mem_fraction"), "w").write(frac)
  wait_for_int(lambda: os.makedirs(os.path.join(run, "checkpoints", "7"), exist_ok=True))
elif module == "experiments.eval_sweep":
  out = args[args.index("--out") + 1]
  open(os.path.join(os.path.dirname(out), "eval_mem_fraction"), "w").write(
      os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION", "-"))
  os.makedirs(out, exist_ok=True)
  open(os.path.join(out, "eval_sweep.csv"), "w").write("condition\nfull\n")
"""


def _alive(pid: int) -> bool:
  try:
    with open(f"/proc/{pid}/stat") as f:
      state = f.read().rsplit(")", 1)[1].split()[0]
  except (OSError, IndexError):
    return False
  return state != "Z"


def _poll(check, deadline_s=120.0):
  end = time.monotonic() + deadline_s
  while time.monotonic() < end:
    if check():
      return True
    time.sleep(0.1)
  return False


@pytest.fixture
def lease(tmp_path):
  """``run(*steps, **env) -> CompletedProcess`` of lease.sh in a scratch checkout; afterwards
  every background process it left is killed (its session)."""
  work, lt, out = tmp_path / "work", tmp_path / "lt", tmp_path / "out"
  for d in (work, lt, out):
    d.mkdir()
  stub = tmp_path / "python"
  stub.write_text(f"#!{sys.executable}\n{STUB}")
  stub.chmod(0o755)
  env = {
    **os.environ,
    "PYTHON": str(stub),
    "LEASE_TMP": str(lt),
    "OUT": str(out),
    "STUB_LOG": str(tmp_path / "calls.jsonl"),
  }

  def run(*steps, **extra):
    return subprocess.run(
      ["bash", LEASE, *steps],
      cwd=work,
      env={**env, **extra},
      capture_output=True,
      text=True,
      timeout=300,
    )

  run.work, run.lt, run.out, run.log = work, lt, out, tmp_path / "calls.jsonl"
  yield run
  for pid_file in lt.glob("*.pid"):
    try:
      os.killpg(int(pid_file.read_text()), signal.SIGKILL)
    except (ValueError, ProcessLookupError, PermissionError):
      pass


def _calls(run):
  return [json.loads(line) for line in run.log.read_text().splitlines()]


def test_runs_outlive_the_call_follow_copies_stop_checkpoints_and_resume(lease):
  r = lease("cal", "matrix", CAL_QUEUES="e128/hammer/1", MATRIX_SEEDS="1")
  assert r.returncode == 0, r.stderr
  assert "cal: queue 1 (e128/hammer/1) started" in r.stdout and "matrix:" in r.stdout
  pids = {f.stem: int(f.read_text()) for f in lease.lt.glob("*.pid")}
  assert set(pids) == {"lease_cal1", "lease_matrix1"}
  assert all(_alive(p) for p in pids.values())  # the call has returned; they run on
  matrix_calls = [c for c in _calls(lease) if c[0] == "experiments.matrix"]
  assert matrix_calls == [["experiments.matrix", "next", "--seeds", "1", "--count", "1"]]
  assert [
    "experiments.calibration",
    "run",
    "runs/calibration",
    "--shapes",
    "e128",
    "--tasks",
    "hammer",
    "--seed-from",
    "docs/reproduction/calibration",
    "--jobs",
    "1",
    "--report-every",
    "120",
  ] in _calls(lease)
  run_dir = lease.work / "runs" / "wo.keys0-0"
  assert _poll(lambda: (run_dir / "metrics.csv").exists())
  # a second start while they run starts nothing
  r = lease("cal", "matrix", CAL_QUEUES="e128/hammer/1")
  assert "still running" in r.stdout and r.stdout.count("still running") == 2
  assert (run_dir / "mem_fraction").read_text() == "-"  # alone on the GPU: JAX's default
  # follow (the matrix run only) gives up at its limit and copies what exists into $OUT
  r = lease("follow", FOLLOW_WHAT="matrix", FOLLOW_UNTIL="0")
  assert (lease.out / "runs" / "wo.keys0-0" / "metrics.csv").read_text().startswith("iteration")
  assert "status of runs/calibration" in (lease.out / "calibration.txt").read_text()
  assert "running at" in r.stdout
  # and says whether the run's worlds stay within njmax (what keeping it will require)
  assert "wo.keys0-0: constraint rows within njmax" in r.stdout
  assert ["experiments.matrix", "check", "runs/wo.keys0-0"] in _calls(lease)
  r = lease("eval")
  assert r.returncode != 0 and "still training" in r.stdout and "no ended matrix run" in r.stdout
  # stop: SIGINT to both; the stand-ins write their checkpoint / line and end
  r = lease("stop", GRACE="60")
  assert r.returncode == 0, r.stderr
  assert not any(_alive(p) for p in pids.values())
  assert (run_dir / "checkpoints" / "7").is_dir()
  assert "calibration: interrupted" in (lease.lt / "lease_cal1.pid.log").read_text()
  # the next start resumes the checkpointed program instead of starting it again
  r = lease("matrix", MATRIX_SEEDS="1")
  assert "--resume runs/wo.keys0-0" in r.stdout
  assert _poll(
    lambda: (
      ["experiments.ppo_metaworld", "--resume", "runs/wo.keys0-0", "--no-progress"] in _calls(lease)
    )
  )
  lease("stop", GRACE="60")
  r = lease("eval", EVAL_EPISODES="5")
  assert r.returncode == 0, r.stdout + r.stderr
  assert (lease.out / "eval" / "eval_sweep.csv").exists()
  assert [c for c in _calls(lease) if c[0] == "experiments.eval_sweep"][-1][1:] == [
    "runs/wo.keys0-0",
    "--episodes",
    "5",
    "--conditions",
    "all",
    "--out",
    str(lease.out / "eval"),
  ]


def test_programs_side_by_side_share_the_gpu_follow_all_and_eval_the_ended_ones(lease):
  r = lease("matrix", MATRIX_PROGRAMS="2", MATRIX_SEEDS="1")
  assert r.returncode == 0, r.stderr
  assert r.stdout.count("memory fraction 0.40") == 2
  runs = [lease.work / "runs" / f"wo.keys{k}-{k}" for k in (0, 1)]
  assert _poll(lambda: all((d / "mem_fraction").exists() for d in runs))
  assert [(d / "mem_fraction").read_text() for d in runs] == ["0.40", "0.40"]
  pids = [int((lease.lt / f"lease_matrix{i}.pid").read_text()) for i in (1, 2)]
  r = lease("matrix", MATRIX_PROGRAMS="2")
  assert "wo.keys0-0 wo.keys1-1 still running" in r.stdout
  r = lease("follow", FOLLOW_WHAT="matrix", FOLLOW_UNTIL="0")
  assert r.stdout.count("running at") == 2
  assert all((lease.out / "runs" / d.name / "metrics.csv").exists() for d in runs)
  # one program ends: eval takes it, with a small share of the memory, and skips the other
  os.kill(pids[0], signal.SIGINT)
  assert _poll(lambda: not _alive(pids[0]))
  r = lease("eval", EVAL_EPISODES="5")
  assert "eval: wo.keys1-1 is still training" in r.stdout
  evals = [c for c in _calls(lease) if c[0] == "experiments.eval_sweep"]
  assert evals[-1][1] == "runs/wo.keys0-0" and evals[-1][2] == "--episodes"
  assert (lease.out / "eval_mem_fraction").read_text() == "0.15"
  r = lease("stop", GRACE="60")
  assert not any(_alive(p) for p in pids)
  assert all((d / "checkpoints" / "7").is_dir() for d in runs)
  r = lease("eval", EVAL_EPISODES="5")
  evals = [c for c in _calls(lease) if c[0] == "experiments.eval_sweep"]
  assert evals[-1][1:3] == ["runs/wo.keys0-0", "runs/wo.keys1-1"]
  assert (lease.out / "eval_mem_fraction").read_text() == "-"


def test_a_queue_runs_its_programs_one_at_a_time_and_stop_ends_it(lease):
  r = lease("matrix", MATRIX_QUEUE="3", MATRIX_SEEDS="1", MATRIX_T="600")
  assert r.returncode == 0, r.stderr
  assert "a queue of 3 programs, one at a time, within 600 s" in r.stdout
  matrix_calls = [c for c in _calls(lease) if c[0] == "experiments.matrix"]
  assert matrix_calls == [["experiments.matrix", "next", "--seeds", "1", "--count", "3"]]
  runs = [lease.work / "runs" / f"wo.keys{k}-{k}" for k in (0, 1, 2)]
  slot = [lease.lt / f"lease_matrix{i}.pid" for i in (1, 2, 3)]
  assert _poll(lambda: (runs[0] / "mem_fraction").exists())
  assert (runs[0] / "mem_fraction").read_text() == "-"  # alone on the GPU
  assert not slot[1].exists() and not runs[1].exists()  # the second waits for the first
  r = lease("eval", EVAL_EPISODES="5")
  assert "wo.keys0-0 is still training" in r.stdout and "wo.keys1-1 has not started" in r.stdout
  assert "still running" in lease("matrix", MATRIX_QUEUE="3").stdout
  # the first ends (with its checkpoint): the queue starts the second
  first = int(slot[0].read_text())
  os.kill(first, signal.SIGINT)
  assert _poll(lambda: not _alive(first) and (runs[1] / "mem_fraction").exists())
  assert (runs[0] / "checkpoints" / "7").is_dir()
  log = (lease.lt / "lease_matrix.queue.pid.log").read_text()
  limits = [
    int(x.split("(at most ")[1].split(" s)")[0]) for x in log.splitlines() if "at most" in x
  ]
  assert len(limits) == 2 and all(0 < t <= 600 for t in limits)
  # stop: the running one checkpoints, the third never starts, and the queue ends
  r = lease("stop", GRACE="60")
  assert r.returncode == 0, r.stderr
  queue = int((lease.lt / "lease_matrix.queue.pid").read_text())
  assert not _alive(queue) and not _alive(int(slot[1].read_text()))
  assert (runs[1] / "checkpoints" / "7").is_dir() and not runs[2].exists()
  assert (
    "queue: stopped; slot 3 not started" in (lease.lt / "lease_matrix.queue.pid.log").read_text()
  )
  r = lease("eval", EVAL_EPISODES="5")
  evals = [c for c in _calls(lease) if c[0] == "experiments.eval_sweep"]
  assert evals[-1][1:3] == ["runs/wo.keys0-0", "runs/wo.keys1-1"] and evals[-1][3] == "--episodes"
  assert "wo.keys2-2 has not started" in r.stdout
  # a new queue resumes the checkpointed programs
  r = lease("matrix", MATRIX_QUEUE="1", MATRIX_SEEDS="1")
  assert _poll(
    lambda: (
      ["experiments.ppo_metaworld", "--resume", "runs/wo.keys0-0", "--no-progress"] in _calls(lease)
    )
  )
  lease("stop", GRACE="60")


def test_a_queue_starts_no_program_without_its_minimum_time_and_is_not_side_by_side(lease):
  r = lease("matrix", MATRIX_QUEUE="2", MATRIX_T="100", MATRIX_MIN_T="200", MATRIX_PER_PROGRAM="4")
  assert r.returncode == 0, r.stderr
  matrix_calls = [c for c in _calls(lease) if c[0] == "experiments.matrix"]
  assert matrix_calls == [["experiments.matrix", "next", "--per-program", "4", "--count", "2"]]
  queue = lease.lt / "lease_matrix.queue.pid"
  assert _poll(lambda: not _alive(int(queue.read_text())))
  assert "slot 1 not started" in (lease.lt / "lease_matrix.queue.pid.log").read_text()
  assert not (lease.work / "runs").exists() or not any((lease.work / "runs").iterdir())
  r = lease("matrix", MATRIX_QUEUE="2", MATRIX_PROGRAMS="2")
  assert "MATRIX_QUEUE runs one program at a time" in r.stdout
  assert not any(c[0] == "experiments.ppo_metaworld" for c in _calls(lease))


def test_collect_packs_the_calibration_runs_with_where_they_trained(lease):
  run = lease.work / "runs" / "calibration" / "box-close.e128.seed1"
  run.mkdir(parents=True)
  (run / "metrics.csv").write_text("iteration\n1\n")
  kept = lease.work / "runs" / "calibration" / "hammer.e128.seed0"
  kept.mkdir()
  (kept / "device.txt").write_text("CPU: somewhere else\n")
  r = lease("collect")
  assert r.returncode == 0, r.stderr
  pieces = sorted((lease.out / "cal").glob("cal.tgz.*"))
  assert pieces and pieces[0].name == "cal.tgz.0"
  data = b"".join(p.read_bytes() for p in pieces)
  with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as t:
    names = t.getnames()
    assert "runs/calibration/box-close.e128.seed1/metrics.csv" in names
    written = t.extractfile("runs/calibration/box-close.e128.seed1/device.txt").read().decode()
    assert written.startswith("CPU: ") and "-core host of an" in written
    assert (
      t.extractfile("runs/calibration/hammer.e128.seed0/device.txt").read()
      == b"CPU: somewhere else\n"
    )


def test_cal_starts_from_the_inflight_runs_the_tree_carries(lease):
  inflight = lease.work / "ops" / "inflight" / "calibration" / "hammer.paper.seed1"
  inflight.mkdir(parents=True)
  (inflight / "checkpoint.msgpack").write_bytes(b"ckpt")
  here = lease.work / "runs" / "calibration" / "box-close.paper.seed0"
  here.mkdir(parents=True)
  (here / "checkpoint.msgpack").write_bytes(b"newer")
  (lease.work / "ops" / "inflight" / "calibration" / "box-close.paper.seed0").mkdir()
  (
    lease.work / "ops" / "inflight" / "calibration" / "box-close.paper.seed0" / "checkpoint.msgpack"
  ).write_bytes(b"older")
  assert lease("cal", CAL_QUEUES="paper/hammer/1 e128/push-wall/1/2").returncode == 0
  cal = lease.work / "runs" / "calibration"

  # a queue's optional fourth field names its seeds; without it the calibration's default
  def started():
    calls = _calls(lease) if lease.log.exists() else []
    return {c[6]: c[7:9] for c in calls if c[:2] == ["experiments.calibration", "run"]}

  assert _poll(lambda: len(started()) == 2)
  assert started() == {
    "hammer": ["--seed-from", "docs/reproduction/calibration"],
    "push-wall": ["--seeds", "2"],
  }
  assert (cal / "hammer.paper.seed1" / "checkpoint.msgpack").read_bytes() == b"ckpt"
  assert (cal / "box-close.paper.seed0" / "checkpoint.msgpack").read_bytes() == b"newer"
  lease("stop", GRACE="60")


def test_cut_measures_two_and_four_seeds_then_lets_the_matrix_decide(lease):
  r = lease("cut")
  assert r.returncode == 0, r.stderr
  calls = _calls(lease)
  bench = [c for c in calls if c[0] == "benchmarks.train"]
  assert [c[c.index("--seeds") + 1] for c in bench] == ["2", "4"]
  for c in bench:
    assert c[c.index("--presets") + 1] == "reproduction" and c[c.index("--pieces") + 1] == "fused"
    assert "dyn=False" in c and "--no-baseline" in c
  two, four = (str(lease.out / f"cut_s{n}.json") for n in (2, 4))
  assert calls[-1] == ["experiments.matrix", "cut", two, four]
  assert (lease.out / "cut.txt").read_text().strip().endswith("per_program=4")


def test_follow_stops_a_run_whose_worlds_dropped_rows_once(lease):
  r = lease("matrix", MATRIX_SEEDS="1")
  run_dir = lease.work / "runs" / "wo.keys0-0"
  assert _poll(lambda: (run_dir / "metrics.csv").exists())
  # FOLLOW_STOP_DROPPED=0: reported, not stopped
  r = lease(
    "follow", FOLLOW_WHAT="matrix", FOLLOW_UNTIL="1", FOLLOW_STOP_DROPPED="0", STUB_DROPPED="1"
  )
  assert "SIGINT to it" not in r.stdout and "not keepable" in r.stdout
  assert _alive(int((lease.lt / "lease_matrix1.pid").read_text()))
  r = lease("follow", FOLLOW_WHAT="matrix", FOLLOW_UNTIL="100", STUB_DROPPED="1")
  assert "wo.keys0-0: not keepable: its worlds dropped constraint rows; SIGINT to it" in r.stdout
  assert (run_dir / "checkpoints" / "7").is_dir()  # the stand-in saved on its one SIGINT
  assert (lease.lt / "lease_dropped").read_text().split() == ["wo.keys0-0"]
  assert "== " + str(lease.lt / "lease_matrix1.pid") + ": ended" in r.stdout
  # the same program is not started again (resumed, it would drop rows again)
  r = lease("matrix", MATRIX_SEEDS="1")
  assert r.returncode != 0 and "wo.keys0-0 dropped constraint rows" in r.stdout, r.stdout


def test_an_unknown_step_is_an_error(lease):
  r = lease("bogus")
  assert r.returncode == 2 and "unknown step bogus" in r.stdout
