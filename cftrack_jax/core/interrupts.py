"""Ctrl-C on the command line: one press stops any `cftrack` command within a few seconds.

`cli.main` runs each command under an `Interrupts` (when it is the process's own command line)
and an `OutGuard` on the command's run folder:

* SIGINT raises KeyboardInterrupt in the main thread, as Python's default handler does, but
  never inside a garbage-collection callback or a `__del__`, where Python prints the exception
  and drops it (JAX's gc callback swallowed whole Ctrl-Cs of warm `cftrack track` runs this
  way): there the interrupt is raised again a moment later, elsewhere.
* cli.main catches the KeyboardInterrupt, removes what the command wrote into its --out
  (`OutGuard.discard`), prints the one line `cftrack <command>: interrupted` and ends the
  process with exit status 130 through os._exit after flushing: a normal interpreter exit can
  crash in XLA's teardown (a segfault after an interrupted compilation).
* A watchdog thread wakes on the signal itself (signal.set_wakeup_fd: the C-level handler
  writes to it even while the main thread is inside one long C++ call, an XLA compilation,
  where no Python handler runs until it returns). If the process has not ended GRACE_S seconds
  after the press, or at a second press, the watchdog ends it the same way: --out discarded,
  the paths registered with `discard_on_interrupt` removed, the line, os._exit(130).
* Forked children (multiprocessing workers) get SIGINT's default action back: a terminal's
  Ctrl-C, sent to the whole process group, ends them without a traceback of theirs.

A training workdir keeps its last checkpoint (orbax writes a checkpoint to a temporary folder
and renames it once complete), a converted cache its finished samples, a study its finished
rows: those commands resume, so their folders are not discarded.
"""

from __future__ import annotations

import _thread
from collections.abc import Iterator
import contextlib
import gc
import os
import pathlib
import select
import shutil
import signal
import socket
import sys
import threading
import time

EXIT_STATUS = 130   # 128 + SIGINT, as a shell reports a command ended by Ctrl-C
GRACE_S = 4.0       # after a press: how long the main thread may take to unwind
RETRY_S = 0.05      # an interrupt that arrived in a gc callback / __del__ is raised again after
_STOP = b'\xff'     # written to the wakeup socket to end the watchdog (no signal has that number)

_SCRATCH: list[pathlib.Path] = []   # paths a hard exit removes (discard_on_interrupt)
_ACTIVE: list['Interrupts'] = []    # the installed handler, if any


@contextlib.contextmanager
def discard_on_interrupt(path: str | os.PathLike) -> Iterator[None]:
  """Within the block, a hard exit by the watchdog removes `path` (e.g. a temporary folder
  whose own `except`/`finally` cleanup would not run)."""
  path = pathlib.Path(path)
  _SCRATCH.append(path)
  try:
    yield
  finally:
    with contextlib.suppress(ValueError):
      _SCRATCH.remove(path)


def _remove(path: pathlib.Path) -> None:
  if path.is_dir() and not path.is_symlink():
    shutil.rmtree(path, ignore_errors=True)
  else:
    with contextlib.suppress(OSError):
      path.unlink()


def _entry_state(entry: os.DirEntry) -> tuple[bool, int, int]:
  st = entry.stat(follow_symlinks=False)
  return entry.is_dir(follow_symlinks=False), st.st_mtime_ns, st.st_size


class OutGuard:
  """The run folder of a command (--out), as it was before the command: `discard` removes what
  the command wrote into it. A folder the command created goes entirely; in a folder that
  existed, the files it created or changed and the folders it created go, everything else
  stays (an existing --out FILE is left as it is)."""

  def __init__(self, path: str | os.PathLike | None):
    self.path = None if path is None else pathlib.Path(path)
    self.existed = self.path is not None and (self.path.exists() or self.path.is_symlink())
    self.before: dict[str, tuple[bool, int, int]] | None = None
    if self.existed and self.path.is_dir():
      with contextlib.suppress(OSError), os.scandir(self.path) as entries:
        self.before = {e.name: _entry_state(e) for e in entries}

  def discard(self) -> None:
    """Removes what the command wrote to the folder (see the class docstring)."""
    if self.path is None:
      return
    if not self.existed:
      if self.path.exists() or self.path.is_symlink():
        _remove(self.path)
      return
    if self.before is None or not self.path.is_dir():
      return
    with contextlib.suppress(OSError), os.scandir(self.path) as entries:
      for entry in list(entries):
        old = self.before.get(entry.name)
        is_dir = entry.is_dir(follow_symlinks=False)
        if old is None or (not is_dir and old != _entry_state(entry)):
          _remove(pathlib.Path(entry.path))


def _gc_callback_codes() -> set:
  return {getattr(cb, '__code__', None) for cb in gc.callbacks} - {None}


def unsafe_frame(frame) -> bool:
  """Whether an exception raised at `frame` would be printed and dropped by Python instead of
  unwinding the program: the frame runs (within) a gc callback or a `__del__`."""
  codes = _gc_callback_codes()
  while frame is not None:
    if frame.f_code in codes or frame.f_code.co_name == '__del__':
      return True
    frame = frame.f_back
  return False


