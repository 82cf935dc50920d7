"""Reporting: the study's tables (Markdown, CSV, JSON) and figure files from its records.

Records are plain dicts, one per method, rho, adaptation steps and split (see
`evaluation`), or per planner, model and split (see `planning`). The
functions here format and write them; they measure nothing.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from mpnet_jax import worlds
from mpnet_jax.experiment import builders, layout
from mpnet_jax.viz import figures

# Metrics shown in tables, with their headings.
TABLE_METRICS = (
  ("path_length", "Path length"),  # Through the waypoints (the seed's eq. 4.1).
  ("path_length_resampled", "Path length (spline)"),
  ("l2", "L2 to expert"),
  ("collision_rate_gamma0", "Collision rate (gamma = 0)"),
  ("exact_collision_rate", "Exact box collision rate"),
  ("reached_rate", "Goal reached rate"),
)

PLANNER_COLUMNS = (
  ("success_rate", "success"),
  ("time_mean_s", "mean s"),
  ("time_median_s", "median s"),
  ("time_p95_s", "p95 s"),
  ("cost_ratio", "cost / expert"),
  ("cost_ratio_common", "cost / expert, queries all solved"),
  ("throughput_qps", "batched queries/s"),
)


# The evaluation splits in report order (`layout.test_splits`): seen environments, unseen
# ones of the training families, the held-out families' (a Panda study with
# `data.held_out_families`).
SPLITS = ("seen", "unseen", "held_out")


def method_label(method: str, adapt_steps: int) -> str:
  """Table row label, e.g. 'PNet' or 'PNet w/ 5 adapt steps'."""
  if method == "PNet" or adapt_steps == 0:
    return method
  return f"{method} w/ {adapt_steps} adapt steps"


def markdown_tables(records: Sequence[dict[str, Any]], metric_names=TABLE_METRICS) -> str:
  """Markdown tables: rows are methods, columns rho x split (the seed's layout)."""
  rhos = sorted({r["rho"] for r in records if r.get("rho") is not None})
  splits = [s for s in SPLITS if any(r["split"] == s for r in records)]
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
  for split in SPLITS:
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
  """Writes `<name>.json`, `.csv` and `.md` under `DIR/results`; returns the Markdown.

  The JSON holds `payload` when given, else the list of records; `extra`, when
  given, goes to `<name>_meta.json`. With `summary_rho`, the Markdown ends with
  `summary_table(records, summary_rho)`.
  """
  path = lambda suffix: layout.results_path(workdir, name + suffix)
  layout.write_json(path(".json"), records if payload is None else payload)
  if extra is not None:
    layout.write_json(path("_meta.json"), extra)
  flat_keys = [k for k in records[0] if not isinstance(records[0][k], dict)]
  gamma_keys = list(records[0].get("collision_rate_by_gamma", {}))
  tmp = path(".csv.tmp")
  with open(tmp, "w", newline="") as f:
    writer = csv.writer(f)
    writer.writerow(flat_keys + [f"collision_rate_gamma_{g}" for g in gamma_keys])
    for r in records:
      by_gamma = r.get("collision_rate_by_gamma", {})
      writer.writerow([r[k] for k in flat_keys] + [by_gamma.get(g) for g in gamma_keys])
  os.replace(tmp, path(".csv"))
  md = markdown_tables(records)
  if summary_rho is not None:
    md += "\n" + summary_table(records, summary_rho)
  layout.atomic_text(path(".md"), md)
  return md


def planners_table(records: Sequence[dict[str, Any]]) -> str:
  """Markdown: one row per planner, model and target, per split."""
  if any("family" in r for r in records):
    return family_table(records)
  header = ["planner", "model / target", "split", "queries"] + [t for _, t in PLANNER_COLUMNS]
  lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
  fmt = lambda v: "" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))
  for split in SPLITS:
    rows = [r for r in records if r["split"] == split]
    for r in rows:
      cells = [r["planner"], r["model"], split, str(r["num_queries"])]
      cells += [fmt(r.get(k)) for k, _ in PLANNER_COLUMNS]
      lines.append("| " + " | ".join(cells) + " |")
    if rows:
      cost = rows[0]["expert_cost_mean"]
      lines.append(
        f"| expert | dataset ({cost:.3f} mean cost) | {split} | {rows[0]['num_queries']} |"
        + " |" * len(PLANNER_COLUMNS)
      )
  return "\n".join(lines) + "\n"


FAMILY_COLUMNS = (
  ("success_rate", "success"),
  ("time_median_s", "median s"),
  ("time_mean_s", "mean s"),
  ("time_p95_s", "p95 s"),
  ("simplify_median_s", "simplify median s"),
  ("cost_mean", "cost"),
  ("state_checks_mean", "state checks"),
  ("motion_checks_mean", "motion checks"),
)


