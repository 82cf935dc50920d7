"""Training loops: one generic `fit` loop, the pure train step, and the ENet, PNet and CNet stages.

`fit(step_fn, batches, eval_fn, ...)` is the only epoch loop of the library:
pre-training and meta-training both run through it. Each epoch it takes the
epoch's batches (which depend only on the seed and the epoch, so a resumed run
sees those of an uninterrupted one), runs the pure `step_fn(state, batch) ->
(state, metrics)` over them (scanned in one jitted call, or one jitted call per
batch), evaluates, appends a JSON-lines log row and checkpoints; it resumes
from the stage's last checkpoint (see `mpnet_jax.experiment.layout`).

`make_train_step(loss_fn, tx)` is the one gradient step of the library:
`value_and_grad`, then `apply_gradients`.

**Config drift.** A stage with a checkpoint, whether it has epochs left or
is finished, compares the config saved with its checkpoint
(`metadata['config']`) with the current one, and refuses to go on with a
ValueError listing every differing dotted field (`old -> new`), unless config
changes are allowed (`fit(..., allow_config_change=True)`, or
`with config_changes_allowed():` around a stage, which the launcher's
`--allow_config_change` does). Allowed, a stage with epochs left trains them
with the new values from its checkpoint, and a finished stage keeps its model
as trained (it is not retrained; a larger epoch count trains on from it, and
a new workdir, or deleting `DIR/checkpoints/<stage>`, trains it afresh).
Some fields may always differ: those that change what no stage computes
(`RESUMABLE_FIELDS`) and, per pre-training stage, the sections it never
reads (`STAGE_FREE_FIELDS`). `finished_stage` applies the same check to a
finished stage without running it (`--mode=all`).
"""

from __future__ import annotations

import contextlib
import contextvars
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from absl import logging

from mpnet_jax.core import losses, models
from mpnet_jax.core.meta import Params
from mpnet_jax.experiment import builders, layout, tasks
from mpnet_jax.experiment.builders import TrainState
from mpnet_jax.runtime import seeds, sharding, watchdog
from mpnet_jax.runtime.progress import bar as progress_bar
from mpnet_jax.viz import reporting

Batch = Any
StepFn = Callable[[Any, Batch], tuple[Any, Mapping[str, jax.Array]]]


# Config fields that may differ between a checkpoint and the run that resumes
# it (`fnmatch` patterns on dotted names): more epochs to continue training, the
# checkpoint cadence and the worker count, and the sections and fields that
# only evaluation, planning or the pipeline's stage list read (no training
# stage reads them, so they do not change a stage's results), and how the work
# is spread or searched (devices, dataset shards, the exact nearest-point grid,
# the rollouts' batched weight gradients).
RESUMABLE_FIELDS = (
  "num_devices",
  "rollout.cloud_grid",
  "rollout.batched_weight_grads",
  "*.epochs",
  "*.checkpoint_every",
  "data.num_workers",
  "data.shard",
  "adapt.rhos",
  "adapt.steps",
  "eval.*",
  "plan.*",
  "planner.*",
  "pipeline.*",
)

# Sections of the config that only later stages read (adaptation and
# meta-training), free for every pre-training stage.
_LATER_SECTIONS = ("adapt.*", "meta.*", "rnet.*", "rollout.*")
# Per pre-training stage, the config fields it never reads, directly or
# through the stages it starts from (ENet's encodings feed PNet and CNet): they
# may differ from its checkpoint's as `RESUMABLE_FIELDS` may.
STAGE_FREE_FIELDS = {
  "enet": _LATER_SECTIONS + ("pnet.*", "cnet.*"),
  "pnet": _LATER_SECTIONS + ("cnet.*",),
  "cnet": _LATER_SECTIONS + ("pnet.*",),
}

_ALLOW_CONFIG_CHANGE = contextvars.ContextVar("allow_config_change", default=False)


@contextlib.contextmanager
def config_changes_allowed(allow: bool = True) -> Iterator[None]:
  """Within the block, resumed stages accept a config that differs from their checkpoint's.

  The launcher's `--allow_config_change` wraps its mode in this, so that
  meta-training (whose `fit` call takes no such argument) follows it too.
  """
  token = _ALLOW_CONFIG_CHANGE.set(bool(allow))
  try:
    yield
  finally:
    _ALLOW_CONFIG_CHANGE.reset(token)


