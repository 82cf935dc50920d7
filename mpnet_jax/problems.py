"""Config to objects: models, optimisers, rollout specs, apply functions, task arrays and states.

Every loop builds what it needs from a config here, once; nothing here touches
the file system. The meta problem of a `MetaVariant` (`make_meta_problem`) and
`adapt`, the one test-time adaptation entry point, serve training and test time
alike: Adapted PNet is the analytic-collision problem (`pnet_problem`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from mpnet_jax import adaptation, losses, meta, metrics, models, nearest, seeds
from mpnet_jax.meta import Params

META_METHODS = ("maml", "fomaml", "reptile", "metasgd")
META_COLLISIONS = ("analytic", "rnet", "cnet")
_METHOD_LABELS = {"maml": "MAML", "fomaml": "FOMAML", "reptile": "Reptile", "metasgd": "Meta-SGD"}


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


def build_pnet(config: ml_collections.ConfigDict) -> models.PNet:
  return models.PNet(
    out_dim=config.dim,
    hidden=tuple(config.pnet.hidden),
    dropout_rate=config.pnet.dropout_rate,
    num_dropout_layers=config.pnet.num_dropout_layers,
  )


def build_rnet(config: ml_collections.ConfigDict) -> models.RNet:
  return models.RNet(hidden=tuple(config.rnet.hidden), num_frequencies=config.rnet.num_frequencies)


def build_cnet(config: ml_collections.ConfigDict) -> models.CNet:
  return models.CNet(hidden=tuple(config.cnet.hidden), num_frequencies=config.cnet.num_frequencies)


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
  """A freshly initialised ENet state (also the restore target)."""
  inputs = (jnp.zeros((1, cloud_size * config.dim)),)
  return init_state(
    build_enet(config), inputs, make_optimizer(config.enet), seeds.init_key(config.seed, "enet")
  )


def pnet_template(config: ml_collections.ConfigDict) -> TrainState:
  """A freshly initialised PNet state (also the restore target)."""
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
  """The `RolloutSpec` of `config.rollout`."""
  r = config.rollout
  return adaptation.RolloutSpec(
    num_steps=r.num_steps,
    goal_tolerance=r.goal_tolerance,
    num_points=r.num_points,
    order=r.order,
    remat=remat,
    merge_fraction=r.merge_fraction,
  )


def pnet_apply_fn(config: ml_collections.ConfigDict) -> Callable[..., jax.Array]:
  """`apply_fn(params, x[, key])` of the configured PNet: dropout on only when a key is given.

  Rollouts and adaptation call it as `apply_fn(params, x)`; the planner's
  stochastic replanning passes a dropout key.
  """
  pnet = build_pnet(config)

  def apply_fn(params, x, key=None):
    if key is None:
      return pnet.apply({"params": params}, x)
    return pnet.apply({"params": params}, x, deterministic=False, rngs={"dropout": key})

  return apply_fn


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
  the free space (`Environment.sample_free`, seeded by the `'cnet_lines'`
  stream of `(seed, env_id)`), and `points_per_line` equidistant points of
  each straight segment, start and goal included, are labelled with the
  analytic cost `c(x) = sigmoid(-min_m ||x - o_m||)` of the environment's cloud.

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
    rng = np.random.default_rng(seeds.env_sequence(seed, env.env_id, "cnet_lines"))
    ends = env.sample_free(rng, 2 * lines_per_env)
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


def cnet_env_ids(config: ml_collections.ConfigDict, ds) -> np.ndarray:
  """Ids of CNet's training environments: the first `cnet.num_envs` that are not unseen."""
  from mpnet_jax import data  # The data layer is needed by CNet only.

  n = config.cnet.num_envs
  spec = {"data": dict(ds.config["data"], num_enet_clouds=n)}
  total = data.num_environments(config.env) - len(ds.unseen_envs)
  if not 1 <= n <= total:
    raise ValueError(
      f"config.cnet.num_envs is {n}; expected 1 .. {total} ({config.env!r} environments "
      "besides the unseen ones)."
    )
  return data.enet_env_ids(spec)


