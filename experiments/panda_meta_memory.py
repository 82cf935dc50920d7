"""Memory and time of one meta-step on the Panda: MAML (second order) and FOMAML through FK.

    JAX_PLATFORMS=cpu python -m experiments.panda_meta_memory --method=maml
    JAX_PLATFORMS=cpu python -m experiments.panda_meta_memory --method=fomaml --variant=small

One meta-step of `panda.py:<variant>` (`meta.tasks_per_step` tasks x
`meta.paths_per_task` paths x `rollout.num_steps` steps x `meta.inner_steps`
inner steps, resampled to `rollout.num_points`, PNet of the variant): the
jitted `meta.meta_value_and_grad` that `--mode=meta_train` runs, built by
`builders.make_meta_problem`, with the Panda's `L_adapt` (the collision term
over the 59 body spheres on the nearest-point grid, and the joint-limit
term). The tasks are MotionBenchMaker's scenes (the first problem of each
family, its cloud of `data.cloud_size` points), with starts and goals drawn
uniformly within the joint limits, the expert the straight joint-space
segment and the encoding standard normal: the sizes and the arithmetic of
training, not its data.

It reports XLA's compiled memory analysis (temp buffers), the peak resident
set size of this process (run one method per process, as here), the compile
time and the median of `--repeats` steps, with the load average.
"""

from __future__ import annotations

import json
import os
import statistics
import time

from absl import app, flags

import mpnet_jax

FLAGS = flags.FLAGS


def define_flags() -> None:
  """The program's flags (defined when it runs, so that tests may import `build`)."""
  flags.DEFINE_enum("method", "maml", ["maml", "fomaml", "metasgd"], "Meta-method.")
  flags.DEFINE_string("variant", "small", "panda.py variant ('small' or 'tiny').")
  flags.DEFINE_string("mbm_dir", "", "Folder of the Panda files (default: the config's).")
  flags.DEFINE_integer("repeats", 2, "Timed meta-steps after the first.")
  flags.DEFINE_string("json_out", "", "Where to write the record as JSON.")


def build(method: str, variant: str, mbm_dir: str = ""):
  """`(step, params, tasks, config)`: the Panda's meta-step and its arguments."""
  import jax
  import jax.numpy as jnp
  import numpy as np

  from experiments.configs import panda
  from mpnet_jax.core import adaptation, meta
  from mpnet_jax.data import mbm
  from mpnet_jax.experiment import builders, tasks
  from mpnet_jax.stages import benchmark_mbm

  config = panda.get_config(variant)
  if mbm_dir:
    config.data.mbm_dir = mbm_dir
  config.meta.method = method
  config.pnet.num_dropout_layers = 0
  m, r = config.meta, config.rollout
  robot = builders.world_robot(config)
  first = {}
  for p in mbm.load_problems(config.data.mbm_dir, families=tuple(config.data.mbm_families)):
    first.setdefault(p.family, p)
  problems = [first[f] for f in list(first)[: m.tasks_per_step]]
  problems += problems[: m.tasks_per_step - len(problems)]  # Fewer families than tasks.
  clouds = benchmark_mbm.problem_clouds(config, problems)  # [T, M, 3]
  rng = np.random.default_rng(0)
  shape = (m.tasks_per_step, m.paths_per_task, robot.dof)
  starts = rng.uniform(robot.lower, robot.upper, shape)
  goals = rng.uniform(robot.lower, robot.upper, shape)
  frac = np.linspace(0.0, 1.0, r.num_points)[:, None]
  expert = starts[:, :, None] + frac * (goals - starts)[:, :, None]
  f32 = lambda x: jnp.asarray(x, jnp.float32)
  grid = tasks.cloud_grids(clouds, mbm.PANDA_WORKSPACE) if r.get("cloud_grid", False) else None
  batch = adaptation.PathTask(
    f32(rng.normal(size=(m.tasks_per_step, config.enet.latent))),
    f32(clouds),
    f32(starts),
    f32(goals),
    f32(expert),
    grid=grid,
  )
  problem = builders.make_meta_problem(config)
  theta = builders.build_pnet(config).init(
    jax.random.PRNGKey(0), jnp.zeros((config.enet.latent + 2 * robot.dof,))
  )["params"]
  params = builders.init_meta_params(config, theta)

  def step(params, batch):
    return meta.meta_value_and_grad(
      problem.adapt_loss,
      problem.meta_loss,
      params,
      batch,
      inner_tx=problem.split,
      num_steps=m.inner_steps,
      order=problem.order,
      task_batch_size=m.get("task_batch_size", 0) or None,
      remat_policy=m.get("remat_policy", "nothing"),
    )

  return step, params, batch, config


def main(argv):
  del argv
  mpnet_jax.apply_cpu_workarounds()
  import jax

  from experiments import timers

  step, params, batch, config = build(FLAGS.method, FLAGS.variant, FLAGS.mbm_dir)
  t0 = time.perf_counter()
  compiled = jax.jit(step).lower(params, batch).compile()
  compile_s = time.perf_counter() - t0
  stats = compiled.memory_analysis()
  temp_gb = stats.temp_size_in_bytes / 1e9 if stats is not None else float("nan")
  times, loads = [], []
  loss = None
  for _ in range(FLAGS.repeats + 1):
    loads.append(os.getloadavg()[0])
    t0 = time.perf_counter()
    loss, _ = jax.block_until_ready(compiled(params, batch))
    times.append(time.perf_counter() - t0)
  m, r = config.meta, config.rollout
  record = {
    "method": FLAGS.method,
    "variant": FLAGS.variant,
    "tasks": m.tasks_per_step,
    "paths": m.paths_per_task,
    "rollout_steps": r.num_steps,
    "num_points": r.num_points,
    "inner_steps": m.inner_steps,
    "pnet_hidden": list(config.pnet.hidden),
    "cloud_size": config.data.cloud_size,
    "cloud_grid": bool(r.get("cloud_grid", False)),
    "compile_s": compile_s,
    "step_s_median": statistics.median(times[1:]) if len(times) > 1 else times[0],
    "step_s_first": times[0],
    "xla_temp_gb": temp_gb,
    "peak_rss_gb": timers.peak_rss_gb(),
    "meta_loss": float(loss),
    "load_avg_1min": loads,
  }
  print(json.dumps(record, indent=1))
  if FLAGS.json_out:
    with open(FLAGS.json_out, "w") as f:
      json.dump(record, f, indent=1)


if __name__ == "__main__":
  define_flags()
  app.run(main)