def config_changes(
  saved: Mapping[str, Any], current: Mapping[str, Any], *, stage: str | None = None
) -> list[str]:
  """The dotted fields where `current` differs from `saved`, as `'field: old -> new'` lines.

  Both are config dicts (`config.to_dict()`; tuples and lists compare equal).
  Fields matching `RESUMABLE_FIELDS`, or `STAGE_FREE_FIELDS[stage]`, are left
  out; a field present on one side only is shown as `<absent>` on the other
  (`workdir.config_diff`).
  """
  ignore = RESUMABLE_FIELDS + STAGE_FREE_FIELDS.get(stage, ())
  return layout.config_diff(saved, current, ignore=ignore)


def check_resumed_config(
  saved: Mapping[str, Any] | None,
  current: Mapping[str, Any] | None,
  *,
  stage: str,
  where: str,
  allow: bool,
  finished: bool = False,
) -> None:
  """Refuses a resume whose config differs from the checkpoint's (see `config_changes`).

  Args:
    saved: The checkpoint's config dict (None: nothing to compare).
    current: The run's config dict (None: nothing to compare).
    stage: The stage, for the messages and `STAGE_FREE_FIELDS`.
    where: The checkpoint (e.g. `'epoch 3 in DIR/checkpoints/pnet'`).
    allow: Whether changes are allowed (then logged as a warning).
    finished: Whether the stage has no epochs left: allowed, its model is
      kept as trained, and the messages say so.

  Raises:
    ValueError: listing each differing field (`old -> new`), unless `allow`,
      when they are logged as a warning instead.
  """
  if not saved or not current:
    return
  lines = config_changes(saved, current, stage=stage)
  if not lines:
    return
  listing = "\n  ".join(lines)
  if allow:
    if finished:
      logging.warning(
        "Stage %r is finished (%s) and has %d changed config field(s) (allowed); its model is "
        "kept as trained with the saved values, not retrained:\n  %s",
        stage,
        where,
        len(lines),
        listing,
      )
    else:
      logging.warning(
        "Stage %r resumes from %s with %d changed config field(s) (allowed):\n  %s",
        stage,
        where,
        len(lines),
        listing,
      )
    return
  if finished:
    raise ValueError(
      f"Stage {stage!r} is finished ({where}) and was trained with another config; "
      f"{len(lines)} field(s) differ (saved -> now):\n  {listing}\nIts model would not change. "
      "Rerun with the saved values, use a new --workdir (or delete the checkpoint folder to "
      "train the stage again), or pass --allow_config_change to keep the finished model as "
      "trained (more epochs then train on from it with the new values)."
    )
  raise ValueError(
    f"Stage {stage!r} resumes from {where}, which was trained with another config; "
    f"{len(lines)} field(s) differ (saved -> now):\n  {listing}\nRerun with the saved "
    "values, use a new --workdir, or pass --allow_config_change to go on with the new ones."
  )


def finished_stage(
  config: ml_collections.ConfigDict | Mapping[str, Any],
  workdir: str,
  stage: str,
  epochs: int,
  *,
  allow: bool | None = None,
) -> bool:
  """Whether `stage` is finished (`layout.finished`), its config checked as `fit` checks it.

  `--mode=all` calls this instead of running a finished stage: a finished
  stage whose saved config differs from `config` is refused, or, allowed,
  kept as trained (`check_resumed_config`).

  Args:
    config: The stage's config (a ConfigDict or its dict).
    workdir: The experiment directory.
    stage: The checkpoint stage (`'enet'`, `'pnet'`, `'cnet'`, a meta stage).
    epochs: The stage's epoch count.
    allow: Whether config changes are allowed; None takes
      `config_changes_allowed`'s setting (default False).

  Returns:
    True when the stage has a checkpoint at `epochs` or later.

  Raises:
    ValueError: when it is finished with another config and changes are not
      allowed.
  """
  step = layout.latest_step(workdir, stage)
  if step is None or step < epochs:
    return False
  ckpt = layout.checkpointer(workdir, stage)
  try:
    saved = ckpt.restore_metadata(step).get("config")
  finally:
    ckpt.close()
  current = config.to_dict() if hasattr(config, "to_dict") else dict(config)
  check_resumed_config(
    saved,
    current,
    stage=stage,
    where=f"epoch {step} in {layout.checkpoint_dir(workdir, stage)}",
    allow=_ALLOW_CONFIG_CHANGE.get() if allow is None else allow,
    finished=True,
  )
  return True


