"""Meta-training (the seed's chapter 3): the pure meta-step and the `meta_train` stage.

Environments are tasks. The jitted `meta_step(state, tasks) -> (state,
metrics)` adapts PNet with A steps of the unsupervised `L_adapt` per
environment and updates the meta-parameters on the supervised `L_meta` (MAML,
FOMAML, Meta-SGD) or moves PNet towards the adapted parameters (Reptile). The
losses and inner loop come from `builders.make_meta_problem`; `meta_train`
runs the meta-step through `train.fit`, the same loop as pre-training, with a
validation that adapts each environment through `builders.adapt_to_task`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from mpnet_jax.core import adaptation, meta
from mpnet_jax.experiment import builders, layout, tasks, variants
from mpnet_jax.experiment.builders import MetaParams, MetaProblem, MetaState
from mpnet_jax.runtime import seeds, sharding
from mpnet_jax.stages import train
from mpnet_jax.viz import reporting


def make_meta_step(
  problem: MetaProblem,
  outer_tx: optax.GradientTransformation,
  *,
  method: str,
  inner_steps: int,
  msl_epochs: float | None = None,
  reptile_step_size: float = 1e-4,
  task_batch_size: int | None = None,
  mesh: jax.sharding.Mesh | None = None,
  remat_policy: str = "nothing",
):
  """The pure meta-step `meta_step(state, tasks) -> (state, metrics)`.

  * MAML / FOMAML / Meta-SGD: `meta.meta_value_and_grad` of `L_meta` after
    `inner_steps` steps of `L_adapt` (with the MAML++ multi-step loss when
    `msl_epochs` is set, annealed by `state.epoch`), then one `outer_tx` step
    on every meta-parameter.
  * Reptile: each task adapts PNet (`meta.inner_adapt`, vmapped) and
    `meta.reptile_update` moves PNet towards the mean adapted parameters. A
    learned collision term has no Reptile update; it takes an `outer_tx` step
    on its first-order `L_meta` gradient through the adaptation (one
    `meta.meta_value_and_grad(..., return_adapted=True)` gives both).

  A step whose loss, gradient or new parameters are not all finite leaves the
  parameters and optimiser state as they were and counts one skip.

  Args:
    problem: from `builders.make_meta_problem`.
    outer_tx: the outer optimiser (see `builders.meta_outer_optimizer`).
    method: one of `variants.META_METHODS`.
    inner_steps: A.
    msl_epochs: MSL annealing epochs, or None for the final-step loss only.
    reptile_step_size: Reptile's outer step size.
    task_batch_size: tasks vmapped per `lax.map` step (None: one at a time).
    remat_policy: what the rematerialised inner step keeps
      (`meta.REMAT_POLICIES`).
    mesh: optional device mesh (`sharding.make_mesh`); the meta-batch's tasks
      are split over its devices and the means over tasks reduced across them
      (`sharding.task_parallel`), which gives the one-device result.

  Returns:
    `meta_step(state: MetaState, tasks: PathTask [T, ...]) -> (MetaState,
    {'loss', 'finite', 'grad_norm'})`, where `loss` is the mean `L_meta` after
    adaptation (MSL: the weighted sum over steps).
  """
  if method not in variants.META_METHODS:
    raise ValueError(f"method is {method!r}; expected one of {variants.META_METHODS}.")
  grad_kw = dict(
    num_steps=inner_steps,
    order=problem.order,
    task_batch_size=task_batch_size,
    remat_policy=remat_policy,
  )

  parallel = lambda fn, **kw: fn if mesh is None else sharding.task_parallel(fn, mesh, **kw)
  # (params, tasks, msl weights) -> (mean L_meta, mean grads), tasks split over `mesh`.
  value_and_grad = parallel(
    lambda params, tasks, weights: meta.meta_value_and_grad(
      problem.adapt_loss,
      problem.meta_loss,
      params,
      tasks,
      inner_tx=problem.split,
      msl_weights=weights,
      **grad_kw,
    )
  )

  def gradient_step(state: MetaState, tasks):
    weights = None
    if msl_epochs is not None:
      weights = meta.msl_weights(inner_steps, state.epoch, msl_epochs)
    loss, grads = value_and_grad(state.params, tasks, weights)
    params, opt_state = train.apply_gradients(outer_tx, grads, state.opt_state, state.params)
    return loss, grads, params, opt_state

  def reptile_rest(rest, pnet, tasks):
    # The learned collision term's L_meta gradient through the adaptation, and
    # each task's adapted PNet (first order, PNet held fixed).
    return meta.meta_value_and_grad(
      problem.adapt_loss,
      problem.meta_loss,
      rest,
      tasks,
      inner_tx=lambda r: problem.split(r._replace(pnet=pnet)),
      return_adapted=True,
      **grad_kw,
    )

  def reptile_adapt(meta_params, tasks):
    theta, tx, loss_params = problem.split(meta_params)
    adapt = lambda t: meta.inner_adapt(
      problem.adapt_loss, theta, t, inner_tx=tx, num_steps=inner_steps, loss_params=loss_params
    )[0]

    def one(task):
      adapted = adapt(task)
      return problem.meta_loss(adapted, task), adapted

    # One task (or `task_batch_size`) at a time, as the gradient methods' `lax.map`: a
    # `vmap` over every task held all their rollouts at once (on the Panda 12 GB, and an
    # epoch 15x FOMAML's).
    losses, adapted = jax.lax.map(one, tasks, batch_size=task_batch_size)
    return jnp.mean(losses), adapted

  reptile_rest = parallel(reptile_rest, task_argnums=(2,), num_per_task_outputs=1)
  reptile_adapt = parallel(reptile_adapt, num_per_task_outputs=1)

  def reptile_step(state: MetaState, tasks):
    theta = problem.split(state.params).theta
    rest = builders.outer_part(state.params, "reptile")
    if jax.tree_util.tree_leaves(rest):  # The learned collision term follows L_meta's gradient.
      loss, grads, adapted = reptile_rest(rest, state.params.pnet, tasks)
      rest, opt_state = train.apply_gradients(outer_tx, grads, state.opt_state, rest)
    else:
      loss, adapted = reptile_adapt(state.params, tasks)
      grads, opt_state = {}, state.opt_state
    pnet = meta.reptile_update(theta, adapted, reptile_step_size)
    return loss, grads, rest._replace(pnet=pnet), opt_state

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


def meta_step_from_config(
  config: ml_collections.ConfigDict, problem: MetaProblem, mesh: jax.sharding.Mesh | None = None
):
  """`make_meta_step` with the options and the outer optimiser of `config.meta`."""
  m = config.meta
  return make_meta_step(
    problem,
    builders.meta_outer_optimizer(config),
    method=m.method,
    inner_steps=m.inner_steps,
    msl_epochs=m.msl_epochs if m.msl else None,
    reptile_step_size=m.reptile_step_size,
    task_batch_size=m.task_batch_size or None,
    mesh=mesh,
    remat_policy=m.get("remat_policy", "nothing"),
  )


def init_meta_state(config: ml_collections.ConfigDict, workdir: str) -> MetaState:
  """The starting meta-state: pre-trained PNet (and CNet), Meta-SGD rates `adapt.alpha`.

  RNet is randomly initialised, with a zero output layer (so it starts as the
  analytic term).
  """
  variant = variants.check_meta_config(config)
  pnet = layout.restore_pnet(config, workdir)
  cnet = layout.restore_cnet(config, workdir) if variant.collision == "cnet" else None
  return builders.meta_state(config, builders.init_meta_params(config, pnet, cnet))


def make_meta_validator(problem: MetaProblem, *, steps: int):
  """Jitted `validate(meta_params, tasks, path_mask) -> [E, 2]`: per-env L_meta sums.

  Each environment of `tasks` (a `PathTask` of `[E, ...]` arrays with
  `expert [E, P, N, D]`) is adapted with `steps` steps of the method's own
  `L_adapt` (`builders.adapt_to_task`). Row `e` holds the sums of the per-path L2 over
  its real paths (`path_mask [E, P]`), before and after adaptation; divide by
  the path counts for means.
  """

  def env_sums(meta_params: MetaParams, task, mask):
    theta = problem.split(meta_params).theta
    adapted = builders.adapt_to_task(problem, meta_params, task, steps=steps)[0] if steps else theta
    weights = mask.astype(task.expert.dtype)
    before = jnp.sum(problem.path_l2(theta, task) * weights)
    return jnp.stack([before, jnp.sum(problem.path_l2(adapted, task) * weights)])

  @jax.jit
  def validate(meta_params, tasks, path_mask):
    return jax.lax.map(lambda a: env_sums(meta_params, *a), (tasks, path_mask))

  return validate


def meta_train(
  config: ml_collections.ConfigDict, workdir: str, *, progress: bool = True
) -> MetaState:
  """Meta-trains PNet from its pre-trained checkpoint (`--mode=meta_train`).

  Each meta-step samples `meta.tasks_per_step` seen training environments and
  `meta.paths_per_task` of their training paths (from the first
  `meta.paths_per_env` of each), whose expert paths are
  resampled to `rollout.num_points` equidistant points; `meta.inner_steps`
  steps of `L_adapt` adapt PNet per environment, and the outer step follows
  `meta.method` (see `make_meta_step`). Batches depend only on
  `(config.seed, step)`, so a resumed run sees those of an uninterrupted one.

  After each epoch of `meta.steps_per_epoch` steps, every seen and unseen
  validation environment is adapted with `meta.val_steps` steps and the mean
  `L_meta` is logged (the seed's Figure 4.2 protocol), with the epoch-0 row
  that of the starting model. Log rows (`logs/<stage>.jsonl`, stage
  `MetaVariant.stage_name`): `epoch`, `step`, `train_loss` (mean over the
  epoch's finite steps), `skipped` (total skipped steps), `skipped_epoch`,
  `val_seen_loss`, `val_unseen_loss` (after adaptation),
  `val_seen_loss_unadapted`, `val_unseen_loss_unadapted` and `seconds`.
  Writes `checkpoints/<stage>/` (resumed from), `plots/<stage>_curve.png` and
  `plots/meta_val_curves.png` (every meta run of the workdir).

  Returns:
    The final `MetaState`.
  """
  stage = variants.check_meta_config(config).stage_name
  m = config.meta
  ds = layout.workdir_dataset(config, workdir)
  problem = builders.make_meta_problem(config)
  state = init_meta_state(config, workdir)
  train_problems = layout.workdir_split(
    workdir, ds, "train", "seen", as_numpy=True, grid=config.rollout.get("cloud_grid", False)
  )
  spec = builders.rollout_spec(config)
  resample = jax.jit(
    lambda p, mask: adaptation.resample_experts(
      p, mask, spec.num_points, spec.order, spec.merge_fraction
    )
  )
  # Seen and unseen validation environments in one call (one compilation).
  val = layout.workdir_split(
    workdir, ds, "val", "all", as_numpy=True, grid=config.rollout.get("cloud_grid", False)
  )
  val_task = val.task._replace(expert=resample(val.expert, val.expert_mask))
  unseen = np.isin(val.env_ids, ds.unseen_envs)
  held = np.isin(val.env_ids, ds.held_out_envs)  # Logged apart, as evaluation reports them.
  groups = {"seen": ~unseen, "unseen": unseen & ~held, "held_out": held}
  groups = {g: rows for g, rows in groups.items() if rows.any()}
  validate = make_meta_validator(problem, steps=m.val_steps)

  def val_row(params) -> dict[str, float]:
    sums = np.asarray(validate(params, val_task, jnp.asarray(val.path_mask)), np.float64)
    row = {}
    for group, rows in groups.items():
      before, after = sums[rows].sum(axis=0) / max(int(val.path_mask[rows].sum()), 1)
      row[f"val_{group}_loss"] = float(after)
      row[f"val_{group}_loss_unadapted"] = float(before)
    return row

  def batches(epoch: int):
    for step in range(epoch * m.steps_per_epoch, (epoch + 1) * m.steps_per_epoch):
      rng = seeds.epoch_rng(config.seed, step)
      batch, mask = tasks.sample_meta_batch(
        train_problems, rng, m.tasks_per_step, m.paths_per_task, m.get("paths_per_env", 0)
      )
      yield batch._replace(expert=resample(batch.expert, mask))

  def skips(before: MetaState, after: MetaState) -> dict[str, int]:
    return {"skipped": int(after.skipped), "skipped_epoch": int(after.skipped - before.skipped)}

  mesh = sharding.config_mesh(config)
  if mesh is not None:
    sharding.check_divisible(m.tasks_per_step, mesh, "config.meta.tasks_per_step")
  state = train.fit(
    meta_step_from_config(config, problem, mesh),
    batches,
    val_row,
    stage=stage,
    workdir=workdir,
    state=state,
    num_epochs=m.epochs,
    scan=False,
    metadata={"config": config.to_dict(), "stage": stage},
    checkpoint_every=m.checkpoint_every,
    watchdog_seconds=config.get("watchdog_seconds", 0),
    mesh=mesh,
    epoch_stats=skips,
    curve_keys=("train_loss", *(f"val_{g}_loss" for g in groups)),
    progress=progress,
  )
  reporting.write_meta_curves(workdir)
  return state
