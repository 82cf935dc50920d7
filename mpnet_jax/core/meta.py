"""Model-agnostic meta-learning core: MAML, FOMAML, Meta-SGD, MSL and Reptile.

Everything here is pure and jittable and knows nothing about MPNet. A *task* is
any pytree. A batch of tasks is a pytree whose leaves share a leading task axis
`[T, ...]`. The two losses are plain functions:

* `adapt_loss(params, task) -> []`: the inner (adaptation) loss, for MPNet the
  unsupervised path loss `L_adapt`.
* `meta_loss(params, task) -> []`: the outer loss evaluated at the adapted
  parameters, for MPNet the supervised L2 to the expert path `L_meta`.

The inner loop (`inner_adapt`) is a `lax.scan` of `num_steps` updates by an optax
transformation. `meta_value_and_grad` differentiates the outer loss through it:

* `order=2` is full MAML (the inner `jax.grad` is differentiated again);
* `order=1` is first-order MAML (inner gradients are taken at
  `stop_gradient(params)`, so d adapted / d params is the identity for plain
  SGD);
* `msl_weights` turns on the MAML++ multi-step loss;
* Meta-SGD passes `inner_tx` as a callable `meta_params -> (theta, tx)`, e.g.
  `lambda p: (p[0], meta_sgd(p[1]))`, so the learning rates are meta-learned
  by the same function.
* Learned inner losses (RNet, CNet) return a third element, the *loss
  parameters* `phi`: `meta_params -> (theta, tx, phi)` (an `InnerSplit`). The
  inner loop then descends `adapt_loss(theta, task, phi)` in `theta` only;
  `phi` is meta-learned through `meta_loss` at the adapted `theta`, which it
  reaches only through the inner gradients.

First order with loss parameters: the inner gradient is taken at
`stop_gradient(theta)` with `phi` live, so `d theta' / d theta` is the identity
(plain SGD) as in FOMAML, while `d theta' / d phi = -alpha sum_k
d^2 adapt_loss / d theta d phi` at the iterates keeps the one mixed
second-order term without which `phi` would get no gradient at all. The
dependence of later iterates on `phi` through earlier ones is dropped, as is
theta's own curvature.

Memory: each task's loss is differentiated on its own, inside a `lax.map` over
tasks, and the per-task gradients are averaged; the scanned inner step is
wrapped in `jax.checkpoint`. Peak memory is then that of one task with one inner
step of activations plus the carried parameters per step. First order without
loss parameters or MSL skips the rematerialisation: its backward pass keeps
only one gradient per step, so remat would recompute every inner gradient for
nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mpnet_jax.core import _checks

Params = Any  # A pytree of arrays.
Task = Any  # A pytree of arrays; batched over a leading task axis when plural.
LossFn = Callable[[Params, Task], chex.Numeric]
# Meta-SGD style: maps the meta-parameters to (parameters adapted by the inner
# loop, inner transformation built from the remaining meta-parameters).
# With a third element, the loss parameters passed to `adapt_loss` (see InnerSplit).
InnerTxFn = Callable[[Params], tuple]


class InnerSplit(NamedTuple):
  """What the inner loop needs from the meta-parameters.

  Attributes:
    theta: the parameters adapted by the inner loop (PNet's).
    tx: the inner transformation (e.g. clipped SGD, or Meta-SGD's learned rates).
    loss_params: meta-learned parameters of `adapt_loss` that are not adapted
      (RNet's or CNet's), passed as its third argument; None for a plain
      `adapt_loss(theta, task)`.
  """

  theta: Params
  tx: optax.GradientTransformation
  loss_params: Params | None = None


def as_inner_split(out: Any) -> InnerSplit:
  """Checks the output of a callable `inner_tx` and returns it as an `InnerSplit`.

  Args:
    out: `(theta, tx)` or `(theta, tx, loss_params)`.

  Returns:
    An `InnerSplit`.

  Raises:
    ValueError: if `out` is not such a tuple, or `tx` is not a transformation.
  """
  if not isinstance(out, tuple) or len(out) not in (2, 3):
    raise ValueError(
      "A callable inner_tx must return (theta, tx) or (theta, tx, loss_params), got "
      f"{type(out).__name__}{'' if not isinstance(out, tuple) else f' of length {len(out)}'}."
    )
  split = InnerSplit(*out)
  _check_inner_tx(split.tx)
  return split


_TASK_BATCHING = ("map", "vmap")

# What the rematerialised inner step keeps from its forward pass (`jax.checkpoint`
# policies): 'nothing' recomputes the whole step on the backward pass (least
# memory); 'dots' keeps every matmul output; 'dots_no_batch' those without
# batch dimensions (which of the rollout's matmuls those are depends on how
# vmap batched them). On the paper's MAML step, 'dots' took 88.5 s at 9.75 GB
# against 'nothing''s 80.0 s at 3.35 GB (README, "Meta-step benchmark").
REMAT_POLICIES: dict[str, Callable[..., bool] | None] = {
  "nothing": None,
  "dots": jax.checkpoint_policies.dots_saveable,
  "dots_no_batch": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}


def checkpoint_policy(name: str) -> Callable[..., bool] | None:
  """The `jax.checkpoint` policy of a `REMAT_POLICIES` name."""
  if name not in REMAT_POLICIES:
    raise ValueError(f"remat_policy must be one of {tuple(REMAT_POLICIES)}, got {name!r}.")
  return REMAT_POLICIES[name]


def _check_num_steps(num_steps: int) -> None:
  if isinstance(num_steps, bool) or not isinstance(num_steps, (int, np.integer)):
    raise ValueError(f"num_steps must be a Python int, got {num_steps!r}.")
  if num_steps < 0:
    raise ValueError(f"num_steps must be >= 0, got {num_steps}.")


def _check_inner_tx(inner_tx: Any) -> None:
  if not isinstance(inner_tx, optax.GradientTransformation):
    raise ValueError(
      f"inner_tx must be an optax.GradientTransformation, got {type(inner_tx).__name__}."
    )


def _inner_loop(
  adapt_loss: LossFn,
  params: Params,
  task: Task,
  inner_tx: optax.GradientTransformation,
  num_steps: int,
  *,
  first_order: bool,
  checkpoint: bool,
  step_loss: LossFn | None,
  loss_params: Params | None = None,
  policy: str = "nothing",
) -> tuple[Params, jax.Array, jax.Array | None]:
  """The one inner loop: `num_steps` updates of `params` on `adapt_loss`.

  Args:
    adapt_loss: `(params, task[, loss_params]) -> []` loss whose gradient
      drives the updates.
    params: initial parameters.
    task: one (unbatched) task.
    inner_tx: transformation turning gradients into updates.
    num_steps: number of updates.
    first_order: if True, each inner gradient is taken at
      `stop_gradient(params)`: constant in the parameters, still a function of
      `loss_params`.
    checkpoint: if True, the scanned step is rematerialised on the backward pass.
    step_loss: optional `(params, task) -> []` evaluated after every update.
    loss_params: optional extra (not adapted) argument of `adapt_loss`.
    policy: with `checkpoint`, what the step keeps (a `REMAT_POLICIES` name).

  Returns:
    `(adapted_params, losses [num_steps], step_losses [num_steps] or None)`;
    `losses[i]` is `adapt_loss` at the parameters the i-th gradient was taken at.
  """

  extra = () if loss_params is None else (loss_params,)

  def step(carry, _):
    p, opt_state = carry
    at = jax.lax.stop_gradient(p) if first_order else p
    loss, grads = jax.value_and_grad(adapt_loss)(at, task, *extra)
    updates, opt_state = inner_tx.update(grads, opt_state, p)
    p = optax.apply_updates(p, updates)
    after = None if step_loss is None else step_loss(p, task)
    return (p, opt_state), (loss, after)

  if checkpoint:
    step = jax.checkpoint(step, prevent_cse=False, policy=checkpoint_policy(policy))
  init = (params, inner_tx.init(params))
  (adapted, _), (losses, step_losses) = jax.lax.scan(step, init, None, length=num_steps)
  return adapted, losses, step_losses


def inner_adapt(
  adapt_loss: LossFn,
  params: Params,
  task: Task,
  *,
  inner_tx: optax.GradientTransformation,
  num_steps: int,
  checkpoint: bool = True,
  loss_params: Params | None = None,
) -> tuple[Params, jax.Array]:
  """Adapts `params` to one task with `num_steps` updates of `inner_tx`.

  It runs the same scanned loop that `meta_value_and_grad` differentiates, and
  serves test-time adaptation and the per-task run of Reptile (`jax.vmap` it
  over tasks). The optimiser state is initialised from `params`.

  Args:
    adapt_loss: `(params, task) -> []` loss to descend, or
      `(params, task, loss_params) -> []` when `loss_params` is given.
    params: initial parameters, any pytree.
    task: one task (no leading task axis).
    inner_tx: an optax transformation, e.g. `optax.sgd(alpha)`,
      `meta_sgd(alpha)` or `optax.chain(optax.clip_by_global_norm(c), ...)`.
    num_steps: number of updates (a static Python int >= 0).
    checkpoint: rematerialise each scanned step on the backward pass, so memory
      does not grow with `num_steps` beyond the carried parameters.
    loss_params: optional parameters of a learned `adapt_loss` (RNet, CNet),
      held fixed.

  Returns:
    `(adapted_params, losses)` where `losses [num_steps]` holds `adapt_loss`
    before each update (at the parameters its gradient was taken at).
  """
  _check_num_steps(num_steps)
  _check_inner_tx(inner_tx)
  adapted, losses, _ = _inner_loop(
    adapt_loss,
    params,
    task,
    inner_tx,
    num_steps,
    first_order=False,
    checkpoint=checkpoint,
    step_loss=None,
    loss_params=loss_params,
  )
  return adapted, losses


def _task_leading_size(tasks: Task) -> int:
  leaves = jax.tree_util.tree_leaves(tasks)
  if not leaves:
    raise ValueError("tasks must have at least one array leaf with a task axis.")
  sizes = set()
  for leaf in leaves:
    shape = np.shape(leaf)
    if not shape:
      raise ValueError(
        f"Every leaf of tasks needs a leading task axis [T, ...]; got a scalar leaf {leaf!r}."
      )
    sizes.add(shape[0])
  if len(sizes) != 1:
    raise ValueError(f"Leaves of tasks disagree on the task axis size: {sorted(sizes)}.")
  (size,) = sizes
  if size < 1:
    raise ValueError("tasks has an empty task axis (T=0).")
  for path, leaf in jax.tree_util.tree_flatten_with_path(tasks)[0]:
    _checks.check_finite(f"tasks{jax.tree_util.keystr(path)}", leaf)
  return size


def meta_value_and_grad(
  adapt_loss: LossFn,
  meta_loss: LossFn,
  params: Params,
  tasks: Task,
  *,
  inner_tx: optax.GradientTransformation | InnerTxFn,
  num_steps: int,
  order: int = 2,
  msl_weights: chex.Array | None = None,
  checkpoint: bool = True,
  task_batching: Literal["map", "vmap"] = "map",
  task_batch_size: int | None = None,
  return_adapted: bool = False,
  remat_policy: str = "nothing",
) -> tuple[jax.Array, Params] | tuple[jax.Array, Params, Params]:
  """Meta-loss and its gradient w.r.t. the initial parameters, over tasks.

  For each task, `params` are adapted with `num_steps` updates of `inner_tx`
  on `adapt_loss` (see `inner_adapt`); the task's outer loss is `meta_loss` at the
  adapted parameters (or, with `msl_weights`, the weighted sum over steps
  i = 1..num_steps of `meta_loss` after step i). Loss and gradient are the
  means over the task axis.

  Meta-SGD: pass `inner_tx` as a callable `meta_params -> (theta, tx)`. Then
  `params` are the meta-parameters (e.g. `(theta, alpha)`), only `theta` is
  adapted, and the gradient covers all of `params`, alpha included:

    meta_value_and_grad(..., params=(theta, alpha),
                        inner_tx=lambda p: (p[0], meta_sgd(p[1])), ...)

  Learned inner loss (RNet, CNet): the callable returns a third element, the
  loss parameters `phi`, and `adapt_loss(theta, task, phi)` is descended in
  `theta` only; `phi` gets the gradient of the outer loss through the inner
  updates (see the module docstring for what `order=1` keeps):

    meta_value_and_grad(adapt_loss, ..., params={'pnet': theta, 'rnet': phi},
                        inner_tx=lambda p: (p['pnet'], tx, p['rnet']), ...)

  Args:
    adapt_loss: `(params, task) -> []` inner loss (with a third argument, the
      loss parameters, when a callable `inner_tx` returns them).
    meta_loss: `(params, task) -> []` outer loss.
    params: initial parameters (or meta-parameters with a callable `inner_tx`).
    tasks: pytree whose leaves have a leading task axis `[T, ...]`.
    inner_tx: an `optax.GradientTransformation` (its state is initialised per
      task from the parameters), or a callable `params -> (theta, tx)` or
      `params -> (theta, tx, loss_params)` (an `InnerSplit`).
    num_steps: number of inner updates (static Python int >= 0).
    order: 2 for full MAML (second order, through the inner `jax.grad`), 1 for
      first-order MAML (inner gradients taken at `stop_gradient(theta)`).
    msl_weights: optional `[num_steps]` multi-step-loss weights (see
      `msl_weights`); None uses only the loss after the final step.
    checkpoint: wrap the scanned inner step in `jax.checkpoint` (ignored at
      `order=1` without loss parameters or MSL, where the backward pass keeps
      only each step's gradient and a rematerialisation would only add time).
    task_batching: 'map' differentiates one task at a time inside `lax.map`
      (memory of one task); 'vmap' does all tasks at once (faster, T times the
      memory). Both give the same values.
    task_batch_size: with 'map', the number of tasks vmapped per map step
      (`lax.map`'s `batch_size`); None is one task at a time.
    return_adapted: also return each task's adapted parameters (e.g. for
      Reptile's update of `theta` while `phi` follows the gradient).
    remat_policy: what the checkpointed inner step saves for the backward
      pass (`REMAT_POLICIES`: 'nothing', 'dots', 'dots_no_batch').

  Returns:
    `(meta_loss [], grads)` with `grads` shaped like `params`; with
    `return_adapted`, `(meta_loss, grads, adapted)` where `adapted` has the
    structure of the adapted parameters with a leading task axis `[T, ...]`.

  Raises:
    ValueError: on a bad `order`, `num_steps`, `task_batching`, `msl_weights`
      shape, `inner_tx` or task axis.
  """
  if order not in (1, 2):
    raise ValueError(f"order must be 1 (first-order MAML) or 2 (full MAML), got {order!r}.")
  _check_num_steps(num_steps)
  if task_batching not in _TASK_BATCHING:
    raise ValueError(f"task_batching must be one of {_TASK_BATCHING}, got {task_batching!r}.")
  checkpoint_policy(remat_policy)  # Validates the name.
  if task_batch_size is not None and task_batching != "map":
    raise ValueError("task_batch_size only applies to task_batching='map'.")
  if msl_weights is not None:
    if num_steps == 0:
      raise ValueError("msl_weights needs num_steps >= 1, got num_steps=0.")
    if np.shape(msl_weights) != (num_steps,):
      raise ValueError(
        f"msl_weights must have shape [num_steps]=({num_steps},), got {np.shape(msl_weights)}."
      )
  if isinstance(inner_tx, optax.GradientTransformation):
    split = lambda p: InnerSplit(p, inner_tx)
  elif callable(inner_tx):
    split = lambda p: as_inner_split(inner_tx(p))
  else:
    raise ValueError(
      "inner_tx must be an optax.GradientTransformation or a callable "
      f"params -> (theta, GradientTransformation), got {type(inner_tx).__name__}."
    )
  _task_leading_size(tasks)

  def task_loss(p: Params, task: Task) -> tuple[jax.Array, Params]:
    theta, tx, loss_params = split(p)
    adapted, _, step_losses = _inner_loop(
      adapt_loss,
      theta,
      task,
      tx,
      num_steps,
      first_order=order == 1,
      # First order without loss parameters or MSL: the backward pass of a
      # step needs only its (constant) gradient, so rematerialising the step
      # would recompute that whole inner gradient for nothing. (MSL's per-step
      # outer losses do need their activations, which remat keeps out of memory.)
      checkpoint=checkpoint and not (order == 1 and loss_params is None and msl_weights is None),
      step_loss=None if msl_weights is None else meta_loss,
      loss_params=loss_params,
      policy=remat_policy,
    )
    if msl_weights is None:
      return meta_loss(adapted, task), adapted
    chex.assert_shape(step_losses, (num_steps,))
    return jnp.sum(jnp.asarray(msl_weights, step_losses.dtype) * step_losses), adapted

  task_value_and_grad = lambda task: jax.value_and_grad(task_loss, has_aux=True)(params, task)
  if task_batching == "map":
    (losses, adapted), grads = jax.lax.map(task_value_and_grad, tasks, batch_size=task_batch_size)
  else:
    (losses, adapted), grads = jax.vmap(task_value_and_grad)(tasks)
  mean = lambda x: jnp.mean(x, axis=0)
  out = (mean(losses), jax.tree_util.tree_map(mean, grads))
  return (*out, adapted) if return_adapted else out


def meta_sgd(alpha: chex.ArrayTree) -> optax.GradientTransformation:
  """Meta-SGD's inner update, `-alpha * g` leafwise, differentiable in alpha.

  Clipping is composed as usual:
  `optax.chain(optax.clip_by_global_norm(c), meta_sgd(alpha))`.

  Args:
    alpha: per-parameter learning rates, a pytree with the structure of the
      parameters whose leaves broadcast to the matching gradient leaves (full
      shape for Meta-SGD, a scalar leaf for a per-tensor rate); or a single
      array leaf (e.g. a scalar) broadcast to every gradient leaf.

  Returns:
    A GradientTransformation (stateless: `optax.EmptyState`).
  """
  single = jax.tree_util.treedef_is_leaf(jax.tree_util.tree_structure(alpha))

  def scale(a, g):
    a = jnp.asarray(a)
    if jnp.broadcast_shapes(a.shape, g.shape) != g.shape:
      raise ValueError(
        f"meta_sgd alpha leaf of shape {a.shape} does not broadcast to the "
        f"gradient leaf of shape {g.shape}."
      )
    return (-a * g).astype(g.dtype)

  def init_fn(params):
    del params
    return optax.EmptyState()

  def update_fn(updates, state, params=None):
    del params
    if single:
      return jax.tree_util.tree_map(lambda g: scale(alpha, g), updates), state
    if jax.tree_util.tree_structure(alpha) != jax.tree_util.tree_structure(updates):
      raise ValueError(
        "meta_sgd alpha must have the structure of the parameters: got "
        f"{jax.tree_util.tree_structure(alpha)} vs {jax.tree_util.tree_structure(updates)}."
      )
    return jax.tree_util.tree_map(scale, alpha, updates), state

  return optax.GradientTransformation(init_fn, update_fn)


def msl_weights(num_steps: int, epoch: chex.Numeric, msl_epochs: float) -> jax.Array:
  """MAML++ multi-step-loss weights for one epoch (jnp; `epoch` may be traced).

  All `num_steps` weights start at 1/N. Each non-final weight decays by
  `1 / (N * msl_epochs)` per epoch down to a floor of `0.03 / N`; the final
  weight takes the rest, `1 - sum(others)`, so the weights always sum to 1 and
  after `msl_epochs` epochs sit almost entirely on the last step. This matches
  `get_per_step_loss_importance_vector` of MAML++ (Antoniou et al., 2019).

  Args:
    num_steps: number of inner steps N (static Python int >= 1).
    epoch: current epoch (>= 0); a Python number or a traced scalar.
    msl_epochs: epochs over which the annealing runs (> 0).

  Returns:
    `[num_steps]` weights.

  Raises:
    ValueError: if `num_steps < 1`, `msl_epochs <= 0` or a concrete `epoch < 0`.
  """
  if isinstance(num_steps, bool) or not isinstance(num_steps, (int, np.integer)) or num_steps < 1:
    raise ValueError(f"num_steps must be a Python int >= 1, got {num_steps!r}.")
  if not np.isscalar(msl_epochs) or not msl_epochs > 0:
    raise ValueError(f"msl_epochs must be a number > 0, got {msl_epochs!r}.")
  if _checks.is_concrete(epoch) and np.any(np.asarray(epoch) < 0):
    raise ValueError(f"epoch must be >= 0, got {epoch!r}.")
  epoch = jnp.asarray(epoch, dtype=jnp.result_type(float))
  chex.assert_rank(epoch, 0)
  decay = 1.0 / num_steps / msl_epochs
  floor = 0.03 / num_steps
  non_final = jnp.maximum(1.0 / num_steps - epoch * decay, floor)
  non_final = jnp.full((num_steps - 1,), non_final)
  final = 1.0 - jnp.sum(non_final, keepdims=True)
  return jnp.concatenate([non_final, final])


def reptile_update(params: Params, adapted_params: Params, step_size: chex.Numeric) -> Params:
  """Reptile's outer update `theta + step_size * (mean_T(adapted) - theta)`.

  Args:
    params: current parameters theta.
    adapted_params: adapted parameters, the structure of `params` with a
      leading task axis `[T, ...]` on every leaf (e.g. `jax.vmap(adapt)` out).
    step_size: outer step size (epsilon in the Reptile paper).

  Returns:
    The updated parameters, shaped like `params`.
  """
  params_def = jax.tree_util.tree_structure(params)
  adapted_def = jax.tree_util.tree_structure(adapted_params)
  if params_def != adapted_def:
    raise ValueError(
      f"adapted_params must have the structure of params: got {adapted_def} vs {params_def}."
    )
  leaves = zip(
    jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(adapted_params), strict=True
  )
  for p, a in leaves:
    if np.shape(a)[1:] != np.shape(p) or np.ndim(a) != np.ndim(p) + 1:
      raise ValueError(
        "Each adapted_params leaf must be [T, *param.shape]; got a leaf of shape "
        f"{np.shape(a)} for a parameter of shape {np.shape(p)}."
      )

  def update(p, a):
    return p + step_size * (jnp.mean(a, axis=0) - p)

  return jax.tree_util.tree_map(update, params, adapted_params)


def is_finite_tree(tree: chex.ArrayTree) -> jax.Array:
  """Whether every element of every leaf is finite (no NaN or inf).

  For a training loop to skip a bad meta-step, e.g.
  `jax.tree_util.tree_map(lambda n, o: jnp.where(ok, n, o), new, old)`, or use
  `optax.apply_if_finite` around the outer optimiser.

  Args:
    tree: any pytree of arrays (an empty tree counts as finite).

  Returns:
    A scalar bool array.
  """
  leaves = jax.tree_util.tree_leaves(tree)
  return jnp.all(jnp.asarray([jnp.all(jnp.isfinite(x)) for x in leaves], dtype=bool))
