"""The workdir: the one place that knows folder layout, stage names, logs, checkpoints, encodings.

Layout of an experiment directory `DIR`:

- `DIR/dataset/` the dataset (`mpnet_jax.data`), and `dataset/encodings.npz`
  (ENet's encodings of its environments: `env_ids [E]`, `encodings [E, L]`);
- `DIR/checkpoints/<stage>/<step>/` Orbax checkpoints of each stage (`enet`,
  `pnet`, `cnet`, and `MetaVariant.stage_name`s such as `meta_fomaml_rnet`);
- `DIR/logs/<stage>.jsonl` one JSON object per epoch;
- `DIR/plots/<stage>_curve.png` and `plots/meta_val_curves.png`;
- `DIR/results/` tables (`.json`, `.csv`, `.md`);
- `DIR/figures/` the study's figures; `DIR/plans/` planned paths.

A stage resumes from its last complete checkpoint (Orbax writes each step to a
temporary folder and renames it when complete); log lines past that
checkpoint are dropped so the curves never hold duplicates.

**Damaged steps.** A finalised step that cannot be read (a file of it deleted
or truncated, or an empty step folder: `checkpointing.DamagedCheckpointError`)
is skipped with a warning naming it, and the newest intact step is used
instead (stages keep two). `resume` also renames the skipped step folder to
`<step>.damaged` (which Orbax ignores), so that the stage redoes and saves
that epoch again; `latest_step` and `finished` count only intact steps, so
`--mode=all` reruns such a stage. When no step is intact, `resume` and
`restore` raise a `DamagedCheckpointError` naming the folder, and nothing is
renamed.
"""

from __future__ import annotations

import fnmatch
import json
import os
import shutil
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import ml_collections
import numpy as np
from absl import logging

from mpnet_jax.core.meta import Params
from mpnet_jax.experiment import builders, tasks, variants

# Hints for a missing checkpoint, by stage (meta stages share one).
_HINTS = {"enet": "--mode=pretrain_enet", "pnet": "--mode=pretrain_pnet"}


def dataset_dir(workdir: str) -> str:
  return os.path.join(workdir, "dataset")


def encodings_path(workdir: str) -> str:
  """Where ENet's encodings of the dataset environments are stored (beside the dataset)."""
  return os.path.join(dataset_dir(workdir), "encodings.npz")


def checkpoint_dir(workdir: str, stage: str) -> str:
  return os.path.join(workdir, "checkpoints", stage)


def log_path(workdir: str, stage: str) -> str:
  return os.path.join(workdir, "logs", f"{stage}.jsonl")


def plot_path(workdir: str, name: str) -> str:
  """`DIR/plots/<name>.png`, its folder created."""
  path = os.path.join(workdir, "plots", f"{name}.png")
  os.makedirs(os.path.dirname(path), exist_ok=True)
  return path


def results_path(workdir: str, name: str) -> str:
  """`DIR/results/<name>`, its folder created."""
  os.makedirs(os.path.join(workdir, "results"), exist_ok=True)
  return os.path.join(workdir, "results", name)


def figure_stem(workdir: str, name: str) -> str:
  """`DIR/figures/<name>` (without suffix)."""
  return os.path.join(workdir, "figures", name)


def plans_dir(workdir: str) -> str:
  path = os.path.join(workdir, "plans")
  os.makedirs(path, exist_ok=True)
  return path


def atomic_text(path: str, text: str) -> None:
  """Writes `text` to `path` through a temporary file and a rename (never half-written)."""
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    f.write(text)
  os.replace(tmp, path)


def write_json(path: str, value: Any) -> None:
  atomic_text(path, json.dumps(value, indent=2))


def workdir_dataset(config: ml_collections.ConfigDict, workdir: str, *, load_enet: bool = False):
  """Loads `DIR/dataset`, checking it exists and matches the config.

  The paths' configurations must have `config.dim` coordinates (the DOF) and
  the clouds' points `config.workspace_dim` (absent: `config.dim`, a point
  world's workspace being its configuration space).
  """
  from mpnet_jax import data  # The data layer is only needed by the stages.

  directory = dataset_dir(workdir)
  if not os.path.exists(os.path.join(directory, "dataset.json")):
    raise FileNotFoundError(f"No dataset in {directory}; run --mode=generate first.")
  ds = data.load_dataset(directory, load_enet=load_enet)
  if ds.dim != config.dim:
    raise ValueError(
      f"config.dim is {config.dim} but the dataset in {directory} has dimension {ds.dim}."
    )
  workspace = builders.workspace_dim(config)
  if ds.workspace_dim != workspace:
    raise ValueError(
      f"The config's workspace dimension (config.workspace_dim, else config.dim) is "
      f"{workspace} but the clouds of the dataset in {directory} have {ds.workspace_dim} "
      "coordinates."
    )
  return ds


