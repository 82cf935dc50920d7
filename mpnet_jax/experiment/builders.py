"""Config to objects: models, optimisers, states, rollout specs, apply functions and meta problems.

Every loop builds what it needs from a config here, once; nothing here touches
the file system, except `world_robot`, which reads a Panda config's robot files
(`config.data.mbm_dir`) once per folder. The meta problem of a `MetaVariant`
(`make_meta_problem`) and `adapt_to_task`, the one test-time adaptation entry
point, serve training and test time alike: Adapted PNet is the
analytic-collision problem (`pnet_problem`).
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from mpnet_jax import robots
from mpnet_jax.core import adaptation, meta, models
from mpnet_jax.core.meta import Params
from mpnet_jax.data import environments
from mpnet_jax.experiment.variants import MetaVariant, check_meta_config
from mpnet_jax.runtime import seeds


class TrainState(NamedTuple):
  """Pre-training state saved in checkpoints.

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


@dataclasses.dataclass(frozen=True)
class MetaParams:
  """The meta-learned parameters (a pytree).

  Attributes:
    pnet: PNet's (initial) parameters, adapted by the inner loop.
    alpha: Meta-SGD's per-parameter inner rates, shaped like `pnet` (None for
      the other methods).
    loss: the learned collision term's parameters, RNet's or CNet's (None for
      the analytic term).
    loss_name: 'rnet' or 'cnet' (static). The leaves are ordered by the names
      `alpha`, `pnet` and `loss_name`, as in the dict these parameters were
      before they had a type: global-norm clipping sums the leaves in this
      order, so the numbers of every run stay the same.
  """

  pnet: Params
  alpha: Params | None = None
  loss: Params | None = None
  loss_name: str = "loss"

  def _replace(self, **fields) -> MetaParams:
    return dataclasses.replace(self, **fields)

  def _asdict(self) -> dict[str, Params]:
    return {"pnet": self.pnet, "alpha": self.alpha, "loss": self.loss}


def _meta_params_order(params: MetaParams) -> tuple[str, ...]:
  """The fields that are set, ordered by their saved names (see `MetaParams`)."""
  names = {"pnet": "pnet", "alpha": "alpha", "loss": params.loss_name}
  present = [f for f in names if getattr(params, f) is not None]
  return tuple(sorted(present, key=names.get))


def _meta_params_key(params: MetaParams, field: str) -> str:
  # The learned term is saved under its own name ('rnet' / 'cnet'), and unset
  # fields are left out, so checkpoints keep the keys of the former dict
  # ({'pnet'}, {'alpha', 'pnet'}, {'pnet', 'rnet'}, ...) and older ones restore.
  return params.loss_name if field == "loss" else field


jax.tree_util.register_pytree_with_keys(
  MetaParams,
  lambda p: (
    [
      (jax.tree_util.GetAttrKey(_meta_params_key(p, f)), getattr(p, f))
      for f in _meta_params_order(p)
    ],
    (_meta_params_order(p), p.loss_name),
  ),
  lambda aux, children: MetaParams(
    **{"pnet": None, **dict(zip(aux[0], children, strict=True))}, loss_name=aux[1]
  ),
  lambda p: ([getattr(p, f) for f in _meta_params_order(p)], (_meta_params_order(p), p.loss_name)),
)


class MetaState(NamedTuple):
  """Meta-training state saved in checkpoints.

  Attributes:
    params: the `MetaParams`.
    opt_state: outer optax state (Reptile: of the parameters besides `pnet`).
    step: `[]` int32 meta-steps taken, skipped ones included.
    epoch: `[]` int32 epochs completed.
    skipped: `[]` int32 meta-steps skipped for a non-finite loss or gradient.
  """

  params: MetaParams
  opt_state: Any
  step: jax.Array  # []
  epoch: jax.Array  # []
  skipped: jax.Array  # []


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


def build_enet(config: ml_collections.ConfigDict) -> models.ENet:
  return models.ENet(hidden=tuple(config.enet.hidden), latent=config.enet.latent)


