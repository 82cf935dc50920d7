"""Evaluation loops: roll out, resample, measure, and tabulate.

`adapt_eval(config, workdir)` is the seed's section 4.2 protocol: for every
test environment (seen and unseen separately), PNet is refined on the test
start/goal pairs with A steps of the unsupervised loss, rolled out, and
measured against the expert paths. The per-environment work is one jitted
function; the Python loop is over environments (with a progress bar) only.

Outputs (`<workdir>/results/`): `adapt_eval.json` (a list of records
`{method, rho, adapt_steps, split, path_length, l2, collision_rate_gamma0,
exact_collision_rate, reached_rate, ...}`), `adapt_eval.csv` and
`adapt_eval.md` (tables laid out like the seed's tables 4.1-4.4).
"""

from __future__ import annotations

import csv
import functools
import json
import os
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from tqdm.auto import tqdm

from mpnet_jax import adaptation, meta_training, metrics, splines, train

Params = Any

# Metrics shown in tables, with their headings.
TABLE_METRICS = (
  ("path_length", "Path length"),
  ("l2", "L2 to expert"),
  ("collision_rate_gamma0", "Collision rate (gamma = 0)"),
  ("exact_collision_rate", "Exact box collision rate"),
  ("reached_rate", "Goal reached rate"),
)


def rollout_spec(
  config: ml_collections.ConfigDict, *, remat: bool = False
) -> adaptation.RolloutSpec:
  """The `RolloutSpec` of `config.rollout`."""
  r = config.rollout
  return adaptation.RolloutSpec(
    num_steps=r.num_steps,
    goal_tolerance=r.goal_tolerance,
    num_points=r.num_points,
    order=r.order,
    remat=remat,
  )


def pnet_apply_fn(config: ml_collections.ConfigDict) -> Callable[[Params, jax.Array], jax.Array]:
  """`apply_fn(params, x)` of the configured PNet with dropout off."""
  pnet = train.build_pnet(config)
  return lambda params, x: pnet.apply({"params": params}, x)


def split_problems(ds, split, encodings: np.ndarray) -> dict[str, np.ndarray]:
  """Arrays of a split's planning problems, one row per environment.

  Returns a dict with `task` (a `PathTask` of `[E_s, ...]` arrays), `expert`
  `[E_s, P, W, D]`, `expert_mask` `[E_s, P, W]`, `path_mask` `[E_s, P]`,
  `epsilon` `[E_s]` and optional `box_centers` / `box_sizes`.
  """
  lengths = split.path_lengths
  w = split.paths.shape[2]
  goal_idx = np.clip(lengths - 1, 0, w - 1)
  starts = split.paths[:, :, 0]
  goals = np.take_along_axis(split.paths, goal_idx[:, :, None, None], axis=2)[:, :, 0]
  # Padded (absent) paths keep a valid two-point mask and are weighted out.
  expert_mask = np.arange(w)[None, None, :] < np.maximum(lengths, 2)[:, :, None]
  eps = np.array([float(metrics.point_cloud_epsilon(c)) for c in split.clouds], np.float32)
  task = adaptation.PathTask(
    encoding=jnp.asarray(encodings, jnp.float32),
    cloud=jnp.asarray(split.clouds, jnp.float32),
    starts=jnp.asarray(starts, jnp.float32),
    goals=jnp.asarray(goals, jnp.float32),
  )
  return {
    "task": task,
    "expert": split.paths,
    "expert_mask": expert_mask,
    "path_mask": split.mask,
    "epsilon": eps,
    "box_centers": split.box_centers,
    "box_sizes": split.box_sizes,
  }


AdaptFn = Callable[..., tuple[Params, jax.Array, jax.Array]]