def dataset_complete(workdir: str) -> bool:
  """True when `DIR/dataset` is there and readable."""
  from mpnet_jax import data

  directory = dataset_dir(workdir)
  if not os.path.exists(os.path.join(directory, "dataset.json")):
    return False
  try:
    data.load_dataset(directory, load_enet=False)
  except ValueError:
    return False
  return True


def save_encodings(workdir: str, env_ids: np.ndarray, encodings: np.ndarray) -> None:
  path = encodings_path(workdir)
  tmp = path + ".tmp.npz"
  np.savez(tmp, env_ids=env_ids, encodings=np.asarray(encodings, np.float32))
  os.replace(tmp, path)


def load_encodings(workdir: str, env_ids: np.ndarray) -> np.ndarray:
  """`[len(env_ids), latent]` encodings of the given environments."""
  path = encodings_path(workdir)
  if not os.path.exists(path):
    raise FileNotFoundError(f"No ENet encodings at {path}; run --mode=pretrain_enet first.")
  try:
    with np.load(path) as z:
      ids, codes = z["env_ids"], z["encodings"]
  except Exception as e:
    raise ValueError(f"{path} cannot be read ({e}); rerun --mode=pretrain_enet.") from e
  rows = {int(e): i for i, e in enumerate(ids)}
  missing = [int(e) for e in env_ids if int(e) not in rows]
  if missing:
    raise ValueError(f"{path} has no encodings for environments {missing}; rerun pretrain_enet.")
  out = codes[[rows[int(e)] for e in env_ids]]
  bad = ~np.isfinite(out).all(axis=1)
  if bad.any():
    raise ValueError(
      f"{path} has non-finite (NaN or inf) encodings for environments "
      f"{[int(e) for e in np.asarray(env_ids)[bad]]}; rerun --mode=pretrain_enet."
    )
  return out


def workdir_split(
  workdir: str, ds, name: str, group: str, *, as_numpy: bool = False, grid: bool = False
) -> tasks.SplitProblems:
  """The `SplitProblems` of split `name` over environment group `group`, with their encodings.

  With `grid`, each task carries its cloud's nearest-point grid over the
  dataset's workspace (`tasks.cloud_grids`).
  """
  split = ds.split(name, group)
  return tasks.split_problems(
    split,
    load_encodings(workdir, split.env_ids),
    as_numpy=as_numpy,
    grid_bounds=ds.bounds if grid else None,
    worlds=split_worlds(ds, split),
  )


def split_worlds(ds, split) -> list | None:
  """The `World` of each environment of `split` (robot datasets), or None (box datasets)."""
  return None if ds.worlds is None else [ds.worlds[r] for r in split.rows]


def test_splits(ds, workdir: str):
  """Yields `(group, split, problems)` for the seen test paths and, when present, the unseen
  ones (of the training families) and those of the held-out families (`'held_out'`)."""
  held = ds.held_out_envs
  present = {
    "seen": True,
    "unseen": len(np.setdiff1d(ds.unseen_envs, held)) > 0,
    "held_out": len(held) > 0,
  }
  for group in (g for g, ok in present.items() if ok):
    split = ds.split("test", group)
    yield (
      group,
      split,
      tasks.split_problems(
        split, load_encodings(workdir, split.env_ids), worlds=split_worlds(ds, split)
      ),
    )


def read_log(workdir: str, stage: str) -> list[dict[str, Any]]:
  """Reads a stage's JSON-lines metrics (empty when absent).

  A torn last line (a run killed while writing it) is skipped with a warning:
  the resume that follows rewrites the log from the checkpointed epochs.
  A damaged line before the last one raises a ValueError naming the file and
  line.
  """
  path = log_path(workdir, stage)
  if not os.path.exists(path):
    return []
  with open(path) as f:
    lines = [(i, line) for i, line in enumerate(f, 1) if line.strip()]
  rows = []
  for k, (i, line) in enumerate(lines):
    try:
      rows.append(json.loads(line))
    except json.JSONDecodeError as e:
      if k == len(lines) - 1:
        logging.warning("%s: line %d is torn (%s); it is ignored.", path, i, e.msg)
        break
      raise ValueError(f"{path}: line {i} is not valid JSON ({e.msg}); the log is damaged.") from e
  return rows


def truncate_log(workdir: str, stage: str, last_epoch: int) -> None:
  """Drops log lines past `last_epoch` (left by a run killed after logging)."""
  rows = [r for r in read_log(workdir, stage) if r["epoch"] <= last_epoch]
  path = log_path(workdir, stage)
  os.makedirs(os.path.dirname(path), exist_ok=True)
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    f.writelines(json.dumps(r) + "\n" for r in rows)
  os.replace(tmp, path)