def pnet_mixture(config: ml_collections.ConfigDict) -> tuple[int, float]:
  """`(components, sigma)` of `config.pnet`'s mixture-density head; components 0: none.

  0 is the seed's PNet (one next waypoint, MSE). K > 0 makes PNet output K modes
  (means and logits) trained by `losses.pnet_mixture_nll` with standard deviation
  `sigma`; planning draws a mode by its weight with the dropout key, rollouts and
  adaptation take the most likely one (`models.mixture_pick`).

  Raises:
    ValueError: for a negative or non-integer count, or a sigma that is not > 0.
  """
  k = config.pnet.get("mixture_components", 0)
  sigma = config.pnet.get("mixture_sigma", 0.3)
  if isinstance(k, bool) or not isinstance(k, int) or k < 0:
    raise ValueError(f"config.pnet.mixture_components must be an int >= 0, got {k!r}.")
  if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not sigma > 0:
    raise ValueError(f"config.pnet.mixture_sigma must be > 0, got {sigma!r}.")
  return k, float(sigma)


def build_pnet(config: ml_collections.ConfigDict) -> models.PNet:
  k, _ = pnet_mixture(config)
  return models.PNet(
    out_dim=config.dim * k + k if k else config.dim,
    hidden=tuple(config.pnet.hidden),
    dropout_rate=config.pnet.dropout_rate,
    num_dropout_layers=config.pnet.num_dropout_layers,
  )


def workspace_dim(config: ml_collections.ConfigDict) -> int:
  """W, the dimension of the workspace (the clouds' points): `config.workspace_dim`.

  A point world's config has no such field: its workspace is its configuration
  space, W = `config.dim`. The Panda's is 3 (`config.dim` = 7 joints).
  """
  return int(config.get("workspace_dim", config.dim))


def is_panda(config: ml_collections.ConfigDict) -> bool:
  """Whether `config` is a Panda config (`config.robot == 'panda'`)."""
  return config.get("robot") == "panda"


def check_point_world(config: ml_collections.ConfigDict, stage: str) -> None:
  """Refuses a stage that only the point worlds have yet (a Panda config: `config.robot`).

  Raises:
    ValueError: naming the stage, on a Panda config.
  """
  if is_panda(config):
    raise ValueError(
      f"`{stage}` is not yet available for the Panda (config.robot = 'panda'): it needs the "
      "point worlds' obstacle boxes and point-robot collision terms. On a Panda config run "
      "generate, pretrain_enet, pretrain_pnet and benchmark_planners (OMPL's baselines)."
    )


@functools.lru_cache(maxsize=4)
def _panda_robot(folder: str) -> robots.Robot:
  from mpnet_jax.robots.panda import panda

  return panda(
    urdf=os.path.join(folder, "panda_spherized.urdf"), srdf=os.path.join(folder, "panda.srdf")
  )


def world_robot(config: ml_collections.ConfigDict) -> robots.Robot:
  """The robot of the configured world.

  A Panda config (`config.robot == 'panda'`) gives the Franka Panda of
  `config.data.mbm_dir` (`panda_spherized.urdf`, `panda.srdf`; read once per
  folder); the point worlds (`config.env` 'simple2d', 'complex3d') a point robot.

  Raises:
    ValueError: a Panda config whose `data.mbm_dir` lacks the robot files.
  """
  if is_panda(config):
    folder = os.path.abspath(os.path.expanduser(str(config.data.get("mbm_dir", "") or "")))
    need = ("panda_spherized.urdf", "panda.srdf")
    if not all(os.path.isfile(os.path.join(folder, f)) for f in need):
      raise ValueError(
        f"`config.data.mbm_dir` is {folder!r}; it must be a folder with {need} (`make "
        "mbm-data` fetches them: see ../shared/panda_mbm/README.md)."
      )
    return _panda_robot(folder)
  return environments.world_robot(config.env)


def _encoding_scale(config: ml_collections.ConfigDict) -> tuple[float, ...]:
  """The positional-encoding scale of RNet and CNet: the robot's limits mapped to [-1, 1].

  (PNet itself has no positional encoding: it takes raw configurations.) A
  point world's is 1 / its workspace bound (1/20 on [-20, 20]); the Panda's is
  1 / max(|lower|, |upper|) of each joint.
  """
  robot = world_robot(config)
  return models.limits_scale(robot.lower, robot.upper)


def build_rnet(config: ml_collections.ConfigDict) -> models.RNet:
  return models.RNet(
    hidden=tuple(config.rnet.hidden),
    num_frequencies=config.rnet.num_frequencies,
    scale=_encoding_scale(config),
  )


def build_cnet(config: ml_collections.ConfigDict) -> models.CNet:
  return models.CNet(
    hidden=tuple(config.cnet.hidden),
    num_frequencies=config.cnet.num_frequencies,
    scale=_encoding_scale(config),
  )


def point_net_inputs(config: ml_collections.ConfigDict) -> tuple[jax.Array, ...]:
  """Sample `(encoding [E], point [D], goal [D])` to initialise an RNet or a CNet."""
  return (jnp.zeros((config.enet.latent,)), jnp.zeros((config.dim,)), jnp.zeros((config.dim,)))