def apply_gradients(
  tx: optax.GradientTransformation, grads: Params, opt_state: Any, params: Params
) -> tuple[Params, Any]:
  """One optimiser update: `(new params, new optimiser state)`."""
  updates, opt_state = tx.update(grads, opt_state, params)
  return optax.apply_updates(params, updates), opt_state


def make_train_step(
  loss_fn: Callable[..., jax.Array], tx: optax.GradientTransformation, *, dropout: bool = False
) -> StepFn:
  """The pure `train_step(state, batch) -> (state, metrics)` of `loss_fn(params, batch[, key])`.

  With `dropout`, `loss_fn` also takes a PRNG key: the state's key with the
  step count folded in. `metrics` holds `loss` and `finite`: a step whose
  loss or gradient is not finite leaves the parameters and optimiser state as
  they were (`fit` counts it and stops a stage whose whole epoch is
  non-finite).
  """

  def train_step(state: TrainState, batch):
    args = (batch, jax.random.fold_in(state.rng, state.step)) if dropout else (batch,)
    loss, grads = jax.value_and_grad(loss_fn)(state.params, *args)
    params, opt_state = apply_gradients(tx, grads, state.opt_state, state.params)
    finite = jnp.isfinite(loss) & jnp.all(
      jnp.array([jnp.all(jnp.isfinite(g)) for g in jax.tree_util.tree_leaves(grads)])
    )
    keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new, old)
    params = keep(params, state.params)
    opt_state = keep(opt_state, state.opt_state)
    state = state._replace(params=params, opt_state=opt_state, step=state.step + 1)
    return state, {"loss": loss, "finite": finite}

  return train_step


def make_enet_step(enet: models.ENet, tx: optax.GradientTransformation, *, penalty: float):
  """`(train_step(state, clouds [B, F]) -> (state, {'loss'}), loss_fn)` for ENet."""

  def loss_fn(params, clouds):
    _, rec = enet.apply({"params": params}, clouds)
    return losses.enet_loss(rec, clouds, models.enet_last_encoder_kernel(params), penalty=penalty)

  return make_train_step(loss_fn, tx), loss_fn


def make_pnet_step(
  pnet: models.PNet, tx: optax.GradientTransformation, *, mixture: tuple[int, float] = (0, 1.0)
):
  """`(train_step(state, (inputs [B, F], targets [B, D])), eval_loss)` for PNet.

  Dropout is on during training; each step folds the step count into the key. The
  loss is the MSE, or with `mixture = (components > 0, sigma)` the mixture's negative
  log-likelihood (`losses.pnet_mixture_nll`; `builders.pnet_mixture`).
  """
  components, sigma = mixture

  def loss(out, targets):
    if components:
      return losses.pnet_mixture_nll(out, targets, components=components, sigma=sigma)
    return losses.pnet_mse(out, targets)

  def loss_fn(params, batch, key):
    inputs, targets = batch
    out = pnet.apply({"params": params}, inputs, deterministic=False, rngs={"dropout": key})
    return loss(out, targets)

  def eval_loss(params, batch):
    inputs, targets = batch
    return loss(pnet.apply({"params": params}, inputs), targets)

  return make_train_step(loss_fn, tx, dropout=True), eval_loss


def make_cnet_step(cnet: models.CNet, tx: optax.GradientTransformation, encodings: jax.Array):
  """`(train_step(state, (env_index, points, goals, targets)), loss_fn)` for CNet.

  The loss is the MSE between CNet and the analytic cost; `encodings [N, E]`
  are looked up by `env_index`.
  """

  def loss_fn(params, batch):
    index, points, goals, targets = batch
    pred = cnet.apply({"params": params}, encodings[index], points, goals)
    return jnp.mean(jnp.square(pred - targets))

  return make_train_step(loss_fn, tx), loss_fn


