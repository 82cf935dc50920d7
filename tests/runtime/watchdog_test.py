"""The progress watchdog: a loop without progress ends the process with a clear message."""

import subprocess
import sys
import textwrap
import time

from mpnet_jax.runtime import watchdog

_HANG = textwrap.dedent(
  """
  import time
  from mpnet_jax.runtime import watchdog
  with watchdog.watch({seconds}, "demo stage") as dog:
    for step in range(3):
      time.sleep(0.2)
      watchdog.kick(f"step {{step + 1}}")
    time.sleep(30)  # A hang: no more progress.
  print("not reached")
  """
)


def test_a_hang_stops_the_process_with_the_stage_and_last_progress():
  t0 = time.monotonic()
  out = subprocess.run(
    [sys.executable, "-c", _HANG.format(seconds=1.0)], capture_output=True, text=True, timeout=60
  )
  assert out.returncode == watchdog.EXIT_CODE, out
  assert time.monotonic() - t0 < 20
  assert "stage 'demo stage' made no progress" in out.stderr
  assert "last progress: step 3" in out.stderr
  assert "rerun the same command to resume" in out.stderr
  assert "time.sleep(30)" in out.stderr or "<string>" in out.stderr  # The stacks follow.
  assert "not reached" not in out.stdout


def test_kicks_keep_it_quiet_and_zero_disables_it():
  with watchdog.watch(0.5, "busy") as dog:
    for _ in range(8):
      time.sleep(0.15)
      dog.kick("tick")
  with watchdog.watch(0, "off") as dog:
    assert dog._thread is None
    time.sleep(0.1)
  watchdog.kick("outside any watch: a no-op")


def test_the_innermost_watch_receives_module_level_kicks():
  with watchdog.watch(60, "outer") as outer:
    with watchdog.watch(60, "inner") as inner:
      watchdog.kick("inner progress")
    assert inner._what == "inner progress" and outer._what == "started"
    watchdog.kick("outer progress")
    assert outer._what == "outer progress"
