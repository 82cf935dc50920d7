"""`--mode=all`: the whole study in order, skipping stages whose outputs already exist.

generate -> pretrain ENet -> pretrain PNet -> pretrain CNet (when a CNet
variant is asked for) -> adapt_eval -> meta_train of every variant in
`config.pipeline.meta_variants` -> evaluate (tables and figures) ->
benchmark_planners (MPNet's planner against OMPL's).

A stage counts as done when its final checkpoint is there; `evaluate` and
`benchmark_planners` when their results are newer than every checkpoint and
were computed with this config (`results.json` and `planners_meta.json` hold
it). An interrupted stage resumes from its last checkpoint. Each stage run
is logged with its wall time (`[all] <stage>: done in <s> s`).

A finished training stage is checked as a resumed one is
(`train.finished_stage`): one whose checkpoint was trained with another
config (beyond the fields that do not change it) is refused, naming the
fields, unless `--allow_config_change` is given, and then kept as trained.
A finished training stage that starts from one which trains in this run (an
upstream stage given more epochs, or deleted) is refused before anything
trains: its model would be kept, trained from the old one; it is not
retrained by itself.

On a Panda config (`config.robot == 'panda'`) the same stages run in joint
space, except what the Panda does not have yet (`PANDA_PENDING`: pretrain_cnet,
and so the CNet meta variants), which is skipped with a log line;
benchmark_planners runs OMPL's baselines on MotionBenchMaker.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable

import ml_collections
from absl import logging

from mpnet_jax.experiment import builders, layout, variants
from mpnet_jax.stages import benchmark_planners, evaluate, meta_train, train

# The stages a Panda config skips: CNet's pre-training samples the point worlds' free
# space, and with it the CNet meta variants.
PANDA_PENDING = ("pretrain_cnet",)
PANDA_PENDING_REASON = "not yet available for the Panda (config.robot = 'panda')"


def _same_config(meta_path, config, log, stage="adapt_eval") -> bool:
  """Whether the JSON file `meta_path` holds `config` (its `"config"`; none: False)."""
  changes = layout.results_config_changes(meta_path, config, ignore=layout.RESULT_NEUTRAL_FIELDS)
  if changes is None:
    log(f"[all] {stage}: {meta_path} holds no config; rerun")
    return False
  if changes:
    log(f"[all] {stage}: the config changed since {meta_path} ({'; '.join(changes)}); rerun")
    return False
  return True


def _up_to_date(path, meta_path, config, workdir, log, stage) -> bool:
  """Whether `path` is newer than every checkpoint and its saved config is `config`'s.

  The config is read from the JSON file `meta_path` (its `"config"`); a file
  without one counts as stale.
  """
  if not layout.newer_than_checkpoints(path, workdir):
    return False
  if not _same_config(meta_path, config, log, stage):
    return False
  log(f"[all] {stage}: {path} is newer than every checkpoint and has this config, skipped")
  return True


def check_dependencies(workdir: str, training: list[tuple[str, str, int, tuple[str, ...]]]) -> None:
  """Refuses a finished training stage that starts from one which will train in this run.

  Args:
    workdir: The experiment directory.
    training: `(stage name, checkpoint stage, epochs, the checkpoint stages it
      starts from)` of each training stage `run_all` runs, in order.

  Raises:
    ValueError: naming both stages and the checkpoint to delete, when a
      stage is finished and one it starts from has fewer epochs than its
      config asks for (or none): `--mode=all` would train that one and keep
      the finished stage's model, made from the old one.
  """
  latest = {stage: layout.latest_step(workdir, stage) for _, stage, _, _ in training}
  names = {stage: name for name, stage, _, _ in training}
  pending = {
    stage: epochs
    for _, stage, epochs, _ in training
    if latest[stage] is None or latest[stage] < epochs
  }
  for name, stage, _, starts_from in training:
    moved = [s for s in starts_from if s in pending]
    if stage in pending or not moved:
      continue
    upstream = moved[0]
    at = "no checkpoint" if latest[upstream] is None else f"checkpoint at epoch {latest[upstream]}"
    folder = layout.checkpoint_dir(workdir, stage)
    raise ValueError(
      f"[all] {name}: its checkpoint in {folder!r} is finished, but it starts from "
      f"{names[upstream]}'s model, which trains in this run ({at} of {pending[upstream]} "
      "epochs), so its finished model, made from the old one, would be kept. Delete "
      f"{folder!r} to train {name} again from the new one, or use a new --workdir."
    )


def run_all(
  config: ml_collections.ConfigDict,
  workdir: str,
  *,
  log: Callable[[str], None] = logging.info,
):
  """Runs every stage of the study in `workdir`; returns `evaluate`'s result.

  On a Panda config the `PANDA_PENDING` stages (and CNet variants) are
  logged as skipped.
  """
  from mpnet_jax import data

  panda = builders.is_panda(config)
  meta_variants = [variants.MetaVariant.parse(v) for v in config.pipeline.meta_variants]
  done = lambda stage, epochs, cfg=config: train.finished_stage(cfg, workdir, stage, epochs)
  # (stage name, checkpoint stage, epochs, the checkpoint stages it starts from).
  training = [
    ("pretrain_enet", "enet", config.enet.epochs, ()),
    ("pretrain_pnet", "pnet", config.pnet.epochs, ("enet",)),
  ]
  stages: list[tuple[str, Callable[[], bool], Callable[[], object]]] = [
    (
      "generate",
      lambda: layout.dataset_complete(workdir),
      lambda: data.generate_dataset(config, layout.dataset_dir(workdir)),
    ),
    (
      "pretrain_enet",
      lambda: done("enet", config.enet.epochs) and os.path.exists(layout.encodings_path(workdir)),
      lambda: train.pretrain_enet(config, workdir),
    ),
    (
      "pretrain_pnet",
      lambda: done("pnet", config.pnet.epochs),
      lambda: train.pretrain_pnet(config, workdir),
    ),
  ]
  if any(v.collision == "cnet" for v in meta_variants) and not panda:
    training.append(("pretrain_cnet", "cnet", config.cnet.epochs, ("enet",)))
    stages.append(
      (
        "pretrain_cnet",
        lambda: done("cnet", config.cnet.epochs),
        lambda: train.pretrain_cnet(config, workdir),
      )
    )
  if panda:
    # CNet is pre-trained on the point worlds' free-space lines only.
    for v in meta_variants:
      if v.collision == "cnet":
        log(f"[all] meta_train ({v.stage_name}): {PANDA_PENDING_REASON}, skipped")
    meta_variants = [v for v in meta_variants if v.collision != "cnet"]
  stages.append(
    (
      "adapt_eval",
      # Newer than the ENet and PNet it measured (meta-training comes after it).
      lambda: (
        layout.newer_than_checkpoints(
          layout.results_path(workdir, "adapt_eval.json"), workdir, stages=("enet", "pnet")
        )
        and _same_config(layout.results_path(workdir, "adapt_eval_meta.json"), config, log)
      ),
      lambda: evaluate.adapt_eval(config, workdir),
    )
  )
  for variant in meta_variants:
    cfg = variant.configure(config)
    starts_from = ("enet", "pnet") + (("cnet",) if variant.collision == "cnet" else ())
    training.append(
      (f"meta_train ({variant.stage_name})", variant.stage_name, cfg.meta.epochs, starts_from)
    )
    stages.append(
      (
        f"meta_train ({variant.stage_name})",
        lambda cfg=cfg, stage=variant.stage_name: done(stage, cfg.meta.epochs, cfg),
        lambda cfg=cfg: meta_train.meta_train(cfg, workdir),
      )
    )
  check_dependencies(workdir, training)
  for name, finished, run in stages:
    if finished():
      log(f"[all] {name}: outputs exist, skipped")
      continue
    log(f"[all] {name} ...")
    t0 = time.perf_counter()
    run()
    log(f"[all] {name}: done in {time.perf_counter() - t0:.1f} s")
  if panda:
    for name in PANDA_PENDING:
      log(f"[all] {name}: {PANDA_PENDING_REASON}, skipped")
  results = layout.results_path(workdir, "results.json")
  if _up_to_date(results, results, config, workdir, log, "evaluate"):
    with open(results) as f:
      result = json.load(f)
  else:
    log("[all] evaluate ...")
    t0 = time.perf_counter()
    result = evaluate.evaluate(config, workdir)
    log(f"[all] evaluate: done in {time.perf_counter() - t0:.1f} s")
  planners = layout.results_path(workdir, "planners.json")
  planners_meta = layout.results_path(workdir, "planners_meta.json")
  if not _up_to_date(planners, planners_meta, config, workdir, log, "benchmark_planners"):
    log("[all] benchmark_planners ...")
    t0 = time.perf_counter()
    benchmark_planners.benchmark_planners(config, workdir)
    log(f"[all] benchmark_planners: done in {time.perf_counter() - t0:.1f} s")
  return result
