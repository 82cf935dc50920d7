"""Evaluation: adapt, roll out, resample and measure each model on the test paths.

`adapt_eval(config, workdir)` is the seed's section 4.2 protocol: for every
test environment (seen and unseen separately), PNet is refined on the test
start/goal pairs with A steps of the unsupervised loss, rolled out, and
measured against the expert paths. `evaluate(config, workdir)` adds the expert
paths and every meta-learned model of the workdir. Every model adapts through
`builders.adapt_to_task` (Adapted PNet is the analytic-collision meta problem). The
per-environment work is one jitted function; the Python loop is over
environments only. Tables and figures are written by `reporting`.

Outputs (`DIR/results/`): `adapt_eval.json` (a list of records `{method, rho,
adapt_steps, split, path_length, l2, collision_rate_gamma0,
exact_collision_rate, reached_rate, ...}`), `adapt_eval.csv` and
`adapt_eval.md` (tables laid out like the seed's tables 4.1-4.4), and
`results.{json,csv,md}` with the figures under `DIR/figures/`.
"""

from __future__ import annotations

import collections
import functools
import json
import os
from collections.abc import Callable, Iterable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from absl import logging

from mpnet_jax.core import adaptation, metrics, splines
from mpnet_jax.experiment import builders, layout, variants
from mpnet_jax.experiment.builders import MetaParams, MetaProblem
from mpnet_jax.experiment.tasks import SplitProblems
from mpnet_jax.runtime import watchdog
from mpnet_jax.runtime.progress import bar as progress_bar
from mpnet_jax.viz import reporting


class EvalModel(NamedTuple):
  """A meta-learned model to evaluate.

  Attributes:
    variant: its `MetaVariant`.
    params: its restored `MetaParams`.
    run: its jitted evaluator (`make_env_evaluator`).
  """

  variant: variants.MetaVariant
  params: MetaParams
  run: Callable[..., Any]


def make_env_evaluator(
  config: ml_collections.ConfigDict, problem_fn: Callable[[jax.Array], MetaProblem]
):
  """A jitted `(meta_params, task, rho, expert, expert_mask, eps, centers, sizes, *, steps)`.

  Adapts with `builders.adapt_to_task` on `problem_fn(rho)` (Adapted PNet:
  `lambda rho: builders.pnet_problem(config, rho)`; a meta-learned model
  ignores `rho`), rolls out and measures one environment. Returns
  `(PathMetrics, loss_before, loss_after, resampled)`, with `resampled [P,
  num_points_l2, D]` the predicted paths.
  """
  apply_fn = builders.pnet_apply_fn(config)
  spec = builders.rollout_spec(config)
  measure = path_measure(config)

  @functools.partial(jax.jit, static_argnames=("steps",))
  def run(meta_params, task, rho, expert, expert_mask, eps, centers, sizes, world=None, *, steps):
    pnet_params, before, after = builders.adapt_to_task(
      problem_fn(rho), meta_params, task, steps=steps
    )
    out = adaptation.rollout_batch(apply_fn, pnet_params, task, spec)
    measured = measure(
      out.points, out.mask, out.reached, expert, expert_mask, task.cloud, eps, centers, sizes, world
    )
    resampled = adaptation.resample_rollouts(
      out, config.eval.num_points_l2, spec.order, spec.merge_fraction
    )
    return measured, before, after, resampled

  return run


def path_measure(config: ml_collections.ConfigDict) -> Callable[..., metrics.PathMetrics]:
  """`metrics.evaluate_paths` with the config's sizes, robot and exact check.

  Returns `(points, mask, reached, expert, expert_mask, cloud, eps, centers,
  sizes, world) -> PathMetrics`. A point world's exact check is against the
  boxes (`centers`, `sizes`); a Panda config's against the environment's
  `world`, through the arm's spheres at `config.data.resolution`, and its
  collision fraction counts states whose body is within `eps` of the cloud.
  """
  robot = builders.world_robot(config) if builders.is_panda(config) else None
  resolution = float(config.data.resolution) if robot is not None else None
  r = config.rollout

  def measure(points, mask, reached, expert, expert_mask, cloud, eps, centers, sizes, world):
    if robot is not None and world is None:
      raise ValueError("A Panda evaluation needs each environment's `world` for the exact check.")
    return metrics.evaluate_paths(
      points,
      mask,
      reached,
      expert,
      expert_mask,
      cloud,
      eps,
      None if robot is not None else centers,
      None if robot is not None else sizes,
      num_points_l2=config.eval.num_points_l2,
      num_points_collision=config.eval.num_points_collision,
      order=r.order,
      merge_fraction=r.merge_fraction,
      robot=robot,
      world=world,
      resolution=resolution,
    )

  return measure