def adapted_pnet_fn(
  apply_fn: Callable[[Params, jax.Array], jax.Array],
  spec: adaptation.RolloutSpec,
  config: ml_collections.ConfigDict,
) -> AdaptFn:
  """`(params, task, rho, steps) -> (pnet_params, loss_before, loss_after)` of Adapted PNet.

  With `steps = 0` the parameters are used as they are (plain PNet).
  """
  inner_tx = adaptation.inner_optimizer(config.adapt.alpha, config.adapt.clipnorm)
  temperature = config.adapt.temperature or None

  def adapt_fn(params, task, rho, steps):
    if steps == 0:
      loss_fn = adaptation.make_adapt_loss(apply_fn, spec, rho=rho, temperature=temperature)
      before = loss_fn(params, task)
      return params, before, before
    result = adaptation.adapt(
      params,
      task,
      task.starts,
      task.goals,
      steps=steps,
      rho=rho,
      inner_tx=inner_tx,
      apply_fn=apply_fn,
      spec=spec,
      temperature=temperature,
    )
    return result.params, result.losses[0], result.losses[-1]

  return adapt_fn


def meta_learned_fn(problem: meta_training.MetaProblem) -> AdaptFn:
  """The `AdaptFn` of a meta-learned model: its own `L_adapt` and inner optimiser.

  `rho` is ignored: the method's problem fixes its collision term.
  """

  def adapt_fn(meta_params, task, rho, steps):
    del rho
    theta, _, loss_params = problem.split(meta_params)
    extra = () if loss_params is None else (loss_params,)
    loss = lambda p: problem.adapt_loss(p, task, *extra)
    if steps == 0:
      before = loss(theta)
      return theta, before, before
    adapted, losses = meta_training.meta_adapt(problem, meta_params, task, steps=steps)
    return adapted, losses[0], loss(adapted)

  return adapt_fn


def make_env_evaluator(
  apply_fn: Callable[[Params, jax.Array], jax.Array],
  spec: adaptation.RolloutSpec,
  config: ml_collections.ConfigDict,
  adapt_fn: AdaptFn | None = None,
):
  """A jitted `(params, task, rho, expert, expert_mask, eps, centers, sizes, *, steps)`.

  Adapts with `adapt_fn` (default: Adapted PNet), rolls out and measures one
  environment. Returns `(PathMetrics, loss_before, loss_after, resampled)`,
  with `resampled [P, num_points_l2, D]` the predicted paths.
  """
  adapt_fn = adapt_fn or adapted_pnet_fn(apply_fn, spec, config)

  @functools.partial(jax.jit, static_argnames=("steps",))
  def run(params, task, rho, expert, expert_mask, eps, centers, sizes, *, steps):
    pnet_params, before, after = adapt_fn(params, task, rho, steps)
    out = adaptation.rollout_batch(apply_fn, pnet_params, task, spec)
    measured = metrics.evaluate_paths(
      out.points,
      out.mask,
      out.reached,
      expert,
      expert_mask,
      task.cloud,
      eps,
      centers,
      sizes,
      num_points_l2=config.eval.num_points_l2,
      num_points_collision=config.eval.num_points_collision,
      order=spec.order,
    )
    resampled = adaptation.resample_rollouts(out, config.eval.num_points_l2, spec.order)
    return measured, before, after, resampled

  return run


def summarize(
  per_path: Sequence[metrics.PathMetrics],
  path_masks: Sequence[np.ndarray],
  gammas: Iterable[float],
) -> dict[str, Any]:
  """Means over the real paths of several environments, and rates at each gamma."""
  keep = np.concatenate([np.asarray(m, bool) for m in path_masks])
  cat = lambda field: np.concatenate([np.asarray(getattr(m, field)) for m in per_path])[keep]
  frac = cat("collision_fraction")
  row = {
    "path_length": float(np.mean(cat("path_length"))),
    "l2": float(np.mean(cat("l2"))),
    "collision_rate_gamma0": float(np.mean(frac > 0.0)),
    "exact_collision_rate": float(np.mean(cat("exact_collision"))),
    "reached_rate": float(np.mean(cat("reached"))),
    "collision_percentage": float(np.mean(frac)),
    "num_paths": int(keep.sum()),
  }
  row["collision_rate_by_gamma"] = {f"{g:g}": float(np.mean(frac > g)) for g in gammas}
  return row