def append_log(workdir: str, stage: str, row: Mapping[str, Any]) -> None:
  """Appends one JSON row to `DIR/logs/<stage>.jsonl` (only process 0 of a multi-host run)."""
  import jax

  if jax.process_index() != 0:
    return
  with open(log_path(workdir, stage), "a") as f:
    f.write(json.dumps(row) + "\n")


def checkpointer(workdir: str, stage: str, **kwargs):
  """The `checkpointing.Checkpointer` of `DIR/checkpoints/<stage>` (Orbax is imported here)."""
  from mpnet_jax.runtime import checkpointing

  return checkpointing.Checkpointer(checkpoint_dir(workdir, stage), **kwargs)


def _newest_intact(ckpt, stage: str, read) -> tuple[Any, int | None, list[int]]:
  """`(read(step), step, skipped steps)` for the newest step that `read` can read.

  `read(step)` raises `DamagedCheckpointError` for a damaged step, which is
  skipped with a warning. `(None, None, [])` when there is no step at all.

  Raises:
    DamagedCheckpointError: naming the folder, when every step is damaged.
  """
  from mpnet_jax.runtime import checkpointing

  steps = ckpt.all_steps()
  skipped, errors = [], []
  for step in reversed(steps):
    try:
      value = read(step)
    except checkpointing.DamagedCheckpointError as e:
      logging.warning("%s Stage %r skips it and falls back to an older step.", e, stage)
      skipped.append(step)
      errors.append(str(e))
      continue
    return value, step, skipped
  if steps:
    raise checkpointing.DamagedCheckpointError(
      f"No intact checkpoint of stage {stage!r} in {str(ckpt.directory)!r}: every step "
      f"({steps}) is damaged:\n  " + "\n  ".join(errors) + f"\nDelete {str(ckpt.directory)!r} "
      "to train the stage again from the start."
    )
  return None, None, []


def latest_step(workdir: str, stage: str) -> int | None:
  """The newest intact (finalised and readable) checkpoint step of `stage`, or None.

  Damaged newer steps are skipped with a warning; when every step is damaged,
  a `DamagedCheckpointError` naming the folder is raised.
  """
  if not os.path.isdir(checkpoint_dir(workdir, stage)):
    return None
  ckpt = checkpointer(workdir, stage)
  try:
    _, latest, _ = _newest_intact(ckpt, stage, ckpt.verify)
  finally:
    ckpt.close()
  return latest


def finished(workdir: str, stage: str, epochs: int) -> bool:
  """True when `stage` has a checkpoint at epoch `epochs` or later."""
  latest = latest_step(workdir, stage)
  return latest is not None and latest >= epochs


def resume(workdir: str, stage: str, state):
  """Opens `DIR/checkpoints/<stage>` and restores its newest intact checkpoint into `state`.

  Damaged newer steps are skipped with a warning and renamed to
  `<step>.damaged` (see the module docstring). Log lines past the restored
  epoch (left by a killed run) are dropped. The state is committed to the
  first local device, like the outputs of the jitted steps, so that a step is
  compiled once and not again for its own outputs.

  Returns:
    `(checkpointer, state, start_epoch)`; `state` keeps its values (epoch 0)
    when there is no checkpoint yet.

  Raises:
    DamagedCheckpointError: naming the folder, when every step is damaged.
  """
  ckpt = checkpointer(workdir, stage, max_to_keep=2)

  def read(step):
    restored = ckpt.restore(state, step)
    ckpt.restore_metadata(step)
    return restored

  try:
    restored, _, skipped = _newest_intact(ckpt, stage, read)
  except Exception:
    ckpt.close()
    raise
  for step in skipped:
    folder = os.path.join(str(ckpt.directory), str(step))
    aside = folder + ".damaged"
    if os.path.isdir(aside):
      shutil.rmtree(aside)
    os.replace(folder, aside)
    logging.warning("Renamed the damaged checkpoint step %s to %s.", folder, aside)
  if restored is not None:
    state = restored
  state = jax.device_put(state, jax.local_devices()[0])
  start_epoch = int(state.epoch)
  truncate_log(workdir, stage, start_epoch)
  return ckpt, state, start_epoch


def restore(workdir: str, stage: str, target):
  """The newest intact checkpoint of `stage` restored into `target`, with a clear error when absent.

  Damaged newer steps are skipped with a warning (and left as they are).

  Raises:
    FileNotFoundError: naming the mode to run, when there is no checkpoint.
    DamagedCheckpointError: naming the folder, when every step is damaged.
  """
  directory = checkpoint_dir(workdir, stage)
  ckpt = checkpointer(workdir, stage)
  try:
    state, step, _ = _newest_intact(ckpt, stage, lambda step: ckpt.restore(target, step))
  finally:
    ckpt.close()
  if step is None:
    hint = _HINTS.get(stage, f"--mode=pretrain_{stage}")
    if variants.MetaVariant.from_stage_name(stage) is not None:
      hint = "--mode=meta_train with this config"
    raise FileNotFoundError(f"No {stage!r} checkpoint in {directory}; run {hint} first.")
  return state


