"""Checkpoints of the whole train state with orbax.

The state (params, optimiser state, reward normaliser, env state incl. ``mjx.Data``, PRNG keys,
episode accumulators) is an arbitrary pytree of arrays. It is saved as a flat dict of its
leaves (``leaf_00000`` ...), and restored into the structure of an abstract template
(``jax.eval_shape(trainer.init, key)``), so any pytree node type (flax structs, mjx dataclasses)
round-trips without orbax having to know it. Typed PRNG key arrays are stored as their raw
key data. A small ``host_<step>.json`` next to each step holds host-side counters (env steps,
wall time), the number of leaves and the size and CRC-32 of every file orbax wrote for the step;
it is written (atomically) only once orbax has finished, so a step without it is one whose write
was interrupted. :meth:`Checkpointer.verify` re-reads those files against it, and
:meth:`Checkpointer.restore_newest` restores the newest step that verifies (and that orbax can
read), naming each newer step it skipped and why. Old checkpoints are rotated out only after a
newer one is complete, so an interrupted write never leaves a run without an intact checkpoint.
"""

from __future__ import annotations

import json
import os
import shutil
import zlib
from typing import Any, Callable, Dict, List, Optional, Tuple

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


class CheckpointDamaged(ValueError):
  """A checkpoint step that cannot be read back; ``str(e)`` says which file and how."""


def _crc32(path: str) -> int:
  crc = 0
  with open(path, "rb") as f:
    while block := f.read(1 << 24):
      crc = zlib.crc32(block, crc)
  return crc


def _files(step_dir: str) -> Dict[str, List[int]]:
  """``{path relative to step_dir: [size in bytes, CRC-32]}`` of every file under ``step_dir``."""
  out = {}
  for root, _, names in os.walk(step_dir):
    for name in sorted(names):
      path = os.path.join(root, name)
      out[os.path.relpath(path, step_dir)] = [os.path.getsize(path), _crc32(path)]
  return dict(sorted(out.items()))


def _first_line(e: BaseException, limit: int = 160) -> str:
  text = (str(e).strip().splitlines() or [type(e).__name__])[0]
  return text if len(text) <= limit else text[: limit - 3] + "..."


