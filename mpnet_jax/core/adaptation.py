"""Test-time refinement of PNet with the unsupervised path loss ("Adapted PNet").

PNet is rolled out on a batch of start/goal pairs of one environment, each
rollout is resampled equidistantly along a polyharmonic spline, and the mean of

    L_adapt = path length + rho * sum_n sigmoid(-min_m ||p_n - o_m||)

over the batch is descended for a few steps. No expert path is used, so this
runs at test time. The inner loop is `mpnet_jax.core.meta.inner_adapt` (one `lax.scan`),
the same loop the meta-learners differentiate through.

Learned collision terms (the seed's section 3.4) plug in as a `collision_fn`
whose parameters are passed to the loss as a third argument:

* RNet: `L_adapt = l(P) + sum_n [sigmoid(-min dist) + R(p_n, goal, encoding)]`
  (`rho=1`, `collision_fn=point_net_collision_fn(rnet)`);
* CNet: `L_adapt = l(P) + sum_n C(p_n, goal, encoding)` (`rho=0`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax

from mpnet_jax import robots
from mpnet_jax.core import _checks, losses, meta, models, nearest, splines
from mpnet_jax.core import rollout as rollout_lib
from mpnet_jax.core.meta import Params
from mpnet_jax.robots import Robot

ApplyFn = Callable[[Params, jax.Array], jax.Array]
# (loss_params, task, resampled path [N, D], goal [D]) -> [] extra per-path term.
CollisionFn = Callable[[Params, "PathTask", jax.Array, jax.Array], jax.Array]


class PathTask(NamedTuple):
  """One environment's planning problems: the unit of adaptation and meta-learning.

  Attributes:
    encoding: `[E]` ENet encoding of the obstacle cloud.
    cloud: `[M, W]` obstacle point cloud in the workspace.
    starts: `[P, n]` start configurations (points of the workspace for a
      point robot, n = W).
    goals: `[P, n]` goal configurations.
    expert: `[P, N, n]` expert paths resampled to `N` equidistant points (used
      only by supervised meta-losses; `None` at test time).
    grid: optional `nearest.CloudGrid` of `cloud` (`tasks.cloud_grids`):
      the hard-min collision term then searches each point's cell's few
      candidates instead of all `M` points (same value and gradient).
  """

  encoding: jax.Array  # [E]
  cloud: jax.Array  # [M, W]
  starts: jax.Array  # [P, n]
  goals: jax.Array  # [P, n]
  expert: jax.Array | None = None  # [P, N, n]
  grid: nearest.CloudGrid | None = None


class RolloutSpec(NamedTuple):
  """Static options of a batch of rollouts and of their resampling.

  Attributes:
    num_steps: PNet steps per rollout.
    goal_tolerance: distance at which a prediction reaches the goal.
    num_points: equidistant points the losses are computed on.
    order: polyharmonic spline order.
    remat: `jax.checkpoint` each rollout step (bounds memory under grad).
    merge_fraction: `splines.resample_path`'s merge distance for close
      waypoints, a fraction of the output spacing (0: keep all).
    layers: optional `params -> rollout.MLP` (`models.pnet_layers` for PNet).
      Given, `rollout_batch` runs `rollout.rollout_mlp` on those layers (the
      same values and gradients, with each layer's weight gradient one matmul
      over all steps and paths) instead of scanning `apply_fn`.
  """

  num_steps: int = 50
  goal_tolerance: float = 1.0
  num_points: int = 256
  order: int = 2
  remat: bool = False
  merge_fraction: float = splines.DEFAULT_MERGE_FRACTION
  layers: Callable[[Params], rollout_lib.MLP] | None = None


_DEFAULT_SPEC = RolloutSpec()


class AdaptResult(NamedTuple):
  """Output of `adapt_pnet`.

  Attributes:
    params: adapted PNet parameters.
    losses: `[steps + 1]` mean `L_adapt` before each step and after the last.
  """

  params: Params
  losses: jax.Array  # [steps + 1]


def rollout_batch(
  apply_fn: ApplyFn, params: Params, task: PathTask, spec: RolloutSpec
) -> rollout_lib.Rollout:
  """Rolls PNet out on every start/goal pair of `task` (vmapped).

  With `spec.layers`, `rollout.rollout_mlp` of `spec.layers(params)` (which
  must be the network `apply_fn` applies, dropout off).

  Returns:
    A `Rollout` with `points [P, num_steps + 2, D]`, `mask [P, num_steps + 2]`
    and `reached [P]`.
  """
  if spec.layers is not None:
    return rollout_lib.rollout_mlp(
      spec.layers(params),
      task.encoding,
      task.starts,
      task.goals,
      num_steps=spec.num_steps,
      goal_tolerance=spec.goal_tolerance,
      remat=spec.remat,
    )
  fn = lambda s, g: rollout_lib.rollout(
    apply_fn,
    params,
    task.encoding,
    s,
    g,
    num_steps=spec.num_steps,
    goal_tolerance=spec.goal_tolerance,
    remat=spec.remat,
  )
  return jax.vmap(fn)(task.starts, task.goals)


def resample_rollouts(
  out: rollout_lib.Rollout,
  num_points: int,
  order: int = 2,
  merge_fraction: float = splines.DEFAULT_MERGE_FRACTION,
) -> jax.Array:
  """`[P, num_points, D]` equidistant resamples of a batch of rollouts."""
  fn = lambda p, m: splines.resample_path(p, num_points, m, order, merge_fraction=merge_fraction)
  return jax.vmap(fn)(out.points, out.mask)


def make_adapt_loss(
  apply_fn: ApplyFn,
  spec: RolloutSpec,
  *,
  rho: float,
  temperature: float | None = None,
  collision_fn: CollisionFn | None = None,
  robot: Robot | None = None,
  limit_weight: float = 0.0,
  collision_length: float = 1.0,
) -> Callable[..., jax.Array]:
  """Builds `L_adapt(params, task[, loss_params])`, the mean unsupervised loss over the paths.

  Per path, the loss is `path_length + rho * collision_term
  + limit_weight * limit_violation`, plus
  `collision_fn(loss_params, task, path, goal)` when given: RNet's residual
  (`rho=1`), or CNet's whole learned term (`rho=0`, which skips the analytic
  term). `loss_params` are the learned term's parameters; they are not adapted
  (see `meta.InnerSplit`).

  Args:
    apply_fn: `apply_fn(params, x) -> [D]` for PNet.
    spec: rollout and resampling options.
    rho: weight of the analytic collision term (0 leaves it out).
    temperature: optional soft-min temperature of the collision term.
    collision_fn: optional extra per-path term
      `(loss_params, task, resampled [N, D], goal [D]) -> []`, e.g.
      `point_net_collision_fn(models.RNet(...))`.
    robot: the robot whose configurations PNet predicts; the analytic term is
      then summed over its body's spheres (`losses.body_collision_term`). None
      or a point robot: the path's points themselves (the seed's term).
    limit_weight: weight of the joint-limit term `losses.limit_violation`
      over the resampled path's states (needs `robot`; 0, the default, leaves
      it out, as in the seed).
    collision_length: the distance over which a body sphere's
      `sigmoid(-clearance / length)` falls (`losses.body_collision_term`;
      needs `robot`); 1, the default, is the seed's `sigmoid(-d)`.

  Returns:
    A function `(params, task, loss_params=None) -> []`.

  Raises:
    ValueError: for a negative or NaN `rho` or `limit_weight`, a
      `limit_weight > 0` without a robot, a `temperature <= 0`, or a
      `collision_length` that is not positive or is set without a robot's body.
  """
  _checks.check_nonnegative("rho", rho)
  _checks.check_nonnegative("limit_weight", limit_weight)
  _checks.check_nonnegative("collision_length", collision_length, strict=True)
  limits = not (isinstance(limit_weight, (int, float)) and limit_weight == 0)
  if limits and robot is None:
    raise ValueError("`limit_weight` > 0 needs the `robot` whose joint limits it enforces.")
  if temperature is not None:
    _checks.check_nonnegative("temperature", temperature, strict=True)
  # A point robot's body is its configuration: the seed's term, computed as it always was.
  body = None if robot is None or robot.is_point else robot
  if body is None and not (isinstance(collision_length, (int, float)) and collision_length == 1):
    raise ValueError(
      f"`collision_length` ({collision_length}) scales a robot body's collision term; a point's "
      "term is the seed's sigmoid(-d)."
    )

  def loss(params: Params, task: PathTask, loss_params: Params | None = None) -> jax.Array:
    if collision_fn is not None and loss_params is None:
      raise ValueError("This L_adapt has a learned collision term; pass its `loss_params`.")
    resampled = resample_rollouts(
      rollout_batch(apply_fn, params, task, spec), spec.num_points, spec.order, spec.merge_fraction
    )

    analytic = not (isinstance(rho, (int, float)) and rho == 0)
    # With a grid, the hard-min term of all P x N points is one search (its
    # out-of-bounds fallback a real `lax.cond`, not a per-path select).
    on_grid = analytic and temperature is None and task.grid is not None

    def per_path(path, goal):
      value = losses.path_length(path)
      if analytic and not on_grid:
        if body is None:
          term = losses.collision_term(path, task.cloud, temperature=temperature)
        else:
          term = losses.body_collision_term(
            body, path, task.cloud, temperature=temperature, length=collision_length
          )
        value = value + rho * term
      if limits:
        value = value + limit_weight * losses.limit_violation(robot, path)
      if collision_fn is not None:
        value = value + collision_fn(loss_params, task, path, goal)
      return value

    total = jnp.mean(jax.vmap(per_path)(resampled, task.goals))
    if on_grid and body is not None:
      centres, radii = robots.body_spheres(body, resampled)  # [P, N, B, W]
      terms = nearest.grid_body_collision_term(
        centres, radii, task.cloud, task.grid, length=collision_length
      )
      total = total + rho * jnp.mean(terms)
    elif on_grid:
      terms = nearest.grid_collision_term(resampled, task.cloud, task.grid)  # [P]
      total = total + rho * jnp.mean(terms)
    return total

  return loss


def point_net_collision_fn(net: models.RNet | models.CNet) -> CollisionFn:
  """The per-path term `sum_n net(encoding, p_n, goal)` of an RNet or a CNet.

  Args:
    net: the flax module; its parameters are the `loss_params` of
      `make_adapt_loss`.

  Returns:
    A `collision_fn(net_params, task, path [N, D], goal [D]) -> []`.
  """

  def term(net_params: Params, task: PathTask, path: jax.Array, goal: jax.Array) -> jax.Array:
    chex.assert_rank(path, 2)
    chex.assert_rank(goal, 1)
    return jnp.sum(net.apply({"params": net_params}, task.encoding, path, goal))

  return term


def path_l2(apply_fn: ApplyFn, params: Params, task: PathTask, spec: RolloutSpec) -> jax.Array:
  """`[P]` supervised L2 of each rollout of `task` to its resampled expert path.

  Rollouts are resampled to as many equidistant points as `task.expert` holds
  (`[P, N, D]`), then compared point by point (the seed's section 3.2.2).
  """
  if task.expert is None:
    raise ValueError("L_meta needs `task.expert` [P, N, D]; got None.")
  chex.assert_rank(task.expert, 3)
  num_points = task.expert.shape[-2]
  out = rollout_batch(apply_fn, params, task, spec)
  pred = resample_rollouts(out, num_points, spec.order, spec.merge_fraction)
  return jax.vmap(losses.supervised_l2)(pred, task.expert)


def make_meta_loss(apply_fn: ApplyFn, spec: RolloutSpec) -> Callable[[Params, PathTask], jax.Array]:
  """Builds `L_meta(params, task)`: mean supervised L2 to the resampled experts.

  See `path_l2`; this is its mean over the task's paths.

  Returns:
    A function `(params, task) -> []`.
  """
  return lambda params, task: jnp.mean(path_l2(apply_fn, params, task, spec))


def resample_experts(
  paths: jax.typing.ArrayLike,
  mask: jax.typing.ArrayLike,
  num_points: int,
  order: int = 2,
  merge_fraction: float = splines.DEFAULT_MERGE_FRACTION,
) -> jax.Array:
  """Resamples padded expert paths to `num_points` equidistant points each.

  Args:
    paths: `[..., W, D]` padded waypoints.
    mask: `[..., W]` bool, True for real waypoints (at least two per path).
    num_points: points per resampled path.
    order: polyharmonic spline order.
    merge_fraction: see `splines.resample_path`.

  Returns:
    `[..., num_points, D]`.
  """
  paths, mask = jnp.asarray(paths), jnp.asarray(mask, bool)
  if paths.shape[:-1] != mask.shape:
    raise ValueError(
      f"`mask` has shape {mask.shape}, expected {paths.shape[:-1]} to match `paths` {paths.shape}."
    )
  lead, (w, d) = paths.shape[:-2], paths.shape[-2:]
  fn = jax.vmap(
    lambda p, m: splines.resample_path(p, num_points, m, order, merge_fraction=merge_fraction)
  )
  out = fn(paths.reshape(-1, w, d), mask.reshape(-1, w))
  return out.reshape(lead + (num_points, d))


def inner_optimizer(alpha: float, clipnorm: float | None = 25.0) -> optax.GradientTransformation:
  """The seed's inner optimiser: global-norm clipping then SGD with step `alpha`.

  Args:
    alpha: SGD step size (1e-4 in the seed).
    clipnorm: global-norm clip (25 in the seed); `None` or 0 disables it.

  Returns:
    A GradientTransformation.
  """
  sgd = optax.sgd(alpha)
  return optax.chain(optax.clip_by_global_norm(clipnorm), sgd) if clipnorm else sgd


def adapt_pnet(
  params: Params,
  env: PathTask,
  starts: jax.typing.ArrayLike,
  goals: jax.typing.ArrayLike,
  *,
  steps: int,
  rho: float,
  inner_tx: optax.GradientTransformation,
  apply_fn: ApplyFn,
  spec: RolloutSpec = _DEFAULT_SPEC,
  temperature: float | None = None,
  collision_fn: CollisionFn | None = None,
  loss_params: Params | None = None,
  robot: Robot | None = None,
  limit_weight: float = 0.0,
  collision_length: float = 1.0,
) -> AdaptResult:
  """Refines PNet on one environment with `steps` steps of `L_adapt`.

  Pure and jittable (close over the keyword options), and `vmap`pable over
  environments (`env`, `starts`, `goals` with a leading axis).

  Args:
    params: PNet parameters.
    env: the environment; only `encoding [E]` and `cloud [M, D]` are used.
    starts: `[P, D]` start points.
    goals: `[P, D]` goal points.
    steps: number of adaptation steps A (static).
    rho: collision weight.
    inner_tx: e.g. `inner_optimizer(1e-4, 25.0)`.
    apply_fn: PNet's `apply_fn(params, x)`.
    spec: rollout options.
    temperature: optional soft-min temperature.
    collision_fn: optional learned per-path term (see `make_adapt_loss`).
    loss_params: its parameters (held fixed).
    robot: the robot of the configurations (see `make_adapt_loss`); None: a
      point of the cloud's workspace.
    limit_weight: weight of the joint-limit term (see `make_adapt_loss`).
    collision_length: the body term's length scale (see `make_adapt_loss`).

  Returns:
    `AdaptResult(params, losses [steps + 1])`.
  """
  _checks.check_rank("starts", starts, 2)
  if jnp.shape(starts) != jnp.shape(goals):
    raise ValueError(
      f"`starts` has shape {jnp.shape(starts)} but `goals` has {jnp.shape(goals)}; "
      "expected both [P, D]."
    )
  if robot is None:
    _checks.check_last_dim("starts", starts, jnp.shape(env.cloud)[-1], other="`env.cloud`")
  elif jnp.shape(starts)[-1] != robot.dof:
    raise ValueError(f"`starts` has shape {jnp.shape(starts)}; expected [P, {robot.dof}].")
  task = env._replace(starts=jnp.asarray(starts), goals=jnp.asarray(goals), expert=None)
  loss_fn = make_adapt_loss(
    apply_fn,
    spec,
    rho=rho,
    temperature=temperature,
    collision_fn=collision_fn,
    robot=robot,
    limit_weight=limit_weight,
    collision_length=collision_length,
  )
  adapted, step_losses = meta.inner_adapt(
    loss_fn, params, task, inner_tx=inner_tx, num_steps=steps, loss_params=loss_params
  )
  final = loss_fn(adapted, task, loss_params)
  chex.assert_shape(step_losses, (steps,))
  return AdaptResult(adapted, jnp.concatenate([step_losses, final[None]]))
