"""`--mode=all`'s staleness checks (`mpnet_jax.stages.pipeline`), on hand-made workdirs."""

import json
import os
import time

from experiments.configs import simple2d
from mpnet_jax.experiment import layout
from mpnet_jax.stages import pipeline


def _workdir(tmp_path, config):
  os.makedirs(tmp_path / "checkpoints" / "pnet")
  time.sleep(0.01)
  path = layout.results_path(str(tmp_path), "results.json")
  layout.write_json(path, {"config": config.to_dict(), "records": []})
  return str(tmp_path), path


def test_results_are_reused_only_when_newer_and_from_the_same_config(tmp_path):
  cfg = simple2d.get_config("tiny")
  wd, path = _workdir(tmp_path, cfg)
  logs = []
  assert pipeline._up_to_date(path, path, cfg, wd, logs.append, "evaluate")
  # Fields that change no result may differ.
  same = simple2d.get_config("tiny")
  same.pipeline.meta_variants, same.data.num_workers = ("fomaml",), 7
  assert pipeline._up_to_date(path, path, same, wd, logs.append, "evaluate")
  # Any other field names itself and forces a rerun.
  changed = simple2d.get_config("tiny")
  changed.eval.epsilon = "env"
  logs.clear()
  assert not pipeline._up_to_date(path, path, changed, wd, logs.append, "evaluate")
  assert "eval.epsilon: 'dataset' -> 'env'" in logs[0]
  # A checkpoint newer than the results forces a rerun too.
  time.sleep(0.01)
  os.makedirs(tmp_path / "checkpoints" / "meta_fomaml")
  assert not pipeline._up_to_date(path, path, cfg, wd, logs.append, "evaluate")


def test_results_without_a_saved_config_are_stale(tmp_path):
  cfg = simple2d.get_config("tiny")
  wd, path = _workdir(tmp_path, cfg)
  with open(path, "w") as f:
    json.dump([{"planner": "rrt_connect"}], f)  # planners.json: records only.
  logs = []
  assert not pipeline._up_to_date(path, path, cfg, wd, logs.append, "benchmark_planners")
  assert "holds no config" in logs[0]
  assert not pipeline._up_to_date(path, str(tmp_path / "missing.json"), cfg, wd, logs.append, "x")
