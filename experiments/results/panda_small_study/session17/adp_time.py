"""Adapted PNet and FOMAML planned alone, alternating in one process: time against calls.

    MPNET_MBM_DIR=../shared/panda_mbm JAX_PLATFORMS=cpu PYTHONPATH=. \
      python experiments/results/panda_small_study/session17/adp_time.py WORKDIR > adp_time.txt

The first 3 MotionBenchMaker problems of each family; for each, both models
adapt to it and the single-problem program of `benchmark_mbm.mpnet_baselines`
(per-problem parameters, 1 device) plans it 3 times, with the adapted
parameters as returned ("raw") and copied through NumPy ("numpy"). Each line:
family, problem, model, kind, success, network calls, the 3 times (s).
"""

import sys
import time


def main(workdir):
  from mpnet_jax import apply_cpu_workarounds

  apply_cpu_workarounds()
  import jax
  import jax.numpy as jnp
  import numpy as np

  from experiments.configs import panda
  from mpnet_jax import planners
  from mpnet_jax.core import adaptation
  from mpnet_jax.experiment import builders
  from mpnet_jax.stages import benchmark_mbm, benchmark_planners

  config = panda.small()
  config.planner.mbm_per_family = 3
  problems = benchmark_mbm.test_problems(config)
  inputs = benchmark_mbm.planner_inputs(config, workdir, problems)
  models = benchmark_planners.load_models(config, workdir, ("adapted", "best_meta"))
  one = planners.robot_planner(
    builders.pnet_apply_fn(config),
    benchmark_mbm.panda_robot(config),
    resolution=float(config.planner.resolution),
    per_query_params=True,
    lanes=int(config.planner.lanes),
    num_devices=1,
    **benchmark_planners.plan_options(config),
  )

  def task(i):
    return adaptation.PathTask(
      jnp.asarray(inputs.encodings[i]),
      jnp.asarray(inputs.clouds[i]),
      jnp.asarray(problems[i].start[None], jnp.float32),
      jnp.asarray(problems[i].goal[None], jnp.float32),
    )

  stack = lambda tree: jax.tree_util.tree_map(lambda x: jnp.stack([x]), tree)
  copied = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)), tree)
  program = None
  for i, problem in enumerate(problems):
    for model in models:
      params = jax.block_until_ready(model.env_params(task(i)))
      for kind, own in (("raw", params), ("numpy", copied(params))):
        args = inputs.args(stack(own), [i])
        program = program or one.compile(*args)
        times = []
        for _ in range(3):
          t0 = time.perf_counter()
          plan = jax.block_until_ready(program(*args))
          times.append(time.perf_counter() - t0)
        cells = (problem.family, i, model.label, kind, "ok", bool(plan.success[0]), "calls")
        cells += (int(plan.num_calls[0]), " ".join(f"{t:.3f}" for t in times))
        print(*cells, flush=True)


if __name__ == "__main__":
  main(sys.argv[1])