class Interrupts:
  """SIGINT handling of one command (see the module docstring): a context manager.

  Args:
    command: the subcommand, for the line `cftrack <command>: interrupted`.
    install: install the handler and the watchdog (the process's own command line, in its
      main thread); False: only `interrupted` applies (an in-process caller keeps Python's
      handler and gets the KeyboardInterrupt back).
    guard: the OutGuard whose folder an interrupt discards (`guard` can be set later).
    grace_s: seconds from a press to the watchdog's hard exit.
  """

  def __init__(self, command: str, install: bool, guard: OutGuard | None = None,
               grace_s: float = GRACE_S):
    self.command, self.guard, self.grace_s = command, guard, grace_s
    self.install = install and threading.current_thread() is threading.main_thread()
    self._raised = False          # the KeyboardInterrupt was raised in the main thread
    self._retries = 0             # interrupt_main calls whose wakeup byte is no press
    self._lock = threading.Lock()
    self._ending = False          # someone is ending the process (main thread or watchdog)
    self._printed = False
    self._sockets: tuple[socket.socket, socket.socket] | None = None
    self._old_handler = None
    self._old_fd = -1

  @property
  def line(self) -> str:
    return f'cftrack {self.command}: interrupted' if self.command else 'cftrack: interrupted'

  # ------------------------------------------------------------------------- installation
  def __enter__(self) -> 'Interrupts':
    if not self.install:
      return self
    r, w = socket.socketpair()
    w.setblocking(False)
    self._sockets = (r, w)
    self._old_fd = signal.set_wakeup_fd(w.fileno(), warn_on_full_buffer=False)
    self._old_handler = signal.signal(signal.SIGINT, self._on_signal)
    _ACTIVE.append(self)
    threading.Thread(target=self._watch, name='cftrack-interrupts', daemon=True).start()
    return self

  def __exit__(self, *exc) -> None:
    if not self.install or self._sockets is None:
      return
    signal.signal(signal.SIGINT, self._old_handler)
    signal.set_wakeup_fd(self._old_fd)
    with contextlib.suppress(ValueError):
      _ACTIVE.remove(self)
    with contextlib.suppress(OSError):
      self._sockets[1].send(_STOP)   # the watchdog closes the sockets

  # ---------------------------------------------------------------------- the main thread
  def _on_signal(self, signum, frame) -> None:
    """SIGINT in the main thread: KeyboardInterrupt once, at a frame that propagates it."""
    del signum
    if self._raised or self._ending:
      return   # a further press: the watchdog ends the process
    if unsafe_frame(frame):
      self._retries += 1
      threading.Timer(RETRY_S, _thread.interrupt_main, (signal.SIGINT,)).start()
      return
    self._raised = True
    raise KeyboardInterrupt

  def interrupted(self) -> int:
    """The main thread caught KeyboardInterrupt: discard --out, print the line; then end the
    process (os._exit(EXIT_STATUS)) when installed, else re-raise (the caller's `except`)."""
    self._raised = True
    with self._lock:
      mine = not self._ending
      self._ending = True
    if not mine:            # the watchdog is ending the process already
      while True:
        time.sleep(1.0)
    self._finish()
    if self.install:
      _exit_now()
    raise KeyboardInterrupt

  # ------------------------------------------------------------------------- the watchdog
  def _watch(self) -> None:
    r, w = self._sockets
    deadline = None
    try:
      while True:
        timeout = None if deadline is None else max(deadline - time.monotonic(), 0.0)
        ready, _, _ = select.select([r], [], [], timeout)
        if not ready:       # the grace period passed
          break
        data = r.recv(256)
        if not data or _STOP in data:
          return
        presses = data.count(bytes([signal.SIGINT]))
        while presses and self._retries:   # a retry of interrupt_main, not a press
          presses, self._retries = presses - 1, self._retries - 1
        if not presses:
          continue
        if deadline is not None or presses > 1:
          break             # a second press: end now
        deadline = time.monotonic() + self.grace_s
      self._hard_exit()
    finally:
      r.close()
      w.close()

  def _hard_exit(self) -> None:
    with self._lock:
      mine = not self._ending
      self._ending = True
    if not mine:             # the main thread is finishing: give it one more grace period
      time.sleep(self.grace_s)
      _exit_now()
    self._finish()
    for path in list(_SCRATCH):
      _remove(path)
    _exit_now()

  def _finish(self) -> None:
    """Closes progress bars, discards --out and prints the line (once)."""
    tqdm = sys.modules.get('tqdm')
    for bar in list(getattr(getattr(tqdm, 'tqdm', None), '_instances', ())):
      with contextlib.suppress(Exception):
        bar.close()
    if self.guard is not None:
      self.guard.discard()
    if not self._printed:
      self._printed = True
      print(self.line, file=sys.stderr, flush=True)


def _exit_now() -> None:
  """Flushes stdout / stderr and ends the process with EXIT_STATUS, skipping the interpreter's
  teardown (XLA's can crash with threads or a compilation in flight)."""
  for stream in (sys.stdout, sys.stderr):
    with contextlib.suppress(Exception):
      stream.flush()
  os._exit(EXIT_STATUS)  # pylint: disable=protected-access


def _after_fork_in_child() -> None:
  """A forked child (a multiprocessing worker) does not take part: SIGINT's default action, no
  wakeup socket, no handler of its parent's command."""
  if not _ACTIVE:
    return
  _ACTIVE.clear()
  with contextlib.suppress(ValueError, OSError):
    signal.set_wakeup_fd(-1)
    signal.signal(signal.SIGINT, signal.SIG_DFL)


os.register_at_fork(after_in_child=_after_fork_in_child)


def command_of(argv: list[str]) -> str:
  """The subcommand of a command line before it is parsed (its first word that is no flag)."""
  return next((a for a in argv if not a.startswith('-')), '')


def out_guard(command: str, args) -> OutGuard:
  """The OutGuard of a parsed command: --out of the commands that write a run folder at once
  (synth, track, viz, import); none for those that resume (convert, train, demo, study)."""
  path = getattr(args, 'out', None) if command in GUARDED else None
  return OutGuard(path)


# The commands whose --out an interrupt discards.
GUARDED = ('synth', 'track', 'viz', 'import')

