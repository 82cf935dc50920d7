"""`--mode=all`: the whole study, skipping stages whose outputs already exist.

generate -> pretrain ENet -> pretrain PNet -> pretrain CNet (when a CNet
variant is asked for) -> adapt_eval -> meta_train of every variant in
`config.pipeline.meta_variants` -> evaluate (tables and figures) ->
benchmark_planners (MPNet's planner against OMPL's).

A stage counts as done when its final checkpoint (or its result file) is
there; an interrupted stage resumes from its last checkpoint.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable

import ml_collections

from mpnet_jax import checkpointing, evaluation, meta_training, planning, train


def parse_variant(spec: str) -> tuple[str, str, bool]:
  """`'fomaml'`, `'fomaml:rnet'`, `'maml:analytic:msl'` -> `(method, collision, msl)`."""
  parts = spec.split(":")
  method = parts[0]
  collision = parts[1] if len(parts) > 1 and parts[1] != "msl" else "analytic"
  msl = parts[-1] == "msl" and len(parts) > 1
  if method not in meta_training.META_METHODS or collision not in meta_training.META_COLLISIONS:
    raise ValueError(
      f"config.pipeline.meta_variants has {spec!r}; expected 'method[:collision][:msl]' with "
      f"method in {meta_training.META_METHODS} and collision in {meta_training.META_COLLISIONS}."
    )
  return method, collision, msl


def _finished(workdir: str, stage: str, epochs: int) -> bool:
  directory = os.path.join(workdir, "checkpoints", stage)
  if not os.path.isdir(directory):
    return False
  ckpt = checkpointing.Checkpointer(directory)
  latest = ckpt.latest_step()
  ckpt.close()
  return latest is not None and latest >= epochs


def run_all(config: ml_collections.ConfigDict, workdir: str, *, log: Callable[[str], None] = print):
  """Runs every stage of the study in `workdir`; returns `evaluate`'s result."""
  variants = [parse_variant(v) for v in config.pipeline.meta_variants]
  data_dir = os.path.join(workdir, "dataset")
  from mpnet_jax import data

  stages: list[tuple[str, Callable[[], bool], Callable[[], object]]] = [
    (
      "generate",
      lambda: os.path.exists(os.path.join(data_dir, "dataset.json")) and _loads(data, data_dir),
      lambda: data.generate_dataset(config, data_dir),
    ),
    (
      "pretrain_enet",
      lambda: (
        _finished(workdir, "enet", config.enet.epochs)
        and os.path.exists(train.encodings_path(workdir))
      ),
      lambda: train.pretrain_enet(config, workdir),
    ),
    (
      "pretrain_pnet",
      lambda: _finished(workdir, "pnet", config.pnet.epochs),
      lambda: train.pretrain_pnet(config, workdir),
    ),
  ]
  if any(c == "cnet" for _, c, _ in variants):
    stages.append(
      (
        "pretrain_cnet",
        lambda: _finished(workdir, "cnet", config.cnet.epochs),
        lambda: train.pretrain_cnet(config, workdir),
      )
    )
  stages.append(
    (
      "adapt_eval",
      lambda: os.path.exists(os.path.join(workdir, "results", "adapt_eval.json")),
      lambda: evaluation.adapt_eval(config, workdir),
    )
  )
  for method, collision, msl in variants:
    cfg = evaluation.with_meta(config, method, collision, msl)
    stage = meta_training.meta_stage_name(cfg)
    stages.append(
      (
        f"meta_train ({stage})",
        lambda cfg=cfg, stage=stage: _finished(workdir, stage, cfg.meta.epochs),
        lambda cfg=cfg: meta_training.meta_train(cfg, workdir),
      )
    )
  for name, done, run in stages:
    if done():
      log(f"[all] {name}: outputs exist, skipped")
      continue
    log(f"[all] {name} ...")
    run()
  results = os.path.join(workdir, "results", "results.json")
  if _newer_than_checkpoints(results, workdir):
    log(f"[all] evaluate: {results} is newer than every checkpoint, skipped")
    with open(results) as f:
      result = json.load(f)
  else:
    log("[all] evaluate ...")
    result = evaluation.evaluate(config, workdir)
  planners = os.path.join(workdir, "results", "planners.json")
  if _newer_than_checkpoints(planners, workdir):
    log(f"[all] benchmark_planners: {planners} is newer than every checkpoint, skipped")
  else:
    log("[all] benchmark_planners ...")
    planning.benchmark_planners(config, workdir)
  return result


def _newer_than_checkpoints(path: str, workdir: str) -> bool:
  if not os.path.exists(path):
    return False
  root = os.path.join(workdir, "checkpoints")
  stamps = (
    [os.path.getmtime(os.path.join(root, d)) for d in os.listdir(root)]
    if os.path.isdir(root)
    else []
  )
  return os.path.getmtime(path) > max(stamps, default=0.0)


def _loads(data, directory: str) -> bool:
  """True when the dataset in `directory` is complete (readable)."""
  try:
    data.load_dataset(directory, load_enet=False)
  except ValueError:
    return False
  return True
