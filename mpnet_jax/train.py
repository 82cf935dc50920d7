"""Pre-training loops: ENet, PNet and CNet, with Orbax resume.

The loops here are the stateful layer: they shuffle fixed-shape arrays on the
host, run one jitted `lax.scan` over the minibatches of each epoch, evaluate,
write JSON-lines metrics and learning-curve plots, and checkpoint. The steps
they scan are pure: `train_step(state, batch) -> (state, metrics)`.
Meta-training, which builds on these helpers, is in `meta_training`.

A run killed at any point restarts from its last complete checkpoint (Orbax
writes each one to a temporary folder and renames it when complete); log lines
past that checkpoint are dropped so the curves never hold duplicates.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from tqdm.auto import tqdm

from mpnet_jax import checkpointing, losses, models

Params = Any
Batch = Any


class TrainState(NamedTuple):
  """Training state saved in checkpoints.

  Attributes:
    params: model parameters.
    opt_state: optax state.
    step: `[]` int32 optimiser steps taken.
    epoch: `[]` int32 epochs completed.
    rng: `[2]` uint32 PRNG key (dropout).
  """

  params: Params
  opt_state: Any
  step: jax.Array  # []
  epoch: jax.Array  # []
  rng: jax.Array  # [2]


def make_optimizer(config: ml_collections.ConfigDict) -> optax.GradientTransformation:
  """Optax optimiser from `config.optimizer` ('adagrad' | 'adam' | 'sgd').

  Fields: `optimizer`, `learning_rate`, and optional `clipnorm` (global norm).

  Returns:
    A GradientTransformation.
  """
  name = config.optimizer
  factories = {"adagrad": optax.adagrad, "adam": optax.adam, "sgd": optax.sgd}
  if name not in factories:
    raise ValueError(f"`optimizer` is {name!r}, expected one of {sorted(factories)}.")
  tx = factories[name](config.learning_rate)
  clipnorm = config.get("clipnorm", None)
  return optax.chain(optax.clip_by_global_norm(clipnorm), tx) if clipnorm else tx


# ---------------------------------------------------------------------------
# Pure steps.


def make_enet_step(enet: models.ENet, tx: optax.GradientTransformation, *, penalty: float):
  """`train_step(state, clouds [B, F]) -> (state, {'loss'})` for ENet."""

  def loss_fn(params, clouds):
    _, rec = enet.apply({"params": params}, clouds)
    return losses.enet_loss(rec, clouds, models.enet_last_encoder_kernel(params), penalty=penalty)

  def train_step(state: TrainState, clouds: jax.Array):
    loss, grads = jax.value_and_grad(loss_fn)(state.params, clouds)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    return state._replace(params=params, opt_state=opt_state, step=state.step + 1), {"loss": loss}

  return train_step, loss_fn


def make_pnet_step(pnet: models.PNet, tx: optax.GradientTransformation):
  """`train_step(state, (inputs [B, F], targets [B, D])) -> (state, {'loss'})` for PNet.

  Dropout is on during training; each step folds the step count into the key.
  """

  def loss_fn(params, batch, key):
    inputs, targets = batch
    pred = pnet.apply({"params": params}, inputs, deterministic=False, rngs={"dropout": key})
    return losses.pnet_mse(pred, targets)

  def train_step(state: TrainState, batch):
    key = jax.random.fold_in(state.rng, state.step)
    loss, grads = jax.value_and_grad(loss_fn)(state.params, batch, key)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    return state._replace(params=params, opt_state=opt_state, step=state.step + 1), {"loss": loss}

  def eval_loss(params, batch):
    inputs, targets = batch
    return losses.pnet_mse(pnet.apply({"params": params}, inputs), targets)

  return train_step, eval_loss


def pnet_samples(
  encodings: np.ndarray, paths: np.ndarray, path_lengths: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
  """All `(encoding, p_m, goal) -> p_{m+1}` pairs of a set of expert paths.

  Vectorised over environments, paths and waypoints (no per-sample Python).

  Args:
    encodings: `[E, L]` one encoding per environment.
    paths: `[E, P, W, D]` padded expert paths.
    path_lengths: `[E, P]` number of real waypoints of each path.

  Returns:
    `inputs [N, L + 2D]` and `targets [N, D]` float32, one row per transition.
  """
  e, p, w, d = paths.shape
  if encodings.shape[0] != e:
    raise ValueError(
      f"`encodings` has {encodings.shape[0]} rows, expected {e} (one per environment)."
    )
  if path_lengths.shape != (e, p):
    raise ValueError(f"`path_lengths` has shape {path_lengths.shape}, expected {(e, p)}.")
  goal_idx = np.clip(path_lengths - 1, 0, w - 1)
  goals = np.take_along_axis(paths, goal_idx[:, :, None, None], axis=2)[:, :, 0]  # [E, P, D]
  valid = np.arange(w - 1)[None, None, :] < (path_lengths[:, :, None] - 1)  # [E, P, W-1]
  ei, pi, mi = np.nonzero(valid)
  inputs = np.concatenate([encodings[ei], paths[ei, pi, mi], goals[ei, pi]], axis=-1)
  return inputs.astype(np.float32), paths[ei, pi, mi + 1].astype(np.float32)


# ---------------------------------------------------------------------------
# The generic epoch loop.


def _log_path(workdir: str, stage: str) -> str:
  return os.path.join(workdir, "logs", f"{stage}.jsonl")


def read_log(workdir: str, stage: str) -> list[dict[str, Any]]:
  """Reads a stage's JSON-lines metrics (empty when absent)."""
  path = _log_path(workdir, stage)
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return [json.loads(line) for line in f if line.strip()]


