"""Where second-order MAML's meta-gradient comes from: first- and second-order norms, f32 and f64.

    python -m experiments.gradient_study --config=experiments/configs/simple2d.py:tiny \
        --workdir=workdir_tiny

On one meta-batch of the workdir's training environments (`meta.tasks_per_step`
tasks x `meta.paths_per_task` paths, the batch of meta-step 0), it computes
the FOMAML (first-order, g1) and MAML (second-order, g2) meta-gradients of
PNet's parameters with the config's inner loop (`meta.inner_steps` steps of
clipped SGD at `adapt.alpha`) in several settings: the default resampling
(stalled waypoints merged, `rollout.merge_fraction`), the seed's (every
waypoint a knot), the soft-min collision term, no collision term, and a
freshly initialised PNet. Each is computed in float32 and float64.

Writes `DIR/results/gradient_study.{json,md}`: `||g1||`, `||g2||`,
`||g2 - g1||`, `||g2 - g1|| / ||g1||`, and the f32-against-f64 relative
error of each gradient. The workdir needs a pre-trained PNet (and the dataset
and encodings); with `--prepare`, missing stages are run first.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from absl import app, flags, logging
from ml_collections import config_flags

from mpnet_jax.core import adaptation, meta
from mpnet_jax.experiment import builders, layout, tasks, variants
from mpnet_jax.runtime import seeds


@dataclasses.dataclass(frozen=True)
class Setting:
  """One row of the study: overrides of the config and which PNet.

  Attributes:
    name: the row label.
    merge_fraction: `rollout.merge_fraction` (None: the config's).
    temperature: soft-min temperature of the inner collision term (0: hard min).
    rho: analytic collision weight (None: `meta.rho`).
    fresh: use a freshly initialised PNet instead of the pre-trained one.
  """

  name: str
  merge_fraction: float | None = None
  temperature: float = 0.0
  rho: float | None = None
  fresh: bool = False


SETTINGS = (
  Setting("default: merged waypoints, hard min"),
  Setting("merged, soft-min T = 0.1", temperature=0.1),
  Setting("the seed's resampling (no merging), hard min", merge_fraction=0.0),
  Setting("no merging, soft-min T = 0.1", merge_fraction=0.0, temperature=0.1),
  Setting("merged, no collision term (rho = 0)", rho=0.0),
  Setting("fresh PNet, merged", fresh=True),
  Setting("fresh PNet, no merging", merge_fraction=0.0, fresh=True),
)


def meta_batch(config: ml_collections.ConfigDict, workdir: str) -> adaptation.PathTask:
  """The meta-batch of meta-step 0 (`meta_training.meta_train`'s), experts resampled."""
  ds = layout.workdir_dataset(config, workdir)
  train = layout.workdir_split(workdir, ds, "train", "seen", as_numpy=True)
  m, spec = config.meta, builders.rollout_spec(config)
  batch, mask = tasks.sample_meta_batch(
    train, seeds.epoch_rng(config.seed, 0), m.tasks_per_step, m.paths_per_task, m.paths_per_env
  )
  # The experts are resampled once, with the config's resampling: every setting is
  # compared with the same L_meta target.
  expert = adaptation.resample_experts(
    batch.expert, mask, spec.num_points, spec.order, spec.merge_fraction
  )
  return batch._replace(expert=np.asarray(expert))


def meta_gradients(
  config: ml_collections.ConfigDict,
  pnet: Any,
  tasks: adaptation.PathTask,
  *,
  temperature: float = 0.0,
  rho: float | None = None,
  dtype=jnp.float32,
) -> tuple[Any, Any]:
  """`(g1, g2)`: the first- and second-order meta-gradients of PNet's parameters.

  Both come from `meta.meta_value_and_grad` on the MAML problem of `config`
  (`builders.make_meta_problem`, its inner loop and `L_meta`), at `order=1` and
  `order=2`, in `dtype` (float64 needs `jax.enable_x64`).
  """
  cast = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), tree)
  variant = variants.MetaVariant.make("maml", t=temperature)
  problem = builders.make_meta_problem(
    variant.configure(config), variant, rho=rho, temperature=temperature, remat=False
  )
  params, tasks = builders.MetaParams(pnet=cast(pnet)), cast(tasks)

  def grad(p, order: int):
    return meta.meta_value_and_grad(
      problem.adapt_loss,
      problem.meta_loss,
      p,
      tasks,
      inner_tx=problem.split,
      num_steps=config.meta.inner_steps,
      order=order,
    )[1].pnet

  # One program for both orders: it compiles in about 80% of the two programs' time.
  return jax.jit(lambda p: (grad(p, 1), grad(p, 2)))(params)


def _relative(a, b) -> float:
  diff = jax.tree_util.tree_map(lambda x, y: np.asarray(x, np.float64) - np.asarray(y), a, b)
  return float(optax.tree.norm(diff) / optax.tree.norm(b))