def method_label(method: str, adapt_steps: int) -> str:
  """Table row label, e.g. 'PNet' or 'PNet w/ 5 adapt steps'."""
  if method == "PNet" or adapt_steps == 0:
    return method
  return f"{method} w/ {adapt_steps} adapt steps"


def markdown_tables(records: Sequence[dict[str, Any]], metric_names=TABLE_METRICS) -> str:
  """Markdown tables: rows are methods, columns rho x split (the seed's layout)."""
  rhos = sorted({r["rho"] for r in records if r.get("rho") is not None})
  splits = [s for s in ("seen", "unseen") if any(r["split"] == s for r in records)]
  rows = []
  for r in records:
    label = method_label(r["method"], r["adapt_steps"])
    if label not in rows:
      rows.append(label)
  index = {(method_label(r["method"], r["adapt_steps"]), r["rho"], r["split"]): r for r in records}
  out = []
  for key, title in metric_names:
    header = ["Method"] + [f"rho={rho:g} {s}" for rho in rhos for s in splits]
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for label in rows:
      cells = []
      for rho in rhos:
        for s in splits:
          rec = index.get((label, rho, s))
          cells.append("" if rec is None else f"{rec[key]:.3f}")
      lines.append("| " + " | ".join([label] + cells) + " |")
    out.append("\n".join(lines))
  return "\n\n".join(out) + "\n"


def summary_table(records: Sequence[dict[str, Any]], rho: float, metric_names=TABLE_METRICS) -> str:
  """One Markdown table at one `rho`: a row per method and split, a column per metric.

  The compact view of `markdown_tables` at one column; `evaluate` uses
  `config.meta.rho`, where the meta-learned models are adapted (PNet and
  Adapted PNet appear when that rho is also in `config.adapt.rhos`).
  """
  at_rho = [r for r in records if r.get("rho") is not None and np.isclose(r["rho"], rho)]
  if not at_rho:
    have = sorted({r["rho"] for r in records if r.get("rho") is not None})
    raise ValueError(f"No records at rho={rho:g}; have rho in {have}.")
  header = ["Method", "split"] + [title for _, title in metric_names]
  lines = [
    f"### Summary at rho = {rho:g}",
    "",
    "| " + " | ".join(header) + " |",
    "|" + "---|" * len(header),
  ]
  for split in ("seen", "unseen"):
    for r in at_rho:
      if r["split"] == split:
        cells = [f"{r[key]:.3f}" for key, _ in metric_names]
        label = method_label(r["method"], r["adapt_steps"])
        lines.append("| " + " | ".join([label, split] + cells) + " |")
  return "\n".join(lines) + "\n"


def write_results(
  workdir: str,
  name: str,
  records: list[dict[str, Any]],
  *,
  payload: Any = None,
  extra: dict | None = None,
  summary_rho: float | None = None,
) -> str:
  """Writes `<name>.json`, `.csv` and `.md` under `<workdir>/results`; returns the Markdown.

  The JSON holds `payload` when given, else the list of records; `extra`, when
  given, goes to `<name>_meta.json`. With `summary_rho`, the Markdown ends with
  `summary_table(records, summary_rho)`.
  """
  directory = os.path.join(workdir, "results")
  os.makedirs(directory, exist_ok=True)
  body = records if payload is None else payload
  atomic_text(os.path.join(directory, f"{name}.json"), json.dumps(body, indent=2))
  if extra is not None:
    atomic_text(os.path.join(directory, f"{name}_meta.json"), json.dumps(extra, indent=2))
  flat_keys = [k for k in records[0] if not isinstance(records[0][k], dict)]
  gamma_keys = list(records[0].get("collision_rate_by_gamma", {}))
  tmp = os.path.join(directory, f"{name}.csv.tmp")
  with open(tmp, "w", newline="") as f:
    writer = csv.writer(f)
    writer.writerow(flat_keys + [f"collision_rate_gamma_{g}" for g in gamma_keys])
    for r in records:
      by_gamma = r.get("collision_rate_by_gamma", {})
      writer.writerow([r[k] for k in flat_keys] + [by_gamma.get(g) for g in gamma_keys])
  os.replace(tmp, os.path.join(directory, f"{name}.csv"))
  md = markdown_tables(records)
  if summary_rho is not None:
    md += "\n" + summary_table(records, summary_rho)
  atomic_text(os.path.join(directory, f"{name}.md"), md)
  return md