def _truncate_log(workdir: str, stage: str, last_epoch: int) -> None:
  """Drops log lines past `last_epoch` (left by a run killed after logging)."""
  rows = [r for r in read_log(workdir, stage) if r["epoch"] <= last_epoch]
  path = _log_path(workdir, stage)
  os.makedirs(os.path.dirname(path), exist_ok=True)
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    f.writelines(json.dumps(r) + "\n" for r in rows)
  os.replace(tmp, path)


def append_log(workdir: str, stage: str, row: Mapping[str, Any]) -> None:
  with open(_log_path(workdir, stage), "a") as f:
    f.write(json.dumps(row) + "\n")


def resume(workdir: str, stage: str, state):
  """Opens `<workdir>/checkpoints/<stage>` and restores its latest checkpoint into `state`.

  Log lines past the restored epoch (left by a killed run) are dropped. The
  state is committed to the first local device, like the outputs of the jitted
  steps, so that a step is compiled once and not again for its own outputs.

  Returns:
    `(checkpointer, state, start_epoch)`; `state` keeps its values (epoch 0)
    when there is no checkpoint yet.
  """
  ckpt = checkpointing.Checkpointer(os.path.join(workdir, "checkpoints", stage), max_to_keep=2)
  latest = ckpt.latest_step()
  if latest is not None:
    state = ckpt.restore(state, latest)
  state = jax.device_put(state, jax.local_devices()[0])
  start_epoch = int(state.epoch)
  _truncate_log(workdir, stage, start_epoch)
  return ckpt, state, start_epoch


