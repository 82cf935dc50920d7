"""Training loops: ENet, PNet and CNet pre-training, and meta-training, with Orbax resume.

The loops here are the stateful layer: they shuffle fixed-shape arrays on the
host, run one jitted `lax.scan` over the minibatches of each epoch, evaluate,
write JSON-lines metrics and learning-curve plots, and checkpoint. The steps
they scan are pure: `train_step(state, batch) -> (state, metrics)`.

Meta-training (`meta_train`, the seed's chapter 3) treats environments as
tasks: each jitted `meta_step(state, tasks) -> (state, metrics)` adapts PNet
with A steps of the unsupervised `L_adapt` per environment and updates the
meta-parameters on the supervised `L_meta` (MAML, FOMAML, Meta-SGD) or moves
PNet towards the adapted parameters (Reptile). `make_meta_problem` builds the
losses and inner loop of a method, with the analytic, RNet or CNet collision
term; evaluation adapts a meta-learned model with the same object
(`meta_adapt(problem, restore_meta_params(config, workdir), task, steps=A)`).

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

from mpnet_jax import adaptation, checkpointing, losses, meta, models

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


def _append_log(workdir: str, stage: str, row: Mapping[str, Any]) -> None:
  with open(_log_path(workdir, stage), "a") as f:
    f.write(json.dumps(row) + "\n")


def _resume(workdir: str, stage: str, state):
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
  ckpt, state, start_epoch = _resume(workdir, stage, state)
  if eval_fn is not None and not read_log(workdir, stage):
    _append_log(workdir, stage, {"epoch": 0, "step": 0, "val_loss": float(eval_fn(state.params))})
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
    _append_log(workdir, stage, row)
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


def _point_net_inputs(config: ml_collections.ConfigDict) -> tuple[jax.Array, ...]:
  """Sample `(encoding [E], point [D], goal [D])` to initialise an RNet or a CNet."""
  return (jnp.zeros((config.enet.latent,)), jnp.zeros((config.dim,)), jnp.zeros((config.dim,)))


def cnet_template(config: ml_collections.ConfigDict) -> TrainState:
  """A freshly initialised CNet state (also the restore target)."""
  tx = make_optimizer(config.cnet)
  return _init_state(build_cnet(config), _point_net_inputs(config), tx, config.seed + 3)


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


# ---------------------------------------------------------------------------
# Meta-training: environments are tasks; A steps of L_adapt inside, L_meta outside.

META_METHODS = ("maml", "fomaml", "reptile", "metasgd")
META_COLLISIONS = ("analytic", "rnet", "cnet")


class MetaState(NamedTuple):
  """Meta-training state saved in checkpoints.

  Attributes:
    params: the meta-parameters, a dict with `'pnet'` (PNet's initial
      parameters), `'alpha'` (Meta-SGD's per-parameter rates, shaped like
      `'pnet'`) and `'rnet'` or `'cnet'` (the learned collision term).
    opt_state: outer optax state (Reptile: of the parameters besides `'pnet'`).
    step: `[]` int32 meta-steps taken, skipped ones included.
    epoch: `[]` int32 epochs completed.
    skipped: `[]` int32 meta-steps skipped for a non-finite loss or gradient.
  """

  params: Params
  opt_state: Any
  step: jax.Array  # []
  epoch: jax.Array  # []
  skipped: jax.Array  # []


class MetaProblem(NamedTuple):
  """The losses and inner loop of a meta-learning method, for training and test time.

  Attributes:
    adapt_loss: `(theta, task[, loss_params]) -> []`, the method's `L_adapt`.
    meta_loss: `(theta, task) -> []`, `L_meta` (needs `task.expert`).
    path_l2: `(theta, task) -> [P]`, the per-path L2 that `meta_loss` averages.
    split: `meta_params -> meta.InnerSplit(theta, tx, loss_params)`: PNet's
      parameters, the inner optimiser (clipped SGD with `meta.alpha`, or
      clipped Meta-SGD with the learned rates) and the RNet/CNet parameters
      (None for the analytic term).
    order: 2 or 1, the order of the meta-gradient.
  """

  adapt_loss: Callable[..., jax.Array]
  meta_loss: Callable[[Params, Any], jax.Array]
  path_l2: Callable[[Params, Any], jax.Array]
  split: Callable[[Params], meta.InnerSplit]
  order: int


def check_meta_config(config: ml_collections.ConfigDict) -> None:
  """Raises a ValueError naming the first bad `config.meta` field."""
  m = config.meta
  if m.method not in META_METHODS:
    raise ValueError(f"config.meta.method is {m.method!r}; expected one of {META_METHODS}.")
  if m.collision not in META_COLLISIONS:
    raise ValueError(
      f"config.meta.collision is {m.collision!r}; expected one of {META_COLLISIONS}."
    )
  if not isinstance(m.msl, bool):
    raise ValueError(f"config.meta.msl must be a bool, got {m.msl!r}.")
  if m.msl and m.method == "reptile":
    raise ValueError("config.meta.msl=True needs a gradient method; Reptile has no outer loss.")
  for field in ("inner_steps", "steps_per_epoch", "tasks_per_step", "paths_per_task"):
    value = m[field]
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
      raise ValueError(f"config.meta.{field} must be an int >= 1, got {value!r}.")
  for field in ("epochs", "val_steps", "task_batch_size"):
    if isinstance(m[field], bool) or not isinstance(m[field], int) or m[field] < 0:
      raise ValueError(f"config.meta.{field} must be an int >= 0, got {m[field]!r}.")
  if m.metasgd_order not in (1, 2):
    raise ValueError(f"config.meta.metasgd_order must be 1 or 2, got {m.metasgd_order!r}.")
  if m.msl and not m.msl_epochs > 0:
    raise ValueError(f"config.meta.msl_epochs must be > 0, got {m.msl_epochs!r}.")


def meta_stage_name(config: ml_collections.ConfigDict) -> str:
  """Checkpoint and log name of a meta-training run, e.g. 'meta_fomaml_rnet', 'meta_maml_msl'.

  Checkpoints are `<workdir>/checkpoints/<name>/`, the log `logs/<name>.jsonl`.
  """
  check_meta_config(config)
  m = config.meta
  name = f"meta_{m.method}"
  if m.collision != "analytic":
    name += f"_{m.collision}"
  return name + ("_msl" if m.msl else "")


def _meta_order(config: ml_collections.ConfigDict) -> int:
  m = config.meta
  return {"maml": 2, "fomaml": 1, "reptile": 1, "metasgd": m.metasgd_order}[m.method]


def make_meta_problem(
  config: ml_collections.ConfigDict, *, rho: float | None = None, remat: bool | None = None
) -> MetaProblem:
  """The method's `L_adapt`, `L_meta` and inner loop, from `config.meta`.

  Training and test time use the same object: evaluation adapts a meta-learned
  model with `meta_adapt(problem, restore_meta_params(config, workdir), task,
  steps=A)`, which applies the right collision term and, for Meta-SGD, the
  learned rates.

  Args:
    config: the experiment config.
    rho: analytic collision weight (default `config.meta.rho`); RNet and CNet
      ignore it (their analytic weight is 1 and 0).
    remat: `jax.checkpoint` the rollout steps (default `config.meta.remat`).

  Returns:
    A `MetaProblem`.
  """
  from mpnet_jax import evaluation  # Evaluation imports this module.

  check_meta_config(config)
  m = config.meta
  spec = evaluation.rollout_spec(config, remat=m.remat if remat is None else remat)
  apply_fn = evaluation.pnet_apply_fn(config)
  temperature = m.temperature or None
  if m.collision == "analytic":
    adapt_loss = adaptation.make_adapt_loss(
      apply_fn, spec, rho=m.rho if rho is None else rho, temperature=temperature
    )
  else:
    net = build_rnet(config) if m.collision == "rnet" else build_cnet(config)
    adapt_loss = adaptation.make_adapt_loss(
      apply_fn,
      spec,
      rho=1.0 if m.collision == "rnet" else 0.0,
      temperature=temperature,
      collision_fn=adaptation.point_net_collision_fn(net),
    )
  clip = m.inner_clipnorm

  def split(meta_params: Params) -> meta.InnerSplit:
    if m.method == "metasgd":
      tx = meta.meta_sgd(meta_params["alpha"])
      tx = optax.chain(optax.clip_by_global_norm(clip), tx) if clip else tx
    else:
      tx = adaptation.inner_optimizer(m.alpha, clip)
    loss_params = None if m.collision == "analytic" else meta_params[m.collision]
    return meta.InnerSplit(meta_params["pnet"], tx, loss_params)

  return MetaProblem(
    adapt_loss=adapt_loss,
    meta_loss=adaptation.make_meta_loss(apply_fn, spec),
    path_l2=lambda theta, task: adaptation.path_l2(apply_fn, theta, task, spec),
    split=split,
    order=_meta_order(config),
  )


def meta_adapt(
  problem: MetaProblem, meta_params: Params, task: Any, *, steps: int
) -> tuple[Params, jax.Array]:
  """Adapts a meta-learned PNet to one task with `steps` steps of its own `L_adapt`.

  Pure and jittable (close over `problem` and `steps`).

  Args:
    problem: from `make_meta_problem`.
    meta_params: from `restore_meta_params` (or `MetaState.params`).
    task: one `adaptation.PathTask` (its `expert` is not used).
    steps: number of adaptation steps A.

  Returns:
    `(adapted PNet parameters, losses [steps])`, `L_adapt` before each step.
  """
  theta, tx, loss_params = problem.split(meta_params)
  return meta.adapt(
    problem.adapt_loss, theta, task, inner_tx=tx, num_steps=steps, loss_params=loss_params
  )


def meta_outer_optimizer(config: ml_collections.ConfigDict) -> optax.GradientTransformation:
  """`chain(clip_by_global_norm(meta.clipnorm), <meta.outer_optimizer>(meta.beta))`."""
  m = config.meta
  view = ml_collections.ConfigDict(
    {"optimizer": m.outer_optimizer, "learning_rate": m.beta, "clipnorm": m.clipnorm}
  )
  return make_optimizer(view)


def _outer_part(params: Params, method: str) -> Params:
  """The meta-parameters the outer optimiser updates (Reptile moves 'pnet' itself)."""
  return {k: v for k, v in params.items() if k != "pnet"} if method == "reptile" else params


def make_meta_step(
  problem: MetaProblem,
  outer_tx: optax.GradientTransformation,
  *,
  method: str,
  inner_steps: int,
  msl_epochs: float | None = None,
  reptile_step_size: float = 1.0,
  task_batch_size: int | None = None,
):
  """The pure meta-step `meta_step(state, tasks) -> (state, metrics)`.

  * MAML / FOMAML / Meta-SGD: `meta.meta_value_and_grad` of `L_meta` after
    `inner_steps` steps of `L_adapt` (with the MAML++ multi-step loss when
    `msl_epochs` is set, annealed by `state.epoch`), then one `outer_tx` step
    on every meta-parameter.
  * Reptile: each task adapts PNet (`meta.adapt`, vmapped) and
    `meta.reptile_update` moves PNet towards the mean adapted parameters. A
    learned collision term has no Reptile update; it takes an `outer_tx` step
    on its first-order `L_meta` gradient through the adaptation (one
    `meta.meta_value_and_grad(..., return_adapted=True)` gives both).

  A step whose loss, gradient or new parameters are not all finite leaves the
  parameters and optimiser state as they were and counts one skip.

  Args:
    problem: from `make_meta_problem`.
    outer_tx: the outer optimiser (see `meta_outer_optimizer`).
    method: one of `META_METHODS`.
    inner_steps: A.
    msl_epochs: MSL annealing epochs, or None for the final-step loss only.
    reptile_step_size: Reptile's outer step size.
    task_batch_size: tasks vmapped per `lax.map` step (None: one at a time).

  Returns:
    `meta_step(state: MetaState, tasks: PathTask [T, ...]) -> (MetaState,
    {'loss', 'finite', 'grad_norm'})`, where `loss` is the mean `L_meta` after
    adaptation (MSL: the weighted sum over steps).
  """
  if method not in META_METHODS:
    raise ValueError(f"method is {method!r}; expected one of {META_METHODS}.")
  grad_kw = dict(num_steps=inner_steps, order=problem.order, task_batch_size=task_batch_size)

  def gradient_step(state: MetaState, tasks):
    weights = None
    if msl_epochs is not None:
      weights = meta.msl_weights(inner_steps, state.epoch, msl_epochs)
    loss, grads = meta.meta_value_and_grad(
      problem.adapt_loss,
      problem.meta_loss,
      state.params,
      tasks,
      inner_tx=problem.split,
      msl_weights=weights,
      **grad_kw,
    )
    updates, opt_state = outer_tx.update(grads, state.opt_state, state.params)
    return loss, grads, optax.apply_updates(state.params, updates), opt_state

  def reptile_step(state: MetaState, tasks):
    theta, tx, loss_params = problem.split(state.params)
    rest = _outer_part(state.params, "reptile")
    if rest:  # The learned collision term follows L_meta's gradient.
      loss, grads, adapted = meta.meta_value_and_grad(
        problem.adapt_loss,
        problem.meta_loss,
        rest,
        tasks,
        inner_tx=lambda r: problem.split(dict(state.params, **r)),
        return_adapted=True,
        **grad_kw,
      )
      updates, opt_state = outer_tx.update(grads, state.opt_state, rest)
      rest = optax.apply_updates(rest, updates)
    else:
      adapt = lambda t: meta.adapt(
        problem.adapt_loss, theta, t, inner_tx=tx, num_steps=inner_steps, loss_params=loss_params
      )[0]
      adapted = jax.vmap(adapt)(tasks)
      loss = jnp.mean(jax.vmap(problem.meta_loss)(adapted, tasks))
      grads, opt_state = {}, state.opt_state
    pnet = meta.reptile_update(theta, adapted, reptile_step_size)
    return loss, grads, dict(rest, pnet=pnet), opt_state

  def meta_step(state: MetaState, tasks) -> tuple[MetaState, dict[str, jax.Array]]:
    step_fn = reptile_step if method == "reptile" else gradient_step
    loss, grads, params, opt_state = step_fn(state, tasks)
    ok = jnp.isfinite(loss) & meta.is_finite_tree(grads) & meta.is_finite_tree(params)
    keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)
    state = MetaState(
      params=keep(params, state.params),
      opt_state=keep(opt_state, state.opt_state),
      step=state.step + 1,
      epoch=state.epoch,
      skipped=state.skipped + jnp.where(ok, 0, 1).astype(state.skipped.dtype),
    )
    return state, {"loss": loss, "finite": ok, "grad_norm": optax.tree.norm(grads)}

  return meta_step


def meta_step_from_config(config: ml_collections.ConfigDict, problem: MetaProblem):
  """`make_meta_step` with the options and the outer optimiser of `config.meta`."""
  m = config.meta
  return make_meta_step(
    problem,
    meta_outer_optimizer(config),
    method=m.method,
    inner_steps=m.inner_steps,
    msl_epochs=m.msl_epochs if m.msl else None,
    reptile_step_size=m.reptile_step_size,
    task_batch_size=m.task_batch_size or None,
  )


def _meta_params(config: ml_collections.ConfigDict, pnet: Params, cnet: Params | None) -> Params:
  """Meta-parameters around PNet's (and CNet's): Meta-SGD rates, a fresh RNet."""
  m = config.meta
  params = {"pnet": pnet}
  if m.method == "metasgd":
    params["alpha"] = jax.tree_util.tree_map(lambda p: jnp.full(p.shape, m.alpha, p.dtype), pnet)
  if m.collision == "rnet":
    key = jax.random.PRNGKey(config.seed + 2)
    params["rnet"] = build_rnet(config).init(key, *_point_net_inputs(config))["params"]
  elif m.collision == "cnet":
    params["cnet"] = cnet
  return params


def meta_params_template(config: ml_collections.ConfigDict) -> Params:
  """Freshly initialised meta-parameters (see `MetaState.params`), nothing restored."""
  check_meta_config(config)
  cnet = cnet_template(config).params if config.meta.collision == "cnet" else None
  return _meta_params(config, pnet_template(config).params, cnet)


def _meta_state(config: ml_collections.ConfigDict, params: Params) -> MetaState:
  part = _outer_part(params, config.meta.method)
  zero = jnp.zeros((), jnp.int32)
  return MetaState(params, meta_outer_optimizer(config).init(part), zero, zero, zero)


def init_meta_state(config: ml_collections.ConfigDict, workdir: str) -> MetaState:
  """The starting meta-state: pre-trained PNet (and CNet), Meta-SGD rates `meta.alpha`.

  RNet is randomly initialised, with a zero output layer (so it starts as the
  analytic term).
  """
  check_meta_config(config)
  pnet = restore_params(workdir, "pnet", jax.eval_shape(lambda: pnet_template(config)))
  cnet = None
  if config.meta.collision == "cnet":
    cnet = restore_params(workdir, "cnet", jax.eval_shape(lambda: cnet_template(config)))
  return _meta_state(config, _meta_params(config, pnet, cnet))


def restore_meta_params(config: ml_collections.ConfigDict, workdir: str) -> Params:
  """The meta-parameters of the latest checkpoint of `meta_stage_name(config)`.

  Returns:
    A dict with `'pnet'` (PNet's meta-learned parameters) and, as the method
    has them, `'alpha'` (Meta-SGD's learned per-parameter rates, shaped like
    `'pnet'`), `'rnet'` or `'cnet'` (the learned collision term). Adapt them
    with `meta_adapt(make_meta_problem(config), params, task, steps=A)`.

  Raises:
    FileNotFoundError: if there is no such checkpoint.
  """
  stage = meta_stage_name(config)
  directory = os.path.join(workdir, "checkpoints", stage)
  ckpt = checkpointing.Checkpointer(directory)
  if ckpt.latest_step() is None:
    raise FileNotFoundError(
      f"No {stage!r} checkpoint in {directory}; run --mode=meta_train with this config first."
    )
  state = ckpt.restore(jax.eval_shape(lambda: _meta_state(config, meta_params_template(config))))
  ckpt.close()
  return state.params


def make_meta_validator(problem: MetaProblem, *, steps: int):
  """Jitted `validate(meta_params, tasks, path_mask) -> [E, 2]`: per-env L_meta sums.

  Each environment of `tasks` (a `PathTask` of `[E, ...]` arrays with
  `expert [E, P, N, D]`) is adapted with `steps` steps of the method's own
  `L_adapt` (`meta_adapt`). Row `e` holds the sums of the per-path L2 over its
  real paths (`path_mask [E, P]`), before and after adaptation; divide by the
  path counts for means.
  """

  def env_sums(meta_params, task, mask):
    theta = problem.split(meta_params).theta
    adapted = meta_adapt(problem, meta_params, task, steps=steps)[0] if steps else theta
    weights = mask.astype(task.expert.dtype)
    before = jnp.sum(problem.path_l2(theta, task) * weights)
    return jnp.stack([before, jnp.sum(problem.path_l2(adapted, task) * weights)])

  @jax.jit
  def validate(meta_params, tasks, path_mask):
    return jax.lax.map(lambda a: env_sums(meta_params, *a), (tasks, path_mask))

  return validate


def load_split_problems(workdir: str, ds, name: str, group: str) -> dict[str, Any]:
  """A split's problems (`evaluation.split_problems`) as NumPy arrays, with `env_ids`."""
  from mpnet_jax import evaluation

  split = ds.split(name, group)
  problems = evaluation.split_problems(ds, split, load_encodings(workdir, split.env_ids))
  problems["task"] = jax.tree_util.tree_map(np.asarray, problems["task"])
  problems["env_ids"] = split.env_ids
  return problems


def sample_meta_batch(
  problems: Mapping[str, Any], rng: np.random.Generator, num_tasks: int, num_paths: int
) -> tuple[adaptation.PathTask, np.ndarray]:
  """Samples `num_tasks` environments and `num_paths` real paths of each.

  Environments are drawn without replacement (with, when there are fewer),
  and so are the paths of each.

  Args:
    problems: from `evaluation.split_problems` of a training split.
    rng: NumPy generator.
    num_tasks: T.
    num_paths: K.

  Returns:
    `(task, expert_mask)`: a `PathTask` of `[T, ...]` arrays whose `expert` is
    the padded `[T, K, W, D]` waypoints, and their `[T, K, W]` mask.
  """
  task, path_mask = problems["task"], problems["path_mask"]
  num_envs = path_mask.shape[0]
  envs = rng.choice(num_envs, num_tasks, replace=num_tasks > num_envs)
  paths = []
  for e in envs:
    real = np.flatnonzero(path_mask[e])
    if not real.size:
      raise ValueError(f"Training environment row {e} has no training paths.")
    paths.append(rng.choice(real, num_paths, replace=num_paths > real.size))
  paths = np.stack(paths)
  pick = lambda a: a[envs[:, None], paths]
  batch = adaptation.PathTask(
    encoding=task.encoding[envs],
    cloud=task.cloud[envs],
    starts=pick(task.starts),
    goals=pick(task.goals),
    expert=pick(problems["expert"]).astype(np.float32),
  )
  return batch, pick(problems["expert_mask"])


def plot_meta_curves(
  workdir: str,
  stages: tuple[str, ...] | None = None,
  keys: tuple[str, ...] = ("val_seen_loss", "val_unseen_loss"),
) -> str:
  """Overlays the validation `L_meta` of meta-training runs (the seed's Figure 4.2).

  Args:
    workdir: experiment directory.
    stages: stage names; None takes every `logs/meta_*.jsonl`.
    keys: logged values, one panel each.

  Returns:
    The path of `<workdir>/plots/meta_val_curves.png`.
  """
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  if stages is None:
    names = sorted(os.listdir(os.path.join(workdir, "logs")))
    stages = tuple(
      n[: -len(".jsonl")] for n in names if n.startswith("meta_") and n.endswith(".jsonl")
    )
  fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.5), squeeze=False)
  for ax, key in zip(axes[0], keys, strict=True):
    for stage in stages:
      rows = [r for r in read_log(workdir, stage) if r.get(key) is not None]
      ax.plot([r["epoch"] for r in rows], [r[key] for r in rows], marker="o", ms=3, label=stage)
    ax.set_xlabel("epoch")
    ax.set_ylabel(f"{key} (L_meta)")
    ax.legend(fontsize=7)
  fig.tight_layout()
  path = os.path.join(workdir, "plots", "meta_val_curves.png")
  os.makedirs(os.path.dirname(path), exist_ok=True)
  fig.savefig(path, dpi=120)
  plt.close(fig)
  return path