class Checkpointer:
  """``Checkpointer(dir).save(step, state, host={...})``; ``restore(template) -> (state, host)``.

  ``max_to_keep``: the newest steps kept on disk (None = all); older ones are deleted after a
  newer step's write is complete.
  """

  def __init__(self, directory: str, max_to_keep: Optional[int] = 3):
    self.directory = os.path.abspath(directory)
    self.max_to_keep = max_to_keep
    self._pending: Optional[Tuple[int, Dict[str, Any]]] = None
    os.makedirs(self.directory, exist_ok=True)
    self._mgr = ocp.CheckpointManager(
      self.directory,
      options=ocp.CheckpointManagerOptions(max_to_keep=None, create=True),
      item_handlers=ocp.StandardCheckpointHandler(),
    )  # so item_metadata reads saved shapes

  def latest_step(self) -> Optional[int]:
    return self._mgr.latest_step()

  def all_steps(self):
    return sorted(self._mgr.all_steps())

  def save(
    self, step: int, state, host: Optional[Dict[str, Any]] = None, wait: bool = True
  ) -> None:
    """Writes ``state`` as ``step``; with ``wait=False`` orbax writes in the background and the
    step is completed (host file, rotation) by the next :meth:`wait`, :meth:`save` or
    :meth:`close`."""
    self._finish()
    if step in self._mgr.all_steps():
      return
    self._mgr.save(step, args=ocp.args.StandardSave(_flatten(state)), force=True)
    self._pending = (step, {"num_leaves": len(jax.tree.leaves(state)), **(host or {})})
    if wait:
      self._finish()

  def _finish(self) -> None:
    """Once orbax's write of the pending step is done: its host file, then the rotation."""
    if self._pending is None:
      return
    self._mgr.wait_until_finished()
    step, host = self._pending
    self._pending = None
    if jax.process_index() == 0:  # several processes: orbax wrote the shards; host file once
      record = {"step": step, **host, "files": _files(os.path.join(self.directory, str(step)))}
      path = self._host_path(step)
      with open(path + ".tmp", "w") as f:
        json.dump(record, f)
        f.flush()
        os.fsync(f.fileno())
      os.replace(path + ".tmp", path)
    self._rotate()  # in every process: orbax's delete is theirs to agree on

  def _rotate(self) -> None:
    steps = self.all_steps()
    if self.max_to_keep is not None:
      for old in steps[: max(0, len(steps) - self.max_to_keep)]:
        self._mgr.delete(old)
    if jax.process_index() != 0:
      return
    kept = set(self._mgr.all_steps())
    for name in os.listdir(self.directory):  # host files of deleted steps
      if name.startswith("host_") and name.endswith(".json"):
        try:
          if int(name[5:-5]) not in kept:
            os.remove(os.path.join(self.directory, name))
        except ValueError:
          pass

  def _host_path(self, step: int) -> str:
    return os.path.join(self.directory, f"host_{step}.json")

  def verify(self, step: int) -> Optional[str]:
    """None if ``step`` is whole: its host file readable and every file orbax wrote present
    with the size and CRC-32 recorded at the write; else what is wrong, in a few words.
    (Steps written before the host file listed the files get structural checks only.)"""
    step_dir = os.path.join(self.directory, str(step))
    if not os.path.isdir(step_dir):
      return f"no directory {step_dir}"
    path = self._host_path(step)
    if not os.path.exists(path):
      return f"host_{step}.json is missing (the write was interrupted)"
    try:
      with open(path) as f:
        host = json.load(f)
    except (OSError, ValueError) as e:
      return f"host_{step}.json is unreadable ({_first_line(e, 60)}: truncated or damaged)"
    if not isinstance(host, dict) or host.get("step") != step or "num_leaves" not in host:
      return f"host_{step}.json does not describe step {step}"
    files = host.get("files")
    if files is None:
      return _check_structure(step_dir)
    for rel, (size, crc) in files.items():
      p = os.path.join(step_dir, rel)
      if not os.path.isfile(p):
        return f"{rel} is missing"
      have = os.path.getsize(p)
      if have != size:
        return f"{rel} has {have} bytes, {size} were written (truncated)"
      try:
        if _crc32(p) != crc:
          return f"{rel} differs from what was written (damaged bytes)"
      except OSError as e:
        return f"{rel} is unreadable ({_first_line(e, 60)})"
    return None

  def _candidates(self, step: Optional[int]) -> List[int]:
    steps = self.all_steps()
    if not steps:
      raise FileNotFoundError(f"no checkpoint in {self.directory}")
    if step is None:
      return steps[::-1]
    if step not in steps:
      raise FileNotFoundError(
        f"no checkpoint at step {step} in {self.directory} (steps: {_steps_text(steps)})"
      )
    return [step]

  def newest_intact(self, step: Optional[int] = None) -> Tuple[int, List[str]]:
    """``(the newest step that verifies, one 'step N: why' per newer step skipped)``; with
    ``step``, only that step is considered. Raises FileNotFoundError where there is no such
    step, CheckpointDamaged (naming each step's damage) where none verifies."""
    skipped = []
    for s in self._candidates(step):
      why = self.verify(s)
      if why is None:
        return s, skipped
      skipped.append(f"step {s}: {why}")
    raise CheckpointDamaged(f"no intact checkpoint in {self.directory}: {'; '.join(skipped)}")

  def newest(self, read: Callable[[int], Any], step: Optional[int] = None):
    """``read(s)`` of the newest step ``s`` that verifies and that ``read`` gets through
    without CheckpointDamaged (``step``: only that one) -> ``(value, s, skipped)``; ``skipped``:
    one 'step N: why' per newer step passed over. Raises as :meth:`newest_intact`."""
    skipped = []
    for s in self._candidates(step):
      why = self.verify(s)
      if why is None:
        try:
          return read(s), s, skipped
        except CheckpointDamaged as e:
          why = str(e)
      skipped.append(f"step {s}: {why}")
    raise CheckpointDamaged(f"no intact checkpoint in {self.directory}: {'; '.join(skipped)}")

  def restore_newest(self, template, step: Optional[int] = None, **kw):
    """:meth:`restore` of the newest intact step (see :meth:`newest`) -> ``(state, host, step,
    skipped)``; ``kw`` as :meth:`restore`'s."""
    (state, host), s, skipped = self.newest(lambda s: self.restore(template, s, **kw), step)
    return state, host, s, skipped

  def set_aside(self, steps) -> str:
    """Moves the given steps (and their host files) out of the way into ``<dir>.skipped/``, so
    that a resumed run writes those steps afresh; returns that directory."""
    aside = self.directory + ".skipped"
    for s in steps:
      os.makedirs(aside, exist_ok=True)
      for name in (str(s), f"host_{s}.json"):
        src = os.path.join(self.directory, name)
        if os.path.exists(src):
          dst = os.path.join(aside, name)
          if os.path.isdir(dst):
            shutil.rmtree(dst)
          elif os.path.exists(dst):
            os.remove(dst)
          os.replace(src, dst)
    self._mgr.reload()
    return aside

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
    path = self._host_path(step)
    if os.path.exists(path):
      try:
        with open(path) as f:
          host = json.load(f)
      except (OSError, ValueError) as e:
        raise CheckpointDamaged(f"host_{step}.json is unreadable ({_first_line(e, 60)})") from None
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
    try:
      saved = self._mgr.item_metadata(step)
    except Exception as e:  # orbax / tensorstore raise many types on bad files
      raise CheckpointDamaged(f"orbax cannot read its metadata ({_first_line(e)})") from None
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
    try:
      restored = self._mgr.restore(step, args=ocp.args.StandardRestore(flat))
    except Exception as e:  # orbax / tensorstore raise many types on bad files
      raise CheckpointDamaged(f"orbax cannot read it ({_first_line(e)})") from None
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
    try:
      flat = self._mgr.restore(step, args=ocp.args.StandardRestore())
    except Exception as e:  # orbax / tensorstore raise many types on bad files
      raise CheckpointDamaged(f"orbax cannot read it ({_first_line(e)})") from None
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

  def reload(self) -> None:
    """Re-reads the steps on disk (after another process moved some)."""
    self._mgr.reload()

  def wait_written(self) -> None:
    """Waits for orbax's write of the pending step, without completing the step (its host
    file, the rotation): :meth:`wait` does that."""
    self._mgr.wait_until_finished()

  def wait(self) -> None:
    self._mgr.wait_until_finished()
    self._finish()

  def close(self) -> None:
    self._finish()
    self._mgr.wait_until_finished()
    self._mgr.close()


def _steps_text(steps) -> str:
  return ", ".join(str(s) for s in steps) or "none"


def _check_structure(step_dir: str) -> Optional[str]:
  """For steps whose host file lists no files: every file non-empty, orbax's JSON readable."""
  for root, _, names in os.walk(step_dir):
    for name in names:
      path = os.path.join(root, name)
      rel = os.path.relpath(path, step_dir)
      if os.path.getsize(path) == 0:
        return f"{rel} is empty"
      if name in ("_CHECKPOINT_METADATA", "_METADATA"):
        try:
          with open(path) as f:
            json.load(f)
        except (OSError, ValueError) as e:
          return f"{rel} is unreadable ({_first_line(e, 60)})"
  return None