def restore_params(workdir: str, stage: str, target) -> Params:
  """Params of the latest checkpoint of `stage` (a pre-training stage)."""
  return restore(workdir, stage, target).params


def restore_pnet(config: ml_collections.ConfigDict, workdir: str) -> Params:
  """The pre-trained PNet's parameters."""
  return restore_params(workdir, "pnet", jax.eval_shape(lambda: builders.pnet_template(config)))


def restore_cnet(config: ml_collections.ConfigDict, workdir: str) -> Params:
  """The pre-trained CNet's parameters."""
  return restore_params(workdir, "cnet", jax.eval_shape(lambda: builders.cnet_template(config)))


def restore_meta_params(
  config: ml_collections.ConfigDict, workdir: str, variant: variants.MetaVariant | None = None
) -> builders.MetaParams:
  """The `MetaParams` of the latest checkpoint of `variant` (default: `config.meta`'s).

  Adapt them with `builders.adapt_to_task(builders.make_meta_problem(config, variant), params, task,
  steps=A)`.

  Raises:
    FileNotFoundError: if there is no such checkpoint.
  """
  if variant is not None:
    config = variant.configure(config)
  variant = variants.check_meta_config(config)
  target = jax.eval_shape(lambda: builders.meta_state_template(config))
  return restore(workdir, variant.stage_name, target).params


def meta_variants(workdir: str) -> list[variants.MetaVariant]:
  """The `MetaVariant` of every meta-training checkpoint folder in `workdir`, by stage name."""
  root = os.path.join(workdir, "checkpoints")
  names = sorted(os.listdir(root)) if os.path.isdir(root) else []
  return [v for v in map(variants.MetaVariant.from_stage_name, names) if v is not None]


def meta_log_stages(workdir: str) -> list[str]:
  """Stage names of every `logs/meta_*.jsonl` of `workdir`."""
  root = os.path.join(workdir, "logs")
  names = sorted(os.listdir(root)) if os.path.isdir(root) else []
  return [n[: -len(".jsonl")] for n in names if n.startswith("meta_") and n.endswith(".jsonl")]


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
  if isinstance(tree, Mapping):
    out = {}
    for k, v in tree.items():
      out.update(_flatten(v, f"{prefix}{k}."))
    return out
  return {prefix[:-1]: tree}


def config_diff(
  saved: Mapping[str, Any], current: Mapping[str, Any], *, ignore: tuple[str, ...] = ()
) -> list[str]:
  """The dotted fields where two config dicts differ, as `'field: old -> new'` lines.

  Tuples and lists compare equal (both go through JSON); fields matching an
  `fnmatch` pattern of `ignore` are left out; a field on one side only is
  shown as `<absent>` on the other.
  """
  old = _flatten(json.loads(json.dumps(dict(saved), default=str)))
  new = _flatten(json.loads(json.dumps(dict(current), default=str)))
  lines = []
  for name in sorted(set(old) | set(new)):
    if any(fnmatch.fnmatchcase(name, pattern) for pattern in ignore):
      continue
    a, b = old.get(name, "<absent>"), new.get(name, "<absent>")
    if a != b:
      lines.append(f"{name}: {a!r} -> {b!r}")
  return lines


def results_config_changes(
  path: str, config: ml_collections.ConfigDict, *, ignore: tuple[str, ...] = ()
) -> list[str] | None:
  """How `config` differs from the `"config"` saved in the JSON file `path` (None: none saved)."""
  try:
    with open(path) as f:
      saved = json.load(f)
  except (OSError, ValueError):
    return None
  if not isinstance(saved, Mapping) or not isinstance(saved.get("config"), Mapping):
    return None
  return config_diff(saved["config"], config.to_dict(), ignore=ignore)


# Config fields that change neither `evaluate`'s nor the planner benchmark's results.
RESULT_NEUTRAL_FIELDS = (
  "plan.*",
  "pipeline.*",
  "data.num_workers",
  "data.shard",
  "watchdog_seconds",
  "num_devices",
  "rollout.cloud_grid",
  "rollout.batched_weight_grads",
  "*.checkpoint_every",
)


def newer_than_checkpoints(path: str, workdir: str, stages: Sequence[str] | None = None) -> bool:
  """True when `path` exists and is newer than every checkpoint folder (of `stages`: all)."""
  if not os.path.exists(path):
    return False
  root = os.path.join(workdir, "checkpoints")
  names = os.listdir(root) if os.path.isdir(root) else []
  stamps = [os.path.getmtime(os.path.join(root, d)) for d in names if stages is None or d in stages]
  return os.path.getmtime(path) > max(stamps, default=0.0)
