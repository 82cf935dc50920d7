"""Experiment launcher: one absl program, one mode per pipeline stage.

    python -m experiments.main --config=experiments/configs/simple2d.py:tiny \
        --workdir=DIR --mode=generate

Modes map to library functions taking `(config, workdir)`; all logic lives in
`mpnet_jax` (and the `experiments.compare_experts` study). The launcher applies
the XLA:CPU workaround before any JAX computation and prints the tables of the
evaluation modes. Before the mode runs, it rejects out-of-range config values
and a workdir it cannot write (`mpnet_jax.experiment.preflight`). A stage resumed, or a
finished one rerun, with a config that differs from its checkpoint's is refused (exit
code 1, naming the fields) unless `--allow_config_change` is given; then a resumed
stage trains on with the new values and a finished one is kept as trained (see
`mpnet_jax.stages.train`).

Multi-host training: start the same command on every host with
`--distributed` (and, outside SLURM, Open MPI or a TPU pod, where JAX finds the
cluster by itself, `--coordinator_address=HOST:PORT --num_processes=N
--process_id=I`). `jax.distributed.initialize()` then runs before anything
else, the training stages split their batches over every host's devices
(`config.num_devices`, `mpnet_jax.runtime.sharding`) and only process 0 writes logs.
"""

import os

from absl import app, flags, logging
from ml_collections import config_flags

import mpnet_jax
from experiments import compare_experts
from mpnet_jax import data
from mpnet_jax.experiment import preflight
from mpnet_jax.stages import benchmark_planners, evaluate, meta_train, pipeline, train

MODES = {
  "generate": lambda config, workdir: data.generate_dataset(
    config, os.path.join(workdir, "dataset")
  ),
  "compare_experts": compare_experts.run,
  "pretrain_enet": train.pretrain_enet,
  "pretrain_pnet": train.pretrain_pnet,
  "pretrain_cnet": train.pretrain_cnet,
  "adapt_eval": evaluate.adapt_eval,
  "meta_train": meta_train.meta_train,
  "evaluate": evaluate.evaluate,
  "plan": benchmark_planners.plan_query,
  "benchmark_planners": benchmark_planners.benchmark_planners,
  "all": lambda config, workdir: pipeline.run_all(config, workdir, log=print),
}
# The Markdown tables each mode prints when it is done.
TABLES = {"adapt_eval": "adapt_eval.md", "evaluate": "results.md"}

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file("config", None, "Config file, `path.py:variant`.", lock_config=True)
flags.DEFINE_string("workdir", None, "Directory for the dataset, checkpoints and results.")
flags.DEFINE_enum("mode", "generate", list(MODES), "Pipeline stage to run.")
flags.DEFINE_bool(
  "allow_config_change",
  False,
  "Let a stage go on with a config that differs from its checkpoint's: a resumed stage "
  "trains its remaining epochs with the new values, a finished one is kept as trained.",
)
flags.DEFINE_bool(
  "distributed",
  False,
  "Call jax.distributed.initialize() first (one process per host of a multi-host run).",
)
flags.DEFINE_string("coordinator_address", None, "With --distributed: HOST:PORT of process 0.")
flags.DEFINE_integer("num_processes", None, "With --distributed: the number of processes.")
flags.DEFINE_integer("process_id", None, "With --distributed: this process's index.")
flags.mark_flags_as_required(["config", "workdir"])


def initialize_distributed() -> None:
  """`jax.distributed.initialize` from the launcher's flags (auto-detected where they are unset)."""
  given = {
    name: FLAGS[name].value
    for name in ("coordinator_address", "num_processes", "process_id")
    if FLAGS[name].value is not None
  }
  if given and not FLAGS.distributed:
    raise app.UsageError(f"--{', --'.join(given)} only apply with --distributed.")
  if FLAGS.distributed:
    import jax

    jax.distributed.initialize(**given)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"Unexpected arguments: {argv[1:]}.")
  mpnet_jax.apply_cpu_workarounds()
  initialize_distributed()
  if not FLAGS["verbosity"].present:
    logging.set_verbosity(logging.WARNING)  # Orbax logs every save at INFO.
  preflight.check_config(FLAGS.config)
  preflight.check_workdir(FLAGS.workdir)
  with train.config_changes_allowed(FLAGS.allow_config_change):
    MODES[FLAGS.mode](FLAGS.config, FLAGS.workdir)
  if FLAGS.mode in TABLES:
    with open(os.path.join(FLAGS.workdir, "results", TABLES[FLAGS.mode])) as f:
      print(f.read())


if __name__ == "__main__":
  app.run(main)