def family_table(records: Sequence[dict[str, Any]]) -> str:
  """Markdown: one row per planner and problem family (MotionBenchMaker's records)."""
  header = ["planner", "model", "family", "solved / valid"] + [t for _, t in FAMILY_COLUMNS]
  lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
  fmt = lambda v: "" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))
  for r in records:
    cells = [
      r["planner"],
      r["model"],
      r.get("family", ""),
      f"{r.get('num_solved')} / {r.get('num_valid')}",
    ]
    cells += [fmt(r.get(k)) for k, _ in FAMILY_COLUMNS]
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines) + "\n"


def write_planner_results(
  workdir: str,
  records: Sequence[dict[str, Any]],
  curves: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]],
  *,
  budget: float,
) -> list[str]:
  """Writes `results/planners.{json,csv,md}` and the success-vs-time figures.

  Args:
    workdir: experiment directory.
    records: the planner records.
    curves: split -> curve label -> `(times [Q], ok [Q])`.
    budget: the classical planners' time budget (the figures' x range).

  Returns:
    The figure files written.
  """
  path = lambda name: layout.results_path(workdir, name)
  layout.write_json(path("planners.json"), list(records))
  keys = list(dict.fromkeys(k for r in records for k in r))
  out = io.StringIO()
  writer = csv.DictWriter(out, fieldnames=keys, restval="", lineterminator="\n")
  writer.writeheader()
  writer.writerows(records)
  layout.atomic_text(path("planners.csv"), out.getvalue())
  layout.atomic_text(path("planners.md"), planners_table(records))
  written = []
  for group, group_curves in curves.items():
    fig = figures.success_vs_time(group_curves, budget=budget, title=f"{group} environments")
    written += figures.save(fig, layout.figure_stem(workdir, f"planners_success_vs_time_{group}"))
  return written


LANES_COLUMNS = (
  ("split", "split"),
  ("lanes", "lanes"),
  ("num_queries", "queries"),
  ("throughput_qps", "queries/s"),
  ("batch_time_s", "batch s"),
  ("compile_batch_s", "compile s"),
  ("success_rate", "success"),
  ("same_decisions", "decisions equal to the first count's"),
  ("max_point_difference", "max waypoint difference"),
)


def write_lanes_results(workdir: str, rows: Sequence[dict[str, Any]]) -> list[str]:
  """Writes `results/planner_lanes.{json,md}` and the throughput-vs-lanes figure."""
  path = lambda name: layout.results_path(workdir, name)
  layout.write_json(path("planner_lanes.json"), list(rows))
  lines = ["| " + " | ".join(t for _, t in LANES_COLUMNS) + " |", "|" + "---|" * len(LANES_COLUMNS)]
  fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)
  for r in rows:
    lines.append("| " + " | ".join(fmt(r[k]) for k, _ in LANES_COLUMNS) + " |")
  layout.atomic_text(path("planner_lanes.md"), "\n".join(lines) + "\n")
  return figures.save(
    figures.throughput_vs_lanes(rows), layout.figure_stem(workdir, "planner_lanes")
  )


def write_learning_curves(workdir: str, stage: str, keys: Sequence[str]) -> str:
  """Writes `DIR/plots/<stage>_curve.png` (`keys` of the stage's log, log scale)."""
  fig = figures.learning_curves(
    {stage: layout.read_log(workdir, stage)},
    key=tuple(keys),
    ylabel="loss",
    title=stage,
    yscale="log",
  )
  path = layout.plot_path(workdir, f"{stage}_curve")
  fig.savefig(path, dpi=120)
  return path


def write_meta_curves(
  workdir: str, keys: Sequence[str] = ("val_seen_loss", "val_unseen_loss")
) -> str:
  """Overlays the validation `L_meta` of every meta run of `workdir` (the seed's Figure 4.2).

  Returns:
    The path of `DIR/plots/meta_val_curves.png`, one panel per key.
  """
  logs = {s: layout.read_log(workdir, s) for s in layout.meta_log_stages(workdir)}
  fig = figures.learning_curves(logs, key=tuple(keys), ylabel="L_meta", panels="by_key", title="")
  path = layout.plot_path(workdir, "meta_val_curves")
  fig.savefig(path, dpi=120)
  return path


def write_evaluation_figures(config, workdir: str, records, examples, models, bounds) -> list[str]:
  """The study's figures from `evaluation.evaluate`'s records and example paths.

  Args:
    config: the experiment config.
    workdir: experiment directory.
    records: the evaluation records.
    examples: split -> `(dataset split, SplitProblems, {label: resampled paths [P, N, D]})`.
    models: `(MetaVariant, MetaParams)` of each meta-learned model.
    bounds: `[D, 2]` workspace bounds.

  Returns:
    The files written (PNG and PDF).
  """
  written = []
  rho = float(config.meta.rho)
  keep = lambda r: (
    r["rho"] == rho
    and (r["method"] != "Adapted PNet" or r["adapt_steps"] == max(config.adapt.steps))
  )
  for group in examples:
    fig = figures.collision_vs_gamma([r for r in records if keep(r)], split=group, rho=rho)
    written += figures.save(fig, layout.figure_stem(workdir, f"collision_vs_gamma_{group}"))
  written += write_study_learning_curves(workdir, list(examples))
  if builders.is_panda(config):
    return written + _panda_examples(config, workdir, examples)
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
    written += figures.save(fig, layout.figure_stem(workdir, f"example_paths_{group}"))
  split, split_problems, _ = examples["seen"]
  written += _heatmaps(config, workdir, split, split_problems, models, bounds)
  return written


