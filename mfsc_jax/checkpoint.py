"""Checkpoints of the whole train state with orbax.

The state (params, optimiser state, reward normaliser, env state incl. ``mjx.Data``, PRNG keys,
episode accumulators) is an arbitrary pytree of arrays. It is saved as a flat dict of its
leaves (``leaf_00000`` ...), and restored into the structure of an abstract template
(``jax.eval_shape(trainer.init, key)``), so any pytree node type (flax structs, mjx dataclasses)
round-trips without orbax having to know it. Typed PRNG key arrays are stored as their raw
key data. A small ``host.json`` next to each step holds host-side counters (env steps, wall time).
"""

from __future__ import annotations

import json
import os
from typing import Any, Callable, Dict, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from mfsc_jax import distributed


def _is_key(x) -> bool:
  return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _empty(x) -> bool:
  """Zero-size leaves (MJX-Warp's unused buffers, e.g. ``cdof_tri_col`` of shape (0,)) are not
  stored: orbax refuses to save them; restore rebuilds them from the template."""
  return int(np.prod(x.shape)) == 0


def _flatten(state) -> Dict[str, Any]:
  leaves = jax.tree.leaves(state)
  return {
    f"leaf_{i:05d}": (jax.random.key_data(x) if _is_key(x) else x)
    for i, x in enumerate(leaves)
    if not _empty(x)
  }


def _abstract(template, sharding) -> Tuple[Dict[str, Any], Any, list]:
  leaves, treedef = jax.tree.flatten(template)
  flat = {}
  for i, x in enumerate(leaves):
    if _empty(x):
      continue
    if _is_key(x):
      data = jax.eval_shape(jax.random.key_data, x)
      flat[f"leaf_{i:05d}"] = jax.ShapeDtypeStruct(data.shape, data.dtype, sharding=sharding)
    else:
      flat[f"leaf_{i:05d}"] = jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
  return flat, treedef, leaves