def atomic_text(path: str, text: str) -> None:
  """Writes `text` to `path` through a temporary file and a rename (never half-written)."""
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    f.write(text)
  os.replace(tmp, path)


def _env_boxes(problems: dict[str, Any], e: int) -> tuple[Any, Any]:
  """`(box_centers [K, D], box_sizes [K, D])` of environment `e`, or `(None, None)`."""
  if problems["box_centers"] is None:
    return None, None
  return problems["box_centers"][e], problems["box_sizes"][e]


def evaluate_method(
  run,
  params: Params,
  problems: dict[str, Any],
  *,
  rho: float,
  steps: int,
  desc: str,
  progress: bool = True,
) -> tuple[list[metrics.PathMetrics], np.ndarray, np.ndarray, np.ndarray]:
  """Runs the jitted evaluator on every environment of a split.

  Returns:
    `(per-environment PathMetrics, L_adapt before [E], after [E], resampled
    predicted paths of the first environment [P, N, D])`.
  """
  task = problems["task"]
  per_path, before, after, first_paths = [], [], [], None
  num_envs = task.cloud.shape[0]
  for e in tqdm(range(num_envs), desc=desc, disable=not progress, leave=False, unit="env"):
    env_task = jax.tree_util.tree_map(lambda a, e=e: a[e], task)
    boxes = _env_boxes(problems, e)
    m, b, a, paths = run(
      params,
      env_task,
      jnp.float32(rho),
      problems["expert"][e],
      problems["expert_mask"][e],
      problems["epsilon"][e],
      *boxes,
      steps=steps,
    )
    per_path.append(jax.device_get(m))
    before.append(float(b))
    after.append(float(a))
    if first_paths is None:
      first_paths = np.asarray(paths)
  return per_path, np.array(before), np.array(after), first_paths


def iter_test_splits(ds, workdir: str):
  """Yields `(group, split, problems)` for the seen and (when present) unseen test paths."""
  for group in ("seen", "unseen"):
    if group == "unseen" and not len(ds.unseen_envs):
      continue
    split = ds.split("test", group)
    yield group, split, split_problems(ds, split, train.load_encodings(workdir, split.env_ids))


def pnet_rows(run, params, problems, config, *, group: str, progress: bool = True):
  """PNet (A = 0) and Adapted PNet rows for every rho x A of `config.adapt`.

  Returns:
    `(records, first)` where `first[(rho, A)]` holds the resampled predicted
    paths of the split's first environment.
  """
  rows, first = [], {}
  for rho in config.adapt.rhos:
    for steps in (0, *config.adapt.steps):
      per_path, before, after, first[float(rho), steps] = evaluate_method(
        run,
        params,
        problems,
        rho=rho,
        steps=steps,
        desc=f"{group} rho={rho:g} A={steps}",
        progress=progress,
      )
      name = "PNet" if steps == 0 else "Adapted PNet"
      rows.append(_method_row(name, rho, steps, group, per_path, problems, config, before, after))
  return rows, first


def _pretrained_pnet(config: ml_collections.ConfigDict, workdir: str):
  """`(dataset, PNet params, apply_fn, rollout spec, PNet/Adapted PNet evaluator)` of a workdir."""
  ds = train.load_workdir_dataset(config, workdir)
  params = train.restore_params(workdir, "pnet", train.pnet_template(config))
  apply_fn = pnet_apply_fn(config)
  spec = rollout_spec(config)
  return ds, params, apply_fn, spec, make_env_evaluator(apply_fn, spec, config)