def shuffled_batches(arrays, batch_size: int, seed: int) -> Callable[[int], Batch]:
  """`batches(epoch)`: the full minibatches of `arrays` stacked as `[num_batches, B, ...]`.

  `arrays` is a pytree of arrays with a shared leading sample axis; each epoch
  shuffles it on the host with a permutation that depends only on
  `(seed, epoch)`. The batch size is clipped to the number of samples.
  """
  n = len(jax.tree_util.tree_leaves(arrays)[0])
  if n == 0:
    raise ValueError("There are no training samples.")
  batch_size = min(batch_size, n)
  nb = n // batch_size

  def batches(epoch: int):
    perm = seeds.epoch_rng(seed, epoch).permutation(n)
    idx = perm[: nb * batch_size].reshape(nb, batch_size)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a[idx]), arrays)

  return batches


def fit(
  step_fn: StepFn,
  batches: Callable[[int], Any],
  eval_fn: Callable[[Params], float | Mapping[str, float]] | None,
  *,
  stage: str,
  workdir: str,
  state,
  num_epochs: int,
  scan: bool = True,
  metadata: Mapping[str, Any] | None = None,
  checkpoint_every: int = 1,
  epoch_stats: Callable[[Any, Any], Mapping[str, Any]] | None = None,
  curve_keys: Iterable[str] | None = None,
  progress: bool = True,
  allow_config_change: bool | None = None,
  watchdog_seconds: float | None = None,
  mesh: jax.sharding.Mesh | None = None,
):
  """Trains `state` for `num_epochs` epochs, resuming from `DIR/checkpoints/<stage>`.

  Args:
    step_fn: the pure step `(state, batch) -> (state, metrics)`; `metrics`
      holds `loss` and, optionally, `finite` (a step whose loss is left out
      of the epoch's mean when False).
    batches: `epoch -> batches`. With `scan`, one pytree of stacked
      `[num_batches, ...]` arrays that one jitted `lax.scan` of `step_fn`
      consumes; otherwise an iterable of batches, one jitted call each.
    eval_fn: `params -> validation loss` (logged as `val_loss`) or `-> {name:
      value}` (logged as given), or None.
    stage: checkpoint and log name (e.g. 'pnet').
    workdir: experiment directory.
    state: freshly initialised state with `params`, `step` and `epoch` (also
      the restore target).
    num_epochs: total epochs (a resumed run does the remaining ones).
    scan: how `batches` is consumed (see above).
    metadata: JSON-serialisable run description saved with each checkpoint.
    checkpoint_every: save every this many epochs (and always at the end).
    epoch_stats: optional `(state before, state after) -> {name: value}` of an
      epoch, logged after `train_loss`.
    curve_keys: the log keys of `DIR/plots/<stage>_curve.png` (default
      `train_loss` and the validation keys).
    progress: show a progress bar (plain lines when stderr is not a terminal).
    allow_config_change: when the stage has a checkpoint (epochs left or
      finished), whether `metadata['config']` may differ from the
      checkpoint's (beyond `RESUMABLE_FIELDS` and `STAGE_FREE_FIELDS`); None
      takes `config_changes_allowed`'s setting (default False). Allowed, a
      finished stage returns its checkpointed state (nothing is retrained).
    watchdog_seconds: stop the process (`mpnet_jax.runtime.watchdog`) when no step
      finishes for this long (a hang); None or 0: no watchdog. With `scan`,
      an epoch is one step.
    mesh: optional device mesh (`sharding.make_mesh`): the state is
      replicated on its devices and each batch split along its batch axis
      (axis 1 of the stacked batches with `scan`, else axis 0), so the jitted
      step runs data-parallel. Every log row records `num_devices`.

  Returns:
    The final state.

  Raises:
    ValueError: when resuming, or rerunning a finished stage, with a changed
      config that is not allowed (see `check_resumed_config`).
  """

  def evaluate(params) -> dict[str, float]:
    if eval_fn is None:
      return {}
    value = eval_fn(params)
    if isinstance(value, Mapping):
      return dict(value)
    return {"val_loss": float(value)}

  ckpt, state, start_epoch = layout.resume(workdir, stage, state)
  # A finished stage is checked too: it would return a model of the saved config.
  if start_epoch > 0 and metadata and "config" in metadata:
    if allow_config_change is None:
      allow_config_change = _ALLOW_CONFIG_CHANGE.get()
    try:
      saved = ckpt.restore_metadata(ckpt.latest_step()).get("config")
      check_resumed_config(
        saved,
        metadata["config"],
        stage=stage,
        where=f"epoch {start_epoch} in {ckpt.directory}",
        allow=allow_config_change,
        finished=start_epoch >= num_epochs,
      )
    except Exception:
      ckpt.close()
      raise
  if scan:
    run = jax.jit(lambda s, b: jax.lax.scan(step_fn, s, b))
  else:
    run = jax.jit(step_fn)
  num_devices = 1
  if mesh is not None:
    num_devices = mesh.size
    state = sharding.replicate(state, mesh)
    place = lambda b: sharding.shard_batch(b, mesh, axis=1 if scan else 0)
    step = run
    run = lambda s, b: step(s, place(b))
  with watchdog.watch(watchdog_seconds, stage) as dog:
    if eval_fn is not None and not layout.read_log(workdir, stage):
      row = {"epoch": 0, "step": 0, "num_devices": num_devices, **evaluate(state.params)}
      layout.append_log(workdir, stage, row)
    dog.kick("epoch 0 validated")
    bar = progress_bar(
      range(start_epoch, num_epochs), desc=stage, disable=not progress, unit="epoch"
    )
    for epoch in bar:
      t0, before = time.time(), state
      if scan:
        state, metrics = run(state, batches(epoch))
        losses_ = np.asarray(metrics["loss"])
        finite = np.asarray(metrics.get("finite", np.isfinite(losses_)), bool)
        step_losses = list(losses_[finite])
        num_steps = int(finite.size)
      else:
        step_losses, num_steps = [], 0
        for batch in batches(epoch):
          state, metrics = run(state, batch)
          num_steps += 1
          if bool(metrics.get("finite", True)):
            step_losses.append(float(metrics["loss"]))
          dog.kick(f"epoch {epoch + 1}, step {num_steps}")
      train_loss = float(np.mean(step_losses)) if step_losses else None
      skipped = num_steps - len(step_losses)
      if num_steps and not step_losses:
        ckpt.close()
        raise FloatingPointError(
          f"Stage {stage!r}: every one of the {num_steps} steps of epoch {epoch + 1} had a "
          "non-finite loss or gradient (NaN or inf in the data or a diverging model); "
          "stopped without saving this epoch."
        )
      state = state._replace(epoch=state.epoch + 1)
      row = {"epoch": epoch + 1, "step": int(state.step), "train_loss": train_loss}
      row["num_devices"] = num_devices
      if skipped:
        row["skipped_steps"] = skipped
      if epoch_stats is not None:
        row.update(epoch_stats(before, state))
      dog.kick(f"epoch {epoch + 1}, training done")
      row.update(evaluate(state.params))
      dog.kick(f"epoch {epoch + 1}, validated")
      row["seconds"] = round(time.time() - t0, 3)
      layout.append_log(workdir, stage, row)
      bar.set_postfix(
        {k: f"{v:.4g}" for k, v in row.items() if k.endswith("loss") and v is not None}
      )
      if (epoch + 1) % checkpoint_every == 0 or epoch + 1 == num_epochs:
        # `start_epoch`: where this process began (0 for a fresh run), for the record.
        meta = dict(metadata or {}, epoch=epoch + 1, start_epoch=start_epoch)
        ckpt.save(epoch + 1, state, metadata=meta, force=True)
    ckpt.close()
  rows = layout.read_log(workdir, stage)
  if rows:
    keys = curve_keys or ("train_loss", *[k for k in rows[0] if k.startswith("val_")])
    reporting.write_learning_curves(workdir, stage, tuple(keys))
  return state


