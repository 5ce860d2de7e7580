"""The conventional pipeline as a practitioner builds it: a vectorised env of N worker processes.

Each of N spawn workers owns a slice of native metaworld v3 envs (C MuJoCo, envs/metaworld/native)
and one ``mujoco.Renderer`` (``MUJOCO_GL`` from the environment; unset: egl where nvidia-smi
exists, else osmesa), and renders the project's three views (``envs.render.rig.METAWORLD_CAMERAS``
view1-3, added to metaworld's XML as envs/metaworld/model.py adds them; ``cameras="native"``: the
XML's own corner, corner2, topview). ``VecEnv.step(actions)`` returns pixels (B, V, H, W, 3) uint8,
the gripper proprio (B, 1) float32 (``data.ctrl[:1]``, as the MJX env), reward, done and success
(B,) float32; an env resets itself after ``episode_length`` (200) steps (done = 1 on that step).

Modes, so that one module serves the three CPU baselines:
  full     physics + rendering: the observation path of the conventional training pipeline;
  physics  env steps only, no renderer is built;
  render   no physics: each step sets the next pose of a recorded rollout (``Rollout``, from
           ``record_rollout``: metaworld's scripted expert, which grasps and pushes, or random
           actions) and renders it.
Scripted actions in full/physics mode are the recorded ones, replayed open loop: the envs reset
identically, so the replay retraces the recording, contacts included (checked in the tests).
The sweep staggers the envs over the episode (VecEnv ``stagger``) so that every timed window
holds the episode's mix of contacts and time-limit resets.

Construction (spawning, imports, env building, GL context creation, a first render per view)
ends before ``VecEnv.__init__`` returns, so no timed region contains it; workers stamp
``built_at`` (``time.monotonic``, system-wide on Linux) so a caller can check that.

Pixels travel through shared memory (``transport="shm"``, the default: workers render straight
into one (B, V, H, W, 3) block, the pipe carries only the small arrays) or pickled through the
pipes (``"pipe"``). Through pipes every byte is also unpickled and concatenated in the parent,
serially, and the parent is the one process whose work grows with N; the sweep times both
(worker ``reply``, parent ``assemble``). Workers run with OMP/MKL/OPENBLAS/NUMEXPR_NUM_THREADS=1,
LP_NUM_THREADS (llvmpipe's rasteriser threads under OSMesa) = ``gl_threads`` (1) and
JAX_PLATFORMS=cpu (they import jax through envs.metaworld.native but must never open the GPU).

Sweep (each N: a new VecEnv, ``--warmup`` untimed steps, then ``--repeats`` timed runs of
``--steps`` vec-steps; median and min-max of env-steps/s and images/s, and per vec-step the
workers' env step / pose / render / reply time, their CPU time, and the parent's send / wait /
assemble time):

  python -m benchmarks.conventional --task drawer-close --workers 1,2,4,8,16 --envs-per-worker 4 \\
      --mode full --image-size 64 --steps 50 --repeats 5 --warmup 10 --out conv.json
  python -m benchmarks.conventional --mode render --actions random,scripted --transport shm,pipe
  python -m benchmarks.conventional --table conv.json          # markdown table of a result file
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import multiprocessing as mp
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
import traceback
import warnings
import weakref
from multiprocessing import connection as mp_connection
from multiprocessing import shared_memory
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

# mujoco, and what imports it or its GL (envs, envs.metaworld.native, OpenGL), is imported in
# the functions that use it ("GL: local"): mujoco binds its GL backend to MUJOCO_GL when first
# imported, and the workers' MUJOCO_GL (worker_environ) is set before they start and may differ
# from this process's, which never renders.

MODES = ("full", "physics", "render")
TRANSPORTS = ("shm", "pipe")
POLICIES = ("random", "scripted")
RIG_CAMERAS = ("view1", "view2", "view3")  # envs.render.rig.METAWORLD_CAMERAS
NATIVE_CAMERAS = ("corner", "corner2", "topview")  # metaworld's own XML
EPISODE_LENGTH = 200
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")
WORKER_TIMERS = ("idle", "step", "pose", "render", "reply", "cpu")
PARENT_TIMERS = ("send", "wait", "assemble")


class ConventionalError(ValueError):
  """Bad input; the message is one line."""


def default_mujoco_gl() -> str:
  """``MUJOCO_GL`` if set, else egl on a machine with nvidia-smi, else osmesa."""
  return os.environ.get("MUJOCO_GL") or ("egl" if shutil.which("nvidia-smi") else "osmesa")


def _tasks() -> tuple:
  from envs.metaworld.tasks import TASKS  # GL: local

  return TASKS


def check_task(task: str) -> str:
  """``task`` (short name, "drawer-close") if it is one of the paper's six, else raises."""
  tasks = _tasks()
  if task not in tasks:
    raise ConventionalError(f"unknown task {task!r} (choose from {', '.join(tasks)})")
  return task


def camera_names(cameras) -> tuple:
  """ "rig" -> view1-3, "native" -> corner, corner2, topview, or a sequence of names kept."""
  if cameras == "rig":
    return RIG_CAMERAS
  if cameras == "native":
    return NATIVE_CAMERAS
  if isinstance(cameras, str):
    raise ConventionalError(f"unknown cameras {cameras!r} (rig, native or a list of names)")
  return tuple(cameras)


# --------------------------------------------------------------------------- envs


_MT1: Dict[tuple, Any] = {}


@dataclasses.dataclass(frozen=True)
class MetaWorldFactory:
  """Builds env ``index`` of a batch: native metaworld v3 ``task`` with MT1 task ``index % 50``
  (MT1 seed ``seed``), on metaworld's XML plus the rig's cameras (``rig=True``).

  Env ``index`` is the same whichever worker builds it, so a rollout recorded with this factory
  replays in any split of the batch over workers.
  """

  task: str
  seed: int = 0
  rig: bool = True

  def __call__(self, index: int):
    from envs.metaworld.native import benchmark  # applies the mujoco 3.17 weld patch (GL: local)

    name = self.task + "-v3"
    key = (name, self.seed)
    if key not in _MT1:
      _MT1[key] = benchmark(name, seed=self.seed)
    mt1 = _MT1[key]
    cls = mt1.train_classes[name]
    if self.rig:
      cls = _rig_class(cls)
    env = cls()
    env.set_task(mt1.train_tasks[index % len(mt1.train_tasks)])
    env.seed(self.seed + index)
    return env


_RIG_CLASSES: Dict[type, type] = {}


def _rig_class(cls: type) -> type:
  """``cls`` whose simulation is compiled from its XML plus METAWORLD_CAMERAS (worldbody
  cameras: bodies, joints and geoms are those of metaworld's model, so physics is unchanged)."""
  if cls not in _RIG_CLASSES:
    import mujoco  # GL: local

    from envs.render.rig import METAWORLD_CAMERAS, add_cameras  # GL: local

    def _initialize_simulation(self):
      spec = mujoco.MjSpec.from_file(self.fullpath)
      add_cameras(spec, METAWORLD_CAMERAS)
      model = spec.compile()
      model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
      model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
      return model, mujoco.MjData(model)

    _RIG_CLASSES[cls] = type(
      cls.__name__, (cls,), {"_initialize_simulation": _initialize_simulation}
    )
  return _RIG_CLASSES[cls]


def state_spec() -> int:
  """``mjSTATE_INTEGRATION``: everything a step reads (qpos, qvel, act, ctrl, mocap, ...)."""
  import mujoco  # GL: local

  return int(mujoco.mjtState.mjSTATE_INTEGRATION)