def adapt_eval(
  config: ml_collections.ConfigDict, workdir: str, *, progress: bool = True
) -> list[dict[str, Any]]:
  """Evaluates PNet and Adapted PNet on the test paths; writes `results/adapt_eval.*`.

  For every rho in `config.adapt.rhos` and A in `{0} + config.adapt.steps`
  (A = 0 is plain PNet) and each of the seen and unseen test splits, adapts
  on each environment's test start/goal pairs, rolls out, and records the
  mean metrics. Also records the mean `L_adapt` before and after adaptation
  and the fraction of environments where adaptation lowered it.

  Returns:
    The list of records written to `adapt_eval.json`.
  """
  ds, params, apply_fn, spec, run = _pretrained_pnet(config, workdir)
  records = []
  for group, _, problems in iter_test_splits(ds, workdir):
    records += pnet_rows(run, params, problems, config, group=group, progress=progress)[0]
  md = write_results(workdir, "adapt_eval", records, extra={"config": config.to_dict()})
  if progress:
    print(md)
  return records


# ---------------------------------------------------------------------------
# `--mode=evaluate`: every available model of a workdir, tables and figures.

META_LABELS = {"maml": "MAML", "fomaml": "FOMAML", "reptile": "Reptile", "metasgd": "Meta-SGD"}


def meta_variants(workdir: str) -> list[tuple[str, str, bool]]:
  """`(method, collision, msl)` of every meta-training checkpoint in `workdir`."""
  root = os.path.join(workdir, "checkpoints")
  found = []
  for name in sorted(os.listdir(root)) if os.path.isdir(root) else []:
    if not name.startswith("meta_"):
      continue
    parts = name[len("meta_") :].split("_")
    msl = parts[-1] == "msl"
    parts = parts[:-1] if msl else parts
    method, collision = parts[0], (parts[1] if len(parts) > 1 else "analytic")
    if method in meta_training.META_METHODS and collision in meta_training.META_COLLISIONS:
      found.append((method, collision, msl))
  return found


def meta_label(method: str, collision: str, msl: bool) -> str:
  """Row label of a meta-learned model, e.g. 'FOMAML', 'FOMAML + RNet', 'MAML + MSL'."""
  label = META_LABELS[method]
  if collision != "analytic":
    label += " + " + collision.upper().replace("NET", "Net")
  return label + (" + MSL" if msl else "")


def with_meta(config: ml_collections.ConfigDict, method: str, collision: str, msl: bool):
  """A copy of `config` whose `meta` names one variant."""
  cfg = ml_collections.ConfigDict(config.to_dict())
  cfg.meta.method, cfg.meta.collision, cfg.meta.msl = method, collision, msl
  return cfg


def expert_record(problems: dict[str, Any], config, *, split: str, label: str) -> dict[str, Any]:
  """The reference row: the expert paths themselves, measured like a prediction."""
  measure = jax.jit(
    functools.partial(
      metrics.evaluate_paths,
      num_points_l2=config.eval.num_points_l2,
      num_points_collision=config.eval.num_points_collision,
      order=config.rollout.order,
    )
  )
  per_path = []
  for e in range(problems["expert"].shape[0]):
    boxes = _env_boxes(problems, e)
    expert, mask = problems["expert"][e], problems["expert_mask"][e]
    m = measure(
      expert,
      mask,
      np.ones(expert.shape[0], bool),
      expert,
      mask,
      problems["task"].cloud[e],
      problems["epsilon"][e],
      *boxes,
    )
    per_path.append(jax.device_get(m))
  row = summarize(per_path, list(problems["path_mask"]), config.eval.gammas)
  return {"method": label, "rho": None, "adapt_steps": 0, "split": split, **row}


def _records_for_rhos(row: dict[str, Any], rhos) -> list[dict[str, Any]]:
  return [dict(row, rho=float(rho)) for rho in rhos]


