"""MPNet NR success on MotionBenchMaker's problems, per family, for a workdir's PNet.

    MPNET_MBM_DIR=../shared/panda_mbm JAX_PLATFORMS=cpu \
    XLA_FLAGS=--xla_force_host_platform_device_count=2 PYTHONPATH=. \
      python experiments/results/panda_small_study/session17/nr_eval.py \
      --workdir=DIR [--config.planner.num_replans=40] [--shuffle=family] --out=rows.jsonl

The pooled planner (`planners.robot_planner`, 2 devices x 32 lanes) on every
problem of `panda.py:small`, one call; `--shuffle` gives each problem another
problem's encoding (of its own family, or of any) to measure what the scene's
encoding is worth. Appends one JSON row to `--out`.
"""

import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags
from ml_collections import config_flags

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file("config", "experiments/configs/panda.py:small")
flags.DEFINE_string("workdir", None, "A trained panda.py workdir.")
flags.DEFINE_string("model", "pnet", "The model (`planner.models` names).")
flags.DEFINE_integer("lanes", 32, "Lanes of each pool.")
flags.DEFINE_integer("devices", 2, "Pools, one per CPU device.")
flags.DEFINE_string("shuffle", "", "'' | 'family' | 'all': encodings permuted among problems.")
flags.DEFINE_string("out", "", "A JSON-lines file to append the row to.")


def main(argv):
  del argv
  from mpnet_jax import apply_cpu_workarounds, planners
  from mpnet_jax.experiment import builders
  from mpnet_jax.runtime.progress import bar as progress_bar
  from mpnet_jax.stages import benchmark_mbm, benchmark_planners

  apply_cpu_workarounds()
  config = FLAGS.config
  problems = benchmark_mbm.test_problems(config)
  robot = benchmark_mbm.panda_robot(config)
  inputs = benchmark_mbm.planner_inputs(config, FLAGS.workdir, problems)
  family = np.array([p.family for p in problems])
  if FLAGS.shuffle:
    rng, perm = np.random.default_rng(0), np.arange(len(problems))
    if FLAGS.shuffle == "all":
      perm = rng.permutation(len(problems))
    else:
      for f in set(family):
        ix = np.nonzero(family == f)[0]
        perm[ix] = rng.permutation(ix)
    inputs = inputs._replace(encodings=inputs.encodings[perm])
  (model,) = benchmark_planners.load_models(config, FLAGS.workdir, (FLAGS.model,))
  params, adapt_seconds = model.params, 0.0
  if model.env_params is not None:  # Adapt on each problem's own start and goal.
    jax.block_until_ready(model.env_params(inputs.task(0)))  # Compiles; not timed.
    own, bar = [], progress_bar(total=len(problems), desc=f"Adapting {model.label}")
    t0 = time.perf_counter()
    for i in range(len(problems)):
      own.append(jax.block_until_ready(model.env_params(inputs.task(i))))
      bar.update(1)
    bar.close()
    adapt_seconds = time.perf_counter() - t0
    params = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *own)
  program = planners.robot_planner(
    builders.pnet_apply_fn(config),
    robot,
    resolution=float(config.planner.resolution),
    per_query_params=model.env_params is not None,
    lanes=FLAGS.lanes,
    num_devices=FLAGS.devices,
    **benchmark_planners.plan_options(config),
  )
  t0 = time.perf_counter()
  args = inputs.args(params, list(range(len(problems))))
  plans = jax.device_get(jax.block_until_ready(program(*args)))
  seconds = time.perf_counter() - t0
  success = np.asarray(plans.success)
  training = np.array([f not in set(config.data.held_out_families) for f in family])
  row = {f: float(success[family == f].mean()) for f in sorted(set(family))}
  row["training"] = float(success[training].mean())
  row["held_out"] = float(success[~training].mean()) if (~training).any() else float("nan")
  row.update(all=float(success.mean()), seconds=seconds, n=len(problems))
  row.update(
    mean_calls=float(np.mean(plans.num_calls)),
    mean_motion_checks=float(np.mean(plans.num_motion_checks)),
    adapt_seconds=adapt_seconds,
  )
  print(json.dumps(row))
  if FLAGS.out:
    extra = dict(workdir=FLAGS.workdir, model=FLAGS.model, planner=config.planner.to_dict())
    with open(FLAGS.out, "a") as f:
      f.write(json.dumps(dict(row, **extra)) + "\n")


if __name__ == "__main__":
  app.run(main)
