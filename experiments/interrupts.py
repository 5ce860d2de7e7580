"""Ctrl-C and SIGTERM for a training run, in every phase.

A training process is, at any moment, in one phase: ``startup`` (imports, config, building the
env and the initial state), ``compile`` (the first compiled chunk: XLA compiles, then runs it),
``chunk`` (a compiled chunk of iterations running), ``host`` (its metrics logged), ``checkpoint``
(a checkpoint being written).
The first SIGINT or SIGTERM says at once what will happen and when:

* startup / compile: the process stops now (there is nothing new to save; a fresh run's
  directory is removed again, so the name can be used again);
* chunk / host: it stops after this chunk (an estimate from the last chunk's time), saves a
  checkpoint and exits with status 130;
* checkpoint: the write finishes, then it exits with status 130.

A second signal ends the process at once (status 130), leaving the last complete checkpoint as
it was (a checkpoint half written then is skipped on resume, mfsc_jax/checkpoint.py).

The signal is read by a thread from ``signal.set_wakeup_fd``'s pipe, so the message comes while
the main thread is inside a compiled call or an XLA compile (where a Python signal handler
would only run once the call returns). The module imports nothing heavy: entry points install
it before importing jax, so start-up is covered too.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from typing import Callable, List, Optional

EXIT_CODE = 130
SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupts:
  """The phase of a training run and what a signal does in it (see the module docstring)."""

  def __init__(self, stream=None):
    self._stream = stream
    self._lock = threading.RLock()
    self.phase = "startup"
    self.requested = threading.Event()
    self._signalled = threading.Event()
    self.count = 0
    self.chunk_started: Optional[float] = None
    self.chunk_seconds: Optional[float] = None  # the last chunk's duration
    self.iteration: Optional[int] = None  # the iteration the running chunk ends at
    self.last_checkpoint: Optional[int] = None  # iteration of the last complete checkpoint
    self.checkpoint_dir = ""
    self.on_exit_now: List[Callable[[], None]] = []  # cleanups before a phase-startup exit
    self._installed = False
    self._old = {}
    self._fds = None

  # ------------------------------------------------------------------ install
  def install(self) -> bool:
    """Handles SIGINT / SIGTERM from now on; False (and nothing done) off the main thread."""
    if self._installed:
      return True
    if threading.current_thread() is not threading.main_thread():
      return False
    r, w = os.pipe()
    os.set_blocking(w, False)
    self._fds = (r, w)
    for s in SIGNALS:
      self._old[s] = signal.signal(s, _ignore)  # the C handler writes to the wakeup fd
    self._old_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    threading.Thread(target=self._watch, args=(r,), name="interrupts", daemon=True).start()
    self._installed = True
    return True

  def uninstall(self) -> None:
    if not self._installed:
      return
    signal.set_wakeup_fd(self._old_fd)
    for s, h in self._old.items():
      signal.signal(s, h)
    os.close(self._fds[1])  # the thread's read returns b"" and it ends
    self._installed = False

  def ensure_handlers(self) -> None:
    """Puts the handlers back where a library imported since replaced them."""
    if self._installed and threading.current_thread() is threading.main_thread():
      for s in SIGNALS:
        if signal.getsignal(s) is not _ignore:
          signal.signal(s, _ignore)

  # ------------------------------------------------------------------ phases
  def enter(self, phase: str, iteration: Optional[int] = None) -> None:
    with self._lock:
      self.phase = phase
      if phase == "chunk":
        self.chunk_started = time.time()
        self.iteration = iteration

  def chunk_done(self) -> None:
    with self._lock:
      if self.chunk_started is not None:
        self.chunk_seconds = time.time() - self.chunk_started

  def checkpoint_done(self, iteration: int) -> None:
    with self._lock:
      self.last_checkpoint = iteration

  # ------------------------------------------------------------------ signals
  def _watch(self, fd: int) -> None:
    while True:
      try:
        data = os.read(fd, 64)
      except OSError:
        return
      if not data:
        os.close(fd)
        return
      for sig in data:
        if sig in [int(s) for s in SIGNALS]:
          self._on_signal(signal.Signals(sig).name)

  def _say(self, msg: str) -> None:
    stream = self._stream or sys.stderr
    try:
      stream.write(f"\n{msg}\n")
      stream.flush()
    except (OSError, ValueError):
      pass

  def _back_to(self) -> str:
    if self.last_checkpoint is None:
      return "no checkpoint saved yet"
    return f"the checkpoint at iteration {self.last_checkpoint} stays"

  def _on_signal(self, name: str) -> None:
    with self._lock:
      self.count += 1
      self.requested.set()
      self._signalled.set()
      if self.count > 1:
        self._say(f"{name} again: quitting now ({self._back_to()})")
        self._exit_now(cleanup=False)
      elif self.phase in ("startup", "compile"):
        what = "start-up" if self.phase == "startup" else "the first compiled chunk"
        self._say(f"{name}: stopping now, during {what}: nothing new to save ({self._back_to()})")
        self._exit_now(cleanup=True)
      elif self.phase == "host":
        self._say(
          f"{name}: stopping now, after saving a checkpoint; {name} again quits now "
          f"({self._back_to()})"
        )
      elif self.phase == "chunk":
        eta = ""
        if self.chunk_seconds is not None and self.chunk_started is not None:
          left = max(0.0, self.chunk_seconds - (time.time() - self.chunk_started))
          eta = f", ~{_seconds(left)}"
        self._say(
          f"{name}: stopping after this chunk (iteration {self.iteration}{eta}), then saving a "
          f"checkpoint; {name} again quits now ({self._back_to()})"
        )
      elif self.phase == "checkpoint":
        self._say(
          f"{name}: stopping once this checkpoint is written; {name} again quits now "
          f"({self._back_to()})"
        )
      else:
        self._say(f"{name}: stopping")

  def _exit_now(self, cleanup: bool) -> None:
    if cleanup:
      for fn in self.on_exit_now:
        try:
          fn()
        except OSError:
          pass
    for stream in (sys.stdout, sys.stderr):
      try:
        stream.flush()
      except (OSError, ValueError):
        pass
    os._exit(EXIT_CODE)  # threads of XLA / Warp may be mid-call: no interpreter teardown

  # ------------------------------------------------------------------ test hook
  def hold(self, point: str) -> None:
    """With ``MFSC_HOLD=<point>`` in the environment (tests): print ``hold: <point>`` and wait
    here for a signal (``MFSC_HOLD_SIGNALS``: for that many), so that a test can signal a
    moment that is otherwise too short to hit (``checkpoint``: orbax's files written, the host
    file not yet)."""
    if os.environ.get("MFSC_HOLD") != point:
      return
    want = int(os.environ.get("MFSC_HOLD_SIGNALS", "1"))
    print(f"hold: {point}", file=sys.stderr, flush=True)
    while self.count < want:
      self._signalled.wait()
      self._signalled.clear()


def _ignore(signum, frame) -> None:
  """Python-level handler: the work is done by :meth:`Interrupts._watch`."""


def _seconds(s: float) -> str:
  return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min"


_CURRENT: Optional[Interrupts] = None


def install() -> Interrupts:
  """The process's :class:`Interrupts`, installed (entry points call this before importing
  jax)."""
  global _CURRENT
  if _CURRENT is None:
    _CURRENT = Interrupts()
  _CURRENT.install()
  return _CURRENT


def current() -> Optional[Interrupts]:
  return _CURRENT


def release() -> None:
  """Uninstalls and forgets the process's handler (in-process callers, e.g. tests)."""
  global _CURRENT
  if _CURRENT is not None:
    _CURRENT.uninstall()
  _CURRENT = None
