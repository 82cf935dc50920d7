"""Throughput of the Panda's collision checker: configurations per second on this machine.

    JAX_PLATFORMS=cpu python -m experiments.benchmark_checker --mbm_dir=../shared/panda_mbm
    JAX_PLATFORMS=cpu python -m experiments.benchmark_checker --batches=4096,65536 \
        --chunks=0,256,1024 --families=cage

Workload: uniformly random configurations within the joint limits of
`robots.panda` (59 spheres, 690 self pairs), checked against the first
MotionBenchMaker scene of each family in `--families` (primitives: rotated
boxes and cylinders), with self-collision and the limits: the full
`worlds.state_collides`.

For each batch size and chunk size the table gives the median over
`--repeats` calls of the jitted float32 check (each ended by
`jax.block_until_ready`): `chunk = 0` checks the whole batch in one
vectorised call; a chunk size c runs `lax.map` over chunks of c
configurations (`batch_size=c`), which keeps each chunk's intermediates in
cache. The float64 NumPy host check (`states_collide_f64`, with the
rigid-link broadphase) is timed on one batch too, and one configuration at a
time (as OMPL calls it). Run it alone: another process on the 2 cores halves
the numbers.
"""

from __future__ import annotations

import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from mpnet_jax import worlds
from mpnet_jax.data import mbm
from mpnet_jax.robots.panda import panda

FLAGS = flags.FLAGS
flags.DEFINE_string("mbm_dir", "../shared/panda_mbm", "Folder with the Panda files and problems.")
flags.DEFINE_list("families", ["bookshelf_tall", "cage", "table_pick"], "Scenes to check against.")
flags.DEFINE_list("batches", ["4096", "65536"], "Configurations per call.")
flags.DEFINE_list("chunks", ["0", "256", "1024"], "lax.map chunk sizes (0: one call).")
flags.DEFINE_integer("repeats", 5, "Timed calls per measurement (the median is reported).")
flags.DEFINE_integer("host_batch", 4096, "Configurations of the float64 NumPy timing.")
flags.DEFINE_integer("seed", 0, "Seed of the configurations.")

GOAL = 1e6  # Configurations per second (issue: the Panda's checker).


def checker(robot, world, chunk: int):
  """The jitted `[N, 7] -> [N]` check, whole or in `lax.map` chunks."""
  one = lambda q: worlds.state_collides(robot, world, q)
  if not chunk:
    return jax.jit(one)
  return jax.jit(lambda q: jax.lax.map(one, q, batch_size=chunk))


def median_seconds(fn, arg, repeats: int) -> float:
  jax.block_until_ready(fn(arg))
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(arg))
    times.append(time.perf_counter() - t0)
  return statistics.median(times)


def main(argv):
  del argv
  folder = FLAGS.mbm_dir
  robot = panda(
    urdf=os.path.join(folder, "panda_spherized.urdf"), srdf=os.path.join(folder, "panda.srdf")
  )
  rng = np.random.default_rng(FLAGS.seed)
  print(f"devices: {jax.devices()}; load average {os.getloadavg()[0]:.2f}")
  print("| family | boxes | cylinders | batch | chunk | ms / call | configs / s | colliding |")
  print("|---|---|---|---|---|---|---|---|")
  for family in FLAGS.families:
    world = mbm.load_problems(folder, families=(family,))[0].world
    nb, nc = np.shape(world.box_sizes)[0], np.shape(world.cylinder_radii)[0]
    for batch in map(int, FLAGS.batches):
      q = jnp.asarray(rng.uniform(robot.lower, robot.upper, (batch, robot.dof)), jnp.float32)
      for chunk in map(int, FLAGS.chunks):
        if chunk and batch % chunk:
          continue
        fn = checker(robot, world, chunk)
        dt = median_seconds(fn, q, FLAGS.repeats)
        frac = float(jnp.mean(fn(q)))
        print(
          f"| {family} | {nb} | {nc} | {batch} | {chunk or '-'} | {1e3 * dt:.2f} | "
          f"{batch / dt:,.0f} | {frac:.2f} |"
        )
    qh = rng.uniform(robot.lower, robot.upper, (FLAGS.host_batch, robot.dof))
    t0 = time.perf_counter()
    worlds.states_collide_f64(robot, world, qh)
    batch_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for x in qh[:200]:
      worlds.states_collide_f64(robot, world, x)
    single_s = (time.perf_counter() - t0) / 200
    print(
      f"| {family} | float64 NumPy | | {FLAGS.host_batch} | - | {1e3 * batch_s:.1f} | "
      f"{FLAGS.host_batch / batch_s:,.0f} | one at a time: {1e6 * single_s:.0f} us each |"
    )
  print(f"goal: {GOAL:,.0f} configurations / s; load average now {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
  app.run(main)
