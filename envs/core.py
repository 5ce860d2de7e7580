"""Environment state and registry shared by every jittable environment.

Environments work on a whole world batch (see docs/DESIGN.md): MJX's batch renderer is one
FFI call over all worlds, so ``reset``/``step`` vmap physics and rendering internally and are
never vmapped by callers.
"""

from __future__ import annotations

import importlib
from typing import Any, Callable, Dict, Optional, Protocol, Tuple, runtime_checkable

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class State:
  """One step of a batch of worlds; every leaf has leading axis ``num_envs``.

  Attributes:
    data: batched ``mjx.Data`` (Warp impl).
    obs: ``{"pixels": uint8 (B, V, H, W, C), "state": float32 (B, S), "proprio": float32 (B, P)}``.
    reward: float32 (B,) reward of the step that produced this state.
    done: float32 (B,) 1 where an episode ended at this step (termination or time limit).
    info: ``(B, ...)`` arrays; always ``truncation``, ``success``, ``steps``, ``key``.
    metrics: ``(B,)`` float32 per-step quantities; the trainer logs each one's mean over a
      rollout's steps and worlds as ``env_<name>``, or its maximum when the name starts with
      ``max_`` (see :func:`buffer_metrics`).
  """

  data: Any
  obs: Dict[str, jax.Array]
  reward: jax.Array
  done: jax.Array
  info: Dict[str, Any] = struct.field(default_factory=dict)
  metrics: Dict[str, jax.Array] = struct.field(default_factory=dict)


@runtime_checkable
class Env(Protocol):
  """What every environment provides and the trainer and evaluator rely on (docs/DESIGN.md).

  An env steps a whole world batch of ``num_envs`` worlds at once, inside ``jit``; callers
  never ``vmap`` it (MJX's batch renderer is one FFI call over all worlds).

  Attributes:
    num_envs: worlds ``B`` in the batch.
    views: camera / view names ``V``, in the order of ``obs["pixels"]``'s view axis.
    image_size: square render size ``H = W`` in pixels.
    action_size: ``A``; actions are float (B, A), clipped to [-1, 1] by the env.
    episode_length: time limit in steps (an episode ends at it, reported as ``truncation``).
    reset_accepts_world_keys: ``reset`` also takes per-world keys ``(num_envs, 2)``, so a
      world's start does not depend on the batch it is in (the trainer then resets seed ``s``'s
      worlds from seed ``s``'s keys; else the batch from one key).
    renderer: the batch renderer (``envs.render.BatchRenderer``) or None (no MJX rendering,
      e.g. toy/reach's jnp drawing or ``render=False``); sharded training on CPU refuses a
      rendering env.
    has_success: the task has a success criterion. ``info["success"]`` is always present
      (float32 (B,) 0/1, 1 while the task is solved at that step); without a criterion it is
      always 0 and evaluation reports success as NaN.
  """

  num_envs: int
  views: Tuple[str, ...]
  image_size: int
  action_size: int
  episode_length: int
  reset_accepts_world_keys: bool
  renderer: Optional[Any]
  has_success: bool

  def observation_spec(self) -> Dict[str, Tuple[Tuple[int, ...], Any]]:
    """``{"pixels": ((B, V, H, W, C), uint8), "state": ((B, S), float32), "proprio": ((B, P),
    float32)}``: shape and dtype of each ``obs`` entry (``C`` = 3 x frame stack)."""

  def reset(self, key: jax.Array) -> "State":
    """New episodes in every world from one PRNG key (or per-world keys, see above)."""

  def step(self, state: "State", action: jax.Array) -> "State":
    """One step of every world; worlds whose episode ended start a new one inside ``step``
    (``done`` is 1 in the returned state and ``obs`` is already the new episode's first)."""