def get_state(env) -> np.ndarray:
  """(S,) float64 ``mj_getState(..., mjSTATE_INTEGRATION)`` of ``env.data``."""
  import mujoco  # GL: local

  spec = state_spec()
  out = np.empty(mujoco.mj_stateSize(env.model, spec), np.float64)
  mujoco.mj_getState(env.model, env.data, out, spec)
  return out


def set_pose(env, state: np.ndarray) -> None:
  """Writes a recorded state and computes what rendering reads (kinematics, cameras, lights)."""
  import mujoco  # GL: local

  mujoco.mj_setState(env.model, env.data, state, state_spec())
  mujoco.mj_kinematics(env.model, env.data)
  mujoco.mj_camlight(env.model, env.data)


@dataclasses.dataclass
class Rollout:
  """A recorded rollout of B envs (env i built by ``MetaWorldFactory(task, seed)(i)``).

  states (T, B, S) float64: ``get_state`` after each step (before the time-limit reset);
  actions (T, B, A) float32: the action of each step; reward, success, done (T, B) float32;
  ncon (T, B) int32: contacts after each step. Episodes restart every ``episode_length`` steps.
  """

  task: str
  policy: str
  seed: int
  episode_length: int
  states: np.ndarray
  actions: np.ndarray
  reward: np.ndarray
  success: np.ndarray
  done: np.ndarray
  ncon: np.ndarray

  @property
  def num_envs(self) -> int:
    return int(self.states.shape[1])

  @property
  def steps(self) -> int:
    return int(self.states.shape[0])

  def envs(self, lo: int, hi: int) -> "Rollout":
    """The rollout of envs ``lo:hi``."""
    arr = {
      f: getattr(self, f)[:, lo:hi]
      for f in ("states", "actions", "reward", "success", "done", "ncon")
    }
    return dataclasses.replace(self, **arr)

  def save(self, path: str) -> None:
    np.savez_compressed(
      path, **{f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}
    )

  @classmethod
  def load(cls, path: str) -> "Rollout":
    with np.load(path) as z:
      kw = {f.name: z[f.name] for f in dataclasses.fields(cls)}
    for f in ("task", "policy"):
      kw[f] = str(kw[f])
    for f in ("seed", "episode_length"):
      kw[f] = int(kw[f])
    return cls(**kw)


def rollout_poses(rollout: Rollout, model) -> Dict[str, np.ndarray]:
  """The recorded states as MjData fields, read back through ``mj_setState`` on ``model`` (an
  MjModel with the rollout envs' state layout): qpos (T, B, nq), mocap_pos (T, B, nmocap, 3),
  mocap_quat (T, B, nmocap, 4), float64."""
  import mujoco  # GL: local

  d = mujoco.MjData(model)
  spec = state_spec()
  if mujoco.mj_stateSize(model, spec) != rollout.states.shape[-1]:
    raise ConventionalError(
      f"model state size {mujoco.mj_stateSize(model, spec)} != rollout's {rollout.states.shape[-1]}"
    )
  T, B = rollout.steps, rollout.num_envs
  out = {
    "qpos": np.empty((T, B, model.nq)),
    "mocap_pos": np.empty((T, B, model.nmocap, 3)),
    "mocap_quat": np.empty((T, B, model.nmocap, 4)),
  }
  for t in range(T):
    for b in range(B):
      mujoco.mj_setState(model, d, rollout.states[t, b], spec)
      for k, v in out.items():
        v[t, b] = getattr(d, k)
  return out


def record_rollout(
  task: str,
  num_envs: int,
  steps: int = EPISODE_LENGTH,
  policy: str = "scripted",
  seed: int = 0,
  episode_length: int = EPISODE_LENGTH,
) -> Rollout:
  """Runs ``num_envs`` native envs for ``steps`` steps in this process and records them.

  ``policy``: "scripted" (metaworld.policies' expert for the task: contact-rich, it grasps and
  moves the object) or "random" (uniform actions in [-1, 1]^4, seeded by ``seed``).
  """
  check_task(task)
  if policy not in POLICIES:
    raise ConventionalError(f"unknown policy {policy!r} (choose from {', '.join(POLICIES)})")
  from envs.metaworld.native import scripted_policy  # GL: local

  fac = MetaWorldFactory(task, seed)
  envs = [fac(i) for i in range(num_envs)]
  obs = [e.reset()[0] for e in envs]
  expert = scripted_policy(task + "-v3") if policy == "scripted" else None
  rng = np.random.default_rng(seed)
  S = get_state(envs[0]).size
  states = np.empty((steps, num_envs, S), np.float64)
  actions = np.empty((steps, num_envs, 4), np.float32)
  reward, success, done = (np.zeros((steps, num_envs), np.float32) for _ in range(3))
  ncon = np.zeros((steps, num_envs), np.int32)
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # the expert warns that its gains exceed the action clip
    for t in range(steps):
      for i, e in enumerate(envs):
        a = expert.get_action(obs[i]) if expert else rng.uniform(-1, 1, 4)
        a = np.clip(np.asarray(a, np.float32), -1, 1)
        obs[i], r, _, _, info = e.step(a)
        actions[t, i], reward[t, i] = a, r
        success[t, i] = float(info.get("success", 0.0))
        states[t, i] = get_state(e)
        ncon[t, i] = e.data.ncon
        if e.curr_path_length >= episode_length:
          obs[i] = e.reset()[0]
          done[t, i] = 1.0
  return Rollout(task, policy, seed, episode_length, states, actions, reward, success, done, ncon)


# --------------------------------------------------------------------------- worker


@dataclasses.dataclass
class _WorkerSpec:
  index: int
  factory: Callable[[int], Any]
  first_env: int
  num_envs: int
  mode: str
  image_size: int
  cameras: tuple
  episode_length: int
  transport: str
  shm_name: Optional[str]
  shm_offset: int  # first env of this worker in the shared block
  total_envs: int
  gl_effects: bool
  pin_cpu: Optional[int]
  rollout: Optional[Rollout]  # render mode: the poses
  phases: List[int]  # per env: its start step (see VecEnv ``stagger``)
  prestep: Optional[np.ndarray]  # (T, n, A): physics/full, actions of the steps before it


def _gl_renderer_name() -> Optional[str]:
  try:
    from OpenGL import GL  # GL: local

    return GL.glGetString(GL.GL_RENDERER).decode()
  except Exception:  # noqa: BLE001 (informative only)
    return None


