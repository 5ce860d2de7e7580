"""Data-parallel training over a ``jax.sharding.Mesh`` of devices (one host or several).

Design. ``config.devices = D`` splits every seed's ``num_envs`` worlds into ``D`` equal shards,
one per device. ``make_train`` wraps ``init`` and ``train_chunk`` in ``jax.shard_map``: each
device steps ITS env shard (an env built with ``num_envs = num_seeds * num_envs / D`` worlds:
MJX-Warp physics and the batch renderer are FFI calls over that device's worlds), runs the
policy on it, and keeps its share of the rollout. The learner is data-parallel and reproduces
the one-device algorithm:

* parameters, optimiser state, reward-normaliser moments and PRNG keys are replicated; every
  random draw is made at the GLOBAL batch size with the replicated key and each device takes
  its rows (:meth:`Sharded.draw`), so sampled actions, crops, masks and view drops do not
  depend on ``D``;
* the epoch's minibatch permutation is the one-device one; device ``d`` computes rows
  ``d*mb/D .. (d+1)*mb/D`` of every minibatch, whose transitions may live on other devices:
  :meth:`Sharded.exchange` gathers each device's owned rows for every destination and
  ``psum_scatter``s them (one minibatch of data moves per step);
* gradients are ``pmean``-ed before Adam; batch statistics that are not per-sample means are
  reduced across devices: advantage standardisation, the reward normaliser's batch moments,
  L_fus's all-pairs matrix (local rows x all-gathered columns, gradients flow back through the
  gather), L_dyn's valid-count normaliser, episode sums. Metrics (approx KL, so the target-KL
  stop) are ``pmean``-ed, so every device takes the same decisions.

The result equals the one-device run for the same total batch up to float reduction order
(tests/test_sharding.py). ``D = 1`` uses :class:`Local`, whose operations are the identity /
the plain one-device reductions: the single-device program is unchanged.

Global layout (what ``init`` / ``train_chunk`` take and return, and what checkpoints hold) is
the one-device layout: env leaves ``(S*E, ...)`` in seed-major order, ``(S, E)`` accumulators.
Inside the program the env leaves are permuted to device-major order (a no-op for one seed), so
checkpoints restore onto any device count. MJX-Warp's work buffers (``mjx.Data._impl``: contact
pool and its per-device counters, whose global shape depends on ``D``) are recomputed by every
step, so a restore onto another ``D`` rebuilds them (``envs.is_scratch_leaf``). MJX-Warp physics
of a world does not depend on the other worlds of its device: sharded and one-device physics
agree bitwise (tests/mjx_sharding_worker.py). Rendering needs one render context per device,
which Warp has only on GPUs (``envs.render.renderer.local_render_devices``); on CPU a sharded
trainer over a rendering env is refused (``ppo.make_train``).

Several hosts: call :func:`initialize` (``jax.distributed.initialize``) before any other JAX
call in every process; the mesh then spans ``jax.devices()`` of all processes.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "devices"


def initialize(
  coordinator: str, num_processes: int, process_id: int, local_device_ids=None
) -> None:
  """``jax.distributed.initialize`` for multi-host runs; on CPU also selects gloo collectives.

  Must run before anything touches a JAX backend.
  """
  if jax.config.jax_platforms in (None, "", "cpu") or str(jax.config.jax_platforms) == "cpu":
    try:
      jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except Exception:  # noqa: BLE001 - option missing in this jax: multi-process CPU unsupported
      pass
  jax.distributed.initialize(
    coordinator_address=coordinator,
    num_processes=num_processes,
    process_id=process_id,
    local_device_ids=local_device_ids,
  )


def home_sharding() -> jax.sharding.SingleDeviceSharding:
  """This process's first device, where one-device train states (init's and restored ones) live.

  Not ``jax.devices()[0]``: under jax.distributed that belongs to process 0 and is not
  addressable from the other processes.
  """
  return jax.sharding.SingleDeviceSharding(jax.local_devices()[0])


def resolve_devices(requested: int) -> int:
  """``requested`` devices (0 = all of ``jax.devices()``), checked against what exists."""
  n = jax.device_count()
  d = n if requested == 0 else int(requested)
  if d < 1 or d > n:
    raise ValueError(f"devices={requested}: {n} device(s) available ({jax.devices()})")
  if jax.process_count() > 1 and d != n:
    raise ValueError(
      f"devices={d}: a run over {jax.process_count()} processes uses all "
      f"{n} devices (--devices all)"
    )
  return d


class Local:
  """One device: every operation is the plain single-device one."""

  n = 1
  axis_name: Optional[str] = None

  def index(self):
    return 0

  def draw(self, fn: Callable, key, n_local: int):
    """``fn(key, n)`` draws randomness for ``n`` rows; here ``n`` is the local row count."""
    return fn(key, n_local)

  def pmean(self, tree):
    return tree

  def psum(self, tree):
    return tree

  def pmax(self, tree):
    return tree

  def all_gather(self, x):
    return x

  def standardise(self, x):
    return (x - jnp.mean(x)) / (jnp.std(x) + 1e-8)

  def ratio(self, num, den):
    """``num / max(den, 1)`` for sums over the (global) batch."""
    return num / jnp.maximum(den, 1.0)

  def exchange(self, gather: Callable, idx, num_envs: int):
    return gather(idx)


class Sharded(Local):
  """Inside ``shard_map`` over :data:`AXIS` with ``n`` devices."""

  axis_name = AXIS

  def __init__(self, n: int):
    self.n = int(n)

  def index(self):
    return jax.lax.axis_index(AXIS)

  def draw(self, fn, key, n_local):
    full = fn(key, n_local * self.n)
    return jax.tree.map(
      lambda x: jax.lax.dynamic_slice_in_dim(x, self.index() * n_local, n_local, 0), full
    )

  def pmean(self, tree):
    return jax.lax.pmean(tree, AXIS)

  def psum(self, tree):
    return jax.lax.psum(tree, AXIS)

  def pmax(self, tree):
    return jax.lax.pmax(tree, AXIS)

  def all_gather(self, x):
    return jax.lax.all_gather(x, AXIS, tiled=True)

  def standardise(self, x):
    mean = self.pmean(jnp.mean(x))
    std = jnp.sqrt(self.pmean(jnp.mean(jnp.square(x - mean))))
    return (x - mean) / (std + 1e-8)

  def ratio(self, num, den):
    # pmean over devices of (n * local num / global den) = global num / global den
    return self.n * num / jnp.maximum(self.psum(den), 1.0)

  def exchange(self, gather, idx, num_envs):
    """Rows ``idx (mb,)`` (global flat ``t * E + e`` indices of one minibatch) -> this device's
    ``mb / n`` rows ``idx[d*mb/n : (d+1)*mb/n]``, gathered from the devices that own them.

    ``gather(idx)`` reads the local rollout (env index already made local and clipped by the
    caller); rows owned by another device are zeroed before the ``psum_scatter``.
    """
    local_envs = num_envs // self.n
    owned = (idx % num_envs) // local_envs == self.index()
    batch = gather(idx)
    mb = idx.shape[0]

    def scatter(x):
      if x.ndim == 0 or x.shape[0] != mb:  # zero-size placeholders (unused next obs)
        return x
      dtype = x.dtype
      if dtype == jnp.bool_:  # a sum takes no bools (the acting view mask); one owner per row
        x = x.astype(jnp.uint8)
      x = jnp.where(owned.reshape((mb,) + (1,) * (x.ndim - 1)), x, jnp.zeros_like(x))
      x = jax.lax.psum_scatter(
        x.reshape((self.n, mb // self.n) + x.shape[1:]), AXIS, scatter_dimension=0, tiled=False
      )
      return x.astype(dtype)

    return jax.tree.map(scatter, batch)


def local_worlds(world_batch: int, devices: int) -> int:
  """Worlds of one device's env: ``world_batch`` split over ``devices`` (0 = all)."""
  return world_batch // (1 if devices == 1 else resolve_devices(devices))