# PNet's evaluators by config (JSON), most recent last: `adapt_eval` and `evaluate` in one
# process (`--mode=all`, a notebook) share one compiled program per shape and A.
_PNET_EVALUATORS: collections.OrderedDict[str, Callable[..., Any]] = collections.OrderedDict()


def pnet_evaluator(config: ml_collections.ConfigDict):
  """The evaluator of PNet and Adapted PNet (`rho` is traced: one compilation per A).

  The same config (by value) gets the same jitted function, so its
  compilations are reused.
  """
  key = config.to_json_best_effort(sort_keys=True)
  if key not in _PNET_EVALUATORS:
    frozen = config.copy_and_resolve_references()
    _PNET_EVALUATORS[key] = make_env_evaluator(
      frozen, lambda rho: builders.pnet_problem(frozen, rho)
    )
    while len(_PNET_EVALUATORS) > 4:
      _PNET_EVALUATORS.popitem(last=False)
  _PNET_EVALUATORS.move_to_end(key)
  return _PNET_EVALUATORS[key]


def summarize(
  per_path: Sequence[metrics.PathMetrics],
  path_masks: Sequence[np.ndarray],
  gammas: Iterable[float],
) -> dict[str, Any]:
  """Means over the real paths of several environments, and rates at each gamma."""
  keep = np.concatenate([np.asarray(m, bool) for m in path_masks])
  cat = lambda field: np.concatenate([np.asarray(getattr(m, field)) for m in per_path])[keep]
  frac = cat("collision_fraction")
  finite = cat("finite").astype(bool)
  # Non-finite paths count as colliding and not reached (see `PathMetrics`);
  # lengths and L2 are averaged over the finite ones, and the others counted.
  finite_mean = lambda x: float(np.mean(x[finite])) if finite.any() else float("nan")
  row = {
    "path_length": finite_mean(cat("path_length")),
    "path_length_resampled": finite_mean(cat("resampled_length")),
    "l2": finite_mean(cat("l2")),
    "collision_rate_gamma0": float(np.mean(frac > 0.0)),
    "exact_collision_rate": float(np.mean(cat("exact_collision"))),
    "reached_rate": float(np.mean(cat("reached"))),
    "collision_percentage": float(np.mean(frac)),
    "num_paths": int(keep.sum()),
    "non_finite_paths": int((~finite).sum()),
  }
  row["collision_rate_by_gamma"] = {f"{g:g}": float(np.mean(frac > g)) for g in gammas}
  return row


def collision_epsilon(config: ml_collections.ConfigDict, splits: Sequence[SplitProblems]):
  """The splits with the collision radius of `config.eval.epsilon`.

  'env': each cloud's own `metrics.point_cloud_epsilon` (as the splits hold
  it); 'dataset': one value, the mean of those over every environment of the
  splits (the seed quotes one epsilon per dataset); a number > 0: that value.

  Raises:
    ValueError: for any other value.
  """
  choice = config.eval.get("epsilon", "env")
  if choice == "env":
    return list(splits)
  if choice == "dataset":
    per_env = {}
    for s in splits:
      per_env.update(
        zip(np.asarray(s.env_ids).tolist(), np.asarray(s.epsilon).tolist(), strict=True)
      )
    value = float(np.mean(list(per_env.values())))
  elif isinstance(choice, (int, float)) and not isinstance(choice, bool) and choice > 0:
    value = float(choice)
  else:
    raise ValueError(
      f"config.eval.epsilon is {choice!r}; expected 'env', 'dataset' or a number > 0."
    )
  return [s._replace(epsilon=np.full_like(s.epsilon, value)) for s in splits]


def _test_splits(config, ds, workdir: str):
  """`workdir.test_splits` with `config.eval.epsilon` applied."""
  groups = list(layout.test_splits(ds, workdir))
  splits = collision_epsilon(config, [p for _, _, p in groups])
  return [(g, s, p) for (g, s, _), p in zip(groups, splits, strict=True)]