class SplitProblems(NamedTuple):
  """Arrays of a split's planning problems, one row per environment.

  Attributes:
    task: a `PathTask` of `[E, ...]` arrays (no expert).
    expert: `[E, P, W, D]` padded expert paths.
    expert_mask: `[E, P, W]` real waypoints (absent paths keep two, weighted out).
    path_mask: `[E, P]` real paths.
    epsilon: `[E]` collision radius of each cloud (`metrics.point_cloud_epsilon`).
    box_centers: `[E, K, D]` or None (MPNet-format data).
    box_sizes: `[E, K, D]` or None.
    env_ids: `[E]` dataset environment ids.
  """

  task: adaptation.PathTask
  expert: np.ndarray  # [E, P, W, D]
  expert_mask: np.ndarray  # [E, P, W]
  path_mask: np.ndarray  # [E, P]
  epsilon: np.ndarray  # [E]
  box_centers: np.ndarray | None  # [E, K, D]
  box_sizes: np.ndarray | None  # [E, K, D]
  env_ids: np.ndarray  # [E]

  @property
  def num_envs(self) -> int:
    return int(self.path_mask.shape[0])

  def env_task(self, e: int) -> adaptation.PathTask:
    """The `PathTask` of environment row `e`."""
    return jax.tree_util.tree_map(lambda a: a[e], self.task)

  def env_boxes(self, e: int) -> tuple[Any, Any]:
    """`(box_centers [K, D], box_sizes [K, D])` of environment row `e`, or `(None, None)`."""
    if self.box_centers is None:
      return None, None
    return self.box_centers[e], self.box_sizes[e]


def cloud_grids(clouds: np.ndarray, bounds: np.ndarray) -> nearest.CloudGrid:
  """The `[E, ...]` nearest-point grids of `[E, M, D]` clouds in a `[D, 2]` workspace.

  The workspace is padded by `nearest.DEFAULT_MARGIN` of its extent on every
  side (rollouts that overshoot it stay on the grid) and cut into
  `nearest.DEFAULT_CELLS_PER_AXIS` cells per axis; every environment gets
  the same candidate-list length K, so tasks batch together.
  """
  bounds = np.asarray(bounds, np.float64)
  lower, upper = bounds[:, 0], bounds[:, 1]
  pad = nearest.DEFAULT_MARGIN * (upper - lower)
  return nearest.build_grids(
    np.asarray(clouds),
    lower=lower - pad,
    upper=upper + pad,
    cells_per_axis=nearest.DEFAULT_CELLS_PER_AXIS[bounds.shape[0]],
  )


def split_problems(
  split, encodings: np.ndarray, *, as_numpy: bool = False, grid_bounds: np.ndarray | None = None
) -> SplitProblems:
  """The `SplitProblems` of a dataset split and its environments' `[E, L]` encodings.

  With `as_numpy`, the task's arrays stay on the host (for host-side sampling).
  With `grid_bounds` (the `[D, 2]` workspace), `task.grid` holds each cloud's
  nearest-point grid (`cloud_grids`), which the hard-min collision term of
  `L_adapt` then searches.
  """
  lengths = split.path_lengths
  w = split.paths.shape[2]
  goal_idx = np.clip(lengths - 1, 0, w - 1)
  starts = split.paths[:, :, 0]
  goals = np.take_along_axis(split.paths, goal_idx[:, :, None, None], axis=2)[:, :, 0]
  # Padded (absent) paths keep a valid two-point mask and are weighted out.
  expert_mask = np.arange(w)[None, None, :] < np.maximum(lengths, 2)[:, :, None]
  eps = np.array([float(metrics.point_cloud_epsilon(c)) for c in split.clouds], np.float32)
  task = adaptation.PathTask(
    encoding=jnp.asarray(encodings, jnp.float32),
    cloud=jnp.asarray(split.clouds, jnp.float32),
    starts=jnp.asarray(starts, jnp.float32),
    goals=jnp.asarray(goals, jnp.float32),
    grid=None if grid_bounds is None else cloud_grids(split.clouds, grid_bounds),
  )
  if as_numpy:
    task = jax.tree_util.tree_map(np.asarray, task)
  return SplitProblems(
    task=task,
    expert=split.paths,
    expert_mask=expert_mask,
    path_mask=split.mask,
    epsilon=eps,
    box_centers=split.box_centers,
    box_sizes=split.box_sizes,
    env_ids=split.env_ids,
  )


