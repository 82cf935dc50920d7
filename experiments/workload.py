"""The benchmark's workload: its `Workload` record, config, random tasks, parameters and FLOPs.

Shared by the JAX meta-step (`experiments.jax_step`), the PyTorch reference
(`experiments.torch_reference`, in its parent process only) and the program
`experiments.benchmark`, whose docstring describes the workload and the FLOP
model that `meta_step_flops` counts.

The data are random but shaped like Simple2D: starts and goals uniform in
[-20, 20]^2, the cloud uniform in seven 5x5 boxes, the expert the straight
start-goal segment sampled at equidistant points, the encoding standard normal.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from experiments.configs import simple2d
from mpnet_jax.core import adaptation, models
from mpnet_jax.experiment import builders, tasks

ENCODING_DIM = 28  # MPNet's 2D ENet code size.
DIM = 2
NUM_BOXES = 7  # Simple2D: seven 5x5 boxes.
BOX_SIZE = 5.0
BOUND = 20.0  # Workspace [-20, 20]^2.


def pnet_layer_shapes(
  hidden: Sequence[int] = models.PNET_HIDDEN, encoding_dim: int = ENCODING_DIM, dim: int = DIM
) -> list[tuple[int, int]]:
  """`(in, out)` of each dense layer of PNet, input `[encoding, current, goal]`."""
  widths = [encoding_dim + 2 * dim, *hidden, dim]
  return list(zip(widths[:-1], widths[1:], strict=True))


def pnet_forward_flops(shapes: Sequence[tuple[int, int]]) -> int:
  """FLOPs of one PNet forward pass on one sample: `2 * sum(in * out)`."""
  return 2 * sum(i * o for i, o in shapes)


def meta_step_flops(
  *,
  order: int,
  num_tasks: int,
  num_paths: int,
  rollout_steps: int,
  inner_steps: int,
  forward_flops: int,
) -> int:
  """Analytic PNet-matmul FLOPs of one meta-step (see `experiments.benchmark`'s docstring).

  Args:
    order: 1 (FOMAML, first-order Meta-SGD) or 2 (MAML, second-order Meta-SGD).
    num_tasks: tasks `T`.
    num_paths: paths per task `P`.
    rollout_steps: PNet steps per rollout `S`.
    inner_steps: inner steps `A`.
    forward_flops: `F`, one forward pass on one sample.

  Returns:
    `T * (A + 1) * 3R` for order 1, `T * (9A + 3) * R` for order 2, where
    `R = P * S * F`.
  """
  if order not in (1, 2):
    raise ValueError(f"order must be 1 or 2, got {order!r}.")
  rollout = num_paths * rollout_steps * forward_flops
  grad = 3 * rollout
  inner = grad if order == 1 else grad + 2 * grad
  return num_tasks * (inner_steps * inner + grad)


def make_tasks(
  seed: int,
  *,
  num_tasks: int,
  num_paths: int,
  num_points: int,
  cloud_size: int,
  cloud_grid: bool = False,
) -> adaptation.PathTask:
  """Random Simple2D-like tasks, batched over a leading task axis.

  Returns:
    A `PathTask` with `encoding [T, 28]`, `cloud [T, M, 2]`, `starts` and
    `goals [T, P, 2]` and `expert [T, P, N, 2]` (straight start-goal segments at
    `N = num_points` equidistant points), and with `cloud_grid` each cloud's
    nearest-point grid over the workspace (`tasks.cloud_grids`, as training).
  """
  rng = np.random.default_rng(seed)
  centers = rng.uniform(-BOUND + BOX_SIZE, BOUND - BOX_SIZE, (num_tasks, NUM_BOXES, 1, DIM))
  per_box = -(-cloud_size // NUM_BOXES)
  unit = rng.uniform(-0.5, 0.5, (num_tasks, NUM_BOXES, per_box, DIM))
  cloud = (centers + BOX_SIZE * unit).reshape(num_tasks, -1, DIM)[:, :cloud_size]
  starts = rng.uniform(-BOUND, BOUND, (num_tasks, num_paths, DIM))
  goals = rng.uniform(-BOUND, BOUND, (num_tasks, num_paths, DIM))
  frac = np.linspace(0.0, 1.0, num_points)[:, None]
  expert = starts[:, :, None] + frac * (goals - starts)[:, :, None]
  encoding = rng.normal(size=(num_tasks, ENCODING_DIM))
  f32 = lambda x: jnp.asarray(x, jnp.float32)
  grid = None
  if cloud_grid:
    grid = tasks.cloud_grids(f32(cloud), np.array([[-BOUND, BOUND]] * DIM))
  return adaptation.PathTask(
    f32(encoding), f32(cloud), f32(starts), f32(goals), f32(expert), grid=grid
  )


@dataclasses.dataclass(frozen=True)
class Workload:
  """The shape and settings of the timed meta-step (the defaults are MPNet's).

  Attributes:
    num_tasks: tasks per meta-step.
    num_paths: paths per task.
    rollout_steps: PNet steps per rollout.
    inner_steps: inner steps.
    num_points: resampled points (also the expert's).
    cloud_size: cloud points per task.
    task_batching: 'map' or 'vmap' (see `meta.meta_value_and_grad`).
    task_batch_size: tasks per map step with 'map'.
    remat_rollout: `jax.checkpoint` each rollout step.
    checkpoint_inner: `jax.checkpoint` each inner step.
    remat_policy: what the checkpointed inner step saves (`meta.REMAT_POLICIES`).
    cloud_grid: search nearest cloud points on a grid (`rollout.cloud_grid`).
    batched_weight_grads: the rollouts' weight gradients as one matmul over all
      steps and paths (`rollout.batched_weight_grads`, `rollout.rollout_mlp`);
      False differentiates the scanned PNet with autodiff.
    metasgd_order: order of Meta-SGD (1 or 2).
    hidden: PNet's hidden widths (MPNet's by default; smaller for tests). Any
      sequence is stored as a tuple (JSON gives a list).
    seed: seed of the data and parameters.
  """

  num_tasks: int = 4
  num_paths: int = 100
  rollout_steps: int = 50
  inner_steps: int = 5
  num_points: int = 256
  cloud_size: int = 1400
  task_batching: str = "map"
  task_batch_size: int | None = None
  remat_rollout: bool = False
  checkpoint_inner: bool = True
  remat_policy: str = "nothing"
  cloud_grid: bool = True
  batched_weight_grads: bool = True
  metasgd_order: int = 1
  hidden: tuple[int, ...] = models.PNET_HIDDEN
  seed: int = 0

  def __post_init__(self):
    if self.metasgd_order not in (1, 2):
      raise ValueError(f"metasgd_order must be 1 or 2, got {self.metasgd_order!r}.")
    object.__setattr__(self, "hidden", tuple(self.hidden))


def benchmark_config(method: str, workload: Workload):
  """The paper's Simple2D config with the workload's sizes and `method` in `config.meta`.

  The inner step size, clipping and rho are the paper's (`config.adapt`,
  `config.meta.rho`), as in training.
  """
  w = workload
  config = simple2d.get_config("paper")
  config.pnet.update(hidden=w.hidden, num_dropout_layers=0)
  config.rollout.update(
    num_steps=w.rollout_steps,
    num_points=w.num_points,
    batched_weight_grads=w.batched_weight_grads,
  )
  config.meta.update(
    method=method, inner_steps=w.inner_steps, metasgd_order=w.metasgd_order, remat=w.remat_rollout
  )
  return config


def build_inputs(config, workload: Workload) -> tuple[builders.MetaParams, adaptation.PathTask]:
  """The meta-parameters and tasks of a meta-step of `benchmark_config(method, workload)`.

  PNet is freshly initialised from `workload.seed` (dropout off, as in
  adaptation) and the meta-parameters come from `builders.init_meta_params`, as
  in training (Meta-SGD's learning rates start at the inner step size
  everywhere). The tasks are `make_tasks` of the workload's sizes and seed.

  Args:
    config: `benchmark_config(method, workload)`.
    workload: the sizes and the seed.

  Returns:
    `(params, tasks)`.
  """
  w = workload
  pnet = builders.build_pnet(config)
  theta = pnet.init(jax.random.PRNGKey(w.seed), jnp.zeros((ENCODING_DIM + 2 * DIM,)))["params"]
  params = builders.init_meta_params(config, theta)
  tasks = make_tasks(
    w.seed,
    num_tasks=w.num_tasks,
    num_paths=w.num_paths,
    num_points=w.num_points,
    cloud_size=w.cloud_size,
    cloud_grid=w.cloud_grid,
  )
  return params, tasks