def _flat(clouds: np.ndarray) -> np.ndarray:
  return clouds.reshape(clouds.shape[0], -1).astype(np.float32)


def _metadata(config: ml_collections.ConfigDict, stage: str, **extra) -> dict[str, Any]:
  return {"config": config.to_dict(), "stage": stage, **extra}


def load_encodings(
  config: ml_collections.ConfigDict, workdir: str, env_ids: np.ndarray
) -> np.ndarray:
  """`[len(env_ids), enet.latent]` ENet encodings (`layout.load_encodings`), checked.

  Raises:
    ValueError: naming the file, the environments and the field, when they
      are not of the declared width `config.enet.latent` or not finite
      (`datasets.check_encodings`).
  """
  from mpnet_jax.data import datasets

  codes = layout.load_encodings(workdir, env_ids)
  datasets.check_encodings(
    codes, path=layout.encodings_path(workdir), env_ids=env_ids, width=config.enet.latent
  )
  return codes


def pretrain_enet(config: ml_collections.ConfigDict, workdir: str) -> TrainState:
  """Trains ENet on its training clouds, then stores the dataset's encodings.

  The training clouds are `config.enet.train_clouds`: 'enet_set' (the default
  when the field is absent, as in the point worlds' configs) is the dataset's
  ENet cloud set; 'seen' is the seen environments' own clouds (the Panda,
  which has no ENet set yet). Each cloud is flattened to `M * W` inputs, W
  the workspace dimension. Validation is the reconstruction loss on the
  dataset's own environment clouds. Writes `DIR/checkpoints/enet/`,
  `logs/enet.jsonl`, `plots/enet_curve.png` and `dataset/encodings.npz`
  (`env_ids [E]`, `encodings [E, latent]`).
  """
  source = config.enet.get("train_clouds", "enet_set")
  if source not in ("enet_set", "seen"):
    raise ValueError(f"config.enet.train_clouds is {source!r}; expected 'enet_set' or 'seen'.")
  ds = layout.workdir_dataset(config, workdir, load_enet=source == "enet_set")
  if source == "seen":
    clouds = ds.clouds[np.isin(ds.env_ids, ds.seen_envs)]
    if not len(clouds):
      raise ValueError(f"The dataset in {layout.dataset_dir(workdir)} has no seen environments.")
  else:
    clouds = ds.enet_clouds
    if clouds is None or len(clouds) == 0:
      raise ValueError(
        f"The dataset in {layout.dataset_dir(workdir)} has no ENet cloud set "
        "(data.num_enet_clouds)."
      )
  enet = builders.build_enet(config)
  tx = builders.make_optimizer(config.enet)
  train_step, loss_fn = make_enet_step(enet, tx, penalty=config.enet.penalty)
  val = jnp.asarray(_flat(ds.clouds))
  state = fit(
    train_step,
    shuffled_batches(_flat(clouds), config.enet.batch_size, config.seed),
    jax.jit(lambda p: loss_fn(p, val)),
    stage="enet",
    workdir=workdir,
    state=builders.enet_template(config, ds.clouds.shape[1]),
    num_epochs=config.enet.epochs,
    metadata=_metadata(config, "enet"),
    checkpoint_every=config.enet.checkpoint_every,
    watchdog_seconds=config.get("watchdog_seconds", 0),
    mesh=sharding.config_mesh(config),
  )
  codes = jax.jit(lambda p, x: enet.apply({"params": p}, x, method=enet.encode))(state.params, val)
  layout.save_encodings(workdir, ds.env_ids, np.asarray(codes, np.float32))
  return state