def init_state(model, inputs: tuple, tx: optax.GradientTransformation, key) -> TrainState:
  """A `TrainState` of `model` initialised on `inputs` from `key` (split into init, dropout)."""
  key, dropout = jax.random.split(key)
  params = model.init(key, *inputs)["params"]
  zero = jnp.zeros((), jnp.int32)
  return TrainState(params, tx.init(params), zero, zero, dropout)


def enet_template(config: ml_collections.ConfigDict, cloud_size: int) -> TrainState:
  """A freshly initialised ENet state (also the restore target).

  ENet's input is a flattened cloud of `cloud_size` workspace points,
  `cloud_size * workspace_dim(config)` wide.
  """
  inputs = (jnp.zeros((1, cloud_size * workspace_dim(config))),)
  return init_state(
    build_enet(config), inputs, make_optimizer(config.enet), seeds.init_key(config.seed, "enet")
  )


def pnet_template(config: ml_collections.ConfigDict) -> TrainState:
  """A freshly initialised PNet state (also the restore target).

  PNet maps `[encoding, q, q_goal]` (`enet.latent + 2 * config.dim` wide, `dim`
  the DOF) to the next configuration (`config.dim`).
  """
  inputs = (jnp.zeros((1, config.enet.latent + 2 * config.dim)),)
  return init_state(
    build_pnet(config), inputs, make_optimizer(config.pnet), seeds.init_key(config.seed, "pnet")
  )


def cnet_template(config: ml_collections.ConfigDict) -> TrainState:
  """A freshly initialised CNet state (also the restore target)."""
  return init_state(
    build_cnet(config),
    point_net_inputs(config),
    make_optimizer(config.cnet),
    seeds.init_key(config.seed, "cnet"),
  )


def rollout_spec(
  config: ml_collections.ConfigDict, *, remat: bool = False
) -> adaptation.RolloutSpec:
  """The `RolloutSpec` of `config.rollout`.

  With `config.rollout.batched_weight_grads` (the default), rollouts run PNet
  as `models.pnet_layers` through `rollout.rollout_mlp`: the same values and
  gradients as autodiff of the scanned PNet, with each layer's weight gradient
  one matmul over all steps and paths.
  """
  r = config.rollout
  batched = r.get("batched_weight_grads", True)
  if not isinstance(batched, bool):
    raise ValueError(f"config.rollout.batched_weight_grads must be a bool, got {batched!r}.")
  return adaptation.RolloutSpec(
    num_steps=r.num_steps,
    goal_tolerance=r.goal_tolerance,
    num_points=r.num_points,
    order=r.order,
    remat=remat,
    merge_fraction=r.merge_fraction,
    # `rollout_mlp` rolls out the plain MLP; a mixture head's mode pick goes through
    # autodiff of the scanned `apply_fn`.
    layers=models.pnet_layers if batched and not pnet_mixture(config)[0] else None,
  )


def pnet_apply_fn(config: ml_collections.ConfigDict) -> Callable[..., jax.Array]:
  """`apply_fn(params, x[, key])` of the configured PNet: dropout on only when a key is given.

  Rollouts and adaptation call it as `apply_fn(params, x)`; the planner's
  stochastic replanning passes a dropout key.
  """
  pnet = build_pnet(config)
  k, _ = pnet_mixture(config)

  def apply_fn(params, x, key=None):
    if key is None:
      out = pnet.apply({"params": params}, x)
      return models.mixture_pick(out, config.dim, k) if k else out
    if k:
      key, mode_key = jax.random.split(key)
    out = pnet.apply({"params": params}, x, deterministic=False, rngs={"dropout": key})
    return models.mixture_pick(out, config.dim, k, mode_key) if k else out

  return apply_fn


class MetaProblem(NamedTuple):
  """The losses and inner loop of a meta-learning method, for training and test time.

  Attributes:
    adapt_loss: `(theta, task[, loss_params]) -> []`, the method's `L_adapt`.
    meta_loss: `(theta, task) -> []`, `L_meta` (needs `task.expert`).
    path_l2: `(theta, task) -> [P]`, the per-path L2 that `meta_loss` averages.
    split: `MetaParams -> meta.InnerSplit(theta, tx, loss_params)`: PNet's
      parameters, the inner optimiser (clipped SGD with `adapt.alpha`, or
      clipped Meta-SGD with the learned rates) and the RNet/CNet parameters
      (None for the analytic term).
    order: 2 or 1, the order of the meta-gradient.
  """

  adapt_loss: Callable[..., jax.Array]
  meta_loss: Callable[[Params, Any], jax.Array]
  path_l2: Callable[[Params, Any], jax.Array]
  split: Callable[[MetaParams], meta.InnerSplit]
  order: int