def plot_curves(
  workdir: str, stage: str, keys: tuple[str, ...] = ("train_loss", "val_loss")
) -> str:
  """Writes `<workdir>/plots/<stage>_curve.png` from the stage's log; returns the path."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  rows = read_log(workdir, stage)
  fig, ax = plt.subplots(figsize=(5, 3.5))
  for key in keys:
    xs = [r["epoch"] for r in rows if key in r]
    ax.plot(xs, [r[key] for r in rows if key in r], marker="o", ms=3, label=key)
  ax.set_xlabel("epoch")
  ax.set_ylabel("loss")
  ax.set_yscale("log")
  ax.set_title(stage)
  ax.legend()
  fig.tight_layout()
  path = os.path.join(workdir, "plots", f"{stage}_curve.png")
  os.makedirs(os.path.dirname(path), exist_ok=True)
  fig.savefig(path, dpi=120)
  plt.close(fig)
  return path


def _batches(arrays, perm: np.ndarray, batch_size: int):
  """Stacks `perm`-ordered full minibatches: leaves `[num_batches, B, ...]`."""
  nb = len(perm) // batch_size
  idx = perm[: nb * batch_size].reshape(nb, batch_size)
  return jax.tree_util.tree_map(lambda a: jnp.asarray(a[idx]), arrays)


def fit(
  *,
  stage: str,
  workdir: str,
  state: TrainState,
  train_step: Callable[[TrainState, Batch], tuple[TrainState, Mapping[str, jax.Array]]],
  train_data: Batch,
  eval_fn: Callable[[Params], float] | None,
  num_epochs: int,
  batch_size: int,
  seed: int,
  metadata: Mapping[str, Any] | None = None,
  checkpoint_every: int = 1,
  progress: bool = True,
) -> TrainState:
  """Trains for `num_epochs` epochs, resuming from `<workdir>/checkpoints/<stage>`.

  Each epoch shuffles `train_data` (a pytree of arrays with a shared leading
  sample axis) on the host with a permutation that depends only on
  `(seed, epoch)`, so a resumed run sees the same batches as an uninterrupted
  one, then scans `train_step` over the full minibatches in one jitted call.

  Args:
    stage: checkpoint and log name (e.g. 'pnet').
    workdir: experiment directory.
    state: freshly initialised state (also the restore target).
    train_step: pure step.
    train_data: pytree of `[N, ...]` arrays.
    eval_fn: `params -> float` validation loss, or None.
    num_epochs: total epochs (a resumed run does the remaining ones).
    batch_size: minibatch size (clipped to N).
    seed: shuffling seed.
    metadata: JSON-serialisable run description saved with each checkpoint.
    checkpoint_every: save every this many epochs (and always at the end).
    progress: show a tqdm bar.

  Returns:
    The final state.
  """
  n = len(jax.tree_util.tree_leaves(train_data)[0])
  if n == 0:
    raise ValueError(f"Stage {stage!r} has no training samples.")
  batch_size = min(batch_size, n)
  ckpt, state, start_epoch = resume(workdir, stage, state)
  if eval_fn is not None and not read_log(workdir, stage):
    append_log(workdir, stage, {"epoch": 0, "step": 0, "val_loss": float(eval_fn(state.params))})
  epoch_fn = jax.jit(lambda s, b: jax.lax.scan(train_step, s, b))
  bar = tqdm(range(start_epoch, num_epochs), desc=stage, disable=not progress, unit="epoch")
  for epoch in bar:
    t0 = time.time()
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    state, metrics = epoch_fn(state, _batches(train_data, perm, batch_size))
    state = state._replace(epoch=state.epoch + 1)
    row = {
      "epoch": epoch + 1,
      "step": int(state.step),
      "train_loss": float(jnp.mean(metrics["loss"])),
    }
    if eval_fn is not None:
      row["val_loss"] = float(eval_fn(state.params))
    row["seconds"] = round(time.time() - t0, 3)
    append_log(workdir, stage, row)
    bar.set_postfix({k: f"{v:.4g}" for k, v in row.items() if k.endswith("loss")})
    if (epoch + 1) % checkpoint_every == 0 or epoch + 1 == num_epochs:
      ckpt.save(epoch + 1, state, metadata=dict(metadata or {}, epoch=epoch + 1), force=True)
  ckpt.close()
  if read_log(workdir, stage):
    plot_curves(workdir, stage)
  return state


def restore_params(workdir: str, stage: str, target_state: TrainState) -> Params:
  """Params of the latest checkpoint of `stage`, with a clear error when absent."""
  directory = os.path.join(workdir, "checkpoints", stage)
  ckpt = checkpointing.Checkpointer(directory)
  if ckpt.latest_step() is None:
    raise FileNotFoundError(
      f"No {stage!r} checkpoint in {directory}; run --mode=pretrain_{stage} first."
    )
  state = ckpt.restore(target_state)
  ckpt.close()
  return state.params


# ---------------------------------------------------------------------------
# Stages run by the launcher: `(config, workdir)`.


def dataset_dir(workdir: str) -> str:
  return os.path.join(workdir, "dataset")


def encodings_path(workdir: str) -> str:
  """Where ENet's encodings of the dataset environments are stored (beside the dataset)."""
  return os.path.join(dataset_dir(workdir), "encodings.npz")


