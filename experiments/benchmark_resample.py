"""Times `splines.resample_path` against the seed's implementation at the meta-step's size.

    JAX_PLATFORMS=cpu python -m experiments.benchmark_resample
    JAX_PLATFORMS=cpu python -m experiments.benchmark_resample --modes=grad,gg --single_core

The workload is the meta-step's (`experiments/benchmark.py`): 100 rollouts of
52 waypoints in 2D (a start, 50 PNet steps, the goal), each resampled to 256
points, `vmap`ped over the paths and jitted. The rollouts are random walks
towards the goal; half of them stall (their steps shrink geometrically, as a
fresh PNet's do), and those that come within a step of the goal are padded
(masked) up to it.

Modes, each timed for the seed's implementation (`seed_resample_path`, kept
here) and the library's, alternating calls so that a shared machine's load
affects both alike:

* `fwd`: the resampled points.
* `grad`: the gradient in the waypoints of `sum(c * resampled)` (first order,
  as in an inner step or FOMAML).
* `hvp`: its derivative along a direction (forward over reverse, as
  `jax.hessian`).
* `gg`: the gradient of the squared norm of that gradient (reverse over
  reverse, as MAML's meta-gradient).

The table gives the median wall and process CPU time per call in ms and the
speedup (old over new, median wall). The load average before and after is
printed beside it. `--single_core` pins the process to one core, so that other
work on a shared machine shows as wall time above CPU time.
"""

from __future__ import annotations

import os
import statistics
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

import mpnet_jax
from experiments import timers
from mpnet_jax.core import splines
from mpnet_jax.core._numerics import safe_norm

FLAGS = flags.FLAGS
MODES = ("fwd", "grad", "hvp", "gg")


def define_flags() -> None:
  """The command line's flags (defined at run time: `experiments.benchmark` shares names)."""
  flags.DEFINE_list("modes", list(MODES), f"Modes to time, a subset of {MODES}.")
  flags.DEFINE_integer("num_paths", 100, "Paths resampled per call (vmapped).")
  flags.DEFINE_integer("num_waypoints", 52, "Waypoints per path (start, rollout steps, goal).")
  flags.DEFINE_integer("num_points", 256, "Equidistant resampled points.")
  flags.DEFINE_integer("dim", 2, "Workspace dimension.")
  flags.DEFINE_integer("oversample", 8, "`resample_path`'s dense samples per output point.")
  flags.DEFINE_integer("repeats", 10, "Timed calls of each implementation per mode.")
  flags.DEFINE_bool("x64", False, "Time in float64 instead of float32.")
  flags.DEFINE_bool("single_core", False, "Pin this process to one CPU core (XLA sizes its pools).")
  flags.DEFINE_integer("seed", 0, "Seed of the random paths.")


def rollout_like_paths(seed: int, *, num_paths: int, num_waypoints: int, dim: int = 2):
  """Random rollouts `points [P, T, D]` (float64 NumPy) and `mask [P, T]` (bool).

  Each path starts and ends uniformly in [-20, 20]^D; in between it walks
  towards the goal with unit steps and Gaussian noise. Half of the paths stall:
  their steps shrink by a random factor in [0.5, 0.9] each step. Waypoints
  after the first one within a step of the goal are masked (padding), the goal
  itself is always real.
  """
  rng = np.random.default_rng(seed)
  points = np.zeros((num_paths, num_waypoints, dim))
  mask = np.ones((num_paths, num_waypoints), bool)
  for p in range(num_paths):
    start, goal = rng.uniform(-20, 20, dim), rng.uniform(-20, 20, dim)
    x, step, reached = start.copy(), 1.0, None
    shrink = rng.uniform(0.5, 0.9) if rng.uniform() < 0.5 else 1.0
    points[p, 0] = start
    for k in range(1, num_waypoints - 1):
      to_goal = goal - x
      dist = np.linalg.norm(to_goal)
      if reached is None and dist < 1.0:
        reached = k
      direction = to_goal / max(dist, 1e-9) + 0.5 * rng.normal(size=dim)
      x = x + step * min(1.0, dist) * direction
      step *= shrink
      points[p, k] = x
    points[p, -1] = goal
    if reached is not None:
      mask[p, reached + 1 : num_waypoints - 1] = False
  return points, mask


def seed_resample_path(points, mask, num_points: int, *, order: int = 2, oversample: int = 8):
  """The seed's `resample_path` (default merging), kept for timing and comparison.

  It evaluates the spline through the generic `d`-dimensional helpers that
  `interpolate_spline` uses, whose kernel is differentiated by autodiff.
  """
  dtype = points.dtype
  t, kept = splines.spline_knots(points, mask, num_points, splines.DEFAULT_MERGE_FRACTION)
  knots = t[None, :, None]
  w, v = splines._solve(knots, points[None], order, 0.0, kept[None])
  dense_t = jnp.linspace(0.0, 1.0, oversample * num_points, dtype=dtype)
  dense = splines._evaluate(dense_t[None, :, None], knots, w, v, order)[0]
  arc = jnp.concatenate([jnp.zeros((1,), dtype), jnp.cumsum(safe_norm(jnp.diff(dense, axis=0)))])
  targets = jnp.linspace(0.0, 1.0, num_points, dtype=dtype) * arc[-1]
  query_t = jnp.interp(targets, arc, dense_t)
  out = splines._evaluate(query_t[None, :, None], knots, w, v, order)[0]
  first = jnp.argmax(mask)
  goal = mask.shape[0] - 1 - jnp.argmax(mask[::-1])
  return out.at[0].set(points[first]).at[-1].set(points[goal])