def evaluate_method(
  run,
  params: MetaParams,
  split: SplitProblems,
  *,
  rho: float,
  steps: int,
  desc: str,
  progress: bool = True,
  max_envs: int | None = None,
) -> tuple[list[metrics.PathMetrics], np.ndarray, np.ndarray, np.ndarray]:
  """Runs the jitted evaluator on every environment of a split (the first `max_envs`).

  Returns:
    `(per-environment PathMetrics, L_adapt before [E], after [E], resampled
    predicted paths of the first environment [P, N, D])`.
  """
  per_path, before, after, first_paths = [], [], [], None
  num = split.num_envs if max_envs is None else min(max_envs, split.num_envs)
  envs = progress_bar(range(num), desc=desc, disable=not progress, leave=False, unit="env")
  for e in envs:
    m, b, a, paths = run(
      params,
      split.env_task(e),
      jnp.float32(rho),
      split.expert[e],
      split.expert_mask[e],
      split.epsilon[e],
      *split.env_boxes(e),
      split.env_world(e),
      steps=steps,
    )
    per_path.append(jax.device_get(m))
    watchdog.kick(f"{desc}: environment {e + 1} of {split.num_envs}")
    before.append(float(b))
    after.append(float(a))
    if first_paths is None:
      first_paths = np.asarray(paths)
  return per_path, np.array(before), np.array(after), first_paths


def method_record(label, rho, steps, group, per_path, split: SplitProblems, config, before, after):
  """The record of one model at one rho and A on one split."""
  return {
    "method": label,
    "rho": float(rho),
    "adapt_steps": int(steps),
    "split": group,
    **summarize(per_path, list(split.path_mask), config.eval.gammas),
    "adapt_loss_before": float(np.mean(before)),
    "adapt_loss_after": float(np.mean(after)),
    "adapt_improved_env_fraction": float(np.mean(after < before)) if steps else 0.0,
  }


def pnet_records(run, params, split: SplitProblems, config, *, group: str, progress: bool = True):
  """PNet (A = 0) and Adapted PNet records for every rho x A of `config.adapt`.

  Returns:
    `(records, first)` where `first[(rho, A)]` holds the resampled predicted
    paths of the split's first environment.
  """
  rows, first = [], {}
  meta_params = MetaParams(pnet=params)
  for rho in config.adapt.rhos:
    for steps in (0, *config.adapt.steps):
      per_path, before, after, first[float(rho), steps] = evaluate_method(
        run,
        meta_params,
        split,
        rho=rho,
        steps=steps,
        desc=f"{group} rho={rho:g} A={steps}",
        progress=progress,
      )
      name = "PNet" if steps == 0 else "Adapted PNet"
      rows.append(method_record(name, rho, steps, group, per_path, split, config, before, after))
  return rows, first


def adapt_eval(
  config: ml_collections.ConfigDict, workdir: str, *, progress: bool = True
) -> list[dict[str, Any]]:
  """Evaluates PNet and Adapted PNet on the test paths; writes `results/adapt_eval.*`.

  For every rho in `config.adapt.rhos` and A in `{0} + config.adapt.steps`
  (A = 0 is plain PNet) and each of the seen and unseen test splits, adapts
  on each environment's test start/goal pairs, rolls out, and records the
  mean metrics. Also records the mean `L_adapt` before and after adaptation
  and the fraction of environments where adaptation lowered it.

  A stage that makes no progress for `config.watchdog_seconds` stops the
  process (`mpnet_jax.runtime.watchdog`).

  Returns:
    The list of records written to `adapt_eval.json`.
  """
  with watchdog.watch(config.get("watchdog_seconds", 0), "adapt_eval"):
    return _adapt_eval(config, workdir, progress=progress)


def _adapt_eval(config, workdir: str, *, progress: bool) -> list[dict[str, Any]]:
  ds = layout.workdir_dataset(config, workdir)
  params, run = layout.restore_pnet(config, workdir), pnet_evaluator(config)
  records = []
  for group, _, split in _test_splits(config, ds, workdir):
    records += pnet_records(run, params, split, config, group=group, progress=progress)[0]
  md = reporting.write_results(workdir, "adapt_eval", records, extra={"config": config.to_dict()})
  logging.info("adapt_eval:\n%s", md)
  return records


# Config fields that change `evaluate`'s results but not PNet's and Adapted PNet's records.
_PNET_NEUTRAL_FIELDS = ("meta.*", "cnet.*", "rnet.*", "planner.*")