def load_workdir_dataset(
  config: ml_collections.ConfigDict, workdir: str, *, load_enet: bool = False
):
  """Loads `<workdir>/dataset`, checking it exists and matches `config.dim`."""
  from mpnet_jax import data  # The data layer is only needed by the stages.

  directory = dataset_dir(workdir)
  if not os.path.exists(os.path.join(directory, "dataset.json")):
    raise FileNotFoundError(f"No dataset in {directory}; run --mode=generate first.")
  ds = data.load_dataset(directory, load_enet=load_enet)
  if ds.dim != config.dim:
    raise ValueError(
      f"config.dim is {config.dim} but the dataset in {directory} has dimension {ds.dim}."
    )
  return ds


def build_enet(config: ml_collections.ConfigDict) -> models.ENet:
  return models.ENet(hidden=tuple(config.enet.hidden), latent=config.enet.latent)


def build_pnet(config: ml_collections.ConfigDict) -> models.PNet:
  return models.PNet(
    out_dim=config.dim,
    hidden=tuple(config.pnet.hidden),
    dropout_rate=config.pnet.dropout_rate,
    num_dropout_layers=config.pnet.num_dropout_layers,
  )


def _init_state(model, inputs: tuple, tx, seed: int) -> TrainState:
  key, dropout = jax.random.split(jax.random.PRNGKey(seed))
  params = model.init(key, *inputs)["params"]
  return TrainState(
    params, tx.init(params), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), dropout
  )


def enet_template(config: ml_collections.ConfigDict, cloud_size: int) -> TrainState:
  """A freshly initialised ENet state (also the restore target)."""
  tx = make_optimizer(config.enet)
  return _init_state(
    build_enet(config), (jnp.zeros((1, cloud_size * config.dim)),), tx, config.seed
  )


def pnet_template(config: ml_collections.ConfigDict) -> TrainState:
  """A freshly initialised PNet state (also the restore target)."""
  tx = make_optimizer(config.pnet)
  width = config.enet.latent + 2 * config.dim
  return _init_state(build_pnet(config), (jnp.zeros((1, width)),), tx, config.seed + 1)


def _flat(clouds: np.ndarray) -> np.ndarray:
  return clouds.reshape(clouds.shape[0], -1).astype(np.float32)