def meta_train(
  config: ml_collections.ConfigDict, workdir: str, *, progress: bool = True
) -> MetaState:
  """Meta-trains PNet from its pre-trained checkpoint (`--mode=meta_train`).

  Each meta-step samples `meta.tasks_per_step` seen training environments and
  `meta.paths_per_task` of their training paths, whose expert paths are
  resampled to `rollout.num_points` equidistant points; `meta.inner_steps`
  steps of `L_adapt` adapt PNet per environment, and the outer step follows
  `meta.method` (see `make_meta_step`). Batches depend only on
  `(config.seed, step)`, so a resumed run sees those of an uninterrupted one.

  After each epoch of `meta.steps_per_epoch` steps, every seen and unseen
  validation environment is adapted with `meta.val_steps` steps and the mean
  `L_meta` is logged (the seed's Figure 4.2 protocol), with the epoch-0 row
  that of the starting model. Log rows (`logs/<stage>.jsonl`, stage
  `meta_stage_name(config)`): `epoch`, `step`, `train_loss` (mean over the
  epoch's finite steps), `skipped` (total skipped steps), `skipped_epoch`,
  `val_seen_loss`, `val_unseen_loss` (after adaptation),
  `val_seen_loss_unadapted`, `val_unseen_loss_unadapted` and `seconds`.
  Writes `checkpoints/<stage>/` (resumed from), `plots/<stage>_curve.png` and
  `plots/meta_val_curves.png` (every meta run of the workdir).

  Returns:
    The final `MetaState`.
  """
  stage = meta_stage_name(config)
  m = config.meta
  ds = load_workdir_dataset(config, workdir)
  problem = make_meta_problem(config)
  state = init_meta_state(config, workdir)
  train_problems = load_split_problems(workdir, ds, "train", "seen")
  num_points, order = config.rollout.num_points, config.rollout.order
  resample = jax.jit(lambda p, mask: adaptation.resample_experts(p, mask, num_points, order))
  # Seen and unseen validation environments in one call (one compilation).
  val = load_split_problems(workdir, ds, "val", "all")
  val_task = val["task"]._replace(expert=resample(val["expert"], val["expert_mask"]))
  val_mask = val["path_mask"]
  unseen = np.isin(val["env_ids"], ds.unseen_envs)
  groups = {"seen": ~unseen, "unseen": unseen}
  groups = {g: rows for g, rows in groups.items() if rows.any()}
  validate = make_meta_validator(problem, steps=m.val_steps)

  def val_row(params) -> dict[str, float]:
    sums = np.asarray(validate(params, val_task, jnp.asarray(val_mask)), np.float64)
    row = {}
    for group, rows in groups.items():
      before, after = sums[rows].sum(axis=0) / max(int(val_mask[rows].sum()), 1)
      row[f"val_{group}_loss"] = float(after)
      row[f"val_{group}_loss_unadapted"] = float(before)
    return row

  ckpt, state, start_epoch = _resume(workdir, stage, state)
  if not read_log(workdir, stage):
    _append_log(workdir, stage, {"epoch": 0, "step": 0, **val_row(state.params)})
  meta_step = jax.jit(meta_step_from_config(config, problem))
  metadata = {"config": config.to_dict(), "stage": stage}
  step = int(state.step)
  total = m.epochs * m.steps_per_epoch
  bar = tqdm(total=total, initial=min(step, total), desc=stage, disable=not progress, unit="step")
  for epoch in range(start_epoch, m.epochs):
    t0, skipped0, step_losses = time.time(), int(state.skipped), []
    for _ in range(m.steps_per_epoch):
      batch, mask = sample_meta_batch(
        train_problems,
        np.random.default_rng([config.seed, step]),
        m.tasks_per_step,
        m.paths_per_task,
      )
      tasks = batch._replace(expert=resample(batch.expert, mask))
      state, metrics = meta_step(state, tasks)
      step += 1
      if bool(metrics["finite"]):
        step_losses.append(float(metrics["loss"]))
      bar.update(1)
      bar.set_postfix({"loss": f"{float(metrics['loss']):.4g}", "skipped": int(state.skipped)})
    state = state._replace(epoch=state.epoch + 1)
    row = {
      "epoch": epoch + 1,
      "step": step,
      "train_loss": float(np.mean(step_losses)) if step_losses else None,
      "skipped": int(state.skipped),
      "skipped_epoch": int(state.skipped) - skipped0,
      **val_row(state.params),
    }
    row["seconds"] = round(time.time() - t0, 3)
    _append_log(workdir, stage, row)
    if (epoch + 1) % m.checkpoint_every == 0 or epoch + 1 == m.epochs:
      ckpt.save(epoch + 1, state, metadata=dict(metadata, epoch=epoch + 1), force=True)
  bar.close()
  ckpt.close()
  plot_curves(workdir, stage, keys=("train_loss", *(f"val_{g}_loss" for g in groups)))
  plot_meta_curves(workdir)
  return state
