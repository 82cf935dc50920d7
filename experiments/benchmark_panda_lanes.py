"""Throughput of MPNet NR on the Panda against the planner's lanes: problems per second.

    MPNET_MBM_DIR=../shared/panda_mbm JAX_PLATFORMS=cpu \
        python -m experiments.benchmark_panda_lanes --workdir=/path/to/panda_small \
        --per_family=8 --lanes=1,2,4,8,16,32
    XLA_FLAGS=--xla_force_host_platform_device_count=2 JAX_PLATFORMS=cpu \
        python -m experiments.benchmark_panda_lanes --workdir=... --devices=2 --lanes=1,16,32,64

Workload: the first `--per_family` MotionBenchMaker problems of every family
of `panda.py:small`, each scene's cloud encoded by the workdir's ENet, and
its PNet (a trained `panda.py:small` workdir; `--mode=pnet` makes one). First
the single-problem program (`robot_planner` on one problem, one lane, after
one untimed run) plans every problem one call at a time; then, for each lane
count, one program plans all of them as a pool (`--devices` pools, one per
CPU device), the best of `--repeats` runs. Each row says whether every
problem's decisions (success and network calls) equal the single program's.
Compile times are reported apart. Run it alone: another process on the 2
cores halves the numbers.
"""

from __future__ import annotations

import json
import os
import time

import jax
import numpy as np
from absl import app, flags, logging

FLAGS = flags.FLAGS
flags.DEFINE_string("workdir", None, "A trained `panda.py:small` workdir (ENet and PNet).")
flags.DEFINE_integer("per_family", 8, "Problems of each family (the first ones).")
flags.DEFINE_list("lanes", ["1", "2", "4", "8", "16", "32"], "Lanes of each pool.")
flags.DEFINE_integer("devices", 1, "Pools, one per device (XLA_FLAGS for more CPU devices).")
flags.DEFINE_integer("repeats", 2, "Timed runs of each pool (the best is reported).")
flags.DEFINE_string("out", "", "A JSON file for the results (default: none).")


def main(argv):
  del argv
  from experiments.configs import panda as panda_config
  from mpnet_jax import apply_cpu_workarounds, planners
  from mpnet_jax.experiment import builders
  from mpnet_jax.stages import benchmark_mbm, benchmark_planners

  apply_cpu_workarounds()
  logging.set_verbosity(logging.WARNING)  # Not the checkpoint reader's lines.
  if not FLAGS.workdir or not os.path.isdir(FLAGS.workdir):
    raise app.UsageError(
      f"--workdir must be a trained panda.py:small workdir, got {FLAGS.workdir!r}."
    )
  config = panda_config.small()
  config.planner.mbm_per_family = FLAGS.per_family
  problems = benchmark_mbm.test_problems(config)
  robot = benchmark_mbm.panda_robot(config)
  inputs = benchmark_mbm.planner_inputs(config, FLAGS.workdir, problems)
  apply_fn = builders.pnet_apply_fn(config)
  options = benchmark_planners.plan_options(config)
  (model,) = benchmark_planners.load_models(config, FLAGS.workdir, ("pnet",))
  resolution = float(config.planner.resolution)
  args = lambda idx: inputs.args(model.params, idx)

  make = lambda lanes, devices: planners.robot_planner(
    apply_fn, robot, resolution=resolution, lanes=lanes, num_devices=devices, **options
  )
  count = len(problems)
  one = make(1, 1).compile(*args([0]))
  jax.block_until_ready(one(*args([0])))  # Not timed.
  t0 = time.perf_counter()
  alone = [jax.device_get(jax.block_until_ready(one(*args([i])))) for i in range(count)]
  single_s = time.perf_counter() - t0
  solved = sum(int(p.success[0]) for p in alone)
  out = {
    "problems": count,
    "device": jax.devices()[0].device_kind,
    "single": {"seconds": single_s, "per_second": count / single_s, "solved": solved},
    "pools": [],
  }
  print(f"{count} problems, one call each: {single_s:.2f} s, {count / single_s:.1f} a second, "
        f"{solved} solved")  # fmt: skip
  print("| lanes | devices | s | problems/s | x single | compile s | solved | same decisions |")
  print("|---|---|---|---|---|---|---|---|")
  everyone = list(range(count))
  for lanes in (int(x) for x in FLAGS.lanes):
    program = make(lanes, FLAGS.devices).compile(*args(everyone))
    best = None
    for _ in range(FLAGS.repeats):
      t0 = time.perf_counter()
      plans = jax.device_get(jax.block_until_ready(program(*args(everyone))))
      seconds = time.perf_counter() - t0
      best = seconds if best is None else min(best, seconds)
    same = all(
      bool(plans.success[i]) == bool(alone[i].success[0])
      and int(plans.num_calls[i]) == int(alone[i].num_calls[0])
      for i in everyone
    )
    row = {
      "lanes": lanes,
      "devices": FLAGS.devices,
      "seconds": best,
      "per_second": count / best,
      "compile_s": program.compile_s,
      "solved": int(np.sum(plans.success)),
      "same_decisions": same,
    }
    out["pools"].append(row)
    cells = (lanes, FLAGS.devices, f"{best:.2f}", f"{count / best:.1f}", f"{single_s / best:.2f}")
    cells += (f"{program.compile_s:.1f}", row["solved"], same)
    print("| " + " | ".join(str(c) for c in cells) + " |", flush=True)
  if FLAGS.out:
    with open(FLAGS.out, "w") as f:
      json.dump(out, f, indent=1)


if __name__ == "__main__":
  app.run(main)
