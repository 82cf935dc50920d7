"""Meta-training (the seed's chapter 3): environments are tasks.

Each jitted `meta_step(state, tasks) -> (state, metrics)` adapts PNet with A
steps of the unsupervised `L_adapt` per environment and updates the
meta-parameters on the supervised `L_meta` (MAML, FOMAML, Meta-SGD) or moves
PNet towards the adapted parameters (Reptile). `make_meta_problem` builds the
losses and inner loop of a method, with the analytic, RNet or CNet collision
term; evaluation adapts a meta-learned model with the same object
(`meta_adapt(problem, restore_meta_params(config, workdir), task, steps=A)`).

`meta_train` is the loop: it samples tasks on the host, validates each epoch,
writes JSON-lines metrics and curves, and checkpoints with Orbax through the
helpers of `train`, so a killed run resumes from its last checkpoint.
"""

from __future__ import annotations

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

from mpnet_jax import adaptation, checkpointing, meta, train

Params = Any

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
    net = train.build_rnet(config) if m.collision == "rnet" else train.build_cnet(config)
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
  return train.make_optimizer(view)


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
    params["rnet"] = train.build_rnet(config).init(key, *train.point_net_inputs(config))["params"]
  elif m.collision == "cnet":
    params["cnet"] = cnet
  return params


def meta_params_template(config: ml_collections.ConfigDict) -> Params:
  """Freshly initialised meta-parameters (see `MetaState.params`), nothing restored."""
  check_meta_config(config)
  cnet = train.cnet_template(config).params if config.meta.collision == "cnet" else None
  return _meta_params(config, train.pnet_template(config).params, cnet)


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
  pnet = train.restore_params(workdir, "pnet", jax.eval_shape(lambda: train.pnet_template(config)))
  cnet = None
  if config.meta.collision == "cnet":
    cnet = train.restore_params(
      workdir, "cnet", jax.eval_shape(lambda: train.cnet_template(config))
    )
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
  problems = evaluation.split_problems(ds, split, train.load_encodings(workdir, split.env_ids))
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
      rows = [r for r in train.read_log(workdir, stage) if r.get(key) is not None]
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
  ds = train.load_workdir_dataset(config, workdir)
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

  ckpt, state, start_epoch = train.resume(workdir, stage, state)
  if not train.read_log(workdir, stage):
    train.append_log(workdir, stage, {"epoch": 0, "step": 0, **val_row(state.params)})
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
    train.append_log(workdir, stage, row)
    if (epoch + 1) % m.checkpoint_every == 0 or epoch + 1 == m.epochs:
      ckpt.save(epoch + 1, state, metadata=dict(metadata, epoch=epoch + 1), force=True)
  bar.close()
  ckpt.close()
  train.plot_curves(workdir, stage, keys=("train_loss", *(f"val_{g}_loss" for g in groups)))
  plot_meta_curves(workdir)
  return state
