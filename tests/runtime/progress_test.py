"""Tests for mpnet_jax.runtime.progress: a tqdm bar on a terminal, plain lines elsewhere."""

import io

import pytest
import tqdm

from mpnet_jax.runtime import progress


class _Terminal(io.StringIO):
  def isatty(self):
    return True


class _Clock:
  """A clock that moves only when told to."""

  def __init__(self):
    self.now = 100.0

  def __call__(self):
    return self.now


def test_a_log_gets_plain_lines_at_intervals_and_a_last_line():
  out, clock = io.StringIO(), _Clock()
  bar = progress.bar(range(5), desc="pnet", unit="epoch", file=out, interval=10.0, clock=clock)
  assert isinstance(bar, progress.Lines) and bar.total == 5
  seen = []
  for i in bar:
    seen.append(i)
    clock.now += 4.0  # Each item takes 4 s: a line after items 3 (12 s) and 5 (20 s, the last).
    if i == 1:
      bar.set_postfix({"loss": "0.5"}, val_loss=0.25)
  assert seen == [0, 1, 2, 3, 4]
  assert out.getvalue() == (
    "pnet: 3/5 epoch (60%) 12.0 s loss=0.5, val_loss=0.25\n"
    "pnet: 5/5 epoch (100%) 20.0 s loss=0.5, val_loss=0.25\n"
  )
  assert "\r" not in out.getvalue()
  bar.close()  # Closing again writes nothing more.
  assert out.getvalue().count("\n") == 2


def test_update_counts_and_close_writes_the_count_once():
  out, clock = io.StringIO(), _Clock()
  with progress.bar(total=4, desc="planners seen", unit="query", file=out, clock=clock) as bar:
    for _ in range(3):
      bar.update(1)
    assert (bar.n, bar.total) == (3, 4)
    assert out.getvalue() == ""  # Less than an interval has passed.
    clock.now += 1.5
  assert out.getvalue() == "planners seen: 3/4 query (75%) 1.5 s\n"
  # Without a total, the count alone.
  out = io.StringIO()
  bar = progress.bar(iter("abc"), desc="envs", unit="env", file=out, clock=clock)
  assert list(bar) == ["a", "b", "c"] and bar.total is None
  assert out.getvalue() == "envs: 3 env 0.0 s\n"


def test_leave_false_and_disabled_reporters_write_no_last_line():
  out, clock = io.StringIO(), _Clock()
  bar = progress.bar(range(3), leave=False, file=out, interval=1.0, clock=clock)
  for _ in bar:
    clock.now += 0.6
  assert out.getvalue() == "2/3 it (67%) 1.2 s\n"  # The timed line only.
  out = io.StringIO()
  bar = progress.bar(range(3), disable=True, file=out, interval=0.0, clock=clock)
  assert list(bar) == [0, 1, 2] and bar.n == 3
  assert out.getvalue() == ""


def test_a_terminal_gets_a_tqdm_bar():
  out = _Terminal()
  bar = progress.bar(range(3), desc="enet", file=out, interval=5.0)
  assert isinstance(bar, tqdm.std.tqdm)
  assert list(bar) == [0, 1, 2]
  assert "\r" in out.getvalue() and "enet" in out.getvalue()


def test_is_terminal():
  assert progress.is_terminal(_Terminal())
  assert not progress.is_terminal(io.StringIO())
  assert not progress.is_terminal(None)
  assert not progress.is_terminal(object())  # No isatty.
  closed = io.StringIO()
  closed.close()
  assert not progress.is_terminal(closed)  # isatty raises ValueError on a closed stream.


def test_iterating_a_reporter_without_an_iterable_is_a_clear_error():
  with pytest.raises(TypeError, match="update"):
    list(progress.Lines(total=3, file=io.StringIO()))