def make(devices: int):
  return Local() if devices == 1 else Sharded(devices)


# --------------------------------------------------------------------------- layout


def mesh(devices: int) -> Mesh:
  return Mesh(np.asarray(jax.devices()[:devices]), (AXIS,))


def permute_worlds(env_state, num_seeds: int, devices: int, to_device_major: bool):
  """Env leaves ``(S*E, ...)``: seed-major ``(S, D, E/D)`` <-> device-major ``(D, S, E/D)``."""
  if num_seeds == 1 or devices == 1:
    return env_state

  def perm(x):
    b = x.shape[0]
    a, c = (num_seeds, devices) if to_device_major else (devices, num_seeds)
    return x.reshape((a, c, b // (a * c)) + x.shape[1:]).swapaxes(0, 1).reshape(x.shape)

  return jax.tree.map(perm, env_state)


def put(tree, shardings):
  """Places ``tree`` (host or one-device arrays, e.g. a restored checkpoint) onto
  ``shardings``; leaves already placed are kept. Works across processes (every process passes
  the same full values)."""

  def one(x, s):
    if isinstance(x, jax.Array) and x.sharding == s:
      return x
    if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
      data = np.asarray(jax.random.key_data(x))
      arr = jax.make_array_from_callback(data.shape, s, lambda i: data[i])
      return jax.random.wrap_key_data(arr, impl=jax.random.key_impl(x))
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, s, lambda i: host[i])

  return jax.tree.map(one, tree, shardings)


WORLD_AXIS = "world_axis"


def world_axis(axis: int):
  """Dataclass field metadata of a train-state field that holds per-world data along ``axis``
  (``struct.field(metadata=world_axis(1))``): its leaves are split over the devices there;
  leaves with fewer axes (a seed's scalars) and fields without it are replicated."""
  return {WORLD_AXIS: axis}


def partition_specs(state):
  """The PartitionSpec of every leaf of ``state`` (a dataclass pytree, e.g. an abstract
  ``ppo.TrainState``), from its fields' :func:`world_axis` metadata."""

  def field_specs(value, axis):
    split = P() if axis is None else P(*([None] * axis), AXIS)
    return jax.tree.map(lambda x: split if axis is not None and x.ndim > axis else P(), value)

  return state.replace(
    **{
      f.name: field_specs(getattr(state, f.name), f.metadata.get(WORLD_AXIS))
      for f in dataclasses.fields(state)
    }
  )


def shard_trainer(init_from_seed_keys, train_chunk, seed_keys, num_seeds: int, devices: int):
  """``shard_map`` + ``jit`` of the per-device ``init_from_seed_keys`` / ``train_chunk``
  (written against :class:`Sharded`) over a mesh of ``devices``. Returns ``(init_from_seed_keys,
  init, train_chunk)`` taking and returning states in the one-device (checkpoint) layout;
  ``train_chunk`` first places a state that is not yet on the mesh (restored, one-device)."""
  m = mesh(devices)
  smap = lambda f, i, o: jax.shard_map(f, mesh=m, in_specs=i, out_specs=o, check_vma=False)
  # check_vma=False: MJX-Warp's env.step has lax.cond branches whose outputs mix values that
  # are device-varying and replicated, which the varying-axes type check rejects.
  keys = jax.ShapeDtypeStruct((num_seeds, 2), jnp.uint32)
  one_device_state = jax.eval_shape(smap(init_from_seed_keys, P(), P()), keys)  # local shapes
  specs = partition_specs(one_device_state)
  is_spec = lambda x: isinstance(x, P)
  shardings = jax.tree.map(lambda s: NamedSharding(m, s), specs, is_leaf=is_spec)
  rep = NamedSharding(m, P())

  def layout(ts, to_device_major):
    return ts.replace(env_state=permute_worlds(ts.env_state, num_seeds, devices, to_device_major))

  def init_keys(keys):
    return layout(smap(init_from_seed_keys, P(), specs)(keys), False)

  def chunk(ts):
    ts, metrics = smap(train_chunk, (specs,), (specs, P()))(layout(ts, True))
    return layout(ts, False), metrics

  init_j = jax.jit(init_keys, out_shardings=shardings)
  init = jax.jit(lambda key: init_keys(seed_keys(key, num_seeds)), out_shardings=shardings)
  chunk_j = jax.jit(
    chunk, in_shardings=(shardings,), out_shardings=(shardings, rep), donate_argnums=0
  )

  def train_chunk_placed(ts):
    return chunk_j(put(ts, shardings))

  return init_j, init, train_chunk_placed