def world_keys(key, num_envs: int) -> jax.Array:
  """Per-world PRNG keys for ``reset``: one key is split into ``num_envs``; ``(num_envs, 2)`` keys
  pass through, so ``reset(jax.random.split(key, B))`` equals ``reset(key)``."""
  key = jnp.asarray(key)
  if key.ndim == 2:
    if key.shape[0] != num_envs:
      raise ValueError(f"per-world reset keys must be ({num_envs}, 2), got {key.shape}")
    return key
  return jax.random.split(key, num_envs)


def is_scratch_leaf(path: str) -> bool:
  """True for train-state leaves (``jax.tree_util.keystr`` paths) that hold MJX-Warp work
  buffers (``mjx.Data._impl``: contact pool, constraint rows, their counters), which every
  ``mjx.step`` recomputes from qpos/qvel before reading them. Under data parallelism their
  global shape depends on the device count (one ``nacon`` counter per device), so a checkpoint
  restored onto another device count rebuilds them (``mfsc_jax.checkpoint``, ``scratch=``)."""
  return "._impl." in path


_ADDED_BUFFER_METRICS = ("max_dropped", "max_epa_horizon", "max_pool_use")


def is_added_leaf(path: str) -> bool:
  """True for train-state leaves that older checkpoints may lack, which a resume rebuilds as
  zeros (``mfsc_jax.checkpoint``, ``added=``): ``info["success"]``, which Ant (no success
  criterion, always 0) holds only since it implements :class:`Env`; and the ``metrics`` of
  :func:`buffer_metrics` other than ``max_nefc``, recomputed at every step."""
  added = [("info", "success")] + [("metrics", m) for m in _ADDED_BUFFER_METRICS]
  return any(
    path.endswith(f".{group}['{name}']") or path.endswith(f"['{group}']['{name}']")
    for group, name in added
  )


# MJX-Warp's per-world overflow bitmask (mujoco_warp's OverflowType). The solver's iteration caps
# (ITERATIONS, LS_ITERATIONS) stop iterating early and drop nothing. EPA_HORIZON is EPA's fixed
# horizon buffer (24 edges, a constant of mujoco_warp, not an option): when a deep penetration
# needs more, that pair's contact is lost for that substep. Every other flag is a buffer an env
# sizes (njmax, the contact pool) that dropped constraint rows, contacts or collision candidates.
# The bits are written out, not imported: this module imports no warp, since mfsc_jax (through
# envs) runs on machines without it (tests/test_metaworld_env.py checks them against the enum).
ITERATION_CAPS = (1 << 9) | (1 << 10)
EPA_HORIZON = 1 << 8
DROPPING_OVERFLOWS = ~(ITERATION_CAPS | EPA_HORIZON)

# the bits of DROPPING_OVERFLOWS by mujoco_warp's name: NEFC constraint rows past njmax,
# NJMAX_NNZ sparse Jacobian entries, BROADPHASE collision candidates and NARROWPHASE contacts past
# the contact pool, CCD convex collision pairs past naccdmax
OVERFLOW_NAMES = {
  1 << 0: "NEFC",
  1 << 1: "NJMAX_NNZ",
  1 << 2: "BROADPHASE",
  1 << 3: "NARROWPHASE",
  1 << 4: "CCD",
  1 << 5: "HFIELD",
  1 << 6: "CONTACT_MATCH",
  1 << 7: "NVMAX",
  1 << 11: "TACTILE",
}


def overflow_names(bits) -> list[str]:
  """The flags set in a ``max_dropped`` value (a bitmask as an int, float or its text, e.g.
  metrics.csv's ``"4.0"``), lowest bit first."""
  return [name for bit, name in OVERFLOW_NAMES.items() if int(float(bits)) & bit]


def clear_overflow(data):
  """``data`` with MJX-Warp's per-world overflow bitmask zeroed. The bitmask accumulates over
  physics steps, so an env clears it before a control step's substeps and
  :func:`buffer_metrics` then reports what those substeps overflowed. Data without it is
  returned as is."""
  impl = getattr(data, "_impl", None)
  if getattr(impl, "overflow", None) is None:
    return data
  return data.replace(_impl=impl.replace(overflow=jnp.zeros_like(impl.overflow)))


