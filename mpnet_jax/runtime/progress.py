"""Progress bars on a terminal, plain lines in a log.

A tqdm bar redraws itself with carriage returns; written to a file or a pipe
(`make demo > log`, CI) every redraw stays in the log, thousands of them on
one line. `bar(...)` takes tqdm's arguments and returns a tqdm bar when the
stream is a terminal (or a Jupyter kernel's, where tqdm draws a widget), and
otherwise a `Lines` reporter with the same interface (`update`, `n`, `total`,
`set_postfix`, `close`, iteration, `with`) that writes one plain line at
most every `interval` seconds and a last line when it closes:

    pretrain_pnet: 12/30 epoch (40%) 8.1 s loss=0.0132, val_loss=0.0174
    pretrain_pnet: 30/30 epoch (100%) 19.5 s loss=0.0071, val_loss=0.0110

A `leave=False` reporter (tqdm's bar that vanishes when done) writes no last
line, only the timed ones. tqdm is imported only when a bar is drawn.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import IO, Any

# Seconds between two lines of a `Lines` reporter (its first after as long from the start).
INTERVAL = 10.0


def is_terminal(stream: IO[str] | None) -> bool:
  """Whether `stream` shows a live bar: a TTY, or a Jupyter kernel's output stream."""
  if stream is None:
    return False
  if type(stream).__module__.startswith("ipykernel"):
    return True
  try:
    return bool(stream.isatty())
  except (AttributeError, ValueError):  # No isatty, or a closed stream.
    return False


def _format_value(value: Any) -> str:
  if isinstance(value, float):
    return f"{value:.4g}"
  return str(value)


class Lines:
  """tqdm's interface, writing plain lines to `file` (see the module docstring)."""

  def __init__(
    self,
    iterable: Iterable[Any] | None = None,
    *,
    total: int | None = None,
    desc: str = "",
    unit: str = "it",
    disable: bool = False,
    leave: bool = True,
    file: IO[str] | None = None,
    interval: float = INTERVAL,
    clock: Callable[[], float] = time.monotonic,
  ):
    if total is None and iterable is not None:
      try:
        total = len(iterable)  # type: ignore[arg-type]
      except TypeError:
        total = None
    self.iterable, self.total, self.desc, self.unit = iterable, total, desc, unit
    self.disable, self.leave, self.interval = disable, leave, float(interval)
    self.file = file if file is not None else sys.stderr
    self.n, self.postfix = 0, ""
    self._clock = clock
    self._start = self._last = clock()
    self._closed = False

  def __iter__(self) -> Iterator[Any]:
    if self.iterable is None:
      raise TypeError("This progress reporter has no iterable; call update() instead.")
    try:
      for item in self.iterable:
        yield item
        self.update(1)
    finally:
      self.close()

  def __len__(self) -> int:
    return self.total or 0

  def __enter__(self) -> Lines:
    return self

  def __exit__(self, *exc) -> None:
    self.close()

  def update(self, n: int = 1) -> None:
    """Counts `n` more done; writes a line when `interval` seconds passed since the last."""
    self.n += n
    if self.disable or self._closed:
      return
    now = self._clock()
    if now - self._last >= self.interval:
      self._last = now
      self._write(now)

  def set_postfix(self, ordered_dict=None, refresh: bool = True, **kwargs) -> None:
    """Sets what follows the count (`name=value, ...`), as tqdm's."""
    del refresh
    items = dict(ordered_dict or {}, **kwargs)
    self.postfix = ", ".join(f"{k}={_format_value(v)}" for k, v in items.items())

  def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
    del refresh
    self.postfix = str(s)

  def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
    del refresh
    self.desc = desc or ""

  def refresh(self) -> None:
    pass

  def write(self, s: str) -> None:
    """Writes `s` on a line of its own, as `tqdm.write`."""
    print(s, file=self.file, flush=True)

  def close(self) -> None:
    """Writes the last line (unless `leave=False` or disabled), once."""
    if self._closed:
      return
    self._closed = True
    if self.leave and not self.disable:
      self._write(self._clock())

  def line(self, now: float | None = None) -> str:
    """The line written now: `desc: n/total unit (p%) seconds s postfix`."""
    elapsed = (self._clock() if now is None else now) - self._start
    count = f"{self.n}/{self.total}" if self.total is not None else f"{self.n}"
    text = f"{self.desc}: {count} {self.unit}" if self.desc else f"{count} {self.unit}"
    if self.total:
      text += f" ({100.0 * self.n / self.total:.0f}%)"
    text += f" {elapsed:.1f} s"
    return f"{text} {self.postfix}" if self.postfix else text

  def _write(self, now: float) -> None:
    print(self.line(now), file=self.file, flush=True)


def bar(iterable: Iterable[Any] | None = None, *, file: IO[str] | None = None, **kwargs):
  """A tqdm bar on a terminal, else a `Lines` reporter (the same arguments as tqdm's).

  Args:
    iterable: what to iterate over, or None (then call `update`).
    file: the stream written to (default `sys.stderr`, as tqdm).
    **kwargs: tqdm's `total`, `desc`, `unit`, `disable`, `leave`; a `Lines`
      reporter also takes `interval` (seconds between lines) and `clock`.

  Returns:
    `tqdm.auto.tqdm(iterable, file=file, **kwargs)` when `file` is a terminal,
    otherwise `Lines(iterable, file=file, **kwargs)`.
  """
  stream = file if file is not None else sys.stderr
  if is_terminal(stream):
    from tqdm.auto import tqdm

    kwargs.pop("interval", None)
    kwargs.pop("clock", None)
    return tqdm(iterable, file=stream, **kwargs)
  return Lines(iterable, file=stream, **kwargs)
