"""A progress watchdog for long loops: no progress for too long stops the process with a message.

A stage that hangs (for example in an XLA:CPU deadlock, see the README's Known
problems) would otherwise wait forever, every thread idle. The loops of the
library (`train.fit`, `evaluation`'s per-environment loop, the planner
benchmark) arm a `Watchdog` and `kick` it at each step. When no kick comes
for `seconds`, it writes a message naming the stage, the last progress and
the timeout, dumps every thread's Python stack (`faulthandler`) to stderr,
and ends the process with exit code `EXIT_CODE`: the hung call cannot be
interrupted from Python, and a stopped run resumes from its last checkpoint.

`seconds <= 0` disables it. The stages set it from `config.watchdog_seconds`.
Inside `with watch(...)`, `kick()` (module level) kicks the innermost active
watchdog, so inner loops report progress without being passed it.
"""

from __future__ import annotations

import contextlib
import contextvars
import faulthandler
import os
import sys
import threading
import time
from collections.abc import Iterator

EXIT_CODE = 75  # EX_TEMPFAIL: rerun to resume.


class Watchdog:
  """Ends the process when `kick` is not called for `seconds` (see the module docstring)."""

  def __init__(self, seconds: float, stage: str):
    self.seconds, self.stage = float(seconds), stage
    self._last, self._what = time.monotonic(), "started"
    self._stop = threading.Event()
    self._thread = None
    if self.seconds > 0:
      self._thread = threading.Thread(target=self._watch, name=f"watchdog:{stage}", daemon=True)
      self._thread.start()

  def kick(self, what: str = "") -> None:
    """Records progress (`what` names it in the message, e.g. 'epoch 3 step 120')."""
    self._last, self._what = time.monotonic(), what or self._what

  def stop(self) -> None:
    self._stop.set()
    if self._thread is not None:
      self._thread.join()

  def _watch(self) -> None:
    while not self._stop.wait(min(1.0, self.seconds / 4)):
      idle = time.monotonic() - self._last
      if idle > self.seconds:
        sys.stderr.write(
          f"\nmpnet_jax watchdog: stage {self.stage!r} made no progress for {idle:.0f} s "
          f"(limit {self.seconds:g} s; last progress: {self._what}). Stopping the process "
          f"with exit code {EXIT_CODE}; rerun the same command to resume from the last "
          "checkpoint. Every thread's stack follows.\n"
        )
        sys.stderr.flush()
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        sys.stderr.flush()
        os._exit(EXIT_CODE)


_CURRENT: contextvars.ContextVar[Watchdog | None] = contextvars.ContextVar(
  "mpnet_jax_watchdog", default=None
)


@contextlib.contextmanager
def watch(seconds: float | None, stage: str) -> Iterator[Watchdog]:
  """`with watch(seconds, stage) as dog: ... dog.kick(...)`; None or <= 0 disables it."""
  dog = Watchdog(seconds or 0.0, stage)
  token = _CURRENT.set(dog)
  try:
    yield dog
  finally:
    _CURRENT.reset(token)
    dog.stop()


def kick(what: str = "") -> None:
  """Kicks the innermost active `watch` (a no-op outside one)."""
  dog = _CURRENT.get()
  if dog is not None:
    dog.kick(what)