def adapt_eval_records(config: ml_collections.ConfigDict, workdir: str) -> list[dict] | None:
  """`results/adapt_eval.json`'s records when `evaluate` may take its PNet rows from them.

  They are `pnet_records`' for `config` when the file is newer than the
  dataset's `dataset.json` and the ENet and PNet checkpoints, `adapt_eval_meta.json` holds
  `config` (up to fields that change no PNet or Adapted PNet record), and the
  records are PNet's and Adapted PNet's at every rho x A of `config.adapt` on
  each test split. Otherwise None (`evaluate` computes them).
  """
  path = layout.results_path(workdir, "adapt_eval.json")
  meta_path = layout.results_path(workdir, "adapt_eval_meta.json")
  if not layout.newer_than_checkpoints(path, workdir, stages=("enet", "pnet")):
    return None
  # `dataset.json` is written when a dataset is complete (the folder's own time moves
  # with any file made or removed in it).
  manifest = os.path.join(layout.dataset_dir(workdir), "dataset.json")
  if not os.path.exists(manifest) or os.path.getmtime(path) <= os.path.getmtime(manifest):
    return None
  # The config is written after the records: an older one is another run's.
  if not os.path.exists(meta_path) or os.path.getmtime(meta_path) < os.path.getmtime(path):
    return None
  changes = layout.results_config_changes(
    meta_path,
    config,
    ignore=layout.RESULT_NEUTRAL_FIELDS + _PNET_NEUTRAL_FIELDS,
  )
  if changes is None or changes:
    return None
  try:
    with open(path) as f:
      records = json.load(f)
    found = sorted((r["split"], float(r["rho"]), int(r["adapt_steps"])) for r in records)
  except (OSError, ValueError, TypeError, KeyError):
    return None
  groups = {r["split"] for r in records}
  steps = (0, *(int(a) for a in config.adapt.steps))
  wanted = sorted((g, float(rho), a) for g in groups for rho in config.adapt.rhos for a in steps)
  return records if found == wanted else None


def expert_record(split: SplitProblems, config, *, group: str, label: str) -> dict[str, Any]:
  """The reference row: the expert paths themselves, measured like a prediction."""
  measure = jax.jit(path_measure(config))
  per_path = []
  for e in range(split.expert.shape[0]):
    expert, mask = split.expert[e], split.expert_mask[e]
    m = measure(
      expert,
      mask,
      np.ones(expert.shape[0], bool),
      expert,
      mask,
      split.task.cloud[e],
      split.epsilon[e],
      *split.env_boxes(e),
      split.env_world(e),
    )
    per_path.append(jax.device_get(m))
  row = summarize(per_path, list(split.path_mask), config.eval.gammas)
  return {"method": label, "rho": None, "adapt_steps": 0, "split": group, **row}


def resampled_experts(split: SplitProblems, config) -> np.ndarray:
  """`[P, num_points_l2, D]` resampled expert paths of the split's first environment."""
  r = config.rollout
  fn = jax.vmap(
    lambda p, m: splines.resample_path(
      p, config.eval.num_points_l2, m, r.order, merge_fraction=r.merge_fraction
    )
  )
  return np.asarray(fn(split.expert[0], split.expert_mask[0]))


def adapts_as_pnet(config: ml_collections.ConfigDict, variant: variants.MetaVariant) -> bool:
  """Whether `variant`'s test-time adaptation is Adapted PNet's (`builders.pnet_problem`).

  MAML, FOMAML and Reptile with the analytic collision term adapt PNet alone,
  with the same clipped SGD and `L_adapt`, at their own rho; so they do when
  their soft-min temperature is `config.adapt.temperature` too. Meta-SGD
  (learned rates) and RNet / CNet (learned collision terms) do not.
  """
  return (
    variant.collision == "analytic"
    and variant.method != "metasgd"
    and float(variant.option("t")) == float(config.adapt.get("temperature", 0.0))
  )


def load_meta_models(config: ml_collections.ConfigDict, workdir: str) -> list[EvalModel]:
  """Every meta-learned model of `workdir`, restored, with its evaluator.

  A model that `adapts_as_pnet` shares PNet's evaluator (`pnet_evaluator`,
  rho traced): one compiled program per A for all of them and Adapted PNet.
  """
  out = []
  for variant in layout.meta_variants(workdir):
    if adapts_as_pnet(config, variant):
      run = pnet_evaluator(config)
    else:
      problem = builders.make_meta_problem(variant.configure(config), variant, remat=False)
      run = make_env_evaluator(config, lambda rho, problem=problem: problem)
    out.append(EvalModel(variant, layout.restore_meta_params(config, workdir, variant), run))
  return out