def pretrain_pnet(config: ml_collections.ConfigDict, workdir: str) -> TrainState:
  """Trains PNet on every transition of the training paths (MSE, dropout on).

  With `config.pnet.mixture_components` > 0, the mixture's negative log-likelihood
  instead (`builders.pnet_mixture`); the logged losses are then that.

  Validation MSE (dropout off) on the seen environments' validation paths is
  logged each epoch. Writes `DIR/checkpoints/pnet/`, `logs/pnet.jsonl`
  and `plots/pnet_curve.png`.
  """
  ds = layout.workdir_dataset(config, workdir)
  tx = builders.make_optimizer(config.pnet)
  train_step, eval_loss = make_pnet_step(
    builders.build_pnet(config), tx, mixture=builders.pnet_mixture(config)
  )

  def samples(split):
    codes = load_encodings(config, workdir, split.env_ids)
    return tasks.pnet_samples(codes, split.paths, split.path_lengths)

  train = samples(ds.split("train", "seen"))
  val = jax.tree_util.tree_map(jnp.asarray, samples(ds.split("val", "seen")))
  return fit(
    train_step,
    shuffled_batches(train, config.pnet.batch_size, config.seed),
    jax.jit(lambda p: eval_loss(p, val)),
    stage="pnet",
    workdir=workdir,
    state=builders.pnet_template(config),
    num_epochs=config.pnet.epochs,
    metadata=_metadata(config, "pnet"),
    checkpoint_every=config.pnet.checkpoint_every,
    watchdog_seconds=config.get("watchdog_seconds", 0),
    mesh=sharding.config_mesh(config),
  )