def pretrain_enet(config: ml_collections.ConfigDict, workdir: str) -> TrainState:
  """Trains ENet on the ENet cloud set, then stores the dataset's encodings.

  Validation is the reconstruction loss on the dataset's own environment clouds.
  Writes `<workdir>/checkpoints/enet/`, `logs/enet.jsonl`, `plots/enet_curve.png`
  and `dataset/encodings.npz` (`env_ids [E]`, `encodings [E, latent]`).
  """
  ds = load_workdir_dataset(config, workdir, load_enet=True)
  if ds.enet_clouds is None or len(ds.enet_clouds) == 0:
    raise ValueError(
      f"The dataset in {dataset_dir(workdir)} has no ENet cloud set (data.num_enet_clouds)."
    )
  enet = build_enet(config)
  tx = make_optimizer(config.enet)
  state = enet_template(config, ds.clouds.shape[1])
  train_step, loss_fn = make_enet_step(enet, tx, penalty=config.enet.penalty)
  val = jnp.asarray(_flat(ds.clouds))
  eval_fn = jax.jit(lambda p: loss_fn(p, val))
  state = fit(
    stage="enet",
    workdir=workdir,
    state=state,
    train_step=train_step,
    train_data=_flat(ds.enet_clouds),
    eval_fn=eval_fn,
    num_epochs=config.enet.epochs,
    batch_size=config.enet.batch_size,
    seed=config.seed,
    metadata={"config": config.to_dict(), "stage": "enet"},
    checkpoint_every=config.enet.checkpoint_every,
  )
  codes = jax.jit(lambda p, x: enet.apply({"params": p}, x, method=enet.encode))(state.params, val)
  path = encodings_path(workdir)
  tmp = path + ".tmp.npz"
  np.savez(tmp, env_ids=ds.env_ids, encodings=np.asarray(codes, np.float32))
  os.replace(tmp, path)
  return state


def load_encodings(workdir: str, env_ids: np.ndarray) -> np.ndarray:
  """`[len(env_ids), latent]` encodings of the given environments."""
  path = encodings_path(workdir)
  if not os.path.exists(path):
    raise FileNotFoundError(f"No ENet encodings at {path}; run --mode=pretrain_enet first.")
  with np.load(path) as z:
    ids, codes = z["env_ids"], z["encodings"]
  rows = {int(e): i for i, e in enumerate(ids)}
  missing = [int(e) for e in env_ids if int(e) not in rows]
  if missing:
    raise ValueError(f"{path} has no encodings for environments {missing}; rerun pretrain_enet.")
  return codes[[rows[int(e)] for e in env_ids]]


def pretrain_pnet(config: ml_collections.ConfigDict, workdir: str) -> TrainState:
  """Trains PNet on every transition of the training paths (MSE, dropout on).

  Validation MSE (dropout off) on the seen environments' validation paths is
  logged each epoch. Writes `<workdir>/checkpoints/pnet/`, `logs/pnet.jsonl`
  and `plots/pnet_curve.png`.
  """
  ds = load_workdir_dataset(config, workdir)
  pnet = build_pnet(config)
  tx = make_optimizer(config.pnet)
  state = pnet_template(config)
  train_step, eval_loss = make_pnet_step(pnet, tx)

  def samples(split):
    codes = load_encodings(workdir, split.env_ids)
    if codes.shape[1] != config.enet.latent:
      raise ValueError(
        f"Encodings have width {codes.shape[1]} but config.enet.latent is {config.enet.latent}."
      )
    return pnet_samples(codes, split.paths, split.path_lengths)

  train = samples(ds.split("train", "seen"))
  val = jax.tree_util.tree_map(jnp.asarray, samples(ds.split("val", "seen")))
  eval_fn = jax.jit(lambda p: eval_loss(p, val))
  return fit(
    stage="pnet",
    workdir=workdir,
    state=state,
    train_step=train_step,
    train_data=train,
    eval_fn=eval_fn,
    num_epochs=config.pnet.epochs,
    batch_size=config.pnet.batch_size,
    seed=config.seed,
    metadata={"config": config.to_dict(), "stage": "pnet"},
    checkpoint_every=config.pnet.checkpoint_every,
  )


# ---------------------------------------------------------------------------
# CNet pre-training: regress the analytic collision cost offline.


def build_rnet(config: ml_collections.ConfigDict) -> models.RNet:
  return models.RNet(hidden=tuple(config.rnet.hidden), num_frequencies=config.rnet.num_frequencies)


def build_cnet(config: ml_collections.ConfigDict) -> models.CNet:
  return models.CNet(hidden=tuple(config.cnet.hidden), num_frequencies=config.cnet.num_frequencies)