def make_meta_problem(
  config: ml_collections.ConfigDict,
  variant: MetaVariant | None = None,
  *,
  rho: Any = None,
  temperature: float | None = None,
  remat: bool | None = None,
) -> MetaProblem:
  """The `L_adapt`, `L_meta` and inner loop of `variant` (default: the one `config.meta` names).

  Training and test time use the same object: `adapt(problem, meta_params,
  task, steps=A)` applies the right collision term and inner optimiser.

  Args:
    config: the experiment config.
    variant: the meta variant; None takes `config.meta`'s.
    rho: analytic collision weight (default: the variant's `rho` option; it
      may be a traced value); RNet and CNet ignore it (their analytic weight is
      1 and 0).
    temperature: soft-min temperature of the collision term, 0 for the hard
      min (default: the variant's `t` option).
    remat: `jax.checkpoint` the rollout steps (default `config.meta.remat`).

  Returns:
    A `MetaProblem`.
  """
  check_meta_config(config)
  variant = (variant or MetaVariant.of(config)).check()
  m, a = config.meta, config.adapt
  spec = rollout_spec(config, remat=m.remat if remat is None else remat)
  apply_fn = pnet_apply_fn(config)
  temperature = (variant.option("t") if temperature is None else temperature) or None
  # The Panda's L_adapt sums the collision term over its body's spheres and may add
  # the joint-limit term; a point world's is the seed's (no robot, no limit term).
  body = dict(
    robot=world_robot(config),
    limit_weight=limit_weight(config),
    collision_length=collision_length(config),
  )
  if not is_panda(config):
    body = {}
  if variant.collision == "analytic":
    adapt_loss = adaptation.make_adapt_loss(
      apply_fn,
      spec,
      rho=variant.option("rho") if rho is None else rho,
      temperature=temperature,
      **body,
    )
  else:
    net = build_rnet(config) if variant.collision == "rnet" else build_cnet(config)
    adapt_loss = adaptation.make_adapt_loss(
      apply_fn,
      spec,
      rho=1.0 if variant.collision == "rnet" else 0.0,
      temperature=temperature,
      collision_fn=adaptation.point_net_collision_fn(net),
      **body,
    )
  clip = a.clipnorm

  def split(meta_params: MetaParams) -> meta.InnerSplit:
    if variant.method == "metasgd":
      tx = meta.meta_sgd(meta_params.alpha)
      tx = optax.chain(optax.clip_by_global_norm(clip), tx) if clip else tx
    else:
      tx = adaptation.inner_optimizer(a.alpha, clip)
    return meta.InnerSplit(meta_params.pnet, tx, meta_params.loss)

  return MetaProblem(
    adapt_loss=adapt_loss,
    meta_loss=adaptation.make_meta_loss(apply_fn, spec),
    path_l2=lambda theta, task: adaptation.path_l2(apply_fn, theta, task, spec),
    split=split,
    order={"maml": 2, "fomaml": 1, "reptile": 1}.get(variant.method, m.metasgd_order),
  )


def limit_weight(config: ml_collections.ConfigDict) -> float:
  """`config.adapt.limit_weight`, the joint-limit term's weight in `L_adapt` (0 when absent).

  Only a robot config sets it (the Panda's); the point worlds leave it out,
  and their `L_adapt` is the seed's.
  """
  value = float(config.adapt.get("limit_weight", 0.0))
  if not (np.isfinite(value) and value >= 0):
    raise ValueError(f"config.adapt.limit_weight must be finite and >= 0, got {value!r}.")
  if value and not is_panda(config):
    raise ValueError(
      "config.adapt.limit_weight applies to a robot's joint limits (config.robot = 'panda'); "
      "a point world's L_adapt has no limit term."
    )
  return value


def collision_length(config: ml_collections.ConfigDict) -> float:
  """`config.adapt.collision_length`, the body collision term's length scale (1 when absent).

  The seed's `sigmoid(-d)` falls over one workspace unit: 2.5% of Simple2D's
  40-unit side, but about 40% of the Panda's 2.5 m workspace. Only a robot
  config may change it; a point world's term is the seed's.
  """
  value = float(config.adapt.get("collision_length", 1.0))
  if not (np.isfinite(value) and value > 0):
    raise ValueError(f"config.adapt.collision_length must be finite and > 0, got {value!r}.")
  if value != 1 and not is_panda(config):
    raise ValueError(
      "config.adapt.collision_length scales a robot body's collision term (config.robot = "
      "'panda'); a point world's L_adapt is the seed's sigmoid(-d)."
    )
  return value