def evaluate(
  config: ml_collections.ConfigDict, workdir: str, *, progress: bool = True
) -> dict[str, Any]:
  """Evaluates every available model of `workdir` on the seen and unseen test paths.

  Rows: the expert paths (reference), PNet, Adapted PNet (each rho in
  `config.adapt.rhos`, each A in `config.adapt.steps`) and every meta-learned
  model found under `checkpoints/meta_*` (adapted with its own `L_adapt`,
  `config.meta.inner_steps` steps, in the column `rho = config.meta.rho`).
  Writes `results/results.{json,csv,md}` (`results.json` holds the config and
  every record) and the figures under `figures/` (PNG and PDF).

  Returns:
    `{"config": ..., "records": [...], "figures": [paths]}`.
  """
  ds, pnet_params, apply_fn, spec, pnet_run = _pretrained_pnet(config, workdir)
  models = []
  for method, collision, msl in meta_variants(workdir):
    cfg = with_meta(config, method, collision, msl)
    problem = meta_training.make_meta_problem(cfg, remat=False)
    run = make_env_evaluator(apply_fn, spec, config, meta_learned_fn(problem))
    models.append(
      (meta_label(method, collision, msl), meta_training.restore_meta_params(cfg, workdir), run)
    )
  rhos = [float(r) for r in config.adapt.rhos]
  meta_rho, meta_steps = float(config.meta.rho), int(config.meta.inner_steps)
  max_steps = max(config.adapt.steps)
  expert_label = f"Expert ({ds.config.get('data', {}).get('expert', 'dataset')})"
  records, examples = [], {}
  for group, split, problems in iter_test_splits(ds, workdir):
    rows = _records_for_rhos(expert_record(problems, config, split=group, label=expert_label), rhos)
    paths = {"expert": _resampled_experts(problems, config)}
    pnet, firsts = pnet_rows(
      pnet_run, pnet_params, problems, config, group=group, progress=progress
    )
    rows += pnet
    for steps in (0, max_steps):
      if (meta_rho, steps) in firsts:
        paths[method_label("PNet" if steps == 0 else "Adapted PNet", steps)] = firsts[
          meta_rho, steps
        ]
    for label, params, run in models:
      per_path, before, after, first = evaluate_method(
        run,
        params,
        problems,
        rho=meta_rho,
        steps=meta_steps,
        desc=f"{group} {label}",
        progress=progress,
      )
      rows.append(
        _method_row(label, meta_rho, meta_steps, group, per_path, problems, config, before, after)
      )
      paths[method_label(label, meta_steps)] = first
    records += rows
    examples[group] = (split, problems, paths)
  result = {"config": config.to_dict(), "records": records}
  md = write_results(workdir, "results", records, payload=result, summary_rho=meta_rho)
  result["figures"] = write_figures(config, workdir, records, examples, models, ds.bounds)
  if progress:
    print(md)
    print("Figures:\n  " + "\n  ".join(result["figures"]))
  return result


def _method_row(label, rho, steps, group, per_path, problems, config, before, after):
  return {
    "method": label,
    "rho": float(rho),
    "adapt_steps": int(steps),
    "split": group,
    **summarize(per_path, list(problems["path_mask"]), config.eval.gammas),
    "adapt_loss_before": float(np.mean(before)),
    "adapt_loss_after": float(np.mean(after)),
    "adapt_improved_env_fraction": float(np.mean(after < before)) if steps else 0.0,
  }


def _resampled_experts(problems, config) -> np.ndarray:
  fn = jax.vmap(
    lambda p, m: splines.resample_path(p, config.eval.num_points_l2, m, config.rollout.order)
  )
  return np.asarray(fn(problems["expert"][0], problems["expert_mask"][0]))