def encode_clouds(
  config: ml_collections.ConfigDict, workdir: str, clouds: np.ndarray
) -> np.ndarray:
  """`[N, latent]` float32 encodings of `[N, M, W]` clouds by the workdir's trained ENet.

  For clouds that are not the dataset's (CNet's environments, MotionBenchMaker's
  test scenes); M must be the cloud size ENet was trained on.
  """
  clouds = np.asarray(clouds)
  if clouds.ndim != 3 or clouds.shape[-1] != builders.workspace_dim(config):
    raise ValueError(
      f"`clouds` has shape {clouds.shape}; expected [N, M, {builders.workspace_dim(config)}]."
    )
  enet = builders.build_enet(config)
  enet_state = jax.eval_shape(lambda: builders.enet_template(config, clouds.shape[1]))
  enet_params = layout.restore_params(workdir, "enet", enet_state)
  encode = jax.jit(
    lambda x: jax.lax.map(
      lambda c: enet.apply({"params": enet_params}, c, method=enet.encode), x, batch_size=256
    )
  )
  return np.asarray(encode(jnp.asarray(_flat(clouds))), np.float32)


def pretrain_cnet(config: ml_collections.ConfigDict, workdir: str) -> TrainState:
  """Pre-trains CNet offline to regress the analytic collision cost.

  Environments are the first `config.cnet.num_envs` ids that are not unseen
  (the seed used 5000 Simple2D environments), with the clouds the dataset
  generator gives them, encoded by the trained ENet. Samples are points of
  random free start/goal lines (`tasks.cnet_samples`). Validation is the
  same regression on the dataset's unseen environments (its seen ones when it
  has none). Writes `DIR/checkpoints/cnet/`, `logs/cnet.jsonl` and
  `plots/cnet_curve.png`.
  """
  from mpnet_jax.data import generation

  builders.check_point_world(config, "pretrain_cnet")
  ds = layout.workdir_dataset(config, workdir)
  if "env" not in ds.config:
    raise ValueError(
      f"The dataset in {layout.dataset_dir(workdir)} was not generated from environments "
      "(MPNet-format data); CNet pre-training needs `--mode=generate` data."
    )
  ids = tasks.cnet_env_ids(config, ds)
  envs = [generation.spec_environment(ds.config, int(i)) for i in ids]
  clouds = np.stack([generation.environment_cloud(ds.config, int(i)) for i in ids])
  codes = jnp.asarray(encode_clouds(config, workdir, clouds))
  c = config.cnet
  kw = dict(lines_per_env=c.lines_per_env, points_per_line=c.points_per_line)
  train_data = tasks.cnet_samples(
    envs, clouds, seed=seeds.sample_seed(config.seed, "cnet_train"), **kw
  )

  group = "unseen" if len(ds.unseen_envs) else "seen"
  rows = np.flatnonzero(np.isin(ds.env_ids, ds.unseen_envs if group == "unseen" else ds.seen_envs))
  val_envs = [generation.spec_environment(ds.config, int(ds.env_ids[r])) for r in rows]
  val = tasks.cnet_samples(
    val_envs, ds.clouds[rows], seed=seeds.sample_seed(config.seed, "cnet_val"), **kw
  )
  val_codes = jnp.asarray(load_encodings(config, workdir, ds.env_ids[rows]))

  cnet = builders.build_cnet(config)
  tx = builders.make_optimizer(c)
  train_step, _ = make_cnet_step(cnet, tx, codes)
  _, val_loss = make_cnet_step(cnet, tx, val_codes)
  val = tuple(jnp.asarray(a) for a in val)
  return fit(
    train_step,
    shuffled_batches(train_data, c.batch_size, config.seed),
    jax.jit(lambda p: val_loss(p, val)),
    stage="cnet",
    workdir=workdir,
    state=builders.cnet_template(config),
    num_epochs=c.epochs,
    metadata=_metadata(config, "cnet", val_group=group),
    checkpoint_every=c.checkpoint_every,
    watchdog_seconds=config.get("watchdog_seconds", 0),
    mesh=sharding.config_mesh(config),
  )