def build_modes(resample: Callable[..., Any], modes, cotangent, direction) -> dict[str, Any]:
  """Jitted `mode -> fn(points, mask)` of `resample(points [T, D], mask [T])`, vmapped."""
  batched = jax.vmap(resample)
  loss = lambda p, m: jnp.sum(cotangent * batched(p, m))
  grad = jax.grad(loss)
  fns = {
    "fwd": batched,
    "grad": grad,
    "hvp": lambda p, m: jax.jvp(lambda q: grad(q, m), (p,), (direction,))[1],
    "gg": jax.grad(lambda p, m: jnp.sum(grad(p, m) ** 2)),
  }
  return {mode: jax.jit(fns[mode]) for mode in modes}


def _load() -> str:
  return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def time_alternating(fns: dict[str, Any], args, repeats: int) -> dict[str, dict[str, float]]:
  """Median wall and CPU ms per call of each of `fns`, calling them in turn `repeats` times."""
  for fn in fns.values():
    jax.block_until_ready(fn(*args))
  walls = {name: [] for name in fns}
  cpus = {name: [] for name in fns}
  for _ in range(repeats):
    for name, fn in fns.items():
      with timers.Stopwatch() as watch:
        jax.block_until_ready(fn(*args))
      walls[name].append(watch.wall)
      cpus[name].append(watch.cpu)
  return {
    name: {
      "wall_ms": 1e3 * statistics.median(walls[name]),
      "cpu_ms": 1e3 * statistics.median(cpus[name]),
    }
    for name in fns
  }


def main(argv):
  del argv
  if FLAGS.single_core:
    # Before the first computation: XLA:CPU sizes its thread pools to the cores it may use.
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
  mpnet_jax.apply_cpu_workarounds()
  unknown = set(FLAGS.modes) - set(MODES)
  if unknown:
    raise app.UsageError(f"--modes must be a subset of {MODES}, got {sorted(unknown)}.")
  jax.config.update("jax_enable_x64", FLAGS.x64)
  dtype = jnp.float64 if FLAGS.x64 else jnp.float32
  points, mask = rollout_like_paths(
    FLAGS.seed, num_paths=FLAGS.num_paths, num_waypoints=FLAGS.num_waypoints, dim=FLAGS.dim
  )
  rng = np.random.default_rng(FLAGS.seed + 1)
  cotangent = jnp.asarray(rng.normal(size=(FLAGS.num_paths, FLAGS.num_points, FLAGS.dim)), dtype)
  direction = jnp.asarray(rng.normal(size=points.shape), dtype)
  args = (jnp.asarray(points, dtype), jnp.asarray(mask))
  n, oversample = FLAGS.num_points, FLAGS.oversample
  old = build_modes(
    lambda p, m: seed_resample_path(p, m, n, oversample=oversample),
    FLAGS.modes,
    cotangent,
    direction,
  )
  new = build_modes(
    lambda p, m: splines.resample_path(p, n, m, oversample=oversample),
    FLAGS.modes,
    cotangent,
    direction,
  )
  length = np.sum(np.linalg.norm(np.diff(points, axis=1), axis=-1) * mask[:, 1:], axis=1)
  fwd = lambda impl: np.asarray(jax.jit(jax.vmap(impl))(*args), np.float64)
  deviation = np.linalg.norm(
    fwd(lambda p, m: splines.resample_path(p, n, m, oversample=oversample))
    - fwd(lambda p, m: seed_resample_path(p, m, n, oversample=oversample)),
    axis=-1,
  )
  print(
    f"{FLAGS.num_paths} paths x {FLAGS.num_waypoints} waypoints (D={FLAGS.dim}) -> {n} points, "
    f"oversample {oversample}, {jnp.dtype(dtype).name}, backend {jax.default_backend()}, "
    f"{len(os.sched_getaffinity(0))} core(s)"
  )
  print(f"max |new - seed| / polyline length: {np.max(deviation.max(axis=1) / length):.2e}")
  print(f"before: {_load()}")
  print(
    f"{'mode':6s} {'seed wall':>10s} {'seed cpu':>10s} {'new wall':>10s} {'new cpu':>10s} speedup"
  )
  for mode in FLAGS.modes:
    times = time_alternating({"seed": old[mode], "new": new[mode]}, args, FLAGS.repeats)
    s, t = times["seed"], times["new"]
    print(
      f"{mode:6s} {s['wall_ms']:10.1f} {s['cpu_ms']:10.1f} {t['wall_ms']:10.1f} "
      f"{t['cpu_ms']:10.1f} {s['wall_ms'] / t['wall_ms']:6.2f}x",
      flush=True,
    )
  print(f"after:  {_load()}")


if __name__ == "__main__":
  define_flags()
  app.run(main)