def _panda_examples(config, workdir: str, examples) -> list[str]:
  """`example_joints_<group>`: the first test path's joint angles, one panel per method; and
  `example_arm_<group>`: that path of the last method (the meta-learned or adapted
  model) as frames of the arm in its scene."""
  from matplotlib.figure import Figure

  from mpnet_jax.viz import robot_figures

  robot = builders.world_robot(config)
  written = []
  for group, (split, problems, paths) in examples.items():
    labels = list(paths)
    fig = Figure(figsize=(4.2 * len(labels), 3.4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(labels), sharey=True))
    for ax, label in zip(axes, labels, strict=True):
      robot_figures.plot_joint_angles(robot, np.asarray(paths[label][0]), ax=ax)
      ax.set_title(label, fontsize=9)
    fig.suptitle(f"{group} environment {int(split.env_ids[0])}: first test path", fontsize=10)
    written += figures.save(fig, layout.figure_stem(workdir, f"example_joints_{group}"))
    world = problems.env_world(0)
    if world is not None:
      world = worlds.unpad_world(world)
      fig = robot_figures.plot_arm_path(robot, world, np.asarray(paths[labels[-1]][0]))
      fig.suptitle(f"{labels[-1]}, {group} environment {int(split.env_ids[0])}", fontsize=10)
      written += figures.save(fig, layout.figure_stem(workdir, f"example_arm_{group}"))
  return written


def write_study_learning_curves(workdir: str, groups: Sequence[str]) -> list[str]:
  """`figures/learning_curves_<group>.{png,pdf}`: validation `L_meta` of every meta run.

  Two panels, as the seed's Figures 4.2 (the methods with the analytic term)
  and 4.9 (FOMAML with fixed rho, RNet and CNet), plus one for the rest; log
  scale, so one diverging run does not flatten the others.
  """
  variants = layout.meta_variants(workdir)
  logs = {v.full_label: layout.read_log(workdir, v.stage_name) for v in variants}
  if not logs:
    return []
  panels = [
    ("meta-learning methods", [v.full_label for v in variants if v.collision == "analytic"]),
    (
      "FOMAML: fixed rho, RNet, CNet",
      [v.full_label for v in variants if v.method == "fomaml" and not v.msl],
    ),
  ]
  shown = {label for _, labels in panels for label in labels}
  panels.append(("other variants", [lb for lb in logs if lb not in shown]))
  written = []
  for group in groups:
    fig = figures.learning_curves(
      logs,
      key=f"val_{group}_loss",
      ylabel="validation L_meta",
      title=f"{group} environments",
      panels=panels,
      yscale="log",
    )
    written += figures.save(fig, layout.figure_stem(workdir, f"learning_curves_{group}"))
  return written


def _heatmaps(config, workdir, split, split_problems, models, bounds) -> list[str]:
  """Analytic collision term, and CNet before/after meta-learning, over the workspace."""
  import jax

  from mpnet_jax.core import losses

  xs, ys, grid = figures.workspace_grid(np.asarray(bounds), 80)
  cloud = split_problems.task.cloud[0]
  boxes = dict(
    box_centers=None if split.box_centers is None else split.box_centers[0],
    box_sizes=None if split.box_sizes is None else split.box_sizes[0],
  )
  stem = lambda name: layout.figure_stem(workdir, name)
  analytic = jax.nn.sigmoid(-losses.nearest_distance(grid, cloud))
  fig = figures.collision_heatmap(
    np.asarray(analytic), xs, ys, title="sigmoid(-min distance)", **boxes
  )
  written = figures.save(fig, stem("heatmap_analytic"))
  if layout.latest_step(workdir, "cnet") is not None:
    net = builders.build_cnet(config)
    encoding, goal = split_problems.task.encoding[0], split_problems.task.goals[0, 0]
    value = jax.jit(lambda p: net.apply({"params": p}, encoding, grid, goal))
    before = layout.restore_cnet(config, workdir)
    fig = figures.collision_heatmap(
      np.asarray(value(before)), xs, ys, title="CNet (pre-trained)", **boxes
    )
    written += figures.save(fig, stem("heatmap_cnet_pretrained"))
    for variant, params in models:
      if variant.collision == "cnet":
        fig = figures.collision_heatmap(
          np.asarray(value(params.loss)), xs, ys, title=f"CNet after {variant.label}", **boxes
        )
        written += figures.save(fig, stem("heatmap_cnet_meta"))
  return written
