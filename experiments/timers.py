"""Wall time, process CPU time and peak resident set size, for every benchmark program.

The one copy of the measurements that `experiments.benchmark`,
`experiments.jax_step`, `experiments.torch_reference`,
`experiments.benchmark_nearest` and `experiments.benchmark_resample` take.
It imports only the standard library: the PyTorch reference's child process,
which must not load JAX, uses it too. Where a call returns before its work is
done (JAX's asynchronous dispatch), pass `block=jax.block_until_ready`.
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable
from typing import Any


def cpu_seconds() -> float:
  """User plus system CPU seconds of this process so far (all its threads)."""
  usage = resource.getrusage(resource.RUSAGE_SELF)
  return usage.ru_utime + usage.ru_stime


def peak_rss_gb() -> float:
  """This process's peak resident set size so far (`ru_maxrss`), in GB."""
  # Linux reports ru_maxrss in KiB.
  return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


class Stopwatch:
  """Wall and process CPU seconds of a `with` block.

      with timers.Stopwatch() as watch:
        work()
      watch.wall, watch.cpu

  Both clocks are read in the same order on entry and exit (wall first), so
  `cpu` covers the same stretch as `wall`.
  """

  wall: float
  cpu: float

  def __enter__(self) -> Stopwatch:
    self._wall_start, self._cpu_start = time.perf_counter(), cpu_seconds()
    return self

  def __exit__(self, *exc_info: Any) -> None:
    self.wall = time.perf_counter() - self._wall_start
    self.cpu = cpu_seconds() - self._cpu_start


def _identity(x: Any) -> Any:
  return x


def timed_calls(
  fn: Callable[..., Any],
  args: tuple[Any, ...],
  repeats: int,
  warmup: int = 0,
  *,
  block: Callable[[Any], Any] = _identity,
) -> tuple[list[float], Any]:
  """Wall seconds of each of `repeats` calls of `block(fn(*args))` after `warmup` untimed ones.

  Args:
    fn: the function to time.
    args: its positional arguments.
    repeats: timed calls.
    warmup: untimed calls first.
    block: applied to each result inside the timed stretch, e.g.
      `jax.block_until_ready`.

  Returns:
    `(seconds of each timed call, the last result)` (None without calls).
  """
  out = None
  for _ in range(warmup):
    out = block(fn(*args))
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    out = block(fn(*args))
    times.append(time.perf_counter() - start)
  return times, out