def point_net_inputs(config: ml_collections.ConfigDict) -> tuple[jax.Array, ...]:
  """Sample `(encoding [E], point [D], goal [D])` to initialise an RNet or a CNet."""
  return (jnp.zeros((config.enet.latent,)), jnp.zeros((config.dim,)), jnp.zeros((config.dim,)))


def cnet_template(config: ml_collections.ConfigDict) -> TrainState:
  """A freshly initialised CNet state (also the restore target)."""
  tx = make_optimizer(config.cnet)
  return _init_state(build_cnet(config), point_net_inputs(config), tx, config.seed + 3)


def cnet_samples(
  envs: list,
  clouds: np.ndarray,
  *,
  lines_per_env: int,
  points_per_line: int,
  seed: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
  """CNet's regression samples: points of random free start/goal lines.

  For each environment, `lines_per_env` start/goal pairs are drawn uniformly in
  the free space (`Environment.sample_free`, seeded by `(seed, env_id)`), and
  `points_per_line` equidistant points of each straight segment, start and goal
  included, are labelled with the analytic cost
  `c(x) = sigmoid(-min_m ||x - o_m||)` of the environment's cloud.

  Args:
    envs: `[N]` `mpnet_jax.data.Environment`s.
    clouds: `[N, M, D]` their obstacle clouds.
    lines_per_env: start/goal pairs per environment.
    points_per_line: points per segment (>= 2).
    seed: sampling seed.

  Returns:
    `env_index [S]` int32 (row into `envs`), `points [S, D]`, `goals [S, D]`
    and `targets [S]` float32, with `S = N * lines_per_env * points_per_line`.
  """
  if len(envs) != len(clouds):
    raise ValueError(f"`clouds` has {len(clouds)} rows, expected {len(envs)} (one per env).")
  if lines_per_env < 1 or points_per_line < 2:
    raise ValueError(
      f"cnet.lines_per_env must be >= 1 and cnet.points_per_line >= 2, got "
      f"{lines_per_env} and {points_per_line}."
    )
  t = np.linspace(0.0, 1.0, points_per_line)[None, :, None]  # [1, K, 1]
  points, goals = [], []
  for env in envs:
    ends = env.sample_free(np.random.default_rng([seed, env.env_id, 11]), 2 * lines_per_env)
    start, goal = ends[:lines_per_env, None], ends[lines_per_env:, None]  # [L, 1, D]
    points.append((start + t * (goal - start)).reshape(-1, env.dim))
    goals.append(
      np.broadcast_to(goal, (lines_per_env, points_per_line, env.dim)).reshape(-1, env.dim)
    )
  points = np.stack(points).astype(np.float32)  # [N, L * K, D]
  goals = np.stack(goals).astype(np.float32)
  cost = jax.jit(
    lambda p, c: jax.lax.map(
      lambda a: jax.nn.sigmoid(-losses.nearest_distance(a[0], a[1])), (p, c), batch_size=16
    )
  )
  targets = np.asarray(cost(points, jnp.asarray(clouds, jnp.float32)), np.float32)
  n, per_env, d = points.shape
  index = np.repeat(np.arange(n, dtype=np.int32), per_env)
  return index, points.reshape(-1, d), goals.reshape(-1, d), targets.reshape(-1)


def make_cnet_step(cnet: models.CNet, tx: optax.GradientTransformation, encodings: jax.Array):
  """`train_step(state, (env_index, points, goals, targets)) -> (state, {'loss'})` for CNet.

  The loss is the MSE between CNet and the analytic cost; `encodings [N, E]`
  are looked up by `env_index`.
  """

  def loss_fn(params, batch):
    index, points, goals, targets = batch
    pred = cnet.apply({"params": params}, encodings[index], points, goals)
    return jnp.mean(jnp.square(pred - targets))

  def train_step(state: TrainState, batch):
    loss, grads = jax.value_and_grad(loss_fn)(state.params, batch)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    return state._replace(params=params, opt_state=opt_state, step=state.step + 1), {"loss": loss}

  return train_step, loss_fn


def cnet_env_ids(config: ml_collections.ConfigDict, ds) -> np.ndarray:
  """Ids of CNet's training environments: the first `cnet.num_envs` that are not unseen."""
  from mpnet_jax import data

  n = config.cnet.num_envs
  spec = {"data": dict(ds.config["data"], num_enet_clouds=n)}
  total = data.num_environments(config.env) - len(ds.unseen_envs)
  if not 1 <= n <= total:
    raise ValueError(
      f"config.cnet.num_envs is {n}; expected 1 .. {total} ({config.env!r} environments "
      "besides the unseen ones)."
    )
  return data.enet_env_ids(spec)


def pretrain_cnet(config: ml_collections.ConfigDict, workdir: str) -> TrainState:
  """Pre-trains CNet offline to regress the analytic collision cost.

  Environments are the first `config.cnet.num_envs` ids that are not unseen
  (the seed used 5000 Simple2D environments), with the clouds the dataset
  generator gives them, encoded by the trained ENet. Samples are points of
  random free start/goal lines (`cnet_samples`). Validation is the same
  regression on the dataset's unseen environments (its seen ones when it has
  none). Writes `<workdir>/checkpoints/cnet/`, `logs/cnet.jsonl` and
  `plots/cnet_curve.png`.
  """
  from mpnet_jax import data
  from mpnet_jax.data import datasets

  ds = load_workdir_dataset(config, workdir)
  if "env" not in ds.config:
    raise ValueError(
      f"The dataset in {dataset_dir(workdir)} was not generated from environments "
      "(MPNet-format data); CNet pre-training needs `--mode=generate` data."
    )
  env_seed = ds.config["data"]["env_seed"]
  enet = build_enet(config)
  enet_state = jax.eval_shape(lambda: enet_template(config, ds.clouds.shape[1]))
  enet_params = restore_params(workdir, "enet", enet_state)
  encode = jax.jit(
    lambda x: jax.lax.map(
      lambda c: enet.apply({"params": enet_params}, c, method=enet.encode), x, batch_size=256
    )
  )
  ids = cnet_env_ids(config, ds)
  envs = [data.make_environment(config.env, int(i), env_seed) for i in ids]
  clouds = np.stack([datasets.environment_cloud(ds.config, int(i)) for i in ids])
  codes = encode(jnp.asarray(_flat(clouds)))
  c = config.cnet
  kw = dict(lines_per_env=c.lines_per_env, points_per_line=c.points_per_line)
  train_data = cnet_samples(envs, clouds, seed=config.seed, **kw)

  group = "unseen" if len(ds.unseen_envs) else "seen"
  rows = np.flatnonzero(np.isin(ds.env_ids, ds.unseen_envs if group == "unseen" else ds.seen_envs))
  val_envs = [data.make_environment(config.env, int(ds.env_ids[r]), env_seed) for r in rows]
  val = cnet_samples(val_envs, ds.clouds[rows], seed=config.seed + 1, **kw)
  val_codes = jnp.asarray(load_encodings(workdir, ds.env_ids[rows]))

  cnet = build_cnet(config)
  tx = make_optimizer(c)
  train_step, _ = make_cnet_step(cnet, tx, codes)
  _, val_loss = make_cnet_step(cnet, tx, val_codes)
  val = tuple(jnp.asarray(a) for a in val)
  return fit(
    stage="cnet",
    workdir=workdir,
    state=cnet_template(config),
    train_step=train_step,
    train_data=train_data,
    eval_fn=jax.jit(lambda p: val_loss(p, val)),
    num_epochs=c.epochs,
    batch_size=c.batch_size,
    seed=config.seed,
    metadata={"config": config.to_dict(), "stage": "cnet", "val_group": group},
    checkpoint_every=c.checkpoint_every,
  )