def study(
  config: ml_collections.ConfigDict,
  pnet: Any,
  fresh_pnet: Any,
  tasks: adaptation.PathTask,
  settings: Sequence[Setting] | None = None,
) -> list[dict[str, Any]]:
  """One record per setting (default `SETTINGS`): gradient norms in f32 and f64, agreement."""
  rows = []
  for s in SETTINGS if settings is None else settings:
    cfg = ml_collections.ConfigDict(config.to_dict())
    if s.merge_fraction is not None:
      cfg.rollout.merge_fraction = s.merge_fraction
    params = fresh_pnet if s.fresh else pnet
    kw = dict(temperature=s.temperature, rho=s.rho)
    g32 = meta_gradients(cfg, params, tasks, dtype=jnp.float32, **kw)
    with jax.enable_x64(True):
      g64 = meta_gradients(cfg, params, tasks, dtype=jnp.float64, **kw)
      g64 = jax.tree_util.tree_map(np.asarray, g64)
    row = {"setting": s.name, **dataclasses.asdict(s)}
    for tag, (g1, g2) in (("f32", g32), ("f64", g64)):
      norm = lambda t: float(optax.tree.norm(jax.tree_util.tree_map(np.asarray, t)))
      diff = jax.tree_util.tree_map(lambda a, b: np.asarray(a) - np.asarray(b), g2, g1)
      row.update(
        {
          f"g1_{tag}": norm(g1),
          f"g2_{tag}": norm(g2),
          f"g2_minus_g1_{tag}": norm(diff),
          f"ratio_{tag}": norm(diff) / norm(g1),
        }
      )
    row["g1_f32_vs_f64"] = _relative(g32[0], g64[0])
    row["g2_f32_vs_f64"] = _relative(g32[1], g64[1])
    logging.info("gradient_study %s: %s", s.name, row)
    rows.append(row)
  return rows


def markdown(rows: Sequence[dict[str, Any]]) -> str:
  """The study's table (f32 norms, the ratio in both precisions, f32-vs-f64 errors)."""
  header = [
    "setting",
    "‖g1‖",
    "‖g2‖",
    "‖g2 − g1‖",
    "‖g2 − g1‖ / ‖g1‖ (f32)",
    "(f64)",
    "g1 f32 vs f64",
    "g2 f32 vs f64",
  ]
  lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
  for r in rows:
    cells = [
      r["setting"],
      f"{r['g1_f32']:.4g}",
      f"{r['g2_f32']:.4g}",
      f"{r['g2_minus_g1_f32']:.4g}",
      f"{r['ratio_f32']:.3g}",
      f"{r['ratio_f64']:.3g}",
      f"{r['g1_f32_vs_f64']:.2g}",
      f"{r['g2_f32_vs_f64']:.2g}",
    ]
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines) + "\n"


def run(
  config: ml_collections.ConfigDict,
  workdir: str,
  *,
  prepare: bool = False,
  settings: Sequence[Setting] | None = None,
) -> list[dict]:
  """Runs the study on `workdir`'s PNet and writes `results/gradient_study.{json,md}`."""
  if prepare:
    _prepare(config, workdir)
  variants.check_meta_config(config)
  tasks = meta_batch(config, workdir)
  pnet = layout.restore_pnet(config, workdir)
  fresh = builders.pnet_template(config).params
  rows = study(config, pnet, fresh, tasks, settings)
  md = markdown(rows)
  layout.write_json(
    layout.results_path(workdir, "gradient_study.json"),
    {"config": config.to_dict(), "records": rows},
  )
  layout.atomic_text(layout.results_path(workdir, "gradient_study.md"), md)
  logging.info("gradient_study:\n%s", md)
  return rows


def _prepare(config: ml_collections.ConfigDict, workdir: str) -> None:
  """Generates the dataset and pre-trains ENet and PNet where they are missing."""
  from mpnet_jax import data
  from mpnet_jax.stages import train

  if not layout.dataset_complete(workdir):
    data.generate_dataset(config, layout.dataset_dir(workdir))
  if not layout.finished(workdir, "enet", config.enet.epochs):
    train.pretrain_enet(config, workdir)
  if not layout.finished(workdir, "pnet", config.pnet.epochs):
    train.pretrain_pnet(config, workdir)


_CONFIG = config_flags.DEFINE_config_file(
  "config", "experiments/configs/simple2d.py:tiny", "Config file, `path.py:variant`."
)
_WORKDIR = flags.DEFINE_string("workdir", None, "Experiment directory with a pre-trained PNet.")
_PREPARE = flags.DEFINE_bool("prepare", True, "Generate data and pre-train what is missing.")


def main(argv: Sequence[str]) -> None:
  del argv
  import mpnet_jax

  mpnet_jax.apply_cpu_workarounds()
  run(_CONFIG.value, _WORKDIR.value, prepare=_PREPARE.value)


if __name__ == "__main__":
  flags.mark_flag_as_required("workdir")
  app.run(main)
