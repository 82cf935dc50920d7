"""Experiment launcher: one absl program, one mode per pipeline stage.

    python -m experiments.main --config=experiments/configs/simple2d.py:tiny \
        --workdir=DIR --mode=generate

Modes map to library functions taking `(config, workdir)`; later stages add
theirs to `MODES`. All logic lives in `mpnet_jax`.
"""

import json
import os

from absl import app, flags, logging
from ml_collections import config_flags

from mpnet_jax import data, evaluation, meta_training, pipeline, planning, train


def generate(config, workdir: str) -> None:
  """Writes the dataset to `workdir/dataset/`."""
  data.generate_dataset(config, os.path.join(workdir, "dataset"))


def compare_experts(config, workdir: str) -> None:
  """Writes expert path costs on shared queries to `workdir/results/compare_experts.json`."""
  report = data.compare_on_environments(config)
  os.makedirs(os.path.join(workdir, "results"), exist_ok=True)
  with open(os.path.join(workdir, "results", "compare_experts.json"), "w") as f:
    json.dump(report, f, indent=2)


MODES = {
  "generate": generate,
  "compare_experts": compare_experts,
  "pretrain_enet": train.pretrain_enet,
  "pretrain_pnet": train.pretrain_pnet,
  "pretrain_cnet": train.pretrain_cnet,
  "adapt_eval": evaluation.adapt_eval,
  "meta_train": meta_training.meta_train,
  "evaluate": evaluation.evaluate,
  "plan": planning.plan_query,
  "benchmark_planners": planning.benchmark_planners,
  "all": pipeline.run_all,
}

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file("config", None, "Config file, `path.py:variant`.", lock_config=True)
flags.DEFINE_string("workdir", None, "Directory for the dataset, checkpoints and results.")
flags.DEFINE_enum("mode", "generate", list(MODES), "Pipeline stage to run.")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"Unexpected arguments: {argv[1:]}.")
  if not FLAGS["verbosity"].present:
    logging.set_verbosity(logging.WARNING)  # Orbax logs every save at INFO.
  MODES[FLAGS.mode](FLAGS.config, FLAGS.workdir)


if __name__ == "__main__":
  app.run(main)