def pnet_problem(config: ml_collections.ConfigDict, rho: Any) -> MetaProblem:
  """Adapted PNet's problem: the analytic collision term at `rho`, clipped SGD, no remat.

  It is the analytic-collision meta problem, with `config.adapt.temperature`;
  adapt `MetaParams(pnet=params)` with `adapt_to_task`.
  """
  return make_meta_problem(
    config, MetaVariant("fomaml"), rho=rho, temperature=config.adapt.temperature, remat=False
  )


def adapt_to_task(
  problem: MetaProblem, meta_params: MetaParams, task: adaptation.PathTask, *, steps: int
) -> tuple[Params, jax.Array, jax.Array]:
  """Adapts PNet to one task with `steps` steps of the problem's own `L_adapt`.

  The one test-time adaptation entry point (Adapted PNet, meta-learned models,
  meta-validation, planning). Pure and jittable (close over `problem` and
  `steps`); with `steps = 0` PNet's parameters are used as they are.

  Args:
    problem: from `make_meta_problem` or `pnet_problem`.
    meta_params: the `MetaParams` (Adapted PNet: `MetaParams(pnet=params)`).
    task: one `adaptation.PathTask` (its `expert` is not used).
    steps: number of adaptation steps A.

  Returns:
    `(adapted PNet parameters, L_adapt before, L_adapt after)`.
  """
  theta, tx, loss_params = problem.split(meta_params)
  extra = () if loss_params is None else (loss_params,)
  loss = lambda p: problem.adapt_loss(p, task, *extra)
  if steps == 0:
    before = loss(theta)
    return theta, before, before
  adapted, step_losses = meta.inner_adapt(
    problem.adapt_loss, theta, task, inner_tx=tx, num_steps=steps, loss_params=loss_params
  )
  return adapted, step_losses[0], loss(adapted)


def meta_outer_optimizer(config: ml_collections.ConfigDict) -> optax.GradientTransformation:
  """`chain(clip_by_global_norm(meta.clipnorm), <meta.outer_optimizer>(meta.beta))`."""
  m = config.meta
  view = ml_collections.ConfigDict(
    {"optimizer": m.outer_optimizer, "learning_rate": m.beta, "clipnorm": m.clipnorm}
  )
  return make_optimizer(view)


def outer_part(params: MetaParams, method: str) -> MetaParams:
  """The meta-parameters the outer optimiser updates (Reptile moves `pnet` itself)."""
  return params._replace(pnet=None) if method == "reptile" else params


def init_meta_params(
  config: ml_collections.ConfigDict, pnet: Params, cnet: Params | None = None
) -> MetaParams:
  """Meta-parameters around PNet's (and CNet's): Meta-SGD rates `adapt.alpha`, a fresh RNet.

  RNet is randomly initialised, with a zero output layer (so it starts as the
  analytic term).
  """
  variant = MetaVariant.of(config)
  alpha = None
  if variant.method == "metasgd":
    rate = config.adapt.alpha
    alpha = jax.tree_util.tree_map(lambda p: jnp.full(p.shape, rate, p.dtype), pnet)
  loss = None
  if variant.collision == "rnet":
    key = seeds.init_key(config.seed, "rnet")
    loss = build_rnet(config).init(key, *point_net_inputs(config))["params"]
  elif variant.collision == "cnet":
    loss = cnet
  loss_name = variant.collision if loss is not None else "loss"
  return MetaParams(pnet, alpha, loss, loss_name)


def meta_state(config: ml_collections.ConfigDict, params: MetaParams) -> MetaState:
  """A fresh `MetaState` (step 0, outer optimiser initialised) around `params`."""
  part = outer_part(params, config.meta.method)
  zero = jnp.zeros((), jnp.int32)
  return MetaState(params, meta_outer_optimizer(config).init(part), zero, zero, zero)


def meta_state_template(config: ml_collections.ConfigDict) -> MetaState:
  """A freshly initialised `MetaState` (nothing restored): the restore target."""
  check_meta_config(config)
  cnet = cnet_template(config).params if config.meta.collision == "cnet" else None
  return meta_state(config, init_meta_params(config, pnet_template(config).params, cnet))