def write_figures(config, workdir: str, records, examples, models, bounds) -> list[str]:
  """The study's figures from `evaluate`'s records and example paths."""
  from mpnet_jax import figures

  out = os.path.join(workdir, "figures")
  written = []
  rho = float(config.meta.rho)
  keep = lambda r: (
    r["rho"] == rho
    and (r["method"] != "Adapted PNet" or r["adapt_steps"] == max(config.adapt.steps))
  )
  for group in examples:
    fig = figures.collision_vs_gamma([r for r in records if keep(r)], split=group, rho=rho)
    written += figures.save(fig, os.path.join(out, f"collision_vs_gamma_{group}"))
  logs = {label: train.read_log(workdir, stage) for label, stage in _meta_logs(workdir)}
  variants = meta_variants(workdir)
  panels = [
    # The seed's Figure 4.2 (meta-learning methods, analytic collision term) ...
    ("meta-learning methods", [meta_label(m, c, s) for m, c, s in variants if c == "analytic"]),
    # ... and 4.9 (FOMAML with the fixed-rho analytic term, RNet and CNet).
    (
      "FOMAML: fixed rho, RNet, CNet",
      [meta_label(m, c, s) for m, c, s in variants if m == "fomaml" and not s],
    ),
  ]
  shown = {label for _, labels in panels for label in labels}
  panels.append(("other variants", [lb for lb in logs if lb not in shown]))
  if logs:
    for group in examples:
      fig = figures.learning_curves(
        logs,
        key=f"val_{group}_loss",
        ylabel="validation L_meta",
        title=f"{group} environments",
        panels=panels,
      )
      written += figures.save(fig, os.path.join(out, f"learning_curves_{group}"))
  for group, (split, _, paths) in examples.items():
    n = min(4, paths["expert"].shape[0])
    fig = figures.example_paths(
      {k: v[:n] for k, v in paths.items()},
      box_centers=None if split.box_centers is None else split.box_centers[0],
      box_sizes=None if split.box_sizes is None else split.box_sizes[0],
      bounds=np.asarray(bounds),
      cloud=split.clouds[0],
      title=f"{group} environment {int(split.env_ids[0])}",
    )
    written += figures.save(fig, os.path.join(out, f"example_paths_{group}"))
  split, problems, _ = examples["seen"]
  written += _heatmaps(config, workdir, split, problems, models, out, bounds)
  return written


def _meta_logs(workdir: str) -> list[tuple[str, str]]:
  return [
    (
      meta_label(m, c, s),
      f"meta_{m}" + ("" if c == "analytic" else f"_{c}") + ("_msl" if s else ""),
    )
    for m, c, s in meta_variants(workdir)
  ]


def _heatmaps(config, workdir, split, problems, models, out, bounds) -> list[str]:
  """Analytic collision term, and CNet before/after meta-learning, over the workspace."""
  from mpnet_jax import figures, losses

  xs, ys, grid = figures.workspace_grid(np.asarray(bounds), 80)
  cloud = problems["task"].cloud[0]
  boxes = dict(
    box_centers=None if split.box_centers is None else split.box_centers[0],
    box_sizes=None if split.box_sizes is None else split.box_sizes[0],
  )
  written = []
  analytic = jax.nn.sigmoid(-losses.nearest_distance(grid, cloud))
  fig = figures.collision_heatmap(
    np.asarray(analytic), xs, ys, title="sigmoid(-min distance)", **boxes
  )
  written += figures.save(fig, os.path.join(out, "heatmap_analytic"))
  cnet_stage = os.path.join(workdir, "checkpoints", "cnet")
  if os.path.isdir(cnet_stage) and any(p.isdigit() for p in os.listdir(cnet_stage)):
    net = train.build_cnet(config)
    encoding, goal = problems["task"].encoding[0], problems["task"].goals[0, 0]
    value = jax.jit(lambda p: net.apply({"params": p}, encoding, grid, goal))
    before = train.restore_params(workdir, "cnet", train.cnet_template(config))
    fig = figures.collision_heatmap(
      np.asarray(value(before)), xs, ys, title="CNet (pre-trained)", **boxes
    )
    written += figures.save(fig, os.path.join(out, "heatmap_cnet_pretrained"))
    for label, params, _ in models:
      if "cnet" in params:
        fig = figures.collision_heatmap(
          np.asarray(value(params["cnet"])), xs, ys, title=f"CNet after {label}", **boxes
        )
        written += figures.save(fig, os.path.join(out, "heatmap_cnet_meta"))
  return written