def _worker(conn, spec: _WorkerSpec) -> None:
  """Worker loop: builds its envs (+ renderer), answers "ready", then serves commands.

  Commands are (name, arg) tuples: step (actions (n, A) or None), reset, states, stats, close.
  Replies are ("ok", payload) or ("error", traceback text).
  """
  spawned_at = time.monotonic()
  renderer = shm = block = pix = None
  try:
    if spec.pin_cpu is not None:
      os.sched_setaffinity(0, {spec.pin_cpu})
    envs = [spec.factory(spec.first_env + i) for i in range(spec.num_envs)]
    n, V, H = spec.num_envs, len(spec.cameras), spec.image_size
    draw = spec.mode in ("full", "render")
    if draw:
      import mujoco  # GL: local

      renderer = mujoco.Renderer(envs[0].model, H, H)
      if not spec.gl_effects:  # the batch renderer casts one ray per pixel: no shadows, no mirrors
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
      if spec.transport == "shm":
        shm = shared_memory.SharedMemory(name=spec.shm_name)
        block = np.ndarray((spec.total_envs, V, H, H, 3), np.uint8, buffer=shm.buf)
        pix = block[spec.shm_offset : spec.shm_offset + n]
      else:
        pix = np.zeros((n, V, H, H, 3), np.uint8)
    rollout = spec.rollout
    phases = np.asarray(spec.phases, np.int64)
    steps = np.zeros(n, np.int64)
    cursor = 0  # render mode: vec-steps since reset; env i shows frame cursor + phases[i]
    env_ix = np.arange(n)

    def start():
      for i, e in enumerate(envs):
        e.reset()
        if spec.mode != "render":
          for t in range(phases[i]):
            e.step(np.clip(spec.prestep[t, i], -1.0, 1.0))
      steps[:] = phases

    def render():
      for i, e in enumerate(envs):
        for v, cam in enumerate(spec.cameras):
          renderer.update_scene(e.data, camera=cam)
          renderer.render(out=pix[i, v])

    def proprio():
      return np.array([[e.data.ctrl[0] if e.data is not None else 0.0] for e in envs], np.float32)

    def frames(c):
      return (c + phases) % rollout.steps

    def pose(c):
      for i, f in enumerate(frames(c)):
        set_pose(envs[i], rollout.states[f, i])

    start()
    if spec.mode == "render":
      pose(0)
    if draw:
      render()  # first render outside any timed region (shader and texture upload)
    zeros = lambda: {k: 0.0 for k in WORKER_TIMERS}
    acc, count, ncon_sum = zeros(), 0, 0
    first_cmd_at = last_done_at = None
    info = {
      "pid": os.getpid(),
      "spawned_at": spawned_at,
      "built_at": time.monotonic(),
      "affinity": sorted(os.sched_getaffinity(0)),
      "gl_renderer": _gl_renderer_name() if draw else None,
      "state_size": int(get_state(envs[0]).size) if envs[0].data is not None else 0,
      "env": {
        k: os.environ.get(k) for k in THREAD_VARS + ("LP_NUM_THREADS", "MUJOCO_GL", "JAX_PLATFORMS")
      },
    }
    conn.send(("ready", info))
  except BaseException:  # noqa: BLE001 (reported to the parent, which raises)
    with contextlib.suppress(Exception):
      conn.send(("error", traceback.format_exc()))
    _worker_cleanup(conn, renderer, shm)
    return

  try:
    t_reply_end = time.perf_counter()
    while True:
      try:
        cmd, arg = conn.recv()
      except EOFError:  # parent gone
        break
      t0 = time.perf_counter()
      c0 = time.process_time()
      if cmd == "step":
        now = time.monotonic()
        first_cmd_at = now if first_cmd_at is None else first_cmd_at
        acc["idle"] += t0 - t_reply_end
        rew, done, succ = (np.zeros(n, np.float32) for _ in range(3))
        if spec.mode == "render":
          cursor += 1
          f = frames(cursor)
          rew[:], succ[:] = rollout.reward[f, env_ix], rollout.success[f, env_ix]
          done[:] = rollout.done[f, env_ix]
          ncon_sum += int(rollout.ncon[f, env_ix].sum())
          t1 = time.perf_counter()
          pose(cursor)
          t2 = time.perf_counter()
        else:
          for i, e in enumerate(envs):
            _, r, _, _, inf = e.step(np.clip(arg[i], -1.0, 1.0))
            rew[i], succ[i] = r, float(inf.get("success", 0.0))
            if e.data is not None:
              ncon_sum += int(e.data.ncon)
            steps[i] += 1
            if steps[i] >= spec.episode_length:  # time limit, treated as terminal (the paper)
              e.reset()
              steps[i], done[i] = 0, 1.0
          t1 = t2 = time.perf_counter()
        if draw:
          render()
        t3 = time.perf_counter()
        small = (proprio(), rew, done, succ)
        msg = ("ok", small + (pix,) if spec.transport == "pipe" else small)
        acc["step"] += t1 - t0
        acc["pose"] += t2 - t1
        acc["render"] += t3 - t2
        last_done_at = time.monotonic()  # before the reply, so it precedes the parent's receipt
        conn.send(msg)
        t_reply_end = time.perf_counter()
        acc["reply"] += t_reply_end - t3
        acc["cpu"] += time.process_time() - c0
        count += 1
        continue
      if cmd == "reset":
        start()
        cursor = 0
        if spec.mode == "render":
          pose(0)
        if draw:
          render()
        small = (proprio(),)
        conn.send(("ok", small + (pix,) if spec.transport == "pipe" else small))
      elif cmd == "source":  # new poses (render) / stagger actions (physics, full)
        if spec.mode == "render":
          rollout = arg[0]
        else:
          spec.prestep = arg[1]
        conn.send(("ok", None))
      elif cmd == "states":
        conn.send(("ok", np.stack([get_state(e) for e in envs])))
      elif cmd == "stats":
        conn.send(
          (
            "ok",
            dict(
              acc,
              n=count,
              ncon=ncon_sum,
              first_cmd_at=first_cmd_at,
              last_done_at=last_done_at,
              **info,
            ),
          )
        )
        if arg:
          acc, count, ncon_sum = zeros(), 0, 0
          first_cmd_at = last_done_at = None
      elif cmd == "close":
        break
      else:
        conn.send(("error", f"unknown command {cmd!r}"))
      t_reply_end = time.perf_counter()
  except BaseException:  # noqa: BLE001
    with contextlib.suppress(Exception):
      conn.send(("error", traceback.format_exc()))
  finally:
    pix = block = None
    _worker_cleanup(conn, renderer, shm)


def _worker_cleanup(conn, renderer, shm) -> None:
  if renderer is not None:
    renderer.close()  # before interpreter shutdown, where the GL bindings are half torn down
  if shm is not None:
    with contextlib.suppress(BufferError):
      shm.close()
  conn.close()


# --------------------------------------------------------------------------- parent


@dataclasses.dataclass
class StepResult:
  """One vec-step: pixels (B, V, H, W, 3) uint8 (None in physics mode), proprio (B, 1) float32,
  reward, done, success (B,) float32."""

  pixels: Optional[np.ndarray]
  proprio: np.ndarray
  reward: np.ndarray
  done: np.ndarray
  success: np.ndarray


@contextlib.contextmanager
def _environ(values: Dict[str, Optional[str]]):
  """Sets (None: removes) environment variables for the block, e.g. around Process.start():
  a spawn child starts from this process's environment, before it imports numpy or mujoco."""
  old = {k: os.environ.get(k) for k in values}
  try:
    for k, v in values.items():
      if v is None:
        os.environ.pop(k, None)
      else:
        os.environ[k] = v
    yield
  finally:
    for k, v in old.items():
      if v is None:
        os.environ.pop(k, None)
      else:
        os.environ[k] = v


def worker_environ(mujoco_gl: str, gl_threads: int = 1) -> Dict[str, Optional[str]]:
  """The environment variables the workers start with (``gl_threads`` 0: llvmpipe's default,
  one rasteriser thread per core)."""
  env: Dict[str, Optional[str]] = {k: "1" for k in THREAD_VARS}
  env.update(
    MUJOCO_GL=mujoco_gl,
    JAX_PLATFORMS="cpu",
    LP_NUM_THREADS=str(gl_threads) if gl_threads > 0 else os.environ.get("LP_NUM_THREADS"),
  )
  return env


def stagger_phases(
  num_envs: int, rollout_steps: int, episode_length: int = EPISODE_LENGTH
) -> np.ndarray:
  """(B,) int64: env i's start step, ``i * min(T, episode_length) // B`` (spread evenly)."""
  return (np.arange(num_envs) * min(rollout_steps, episode_length)) // num_envs