def sample_meta_batch(
  problems: SplitProblems,
  rng: np.random.Generator,
  num_tasks: int,
  num_paths: int,
  paths_per_env: int = 0,
) -> tuple[adaptation.PathTask, np.ndarray]:
  """Samples `num_tasks` environments and `num_paths` real paths of each.

  Environments are drawn without replacement (with, when there are fewer),
  and so are the paths of each, from the first `paths_per_env` real paths of
  the environment (0: all of them).

  Args:
    problems: a training split's `SplitProblems` (host arrays).
    rng: NumPy generator.
    num_tasks: T.
    num_paths: K.
    paths_per_env: the pool of paths of each environment (0: all).

  Returns:
    `(task, expert_mask)`: a `PathTask` of `[T, ...]` arrays whose `expert` is
    the padded `[T, K, W, D]` waypoints, and their `[T, K, W]` mask.
  """
  task, path_mask = problems.task, problems.path_mask
  num_envs = path_mask.shape[0]
  envs = rng.choice(num_envs, num_tasks, replace=num_tasks > num_envs)
  paths = []
  for e in envs:
    real = np.flatnonzero(path_mask[e])
    if paths_per_env:
      real = real[:paths_per_env]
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
    expert=pick(problems.expert).astype(np.float32),
    grid=None if task.grid is None else jax.tree_util.tree_map(lambda a: a[envs], task.grid),
  )
  return batch, pick(problems.expert_mask)


# The study options a variant may set, by the key its spec and stage name use, with the
# `config.meta` field each sets and the seed's value (a variant that leaves an option out
# runs at the seed's value; an option at that value is left out of the name).
VARIANT_OPTIONS = {
  "rho": ("rho", 1.0),
  "t": ("temperature", 0.0),
  "step": ("reptile_step_size", 1e-4),
  "opt": ("outer_optimizer", "sgd"),
}
_OPTION_LABELS = {"t": "soft-min T={:g}", "step": "step={:g}", "opt": "{}", "rho": "rho={:g}"}
_OUTER_OPTIMIZERS = ("sgd", "adam", "adagrad")


def _option_applies(key: str, method: str, collision: str) -> bool:
  """Whether option `key` changes anything for this method and collision term."""
  if key == "rho":
    return collision == "analytic"  # RNet and CNet fix their analytic weight.
  if key == "step":
    return method == "reptile"
  if key == "opt":
    # Reptile's outer optimiser only moves a learned collision term.
    return method != "reptile" or collision != "analytic"
  return True


def _format_option(key: str, value: Any) -> str:
  return value if isinstance(value, str) else f"{float(value):g}"


def _parse_option(key: str, text: str, where: str) -> Any:
  field, _ = VARIANT_OPTIONS[key]
  if key == "opt":
    if text not in _OUTER_OPTIMIZERS:
      raise ValueError(f"{where}: opt={text!r}; expected one of {_OUTER_OPTIMIZERS}.")
    return text
  try:
    value = float(text)
  except ValueError:
    raise ValueError(f"{where}: {key}={text!r} ({field}) is not a number.") from None
  if not np.isfinite(value) or value < 0:
    raise ValueError(f"{where}: {key}={text!r} ({field}) must be finite and >= 0.")
  return value