def evaluate(
  config: ml_collections.ConfigDict, workdir: str, *, progress: bool = True
) -> dict[str, Any]:
  """Evaluates every available model of `workdir` on the seen and unseen test paths.

  Rows: the expert paths (reference), PNet, Adapted PNet (each rho in
  `config.adapt.rhos`, each A in `config.adapt.steps`) and every meta-learned
  model found under `checkpoints/meta_*` (adapted with its own `L_adapt`,
  `config.meta.inner_steps` steps, in the column of the rho it was trained at;
  RNet and CNet models in `rho = config.meta.rho`'s).
  Writes `results/results.{json,csv,md}` (`results.json` holds the config and
  every record) and the figures under `figures/` (PNG and PDF). PNet's and
  Adapted PNet's rows are `results/adapt_eval.json`'s when `adapt_eval_records`
  finds them valid (`pnet_records_from` says which).

  A stage that makes no progress for `config.watchdog_seconds` stops the
  process (`mpnet_jax.runtime.watchdog`).

  Returns:
    `{"config": ..., "records": [...], "pnet_records_from": "computed" or
    "adapt_eval.json", "figures": [paths]}`.
  """
  with watchdog.watch(config.get("watchdog_seconds", 0), "evaluate"):
    return _evaluate(config, workdir, progress=progress)


def _evaluate(config, workdir: str, *, progress: bool) -> dict[str, Any]:
  ds = layout.workdir_dataset(config, workdir)
  pnet_params, pnet_run = layout.restore_pnet(config, workdir), pnet_evaluator(config)
  models = load_meta_models(config, workdir)
  rhos = [float(r) for r in config.adapt.rhos]
  meta_rho, meta_steps = float(config.meta.rho), int(config.meta.inner_steps)
  # A model trained at its own rho is adapted there and shown in that rho's column;
  # RNet and CNet models (no analytic weight) in `config.meta.rho`'s.
  model_rho = lambda m: meta_rho if m.variant.rho is None else float(m.variant.rho)
  max_steps = max(config.adapt.steps)
  expert_label = f"Expert ({ds.config.get('data', {}).get('expert', 'dataset')})"
  records, examples = [], {}
  # PNet's and Adapted PNet's rows are adapt_eval's, when it ran on this config and PNet.
  reused = adapt_eval_records(config, workdir)
  splits = _test_splits(config, ds, workdir)
  if reused is not None and {r["split"] for r in reused} != {g for g, _, _ in splits}:
    reused = None
  if reused is not None:
    logging.info("evaluate: PNet and Adapted PNet rows from results/adapt_eval.json")
  for group, split, problems_ in splits:
    expert = expert_record(problems_, config, group=group, label=expert_label)
    rows = [dict(expert, rho=rho) for rho in rhos]
    paths = {"expert": resampled_experts(problems_, config)}
    if reused is None:
      pnet, firsts = pnet_records(
        pnet_run, pnet_params, problems_, config, group=group, progress=progress
      )
    else:
      pnet = [r for r in reused if r["split"] == group]
      # The figures' paths: the first environment's, at the meta-training rho.
      firsts = {
        (meta_rho, steps): evaluate_method(
          pnet_run,
          MetaParams(pnet=pnet_params),
          problems_,
          rho=meta_rho,
          steps=steps,
          desc=f"{group} PNet A={steps} (figures)",
          progress=progress,
          max_envs=1,
        )[3]
        for steps in (0, max_steps)
        if meta_rho in rhos
      }
    rows += pnet
    for steps in (0, max_steps):
      if (meta_rho, steps) in firsts:
        name = "PNet" if steps == 0 else "Adapted PNet"
        paths[reporting.method_label(name, steps)] = firsts[meta_rho, steps]
    for model in models:
      label, rho = model.variant.label, model_rho(model)
      per_path, before, after, first = evaluate_method(
        model.run,
        model.params,
        problems_,
        rho=rho,
        steps=meta_steps,
        desc=f"{group} {label}",
        progress=progress,
      )
      rows.append(
        method_record(label, rho, meta_steps, group, per_path, problems_, config, before, after)
      )
      if rho == meta_rho:
        paths[reporting.method_label(label, meta_steps)] = first
    records += rows
    examples[group] = (split, problems_, paths)
  result = {
    "config": config.to_dict(),
    "records": records,
    "pnet_records_from": "computed" if reused is None else "adapt_eval.json",
  }
  md = reporting.write_results(workdir, "results", records, payload=result, summary_rho=meta_rho)
  trained = [(m.variant, m.params) for m in models]
  result["figures"] = reporting.write_evaluation_figures(
    config, workdir, records, examples, trained, ds.bounds
  )
  logging.info("evaluate:\n%s", md)
  return result