def split(num_envs: int, workers: int) -> List[int]:
  """Envs per worker, as even as possible (the first ``num_envs % workers`` get one more)."""
  return [num_envs // workers + (1 if w < num_envs % workers else 0) for w in range(workers)]


def _shutdown(procs, conns, shm, timeout: float = 10.0) -> None:
  for c in conns:
    with contextlib.suppress(Exception):
      c.send(("close", None))
  deadline = time.monotonic() + timeout
  for p in procs:
    p.join(max(0.1, deadline - time.monotonic()))
  for p in procs:
    if p.is_alive():
      p.terminate()
      p.join(2.0)
    if p.is_alive():
      p.kill()
      p.join(2.0)
  for c in conns:
    with contextlib.suppress(Exception):
      c.close()
  if shm is not None:
    with contextlib.suppress(FileNotFoundError):
      shm.unlink()
    with contextlib.suppress(BufferError):  # a caller still holds a view: freed with it
      shm.close()


class VecEnv:
  """``num_envs`` envs in ``workers`` spawn processes (see the module docstring).

  Args:
    num_envs: B, envs in all; ``workers``: N, 1 <= N <= B.
    mode: "full", "physics" or "render" (needs ``rollout`` with >= B envs).
    image_size: H = W, pixels; cameras: "rig", "native" or a list of camera names (V of them).
    task: metaworld task (short name) when ``factory`` is None; factory: ``factory(i) -> env``
      with gymnasium's reset/step (and ``model``/``data`` for rendering), picklable.
    transport: "shm" or "pipe" for the pixels. copy: return a copy of the shared block (else a
      view, valid until the next step; shm only).
    gl_effects: keep mujoco.Renderer's shadows and reflections (default off, like the batch
      renderer); gl_threads: LP_NUM_THREADS in the workers (0: unset).
    pin: pin worker w to CPU ``sorted(sched_getaffinity)[w % cpus]``.
    stagger: spread the envs over an episode: env i starts at step ``phases[i]`` =
      :func:`stagger_phases`, so that every window of steps holds the episode's mix of poses,
      contacts and time-limit resets. Render: env i shows frame ``(k + phases[i]) % T`` of
      ``rollout``. Physics/full: after each reset the worker steps env i with the first
      ``phases[i]`` rows of ``stagger_actions`` (T, >= B, A) (default ``rollout.actions``);
      its episode step is then ``phases[i]``, and sending it
      ``stagger_actions[(phases[i] + k) % episode_length % T, i]`` at vec-step k continues
      that action sequence (for a recorded rollout with T >= episode_length: retraces it).
    timeout: seconds to wait for the workers to build.
  """

  def __init__(
    self,
    num_envs: int,
    workers: int,
    mode: str = "full",
    image_size: int = 64,
    cameras="rig",
    task: Optional[str] = "drawer-close",
    factory=None,
    transport: str = "shm",
    episode_length: int = EPISODE_LENGTH,
    rollout: Optional[Rollout] = None,
    copy: bool = False,
    gl_effects: bool = False,
    gl_threads: int = 1,
    pin: bool = False,
    seed: int = 0,
    mujoco_gl: Optional[str] = None,
    stagger: bool = False,
    stagger_actions: Optional[np.ndarray] = None,
    timeout: float = 600.0,
  ):
    validate(
      workers=[workers],
      num_envs=num_envs,
      mode=mode,
      transport=transport,
      image_size=image_size,
      task=task if factory is None else None,
    )
    if mode == "render":
      if rollout is None or rollout.num_envs < num_envs:
        have = "none" if rollout is None else f"{rollout.num_envs} envs"
        raise ConventionalError(f"render mode needs a rollout of >= {num_envs} envs ({have})")
    prestep = None
    self.phases = np.zeros(num_envs, np.int64)
    self._T = rollout.steps if mode == "render" else None  # steps of the poses / stagger actions
    if stagger and mode == "render":
      self.phases = stagger_phases(num_envs, rollout.steps, episode_length)
    elif stagger:
      prestep = (
        stagger_actions
        if stagger_actions is not None
        else (None if rollout is None else rollout.actions)
      )
      if prestep is None or prestep.ndim != 3 or prestep.shape[1] < num_envs:
        raise ConventionalError(f"stagger needs actions (T, >= {num_envs}, A) or a rollout")
      self.phases = stagger_phases(num_envs, prestep.shape[0], episode_length)
      self._T = prestep.shape[0]
    self.num_envs, self.workers, self.mode = num_envs, workers, mode
    self.cameras = camera_names(cameras) if mode != "physics" else ()
    self.image_size, self.transport, self.copy = image_size, transport, copy
    self.mujoco_gl = mujoco_gl or default_mujoco_gl()
    self.environ = worker_environ(self.mujoco_gl, gl_threads)
    factory = factory or MetaWorldFactory(task, seed)
    self.sizes = split(num_envs, workers)
    self.offsets = np.cumsum([0] + self.sizes).tolist()
    V, H = len(self.cameras), image_size
    self._shm = self._pixels = None
    if mode != "physics" and transport == "shm":
      self._shm = shared_memory.SharedMemory(create=True, size=max(1, num_envs * V * H * H * 3))
      self._pixels = np.ndarray((num_envs, V, H, H, 3), np.uint8, buffer=self._shm.buf)
    self.procs: List[Any] = []
    self._conns: List[Any] = []
    # stops the workers and frees the block also when the VecEnv is dropped without close()
    self._finalizer = weakref.finalize(self, _shutdown, self.procs, self._conns, self._shm)
    self.timers = {k: 0.0 for k in PARENT_TIMERS}
    self.timers["n"] = 0
    try:
      cpus = sorted(os.sched_getaffinity(0))
      ctx = mp.get_context("spawn")
      for w, n in enumerate(self.sizes):
        lo = self.offsets[w]
        spec = _WorkerSpec(
          index=w,
          factory=factory,
          first_env=lo,
          num_envs=n,
          mode=mode,
          image_size=H,
          cameras=self.cameras,
          episode_length=episode_length,
          transport=transport,
          shm_name=self._shm.name if self._shm else None,
          shm_offset=lo,
          total_envs=num_envs,
          gl_effects=gl_effects,
          pin_cpu=cpus[w % len(cpus)] if pin else None,
          rollout=rollout.envs(lo, lo + n) if mode == "render" else None,
          phases=self.phases[lo : lo + n].tolist(),
          prestep=None if prestep is None else np.asarray(prestep[:, lo : lo + n]),
        )
        parent_end, child_end = ctx.Pipe()
        p = ctx.Process(
          target=_worker, args=(child_end, spec), daemon=True, name=f"conventional-worker-{w}"
        )
        with _environ(self.environ):
          p.start()
        child_end.close()  # so that the parent sees EOF if the worker dies
        self.procs.append(p)
        self._conns.append(parent_end)
      self.info = [self._recv(w, timeout, "ready") for w in range(workers)]
    except BaseException:
      self.close()
      raise

  # -- plumbing

  def _recv(self, w: int, timeout: Optional[float] = None, expect: str = "ok"):
    conn, proc = self._conns[w], self.procs[w]
    if timeout is not None:
      ready = mp_connection.wait([conn, proc.sentinel], timeout)
      if not ready:
        raise RuntimeError(f"worker {w} did not answer within {timeout:.0f} s")
      if conn not in ready and not conn.poll():
        raise RuntimeError(f"worker {w} died (exit code {proc.exitcode})")
    try:
      kind, payload = conn.recv()
    except EOFError:
      proc.join(1.0)
      raise RuntimeError(f"worker {w} died (exit code {proc.exitcode})") from None
    if kind == "error":
      raise RuntimeError(f"worker {w} failed:\n{payload}")
    if kind != expect:
      raise RuntimeError(f"worker {w}: expected {expect!r}, got {kind!r}")
    return payload

  def _send(self, w: int, msg) -> None:
    try:
      self._conns[w].send(msg)
    except (BrokenPipeError, ConnectionResetError, EOFError):
      self.procs[w].join(1.0)
      raise RuntimeError(f"worker {w} died (exit code {self.procs[w].exitcode})") from None

  def _all(self, cmd: str, arg=None) -> list:
    for w in range(self.workers):
      self._send(w, (cmd, arg))
    return [self._recv(w) for w in range(self.workers)]

  def _pixels_out(self, parts) -> Optional[np.ndarray]:
    if self.mode == "physics":
      return None
    if self.transport == "pipe":
      return np.concatenate(parts)
    return self._pixels.copy() if self.copy else self._pixels

  # -- API

  def reset(self):
    """Resets every env (render mode: back to frame 0) -> (pixels (B, V, H, W, 3) uint8 or
    None, proprio (B, 1) float32)."""
    res = self._all("reset")
    return self._pixels_out(
      [r[1] for r in res] if self.transport == "pipe" else None
    ), np.concatenate([r[0] for r in res])

  def step_async(self, actions: Optional[np.ndarray]) -> None:
    """Sends env i action ``actions[i]`` ((B, A) float, clipped to [-1, 1] by the workers;
    None in render mode)."""
    t0 = time.perf_counter()
    for w in range(self.workers):
      lo, hi = self.offsets[w], self.offsets[w + 1]
      self._send(w, ("step", None if actions is None else actions[lo:hi]))
    self._t_sent = time.perf_counter()
    self.timers["send"] += self._t_sent - t0

  def step_wait(self) -> StepResult:
    res = [self._recv(w) for w in range(self.workers)]
    t1 = time.perf_counter()
    pixels = self._pixels_out([r[4] for r in res] if self.transport == "pipe" else None)
    cat = lambda j: np.concatenate([r[j] for r in res])
    out = StepResult(pixels, cat(0), cat(1), cat(2), cat(3))
    self.timers["wait"] += t1 - self._t_sent
    self.timers["assemble"] += time.perf_counter() - t1
    self.timers["n"] += 1
    return out

  def step(self, actions: Optional[np.ndarray]) -> StepResult:
    """One step of every env; see :class:`StepResult`."""
    self.step_async(actions)
    return self.step_wait()

  def set_source(
    self, rollout: Optional[Rollout] = None, stagger_actions: Optional[np.ndarray] = None
  ) -> None:
    """Replaces the recorded poses (render mode: ``rollout``, >= B envs) or the stagger
    actions (physics/full, (T, >= B, A)) of a VecEnv built with them, keeping the workers, their
    envs and renderers; T must equal the one the phases were spread over. Call ``reset`` next."""
    if self.mode == "render":
      if rollout is None or rollout.num_envs < self.num_envs or rollout.steps != self._T:
        raise ConventionalError(
          f"set_source: a rollout of >= {self.num_envs} envs x {self._T} steps"
        )
      parts = [(rollout.envs(lo, hi), None) for lo, hi in zip(self.offsets, self.offsets[1:])]
    else:
      a = stagger_actions
      if self._T is None or a is None or a.ndim != 3 or a.shape[:2] < (self._T, self.num_envs):
        raise ConventionalError(f"set_source: stagger actions ({self._T}, >= {self.num_envs}, A)")
      parts = [(None, np.asarray(a[:, lo:hi])) for lo, hi in zip(self.offsets, self.offsets[1:])]
    for w, part in enumerate(parts):
      self._send(w, ("source", part))
    for w in range(self.workers):
      self._recv(w)

  def get_states(self) -> np.ndarray:
    """(B, S) float64: each env's ``get_state``."""
    return np.concatenate(self._all("states"))

  def worker_stats(self, reset: bool = True) -> List[Dict[str, Any]]:
    """Per worker: accumulated seconds (WORKER_TIMERS: idle = waiting for a command; cpu =
    process CPU time while busy, rasteriser threads included), steps ``n``, contacts ``ncon``
    summed over its envs and steps, ``first_cmd_at`` (a step command's receipt) and
    ``last_done_at`` (a step's work done, just before its reply), time.monotonic, and
    the construction info (pid, spawned_at, built_at, affinity, gl_renderer, env)."""
    return self._all("stats", reset)

  def parent_timers(self, reset: bool = True) -> Dict[str, float]:
    """Accumulated seconds of the parent: send (actions into the pipes), wait (until every
    reply is in), assemble (unpickled parts concatenated / the shared block copied), and n."""
    out = dict(self.timers)
    if reset:
      self.timers = {k: 0.0 for k in PARENT_TIMERS}
      self.timers["n"] = 0
    return out

  def close(self) -> None:
    """Stops every worker (close, then terminate, then kill) and frees the shared block."""
    self._pixels = None
    self._finalizer()

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()


# --------------------------------------------------------------------------- sweep


def validate(
  workers: Sequence[int],
  num_envs: Optional[int] = None,
  mode: str = "full",
  transport: str = "shm",
  image_size: int = 64,
  task: Optional[str] = None,
  policies: Sequence[str] = ("random",),
  steps: int = 1,
  repeats: int = 1,
  warmup: int = 0,
) -> None:
  """Raises ConventionalError (one line) on bad input, before anything is spawned."""
  if mode not in MODES:
    raise ConventionalError(f"unknown mode {mode!r} (choose from {', '.join(MODES)})")
  if transport not in TRANSPORTS:
    raise ConventionalError(
      f"unknown transport {transport!r} (choose from {', '.join(TRANSPORTS)})"
    )
  for p in policies:
    if p not in POLICIES:
      raise ConventionalError(f"unknown actions {p!r} (choose from {', '.join(POLICIES)})")
  if not workers:
    raise ConventionalError("no worker counts given")
  for n in workers:
    if int(n) < 1:
      raise ConventionalError(f"workers must be >= 1 (got {n})")
    if num_envs is not None and int(n) > num_envs:
      raise ConventionalError(f"{n} workers for {num_envs} envs: each worker needs >= 1 env")
  if num_envs is not None and num_envs < 1:
    raise ConventionalError(f"envs must be >= 1 (got {num_envs})")
  if image_size < 1:
    raise ConventionalError(f"image size must be >= 1 (got {image_size})")
  if steps < 1 or repeats < 1 or warmup < 0:
    raise ConventionalError(
      f"need steps >= 1, repeats >= 1, warmup >= 0 (got {steps}, {repeats}, {warmup})"
    )
  if task is not None:
    check_task(task)


def _ms(x: float, n: int) -> float:
  return 1e3 * x / max(n, 1)


def _spread(xs: Sequence[float]) -> Dict[str, float]:
  return {"median": statistics.median(xs), "min": min(xs), "max": max(xs)}


def _repeat_breakdown(wstats: List[dict], ptimers: dict, sizes: List[int]) -> Dict[str, Any]:
  """Per vec-step milliseconds of one timed repeat: each worker's timers (busy = step + pose
  + render, its compute), their mean and max over workers, the parent's timers, and
  ``overhead``: the parent's step minus the slowest worker's compute (replies, pipes,
  scheduling)."""
  per = [{k: _ms(s[k], s["n"]) for k in WORKER_TIMERS} for s in wstats]
  for d in per:
    d["busy"] = d["step"] + d["pose"] + d["render"]
  n = ptimers["n"]
  parent = {k: _ms(ptimers[k], n) for k in PARENT_TIMERS}
  parent["step"] = sum(parent.values())
  keys = WORKER_TIMERS + ("busy",)
  out = {
    "parent": parent,
    "workers": per,
    "worker_mean": {k: statistics.fmean(d[k] for d in per) for k in keys},
    "worker_max": {k: max(d[k] for d in per) for k in keys},
  }
  out["overhead"] = parent["step"] - out["worker_max"]["busy"]
  steps = sum(s["n"] * b for s, b in zip(wstats, sizes))
  out["ncon_per_env_step"] = sum(s["ncon"] for s in wstats) / max(steps, 1)
  return out


def _median_dicts(ds: List[dict]) -> dict:
  return {
    k: (
      _median_dicts([d[k] for d in ds])
      if isinstance(ds[0][k], dict)
      else statistics.median(d[k] for d in ds)
    )
    for k in ds[0]
  }


def run_row(
  num_envs: int,
  workers: int,
  mode: str,
  image_size: int,
  steps: int,
  repeats: int,
  warmup: int,
  actions: Callable[[int], Optional[np.ndarray]],
  log=print,
  **venv_kw,
) -> Dict[str, Any]:
  """Times one VecEnv(num_envs, workers, mode, ...): ``warmup`` steps, then ``repeats`` timed
  runs of ``steps`` vec-steps, vec-step k sending ``actions(k)``. Construction, warm-up and
  every stats round trip are outside the timed regions (``t_start``/``t_end``, time.monotonic).
  """
  t0 = time.monotonic()
  venv = VecEnv(num_envs, workers, mode=mode, image_size=image_size, **venv_kw)
  construct_s = time.monotonic() - t0
  try:
    return time_venv(venv, construct_s, steps, repeats, warmup, actions, log)
  finally:
    venv.close()


def time_venv(
  venv: "VecEnv",
  construct_s: float,
  steps: int,
  repeats: int,
  warmup: int,
  actions: Callable[[int], Optional[np.ndarray]],
  log=print,
) -> Dict[str, Any]:
  """Times a built VecEnv (see :func:`run_row`; ``construct_s``: the seconds its construction
  took, recorded in the row); the VecEnv stays open."""
  load0 = os.getloadavg()
  num_envs, workers, mode, image_size = venv.num_envs, venv.workers, venv.mode, venv.image_size
  V = len(venv.cameras)
  reps = []
  venv.reset()
  k = 0
  for _ in range(warmup):
    venv.step(actions(k))
    k += 1
  venv.worker_stats(reset=True)
  venv.parent_timers(reset=True)
  for _ in range(repeats):
    acts = [actions(k + s) for s in range(steps)]
    t_start = time.monotonic()
    for a in acts:
      venv.step(a)
    t_end = time.monotonic()
    k += steps
    ws = venv.worker_stats(reset=True)
    pt = venv.parent_timers(reset=True)
    sec = t_end - t_start
    reps.append(
      {
        "seconds": sec,
        "t_start": t_start,
        "t_end": t_end,
        "env_steps_per_s": num_envs * steps / sec,
        "images_per_s": num_envs * V * steps / sec if V else None,
        "first_cmd_at": [s["first_cmd_at"] for s in ws],
        "last_done_at": [s["last_done_at"] for s in ws],
        "breakdown": _repeat_breakdown(ws, pt, venv.sizes),
      }
    )
  info = venv.info
  row = {
    "workers": workers,
    "num_envs": num_envs,
    "envs_per_worker": venv.sizes,
    "mode": mode,
    "transport": venv.transport,
    "views": V,
    "image_size": image_size,
    "steps": steps,
    "repeats": repeats,
    "warmup": warmup,
    "construct_s": construct_s,
    "env_steps_per_s": _spread([r["env_steps_per_s"] for r in reps]),
    "images_per_s": _spread([r["images_per_s"] for r in reps]) if V else None,
    "breakdown_median": _median_dicts(
      [{k: v for k, v in r["breakdown"].items() if k != "workers"} for r in reps]
    ),
    "repeats_detail": reps,
    "loadavg_before": load0,
    "loadavg_after": os.getloadavg(),
    "worker_info": [
      {k: i[k] for k in ("pid", "spawned_at", "built_at", "affinity", "gl_renderer", "env")}
      for i in info
    ],
  }
  b = row["breakdown_median"]
  log(
    f"  N={workers:3d} B={num_envs:4d} {venv.transport:4s} "
    f"{row['env_steps_per_s']['median']:9.1f} env-steps/s "
    f"({row['env_steps_per_s']['min']:.1f}-{row['env_steps_per_s']['max']:.1f})"
    + (f"  {row['images_per_s']['median']:9.1f} images/s" if V else "")
    + f"  | ms/step: worker step {b['worker_max']['step']:.2f} pose {b['worker_max']['pose']:.2f}"
    f" render {b['worker_max']['render']:.2f} reply {b['worker_max']['reply']:.2f}"
    f" cpu {b['worker_max']['cpu']:.2f}; parent {b['parent']['step']:.2f}"
    f" (wait {b['parent']['wait']:.2f}, assemble {b['parent']['assemble']:.2f});"
    f" build {construct_s:.1f} s",
    flush=True,
  )
  return row


def _commit() -> str:
  try:
    here = os.path.dirname(os.path.abspath(__file__))
    return subprocess.check_output(
      ["git", "rev-parse", "--short", "HEAD"], cwd=here, text=True, stderr=subprocess.DEVNULL
    ).strip()
  except Exception:  # noqa: BLE001
    return "unknown"


def cgroup_cpu_limit() -> Optional[float]:
  """CPUs the container's cgroup quota allows (cgroup v2 cpu.max or v1 cfs quota/period), or
  None when unlimited or unreadable: a quota below the visible CPU count caps any worker count."""
  with contextlib.suppress(OSError, ValueError):
    with open("/sys/fs/cgroup/cpu.max") as f:
      quota, period = f.read().split()[:2]
    return None if quota == "max" else int(quota) / int(period)
  with contextlib.suppress(OSError, ValueError):
    with open("/sys/fs/cgroup/cpu/cpu.cfs_quota_us") as f:
      quota = int(f.read())
    with open("/sys/fs/cgroup/cpu/cpu.cfs_period_us") as f:
      period = int(f.read())
    return None if quota <= 0 else quota / period
  return None


def _device() -> Dict[str, Any]:
  cpu_model = None
  with contextlib.suppress(OSError):
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("model name"):
          cpu_model = line.split(":", 1)[1].strip()
          break
  gpu = None
  if shutil.which("nvidia-smi"):
    with contextlib.suppress(Exception):
      gpu = (
        subprocess.check_output(
          ["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], text=True, timeout=30
        )
        .strip()
        .splitlines()
      )
  try:
    import mujoco  # GL: local

    mj = mujoco.__version__
  except Exception:  # noqa: BLE001
    mj = None
  return {
    "host": platform.node(),
    "cpu_model": cpu_model,
    "cpu_count": os.cpu_count(),
    "affinity": sorted(os.sched_getaffinity(0)),
    "cgroup_cpu_limit": cgroup_cpu_limit(),
    "gpu": gpu,
    "python": platform.python_version(),
    "mujoco": mj,
  }


def sweep(
  task: Optional[str] = "drawer-close",
  workers: Sequence[int] = (1, 2, 4, 8, 16),
  envs_per_worker: Optional[int] = None,
  total_envs: Optional[int] = None,
  mode: str = "full",
  image_size: int = 64,
  steps: int = 50,
  repeats: int = 5,
  warmup: int = 10,
  policies: Sequence[str] = ("random",),
  transports: Sequence[str] = ("shm",),
  cameras="rig",
  gl_effects: bool = False,
  gl_threads: int = 1,
  pin: bool = False,
  seed: int = 0,
  rollout: Optional[Rollout] = None,
  rollout_steps: int = EPISODE_LENGTH,
  stagger: bool = True,
  factory=None,
  log=print,
  argv: Optional[list] = None,
) -> Dict[str, Any]:
  """Times VecEnv for every (policy, transport, N) and returns the JSON-ready result.

  B = N x ``envs_per_worker`` (default 1), or ``total_envs`` for every N. ``policies``: the
  actions (physics/full: uniform random, or the scripted expert's recorded actions replayed)
  or the recorded poses (render). A rollout (``rollout``: one for every policy, or a dict
  {policy: Rollout}; else recorded here, outside any timed region, with ``rollout_steps`` steps
  for the largest B) serves every N. With ``stagger`` the
  envs start spread over the episode (VecEnv ``stagger``), so every timed window holds the
  episode's contacts and resets, not only those of its first steps.
  """
  workers = [int(n) for n in workers]
  if total_envs is not None and envs_per_worker is not None:
    raise ConventionalError("give envs per worker or total envs, not both")
  per = 1 if envs_per_worker is None and total_envs is None else envs_per_worker
  if per is not None and per < 1:
    raise ConventionalError(f"envs per worker must be >= 1 (got {per})")
  for tr in transports:
    validate(
      workers,
      total_envs,
      mode,
      tr,
      image_size,
      task if factory is None else None,
      policies,
      steps,
      repeats,
      warmup,
    )
  if mode == "physics":
    transports = transports[:1]  # no pixels: the transport does not matter
  sizes = {n: total_envs if total_envs is not None else n * per for n in workers}
  B_max = max(sizes.values())
  mujoco_gl = default_mujoco_gl()
  res: Dict[str, Any] = {
    "tool": "benchmarks.conventional",
    "argv": argv if argv is not None else sys.argv,
    "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
    "commit": _commit(),
    "device": _device(),
    "mujoco_gl": mujoco_gl,
    "worker_environ": worker_environ(mujoco_gl, gl_threads),
    "config": {
      "task": task,
      "mode": mode,
      "image_size": image_size,
      "steps": steps,
      "repeats": repeats,
      "warmup": warmup,
      "policies": list(policies),
      "transports": list(transports),
      "cameras": list(camera_names(cameras)) if mode != "physics" else [],
      "gl_effects": gl_effects,
      "gl_threads": gl_threads,
      "pin": pin,
      "seed": seed,
      "episode_length": EPISODE_LENGTH,
      "stagger": stagger,
      "envs_per_worker": per,
      "total_envs": total_envs,
    },
    "rows": [],
    "best": {},
  }
  log(
    f"conventional {mode} {task}: workers {workers}, {image_size}px, MUJOCO_GL={mujoco_gl}, "
    f"{os.cpu_count()} cpus ({len(os.sched_getaffinity(0))} in affinity), commit {res['commit']}",
    flush=True,
  )
  sources = {}  # policy -> (rollout for render poses or None, actions (T, >= B, A))
  for policy in policies:
    rec = rollout.get(policy) if isinstance(rollout, dict) else rollout
    if (mode == "render" or policy == "scripted") and rec is None:
      t0 = time.monotonic()
      rec = record_rollout(task, B_max, rollout_steps, policy, seed)
      log(
        f"  recorded {policy} rollout: {B_max} envs x {rollout_steps} steps in "
        f"{time.monotonic() - t0:.1f} s, {rec.ncon.mean():.2f} contacts per env-step",
        flush=True,
      )
    if rec is not None and rec.num_envs < B_max:
      raise ConventionalError(f"rollout has {rec.num_envs} envs, the sweep needs {B_max}")
    if rec is not None:
      res.setdefault("rollouts", {})[policy] = {
        "envs": rec.num_envs,
        "steps": rec.steps,
        "policy": rec.policy,
        "ncon_mean": float(rec.ncon.mean()),
        "success_mean": float(rec.success.mean()),
      }
    rng = np.random.default_rng(seed)
    rand = rng.uniform(-1, 1, (EPISODE_LENGTH, B_max, 4)).astype(np.float32)
    use_rec = rec is not None and (mode == "render" or policy == "scripted")
    src = rec.actions if policy == "scripted" else rand  # (T, >= B, A)
    sources[policy] = (rec if use_rec else None, src)

  def make_actions(B, src):
    if mode == "render":
      return lambda k: None
    T = src.shape[0]
    ph = stagger_phases(B, T) if stagger else np.zeros(B, np.int64)
    ix = np.arange(B)
    # env i's episode step at vec-step k is (phase_i + k) % 200: all resets are time limits
    return lambda k: src[((ph + k) % EPISODE_LENGTH) % T, ix]

  def steps_of(policy):  # what the stagger phases are spread over
    rec, src = sources[policy]
    return rec.steps if mode == "render" else (src.shape[0] if stagger else 0)

  # one VecEnv per (transport, N) serves every policy whose poses / actions have as many steps
  # as the first one's (set_source), so that its construction is paid once
  rows = {(p, tr): [] for p in policies for tr in transports}
  for tr in transports:
    for n in workers:
      B = sizes[n]
      venv, T_built, construct_s = None, None, 0.0
      try:
        for policy in policies:
          rec, src = sources[policy]
          if venv is not None and steps_of(policy) != T_built:
            venv.close()
            venv = None
          if venv is None:
            t0 = time.monotonic()
            venv = VecEnv(
              B,
              n,
              mode=mode,
              image_size=image_size,
              cameras=cameras,
              task=task,
              factory=factory,
              transport=tr,
              rollout=rec,
              stagger=stagger,
              stagger_actions=None if mode == "render" else src,
              gl_effects=gl_effects,
              gl_threads=gl_threads,
              pin=pin,
              seed=seed,
              mujoco_gl=mujoco_gl,
            )
            construct_s, T_built, reused = time.monotonic() - t0, steps_of(policy), False
          else:
            if mode == "render" or stagger:
              venv.set_source(rollout=rec, stagger_actions=None if mode == "render" else src)
            reused = True
          row = time_venv(venv, construct_s, steps, repeats, warmup, make_actions(B, src), log)
          row["policy"] = policy
          row["venv_reused"] = reused  # built for an earlier policy: construct_s is its build
          rows[(policy, tr)].append(row)
      finally:
        if venv is not None:
          venv.close()
  for policy in policies:
    for tr in transports:
      rs = rows[(policy, tr)]
      res["rows"] += rs
      base = rs[0]["env_steps_per_s"]["median"]
      for r in rs:
        r["speedup_vs_first"] = r["env_steps_per_s"]["median"] / base
      best = max(rs, key=lambda r: r["env_steps_per_s"]["median"])
      res["best"][f"{policy}/{tr}"] = {
        "workers": best["workers"],
        "num_envs": best["num_envs"],
        "env_steps_per_s": best["env_steps_per_s"]["median"],
        "images_per_s": (best["images_per_s"] or {}).get("median"),
      }
  return res


def markdown(res: Dict[str, Any]) -> str:
  """A markdown table of a sweep result: per vec-step milliseconds, the slowest worker's
  (max over workers) env step, pose, render, reply (pickle + send) and CPU time, the
  parent's wait and assemble, and "other": the parent's step minus the slowest worker's
  step + pose + render (replies, pipes, scheduling)."""
  c = res["config"]
  dev = res.get("device", {})
  gls = sorted({w.get("gl_renderer") or "" for r in res["rows"] for w in r["worker_info"]} - {""})
  gl = f" (GL renderer: {', '.join(gls)})" if gls else ""
  views = f"{c['image_size']}² x {len(c['cameras'])} views" if c["cameras"] else "no rendering"
  head = (
    f"`benchmarks.conventional` {c['mode']}, {c['task']}, {views}, "
    f"{c['steps']} steps x {c['repeats']} repeats after {c['warmup']}; "
    f"{dev.get('cpu_count')} CPUs ({dev.get('cpu_model')}), "
    f"cgroup CPU limit {dev.get('cgroup_cpu_limit') or 'none'}, "
    f"GPU {', '.join(dev.get('gpu') or ['none'])}, MUJOCO_GL={res['mujoco_gl']}"
    f"{gl}; "
    f"{res['date']}, commit {res['commit']}."
  )
  cols = [
    "actions",
    "transport",
    "N",
    "envs",
    "env-steps/s median (min-max)",
    "images/s median (min-max)",
    "vs first N",
    "worker step ms",
    "pose ms",
    "render ms",
    "reply ms",
    "CPU ms",
    "parent wait ms",
    "assemble ms",
    "other ms",
    "contacts/env-step",
  ]
  lines = [head, "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
  f = lambda s: f"{s['median']:,.1f} ({s['min']:,.1f}-{s['max']:,.1f})" if s else "-"
  for r in res["rows"]:
    b = r["breakdown_median"]
    wm = b["worker_max"]
    lines.append(
      "| "
      + " | ".join(
        [
          r["policy"],
          r["transport"],
          str(r["workers"]),
          str(r["num_envs"]),
          f(r["env_steps_per_s"]),
          f(r["images_per_s"]),
          f"{r['speedup_vs_first']:.2f}x",
          f"{wm['step']:.2f}",
          f"{wm['pose']:.2f}",
          f"{wm['render']:.2f}",
          f"{wm['reply']:.2f}",
          f"{wm['cpu']:.2f}",
          f"{b['parent']['wait']:.2f}",
          f"{b['parent']['assemble']:.2f}",
          f"{b['overhead']:.2f}",
          f"{b['ncon_per_env_step']:.2f}",
        ]
      )
      + " |"
    )
  lines.append("")
  for k, b in res["best"].items():
    img = f", {b['images_per_s']:,.1f} images/s" if b["images_per_s"] else ""
    lines.append(
      f"Best N ({k}): {b['workers']} workers, {b['num_envs']} envs: "
      f"{b['env_steps_per_s']:,.1f} env-steps/s{img}."
    )
  return "\n".join(lines)


class _Parser(argparse.ArgumentParser):
  def error(self, message):  # one line, no usage block
    self.exit(2, f"{self.prog}: error: {message}\n")


def _int_list(s: str) -> List[int]:
  try:
    return [int(x) for x in s.split(",") if x.strip()]
  except ValueError:
    raise argparse.ArgumentTypeError(f"not a comma list of integers: {s!r}") from None


def main(argv=None) -> int:
  p = _Parser(
    prog="python -m benchmarks.conventional",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  p.add_argument("--task", default="drawer-close")
  p.add_argument("--workers", type=_int_list, default=[1, 2, 4, 8, 16], help="comma list of N")
  g = p.add_mutually_exclusive_group()
  g.add_argument("--envs-per-worker", type=int, default=None, help="K: B = N x K (default 1)")
  g.add_argument("--total-envs", type=int, default=None, help="B for every N")
  p.add_argument("--mode", default="full", help="full, physics or render")
  p.add_argument("--image-size", type=int, default=64)
  p.add_argument("--steps", type=int, default=50, help="timed vec-steps per repeat")
  p.add_argument("--repeats", type=int, default=5)
  p.add_argument("--warmup", type=int, default=10, help="untimed vec-steps first")
  p.add_argument(
    "--actions",
    default="random",
    help="comma list from random, scripted (render mode: the recorded poses' policy)",
  )
  p.add_argument("--transport", default="shm", help="comma list from shm, pipe")
  p.add_argument("--cameras", default="rig", help="rig (view1-3), native, or a comma list")
  p.add_argument("--gl-effects", action="store_true", help="keep shadows and reflections")
  p.add_argument("--gl-threads", type=int, default=1, help="LP_NUM_THREADS (0: llvmpipe default)")
  p.add_argument("--pin", action="store_true", help="pin worker w to one CPU")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument(
    "--rollout",
    default=None,
    metavar="NPZ",
    help="recorded rollout to replay (loaded if it exists, else recorded and saved)",
  )
  p.add_argument("--rollout-steps", type=int, default=EPISODE_LENGTH)
  p.add_argument(
    "--no-stagger",
    dest="stagger",
    action="store_false",
    help="start every env at the recorded episode's first step",
  )
  p.add_argument("--out", default=None, help="write the result JSON here")
  p.add_argument("--table", default=None, metavar="JSON", help="print a result file's table")
  a = p.parse_args(argv)
  try:
    if a.table:
      with open(a.table) as f:
        print(markdown(json.load(f)))
      return 0
    policies = [x for x in a.actions.split(",") if x]
    transports = [x for x in a.transport.split(",") if x]
    cameras = a.cameras if a.cameras in ("rig", "native") else tuple(a.cameras.split(","))
    validate(
      a.workers,
      a.total_envs,
      a.mode,
      "shm",
      a.image_size,
      a.task,
      policies,
      a.steps,
      a.repeats,
      a.warmup,
    )
    for tr in transports:
      validate(a.workers, mode=a.mode, transport=tr)
    rollout = None
    if a.rollout and os.path.exists(a.rollout):
      rollout = Rollout.load(a.rollout)
      if len(policies) != 1 or rollout.policy != policies[0] or rollout.task != a.task:
        raise ConventionalError(
          f"{a.rollout} holds a {rollout.policy} {rollout.task} rollout, "
          f"not {','.join(policies)} {a.task}"
        )
    elif a.rollout:
      if len(policies) != 1:
        raise ConventionalError("--rollout goes with one --actions policy")
      B = a.total_envs or max(a.workers) * (a.envs_per_worker or 1)
      rollout = record_rollout(a.task, B, a.rollout_steps, policies[0], a.seed)
      rollout.save(a.rollout)
    res = sweep(
      a.task,
      a.workers,
      a.envs_per_worker,
      a.total_envs,
      a.mode,
      a.image_size,
      a.steps,
      a.repeats,
      a.warmup,
      policies,
      transports,
      cameras,
      a.gl_effects,
      a.gl_threads,
      a.pin,
      a.seed,
      rollout,
      a.rollout_steps,
      a.stagger,
      argv=sys.argv if argv is None else argv,
    )
  except (ConventionalError, FileNotFoundError) as e:
    p.exit(2, f"{p.prog}: error: {e}\n")
  if a.out:
    with open(a.out, "w") as f:
      json.dump(res, f, indent=1, default=str)
  print(markdown(res))
  return 0


if __name__ == "__main__":
  sys.exit(main())
