"""Experiment launcher: one absl program, one mode per pipeline stage.

    python -m experiments.main --config=experiments/configs/simple2d.py:tiny \
        --workdir=DIR --mode=generate

Modes map to library functions taking `(config, workdir)`; all logic lives in
`mpnet_jax` (and `experiments.compare_experts`). The launcher applies the
XLA:CPU workaround before any JAX computation and prints the tables of the
evaluation modes.
"""

import os

from absl import app, flags, logging
from ml_collections import config_flags

import mpnet_jax


def _print_table(name: str):
  def after(config, workdir: str) -> None:
    with open(os.path.join(workdir, "results", f"{name}.md")) as f:
      print(f.read())

  return after


def _modes():
  """`{mode: (run(config, workdir), after(config, workdir) or None)}`."""
  from experiments import compare_experts
  from mpnet_jax import data, evaluation, meta_training, pipeline, planning, train

  generate = lambda config, workdir: data.generate_dataset(config, os.path.join(workdir, "dataset"))
  return {
    "generate": (generate, None),
    "compare_experts": (compare_experts.run, None),
    "pretrain_enet": (train.pretrain_enet, None),
    "pretrain_pnet": (train.pretrain_pnet, None),
    "pretrain_cnet": (train.pretrain_cnet, None),
    "adapt_eval": (evaluation.adapt_eval, _print_table("adapt_eval")),
    "meta_train": (meta_training.meta_train, None),
    "evaluate": (evaluation.evaluate, _print_table("results")),
    "plan": (planning.plan_query, None),
    "benchmark_planners": (planning.benchmark_planners, None),
    "all": (lambda config, workdir: pipeline.run_all(config, workdir, log=print), None),
  }


MODES = (
  "generate",
  "compare_experts",
  "pretrain_enet",
  "pretrain_pnet",
  "pretrain_cnet",
  "adapt_eval",
  "meta_train",
  "evaluate",
  "plan",
  "benchmark_planners",
  "all",
)

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file("config", None, "Config file, `path.py:variant`.", lock_config=True)
flags.DEFINE_string("workdir", None, "Directory for the dataset, checkpoints and results.")
flags.DEFINE_enum("mode", "generate", list(MODES), "Pipeline stage to run.")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"Unexpected arguments: {argv[1:]}.")
  mpnet_jax.apply_cpu_workarounds()
  if not FLAGS["verbosity"].present:
    logging.set_verbosity(logging.WARNING)  # Orbax logs every save at INFO.
  run, after = _modes()[FLAGS.mode]
  run(FLAGS.config, FLAGS.workdir)
  if after is not None:
    after(FLAGS.config, FLAGS.workdir)


if __name__ == "__main__":
  app.run(main)
