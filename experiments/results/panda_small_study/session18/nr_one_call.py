"""MPNet NR one problem a call: the MSE PNet against the mixture PNet, same problems, timed.

    MPNET_MBM_DIR=../shared/panda_mbm JAX_PLATFORMS=cpu PYTHONPATH=. python \
      experiments/results/panda_small_study/session18/nr_one_call.py \
      --mse=DIR --mixture=DIR [--per_family=10] [--lanes=32]

Each workdir's PNet plans the first `--per_family` problems of each family one
at a time with the benchmark's single-problem program (`robot_planner`, one
device, `--lanes` lanes), after one compiling call. Prints, per model, the
median and mean seconds a call, the network calls a problem, the seconds per
network call and the success count, then the median seconds of each over the
problems both solved.
"""

import time

import jax
import numpy as np
from absl import app, flags

FLAGS = flags.FLAGS
flags.DEFINE_string("mse", None, "Workdir of an MSE PNet (pnet.mixture_components = 0).")
flags.DEFINE_string("mixture", None, "Workdir of a mixture PNet (16 modes).")
flags.DEFINE_integer("per_family", 10, "Problems per family.")
flags.DEFINE_integer("lanes", 32, "Lanes of the single-problem pool (the benchmark's).")


def main(argv):
  del argv
  from experiments.configs import panda
  from mpnet_jax import apply_cpu_workarounds, planners
  from mpnet_jax.experiment import builders
  from mpnet_jax.stages import benchmark_mbm, benchmark_planners

  apply_cpu_workarounds()
  solved = {}
  for name, workdir, k in (("MSE", FLAGS.mse, 0), ("mixture", FLAGS.mixture, 16)):
    config = panda.get_config("small")
    config.pnet.mixture_components = k
    config.planner.mbm_per_family = FLAGS.per_family
    problems = benchmark_mbm.test_problems(config)
    inputs = benchmark_mbm.planner_inputs(config, workdir, problems)
    (model,) = benchmark_planners.load_models(config, workdir, ("pnet",))
    program = planners.robot_planner(
      builders.pnet_apply_fn(config),
      benchmark_mbm.panda_robot(config),
      resolution=float(config.planner.resolution),
      lanes=FLAGS.lanes,
      num_devices=1,
      **benchmark_planners.plan_options(config),
    )
    jax.block_until_ready(program(*inputs.args(model.params, [0])))  # Compiles.
    seconds, calls, ok = [], [], []
    for i in range(len(problems)):
      t0 = time.perf_counter()
      plan = jax.block_until_ready(program(*inputs.args(model.params, [i])))
      seconds.append(time.perf_counter() - t0)
      calls.append(int(np.asarray(plan.num_calls)[0]))
      ok.append(bool(np.asarray(plan.success)[0]))
    s, c = np.array(seconds), np.array(calls)
    solved[name] = (s, np.array(ok))
    print(
      f"{name}: {len(s)} problems, solved {sum(ok)}, median {np.median(s) * 1e3:.1f} ms, "
      f"mean {s.mean() * 1e3:.1f} ms, calls/problem {c.mean():.1f}, "
      f"ms per call {s.sum() / max(c.sum(), 1) * 1e3:.3f}, "
      f"median over solved {np.median(s[np.array(ok)]) * 1e3:.1f} ms"
    )

  both = solved["MSE"][1] & solved["mixture"][1]
  print(
    f"both solved: {both.sum()}, median MSE {np.median(solved['MSE'][0][both]) * 1e3:.1f} ms, "
    f"mixture {np.median(solved['mixture'][0][both]) * 1e3:.1f} ms"
  )


if __name__ == "__main__":
  app.run(main)