class Checkpointer:
  """``Checkpointer(dir).save(step, state, host={...})``; ``restore(template) -> (state, host)``."""

  def __init__(self, directory: str, max_to_keep: Optional[int] = 3):
    self.directory = os.path.abspath(directory)
    os.makedirs(self.directory, exist_ok=True)
    self._mgr = ocp.CheckpointManager(
      self.directory,
      options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
      item_handlers=ocp.StandardCheckpointHandler(),
    )  # so item_metadata reads saved shapes

  def latest_step(self) -> Optional[int]:
    return self._mgr.latest_step()

  def all_steps(self):
    return list(self._mgr.all_steps())

  def save(
    self, step: int, state, host: Optional[Dict[str, Any]] = None, wait: bool = True
  ) -> None:
    if step in self._mgr.all_steps():
      return
    self._mgr.save(step, args=ocp.args.StandardSave(_flatten(state)), force=True)
    if wait:
      self._mgr.wait_until_finished()
    if jax.process_index() != 0:  # several processes: orbax wrote the shards; host file once
      return
    with open(os.path.join(self.directory, f"host_{step}.json"), "w") as f:
      json.dump({"step": step, "num_leaves": len(jax.tree.leaves(state)), **(host or {})}, f)
    kept = set(self._mgr.all_steps())
    for name in os.listdir(self.directory):  # host files of checkpoints orbax rotated out
      if name.startswith("host_") and name.endswith(".json"):
        try:
          if int(name[5:-5]) not in kept:
            os.remove(os.path.join(self.directory, name))
        except ValueError:
          pass

  def restore(
    self,
    template,
    step: Optional[int] = None,
    scratch: Optional[Callable[[str], bool]] = None,
    added: Optional[Callable[[str], bool]] = None,
  ):
    """Restores into the structure of ``template`` (arrays or ``ShapeDtypeStruct``s).

    Args:
      template: the train state's structure, shapes and dtypes (``jax.eval_shape(init, key)``).
      step: which checkpoint (default the latest).
      scratch: ``scratch(path) -> bool`` for leaves (``jax.tree_util.keystr`` paths) that may be
        rebuilt as zeros when their saved shape differs from the template's: work buffers that
        every step recomputes, e.g. MJX-Warp's per-device contact counters when a run resumes
        on another device count (``envs.core.is_scratch_leaf``). Any other shape mismatch raises.
      added: ``added(path) -> bool`` for leaves that checkpoints written before they existed
        lack (``envs.core.is_added_leaf``: Ant's ``info["success"]``, always 0). When the saved
        state has exactly that many leaves fewer, the others are read in order and these are
        rebuilt as zeros.
    """
    step = self.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint in {self.directory}")
    home = distributed.home_sharding()  # where init's states live too (jit keys on it)
    flat, treedef, leaves = _abstract(template, home)
    host = {}
    path = os.path.join(self.directory, f"host_{step}.json")
    if os.path.exists(path):
      with open(path) as f:
        host = json.load(f)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(template)[0]]
    new = [i for i, p in enumerate(paths) if added is not None and added(p)]
    num_saved = host.get("num_leaves", len(leaves))
    if num_saved == len(leaves) - len(new) and new:  # written before the added leaves existed
      saved_index = {i: i - sum(j < i for j in new) for i in range(len(leaves)) if i not in new}
      flat = {
        f"leaf_{saved_index[int(k[5:])]:05d}": v
        for k, v in flat.items()
        if int(k[5:]) in saved_index
      }
    elif num_saved != len(leaves):
      raise ValueError(
        f"checkpoint has {num_saved} leaves, the train state "
        f"{len(leaves)}: different config or code version"
      )
    else:
      saved_index, new = {i: i for i in range(len(leaves))}, []
    template_index = {j: i for i, j in saved_index.items()}
    saved = self._mgr.item_metadata(step)
    saved = getattr(saved, "tree", None) or {}
    rebuilt = set()
    for name, want in list(flat.items()):
      have = getattr(saved.get(name), "shape", want.shape)
      if tuple(have) != tuple(want.shape):
        i = template_index[int(name[5:])]
        if scratch is None or not scratch(paths[i]):
          raise ValueError(
            f"checkpoint {self.directory}/{step}: {paths[i]} was saved with "
            f"shape {tuple(have)}, the train state has {tuple(want.shape)}: "
            "a different config or code version"
          )
        rebuilt.add(i)  # read as saved (orbax restores whole trees), then replaced by zeros
        flat[name] = jax.ShapeDtypeStruct(tuple(have), want.dtype, sharding=want.sharding)
    restored = self._mgr.restore(step, args=ocp.args.StandardRestore(flat))
    out = []
    for i, x in enumerate(leaves):
      if _empty(x) or i in rebuilt or i in new:
        out.append(jnp.zeros(x.shape, x.dtype, device=home))  # committed, as the rest
        continue
      v = restored[f"leaf_{saved_index[i]:05d}"]
      if _is_key(x):
        # a template from jax.eval_shape holds ShapeDtypeStructs, whose key dtype carries the impl
        impl = jax.random.key_impl(x) if isinstance(x, jax.Array) else x.dtype._impl  # noqa: SLF001
        v = jax.random.wrap_key_data(v, impl=impl)
      out.append(v)
    return jax.tree.unflatten(treedef, out), host

  def restore_leading(self, template, step: Optional[int] = None):
    """The saved state's first leaves, restored into ``template``'s structure (arrays or
    ``ShapeDtypeStruct``s): for a template of the state's leading fields, e.g. the params of a
    ``ppo.TrainState`` (its first field), without the rest of the state's structure (no
    training-sized env needed). Raises ValueError where a saved leaf's shape differs from the
    template's or the checkpoint has fewer leaves."""
    step = self.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint in {self.directory}")
    flat = self._mgr.restore(step, args=ocp.args.StandardRestore())
    leaves, treedef = jax.tree.flatten(template)
    out = []
    for i, t in enumerate(leaves):
      v = flat.get(f"leaf_{i:05d}")
      if v is None or tuple(v.shape) != tuple(t.shape):
        raise ValueError(
          f"checkpoint {self.directory}/{step}: leaf {i} is "
          f"{None if v is None else tuple(v.shape)}, the template's "
          f"{tuple(t.shape)}"
        )
      out.append(jnp.asarray(v, t.dtype))
    return jax.tree.unflatten(treedef, out)

  def wait(self) -> None:
    self._mgr.wait_until_finished()

  def close(self) -> None:
    self._mgr.wait_until_finished()
    self._mgr.close()