def buffer_metrics(data) -> Dict[str, jax.Array]:
  """How close each world came to MJX-Warp's buffers, as ``(B,)`` float32 ``max_*`` high-water
  marks (the rollout keeps their maximum over worlds and steps); each is left out for data
  without its field:

  - ``max_nefc``: the constraint rows the world asked for in its last physics step (``nefc``
    counts past ``njmax`` when rows overflow and are dropped);
  - ``max_pool_use``: the shared contact pool's use in the last physics step, the larger of the
    broadphase's candidate pairs and the contacts over ``naconmax`` (above 1: dropped; one value
    for every world, as the pool is one);
  - ``max_dropped``: the buffer flags the world raised in any substep since
    :func:`clear_overflow` (its bitmask AND :data:`DROPPING_OVERFLOWS`; 0 where nothing was
    dropped; :func:`overflow_names` reads it). The maximum over worlds keeps the largest
    bitmask, so > 0 says a buffer dropped something and the value names at least its highest flag;
  - ``max_epa_horizon``: 1 where EPA's fixed horizon lost a contact in any substep since
    :func:`clear_overflow`.
  """
  impl = getattr(data, "_impl", None)
  out = {}
  nefc = getattr(impl, "nefc", None)
  if nefc is not None:
    out["max_nefc"] = nefc.astype(jnp.float32)
  naconmax = getattr(impl, "naconmax", None)
  if nefc is not None and naconmax and getattr(impl, "ncollision", None) is not None:
    used = jnp.maximum(jnp.max(impl.ncollision), jnp.max(impl.nacon)).astype(jnp.float32)
    out["max_pool_use"] = jnp.broadcast_to(used / naconmax, nefc.shape)
  overflow = getattr(impl, "overflow", None)
  if overflow is not None:
    out["max_dropped"] = (overflow & DROPPING_OVERFLOWS).astype(jnp.float32)
    out["max_epa_horizon"] = ((overflow & EPA_HORIZON) != 0).astype(jnp.float32)
  return out


_REGISTRY: Dict[str, Callable[..., Any]] = {}


def register(name: str, factory: Callable[..., Any]) -> None:
  """Registers ``factory(**options) -> env`` under ``name``."""
  _REGISTRY[name] = factory


def registered() -> list[str]:
  """Names accepted by :func:`make`, sorted."""
  _load_builtin()
  return sorted(_REGISTRY)


def make(name: str, **options) -> Any:
  """Builds the environment registered as ``name`` (e.g. ``"metaworld/drawer-close"``).

  Only the family that ``name`` names is imported first, so ``make("toy/reach")`` works where
  mujoco is not installed (the learner benchmarked alone on a bare GPU machine)."""
  family = _FAMILIES.get(name.split("/")[0].split("-")[0])  # "ant-nocolor" -> "ant"
  if name not in _REGISTRY:
    _load_builtin((family,) if family else tuple(_FAMILIES.values()))
  if name not in _REGISTRY:
    _load_builtin()  # every family, for the error's list of known names
    raise ValueError(f"unknown environment {name!r}; known: {', '.join(sorted(_REGISTRY))}")
  return _REGISTRY[name](**options)


_FAMILIES = {
  "metaworld": "envs.metaworld",
  "ant": "envs.ant",
  "toy": "envs.toy",
  "dmc": "envs.dmc",
}


def _load_builtin(modules: Optional[Tuple[str, ...]] = None) -> None:
  # Imported lazily: building the registry must not import mujoco-warp for users of one env.
  for module in tuple(_FAMILIES.values()) if modules is None else modules:
    try:
      importlib.import_module(module)
    except ModuleNotFoundError as e:  # an env family not written yet
      if e.name != module:
        raise
