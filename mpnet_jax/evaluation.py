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

from mpnet_jax import adaptation, metrics, train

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


def make_env_evaluator(
  apply_fn: Callable[[Params, jax.Array], jax.Array],
  spec: adaptation.RolloutSpec,
  config: ml_collections.ConfigDict,
):
  """A jitted `(params, task, rho, steps, expert, expert_mask, eps, boxes) -> results`.

  With `steps = 0` the parameters are used as they are (plain PNet). Returns
  `(PathMetrics, loss_before, loss_after)` for one environment.
  """
  inner_tx = adaptation.inner_optimizer(config.adapt.alpha, config.adapt.clipnorm)
  temperature = config.adapt.temperature or None

  @functools.partial(jax.jit, static_argnames=("steps",))
  def run(params, task, rho, expert, expert_mask, eps, centers, sizes, *, steps):
    if steps > 0:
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
      params, before, after = result.params, result.losses[0], result.losses[-1]
    else:
      loss_fn = adaptation.make_adapt_loss(apply_fn, spec, rho=rho, temperature=temperature)
      before = after = loss_fn(params, task)
    out = adaptation.rollout_batch(apply_fn, params, task, spec)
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
    return measured, before, after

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


def write_results(
  workdir: str, name: str, records: list[dict[str, Any]], extra: dict | None = None
) -> str:
  """Writes `<name>.json`, `.csv` and `.md` under `<workdir>/results`; returns the Markdown."""
  directory = os.path.join(workdir, "results")
  os.makedirs(directory, exist_ok=True)
  _atomic_text(os.path.join(directory, f"{name}.json"), json.dumps(records, indent=2))
  if extra is not None:
    _atomic_text(os.path.join(directory, f"{name}_meta.json"), json.dumps(extra, indent=2))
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
  _atomic_text(os.path.join(directory, f"{name}.md"), md)
  return md


def _atomic_text(path: str, text: str) -> None:
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    f.write(text)
  os.replace(tmp, path)


def evaluate_method(
  run,
  params: Params,
  problems: dict[str, Any],
  *,
  rho: float,
  steps: int,
  desc: str,
  progress: bool = True,
) -> tuple[list[metrics.PathMetrics], np.ndarray, np.ndarray]:
  """Runs the jitted evaluator on every environment of a split."""
  task = problems["task"]
  per_path, before, after = [], [], []
  num_envs = task.cloud.shape[0]
  for e in tqdm(range(num_envs), desc=desc, disable=not progress, leave=False, unit="env"):
    env_task = jax.tree_util.tree_map(lambda a, e=e: a[e], task)
    boxes = (
      (None, None)
      if problems["box_centers"] is None
      else (problems["box_centers"][e], problems["box_sizes"][e])
    )
    m, b, a = run(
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
  return per_path, np.array(before), np.array(after)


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
  ds = train.load_workdir_dataset(config, workdir)
  params = train.restore_params(workdir, "pnet", train.pnet_template(config))
  apply_fn = pnet_apply_fn(config)
  spec = rollout_spec(config)
  run = make_env_evaluator(apply_fn, spec, config)
  records = []
  for group in ("seen", "unseen"):
    if group == "unseen" and not len(ds.unseen_envs):
      continue
    split = ds.split("test", group)
    problems = split_problems(ds, split, train.load_encodings(workdir, split.env_ids))
    for rho in config.adapt.rhos:
      for steps in (0, *config.adapt.steps):
        per_path, before, after = evaluate_method(
          run,
          params,
          problems,
          rho=rho,
          steps=steps,
          desc=f"{group} rho={rho:g} A={steps}",
          progress=progress,
        )
        row = {
          "method": "PNet" if steps == 0 else "Adapted PNet",
          "rho": float(rho),
          "adapt_steps": int(steps),
          "split": group,
          **summarize(
            per_path, [problems["path_mask"][e] for e in range(len(per_path))], config.eval.gammas
          ),
          "adapt_loss_before": float(np.mean(before)),
          "adapt_loss_after": float(np.mean(after)),
          "adapt_improved_env_fraction": float(np.mean(after < before)) if steps else 0.0,
        }
        records.append(row)
  md = write_results(workdir, "adapt_eval", records, extra={"config": config.to_dict()})
  if progress:
    print(md)
  return records