class MetaVariant(NamedTuple):
  """One meta-learning variant: method, collision term, multi-step loss and study options.

  `options` are `(key, value)` pairs of `VARIANT_OPTIONS` (sorted by key, only
  those that differ from the seed's value and apply to the method): `rho`
  (analytic collision weight), `t` (soft-min temperature of the collision
  term, 0 is the hard min), `step` (Reptile's outer step) and `opt` (the outer
  optimiser). Its stage name (`meta_<method>[_<collision>][_msl][_<key><value>...]`,
  e.g. `meta_fomaml_rho0.5`, `meta_maml_t0.1`, `meta_reptile_step1`) names its
  checkpoints and log, so runs that differ in an option do not overwrite each
  other; its label names its table rows (rho is the tables' column, not part
  of the label).
  """

  method: str = "fomaml"  # One of META_METHODS.
  collision: str = "analytic"  # One of META_COLLISIONS.
  msl: bool = False
  options: tuple[tuple[str, Any], ...] = ()

  @classmethod
  def make(cls, method: str, collision: str = "analytic", msl: bool = False, **options):
    """A variant with its options canonicalised (seed values and inapplicable ones dropped)."""
    kept = []
    for key in sorted(options):
      if key not in VARIANT_OPTIONS:
        raise ValueError(f"Unknown meta variant option {key!r}; expected {tuple(VARIANT_OPTIONS)}.")
      value = options[key]
      if value != VARIANT_OPTIONS[key][1] and _option_applies(key, method, collision):
        kept.append((key, value if isinstance(value, str) else float(value)))
    return cls(method, collision, msl, tuple(kept))

  def option(self, key: str) -> Any:
    """The value of option `key` (the seed's when not set)."""
    return dict(self.options).get(key, VARIANT_OPTIONS[key][1])

  def check(self) -> MetaVariant:
    """Returns self, or raises a ValueError naming the bad `config.meta` field."""
    if self.method not in META_METHODS:
      raise ValueError(f"config.meta.method is {self.method!r}; expected one of {META_METHODS}.")
    if self.collision not in META_COLLISIONS:
      raise ValueError(
        f"config.meta.collision is {self.collision!r}; expected one of {META_COLLISIONS}."
      )
    if not isinstance(self.msl, bool):
      raise ValueError(f"config.meta.msl must be a bool, got {self.msl!r}.")
    if self.msl and self.method == "reptile":
      raise ValueError("config.meta.msl=True needs a gradient method; Reptile has no outer loss.")
    for key, value in self.options:
      _parse_option(key, _format_option(key, value), f"config.meta.{VARIANT_OPTIONS[key][0]}")
    return self

  @property
  def stage_name(self) -> str:
    """Checkpoint and log name, e.g. 'meta_fomaml', 'meta_fomaml_rnet', 'meta_maml_t0.1'."""
    name = f"meta_{self.method}"
    if self.collision != "analytic":
      name += f"_{self.collision}"
    name += "_msl" if self.msl else ""
    return name + "".join(f"_{k}{_format_option(k, v)}" for k, v in self.options)

  @classmethod
  def from_stage_name(cls, name: str) -> MetaVariant | None:
    """The variant whose `stage_name` is `name`, or None when `name` names none."""
    if not name.startswith("meta_"):
      return None
    method, *parts = name[len("meta_") :].split("_")
    collision, msl, options = "analytic", False, {}
    if parts and parts[0] in META_COLLISIONS[1:]:
      collision = parts.pop(0)
    if parts and parts[0] == "msl":
      msl = parts.pop(0) == "msl"
    for part in parts:
      key = next(
        (k for k in sorted(VARIANT_OPTIONS, key=len, reverse=True) if part.startswith(k)), None
      )
      if key is None or key in options:
        return None
      try:
        options[key] = _parse_option(key, part[len(key) :], name)
      except ValueError:
        return None
    if method not in META_METHODS:
      return None
    try:
      variant = cls.make(method, collision, msl, **options).check()
    except ValueError:
      return None
    return variant if variant.stage_name == name else None

  @classmethod
  def parse(cls, spec: str) -> MetaVariant:
    """`'fomaml'`, `'fomaml:rnet'`, `'maml:msl'`, `'fomaml:rho=0.5'`, `'maml:t=0.1'` -> variant."""
    method, *parts = spec.split(":")
    collision, msl, options = "analytic", False, {}
    where = f"config.pipeline.meta_variants has {spec!r}"
    for part in parts:
      if part in META_COLLISIONS:
        collision = part
      elif part == "msl":
        msl = True
      elif "=" in part and part.split("=", 1)[0] in VARIANT_OPTIONS:
        key, text = part.split("=", 1)
        options[key] = _parse_option(key, text, where)
      else:
        method = None  # Reported below.
        break
    if method not in META_METHODS:
      raise ValueError(
        f"{where}; expected 'method[:collision][:msl][:key=value...]' with method in "
        f"{META_METHODS}, collision in {META_COLLISIONS} and keys in {tuple(VARIANT_OPTIONS)}."
      )
    return cls.make(method, collision, msl, **options).check()

  @classmethod
  def of(cls, config: ml_collections.ConfigDict) -> MetaVariant:
    """The variant that `config.meta` names (checked)."""
    m = config.meta
    options = {key: m.get(field, seed) for key, (field, seed) in VARIANT_OPTIONS.items()}
    return cls.make(m.method, m.collision, m.msl, **options).check()

  @property
  def label(self) -> str:
    """Row label, e.g. 'FOMAML', 'FOMAML + RNet', 'MAML + MSL', 'MAML (soft-min T=0.1)'."""
    label = _METHOD_LABELS[self.method]
    if self.collision != "analytic":
      label += " + " + self.collision.upper().replace("NET", "Net")
    label += " + MSL" if self.msl else ""
    shown = [_OPTION_LABELS[k].format(v) for k, v in self.options if k != "rho"]
    return label + (f" ({', '.join(shown)})" if shown else "")

  @property
  def full_label(self) -> str:
    """`label` with the rho it trains at when that is an option, e.g. 'FOMAML (rho=0.5)'."""
    if "rho" not in dict(self.options):
      return self.label
    rho = f"rho={self.option('rho'):g}"
    return self.label[:-1] + f", {rho})" if self.label.endswith(")") else f"{self.label} ({rho})"

  @property
  def rho(self) -> float | None:
    """The analytic collision weight the variant trains and adapts with (None: RNet/CNet)."""
    return self.option("rho") if self.collision == "analytic" else None

  def configure(self, config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """A copy of `config` whose `meta` names this variant (unset options at the seed's values)."""
    cfg = ml_collections.ConfigDict(config.to_dict())
    cfg.meta.method, cfg.meta.collision, cfg.meta.msl = self.method, self.collision, self.msl
    for key, (field, _) in VARIANT_OPTIONS.items():
      if _option_applies(key, self.method, self.collision):
        cfg.meta[field] = self.option(key)
    return cfg


def check_meta_config(config: ml_collections.ConfigDict) -> MetaVariant:
  """Raises a ValueError naming the first bad `config.meta` field; returns the variant."""
  variant = MetaVariant.of(config)
  m = config.meta
  for field in ("inner_steps", "steps_per_epoch", "tasks_per_step", "paths_per_task"):
    value = m[field]
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
      raise ValueError(f"config.meta.{field} must be an int >= 1, got {value!r}.")
  for field in ("epochs", "val_steps", "task_batch_size"):
    if isinstance(m[field], bool) or not isinstance(m[field], int) or m[field] < 0:
      raise ValueError(f"config.meta.{field} must be an int >= 0, got {m[field]!r}.")
  if m.get("remat_policy", "nothing") not in meta.REMAT_POLICIES:
    raise ValueError(
      f"config.meta.remat_policy must be one of {tuple(meta.REMAT_POLICIES)}, "
      f"got {m.remat_policy!r}."
    )
  if m.metasgd_order not in (1, 2):
    raise ValueError(f"config.meta.metasgd_order must be 1 or 2, got {m.metasgd_order!r}.")
  if m.msl and not m.msl_epochs > 0:
    raise ValueError(f"config.meta.msl_epochs must be > 0, got {m.msl_epochs!r}.")
  if m.get("paths_per_env", 0) < 0:
    raise ValueError(f"config.meta.paths_per_env must be >= 0, got {m.paths_per_env!r}.")
  for field in ("beta", "reptile_step_size"):
    if not (isinstance(m[field], (int, float)) and np.isfinite(m[field]) and m[field] > 0):
      raise ValueError(f"config.meta.{field} must be a finite number > 0, got {m[field]!r}.")
  return variant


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
  if variant.collision == "analytic":
    adapt_loss = adaptation.make_adapt_loss(
      apply_fn, spec, rho=variant.option("rho") if rho is None else rho, temperature=temperature
    )
  else:
    net = build_rnet(config) if variant.collision == "rnet" else build_cnet(config)
    adapt_loss = adaptation.make_adapt_loss(
      apply_fn,
      spec,
      rho=1.0 if variant.collision == "rnet" else 0.0,
      temperature=temperature,
      collision_fn=adaptation.point_net_collision_fn(net),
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


def pnet_problem(config: ml_collections.ConfigDict, rho: Any) -> MetaProblem:
  """Adapted PNet's problem: the analytic collision term at `rho`, clipped SGD, no remat.

  It is the analytic-collision meta problem, with `config.adapt.temperature`;
  adapt `MetaParams(pnet=params)` with `adapt`.
  """
  return make_meta_problem(
    config, MetaVariant("fomaml"), rho=rho, temperature=config.adapt.temperature, remat=False
  )


def adapt(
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
  adapted, step_losses = meta.adapt(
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
