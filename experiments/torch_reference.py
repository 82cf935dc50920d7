"""The benchmark's meta-step in PyTorch: a side-by-side baseline for `experiments.benchmark`.

    JAX_PLATFORMS=cpu python -m experiments.torch_reference --methods=fomaml,maml \
        --repeats=1 --warmup=1 [--num_threads=1] [--json_out=/tmp/torch.json]

`torch_meta_step` computes what `jax_step.build_meta_step` computes (the
library's `meta.meta_value_and_grad` with `builders.make_meta_problem`'s losses
and inner loop), written the way learn2learn's MAML is: the parameters are a
functional list of tensors, each inner step is `torch.autograd.grad` of
`L_adapt` with `create_graph=(order == 2)`, and first order (FOMAML) takes
the inner gradients at detached parameters, so they are constants of the
meta-gradient. The tasks are a Python loop; each task's meta-gradient is taken
on its own (its graph freed before the next task), as the library's
`task_batching='map'` does.

Per task and loss evaluation, mirroring the JAX code operation by operation:

* Rollout (`rollout.rollout`, vmapped): all `P` paths batched, a Python loop
  over the `S` steps as in PyTorch MPNet. PNet is `Dense -> PReLU` per hidden
  layer and a linear output (dropout off). Once a prediction is within
  `goal_tolerance` of the goal, later points are the goal, and the mask keeps
  the start, each real prediction and the first goal point.
* Resampling (`splines.resample_path`): interior waypoints closer than
  `merge_fraction * L / N` to the previous kept one or to the goal are merged
  away (decided without gradient), the knots are the normalised cumulative
  chord lengths with the same chord floor, the order-2 polyharmonic system
  with identity rows for dropped knots is solved with `torch.linalg.solve`, the
  arc length is measured on `oversample * N` dense samples and inverted with
  `jnp.interp`'s formula, and the endpoints are pinned.
* `L_adapt = mean_P(length + rho * sum_n sigmoid(-d_n))`, `d_n` the distance to
  the nearest cloud point, chosen (without gradient) by a brute-force argmin over
  the clamped matmul-form squared distances, as `losses.nearest_distance` does
  (the benchmark's default `cloud_grid` search in JAX finds the same points);
  `L_meta = mean_P(sum_n ||p_n - expert_n||)`.
* The inner optimiser is clipped SGD (`optax.clip_by_global_norm(clip)` then
  `optax.sgd(lr)`), with the paper's `config.adapt` values.

Norms use the library's `safe_norm` (value and gradient 0 at 0), so the
gradients stay finite where the JAX ones do. One difference remains by
design: PReLU is `F.prelu`, whose gradient at an exact zero pre-activation
takes the negative slope where flax's `where(x >= 0, ...)` takes 1 (the values
agree; a zero pre-activation does not occur with continuous data).

`measure_torch` times the step like `jax_step.measure_method` (with the same
`experiments.timers`), and `measure_torch_isolated` runs it in a fresh Python
process for its own peak RSS. That process does not import JAX: the
parameters and tasks (the same as the JAX benchmark's, from
`jax_step.build_meta_step`) are built in the parent and passed in an `.npz`
file. This module's top-level imports are numpy, torch and `experiments.timers`
only; the helpers that need the JAX side (`step_options`, `jax_inputs`,
`measure_torch`, `measure_torch_isolated`, `main`) import `experiments.workload`
and `experiments.jax_step` inside their functions, and the child calls none of
them.

Threads: torch's OpenMP threads spin at their barriers, so on a machine whose
cores other processes are using, `num_threads = os.cpu_count()` (the default)
can run several times slower than one thread (on the 2-core machine at load
~4, a one-task slice of the step took 21-27 s with two threads and 5 s with
one). `OMP_WAIT_POLICY=PASSIVE` in the environment (the child inherits it)
mostly removes that; compare timings at the same setting.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F

from experiments import timers

if TYPE_CHECKING:
  from experiments import workload as workload_lib

METHODS = ("fomaml", "maml")
TASK_FIELDS = ("encoding", "cloud", "starts", "goals", "expert")
_ORDERS = {"fomaml": 1, "maml": 2}
# splines._R2_EPS: squared distances below it are zero for the kernel.
_R2_EPS = 1e-20


# ---------------------------------------------------------------------------
# Conversion from the JAX benchmark.


def num_hidden(theta: Any) -> int:
  """Number of hidden layers of a flax PNet parameter dict (`dense_{i}`, `prelu_{i}`, `output`)."""
  theta = getattr(theta, "pnet", theta)
  return sum(1 for name in theta if name.startswith("dense_"))


def param_names(hidden: int) -> list[tuple[str, str]]:
  """`(module, name)` of each tensor of `params_from_jax`, in order.

  Args:
    hidden: number of hidden layers.

  Returns:
    `[('dense_0', 'kernel'), ('dense_0', 'bias'), ('prelu_0', 'negative_slope'), ...,
    ('output', 'kernel'), ('output', 'bias')]`.
  """
  names = []
  for i in range(hidden):
    names += [(f"dense_{i}", "kernel"), (f"dense_{i}", "bias"), (f"prelu_{i}", "negative_slope")]
  return names + [("output", "kernel"), ("output", "bias")]


def params_from_jax(theta: Any, dtype: torch.dtype | None = None) -> list[torch.Tensor]:
  """PNet's flax parameters as the tensor list of `torch_meta_step`.

  Args:
    theta: `builders.MetaParams` (its `pnet`, as `jax_step.build_meta_step`
      returns) or PNet's flax parameter dict.
    dtype: torch dtype; None keeps the arrays' own.

  Returns:
    Tensors in `param_names` order: kernels `[in, out]` (flax's layout, used as
    `x @ W + b`), biases `[out]` and PReLU slopes `[]`.
  """
  theta = getattr(theta, "pnet", theta)
  return [
    torch.tensor(np.asarray(theta[module][name]), dtype=dtype)
    for module, name in param_names(num_hidden(theta))
  ]


def params_to_flax(tensors: Sequence[torch.Tensor]) -> dict[str, dict[str, np.ndarray]]:
  """The inverse of `params_from_jax` (e.g. for gradients): a flax-shaped dict of numpy arrays."""
  hidden = (len(tensors) - 2) // 3
  out: dict[str, dict[str, np.ndarray]] = {}
  for (module, name), t in zip(param_names(hidden), tensors, strict=True):
    out.setdefault(module, {})[name] = t.detach().cpu().numpy()
  return out


def tasks_from_jax(tasks: Any, dtype: torch.dtype | None = None) -> dict[str, torch.Tensor]:
  """A batched `adaptation.PathTask` (`workload.make_tasks`) as a dict of tensors.

  Args:
    tasks: a `PathTask` with a leading task axis (its `expert` set).
    dtype: torch dtype; None keeps the arrays' own.

  Returns:
    `{'encoding' [T, E], 'cloud' [T, M, D], 'starts' [T, P, D], 'goals' [T, P, D],
    'expert' [T, P, N, D]}`.
  """
  return {f: torch.tensor(np.asarray(getattr(tasks, f)), dtype=dtype) for f in TASK_FIELDS}


def step_options(method: str, workload: workload_lib.Workload) -> dict[str, Any]:
  """The keyword options of `torch_meta_step` for the JAX benchmark's `method` and `workload`.

  They are read from `workload.benchmark_config` (the paper's Simple2D config),
  as `builders.make_meta_problem` reads them.

  Raises:
    ValueError: for a method other than 'fomaml' or 'maml', or a config whose
      meta problem this reference does not implement (MSL, a soft-min or a
      learned collision term).
  """
  from experiments import workload as workload_lib
  from mpnet_jax.experiment import variants

  if method not in METHODS:
    raise ValueError(f"method must be one of {METHODS}, got {method!r}.")
  config = workload_lib.benchmark_config(method, workload)
  variant = variants.MetaVariant.of(config)
  if variant.collision != "analytic" or variant.msl or variant.option("t"):
    raise ValueError(
      f"The PyTorch reference implements only the analytic hard-min L_adapt, "
      f"without MSL; got {variant}."
    )
  r = config.rollout
  return dict(
    order=_ORDERS[method],
    inner_steps=workload.inner_steps,
    lr=float(config.adapt.alpha),
    clip=float(config.adapt.clipnorm),
    rho=float(variant.option("rho")),
    goal_tolerance=float(r.goal_tolerance),
    num_points=int(r.num_points),
    merge_fraction=float(r.merge_fraction),
    rollout_steps=int(r.num_steps),
    spline_order=int(r.order),
  )


def jax_inputs(
  method: str, workload: workload_lib.Workload, dtype: Any = np.float32
) -> tuple[list[np.ndarray], dict[str, np.ndarray], dict[str, Any]]:
  """The JAX benchmark's parameters, tasks and options for `method`, as numpy.

  Args:
    method: 'fomaml' or 'maml'.
    workload: the benchmark's workload (its seed fixes the data and parameters).
    dtype: numpy dtype of the arrays.

  Returns:
    `(params in param_names order, tasks by TASK_FIELDS, step_options)`.
  """
  from experiments import jax_step

  options = step_options(method, workload)
  _, (params, tasks), order = jax_step.build_meta_step(method, workload)
  assert order == options["order"], (order, options)
  theta = params.pnet
  # Copies: numpy views of JAX arrays are read-only, which torch.from_numpy warns about.
  arrays = [np.array(theta[m][n], dtype) for m, n in param_names(num_hidden(theta))]
  task_arrays = {f: np.array(getattr(tasks, f), dtype) for f in TASK_FIELDS}
  return arrays, task_arrays, options


# ---------------------------------------------------------------------------
# The computation.


def safe_norm(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
  """`_numerics.safe_norm`: the Euclidean norm, with value and gradient 0 at 0."""
  sq = torch.sum(torch.square(x), dim=dim)
  zero = sq <= 0
  return torch.where(zero, 0.0, torch.sqrt(torch.where(zero, 1.0, sq)))


def pnet_forward(params: Sequence[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
  """PNet on `x [B, E + 2D]`: `Dense -> PReLU` per hidden layer, then a linear `Dense`."""
  for i in range(0, len(params) - 2, 3):
    w, b, a = params[i : i + 3]
    x = F.prelu(torch.addmm(b, x, w), a.reshape(1))
  return torch.addmm(params[-1], x, params[-2])


def rollout_batch(
  params: Sequence[torch.Tensor],
  encoding: torch.Tensor,
  starts: torch.Tensor,
  goals: torch.Tensor,
  *,
  num_steps: int,
  goal_tolerance: float,
) -> tuple[torch.Tensor, torch.Tensor]:
  """`rollout.rollout` on every start/goal pair at once.

  Args:
    params: PNet's tensors.
    encoding: `[E]`.
    starts: `[P, D]`.
    goals: `[P, D]`.
    num_steps: PNet steps `S`.
    goal_tolerance: a prediction this close to the goal reaches it.

  Returns:
    `(points [P, S + 2, D], mask [P, S + 2] bool)`: the start, the predictions
    (the goal once reached) and the goal; the mask keeps the start, each real
    prediction and the first goal point.
  """
  p = starts.shape[0]
  enc = encoding.expand(p, -1)
  current = starts
  reached = torch.zeros(p, dtype=torch.bool)
  emitted = torch.zeros(p, dtype=torch.bool)
  points, masks = [starts], [torch.ones(p, dtype=torch.bool)]
  for _ in range(num_steps):
    pred = pnet_forward(params, torch.cat([enc, current, goals], dim=-1))
    current = torch.where(reached[:, None], goals, pred)
    masks.append(~reached | ~emitted)
    emitted = emitted | reached
    with torch.no_grad():
      dist = torch.sqrt(torch.sum(torch.square(pred - goals), dim=-1))  # jnp.linalg.norm
      reached = reached | (dist <= goal_tolerance)
    points.append(current)
  points.append(goals)
  masks.append(~emitted)
  return torch.stack(points, dim=1), torch.stack(masks, dim=1)


def _previous_real_index(mask: torch.Tensor) -> torch.Tensor:
  """`_numerics.previous_real_index` along the last axis of `mask [P, T]`."""
  idx = torch.arange(mask.shape[-1]).expand_as(mask)
  last_real = torch.cummax(torch.where(mask, idx, -1), dim=-1).values
  return torch.cat([torch.full_like(last_real[:, :1], -1), last_real[:, :-1]], dim=-1)


def _gather_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
  """`points [P, T, D]` at `idx [P, K]`: `[P, K, D]`."""
  return torch.gather(points, 1, idx[:, :, None].expand(-1, -1, points.shape[-1]))


def _chords(points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
  """`splines._chords`: `[P, T]` chord from the previous real waypoint, and whether there is one."""
  prev = _previous_real_index(mask)
  has_prev = mask & (prev >= 0)
  ref = _gather_points(points, torch.clamp(prev, min=0))
  return torch.where(has_prev, safe_norm(points - ref), 0.0), has_prev


def _ends(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
  """`[P]` indices of the first and last real waypoints (argmax takes the first maximum)."""
  t_len = mask.shape[-1]
  first = torch.argmax(mask.to(torch.int8), dim=-1)
  goal_idx = t_len - 1 - torch.argmax(torch.flip(mask, dims=[-1]).to(torch.int8), dim=-1)
  return first, goal_idx


@torch.no_grad()
def merge_close_waypoints(
  points: torch.Tensor, mask: torch.Tensor, min_distance: torch.Tensor
) -> torch.Tensor:
  """`splines.merge_close_waypoints` on `[P, T, D]` points, `[P, T]` mask and `[P]` distances.

  Walks the real waypoints in order, keeping one when it lies at least
  `min_distance` from the last kept one (start and goal always kept), then
  drops the kept interior ones within `min_distance` of the goal.
  """
  p, t_len, _ = points.shape
  rows = torch.arange(p)
  first, goal_idx = _ends(mask)
  idx = torch.arange(t_len)
  ends = (idx == first[:, None]) | (idx == goal_idx[:, None])
  last = points[rows, first]
  keep = []
  for i in range(t_len):
    k = mask[:, i] & (ends[:, i] | (safe_norm(points[:, i] - last) >= min_distance))
    last = torch.where(k[:, None], points[:, i], last)
    keep.append(k)
  near_goal = safe_norm(points - points[rows, goal_idx][:, None]) < min_distance[:, None]
  return torch.stack(keep, dim=1) & (ends | ~near_goal)


def _linspace(num: int, dtype: torch.dtype) -> torch.Tensor:
  """`jnp.linspace(0, 1, num)` bit for bit: `iota / (num - 1)`, the last entry exactly 1."""
  return torch.cat([torch.arange(num - 1, dtype=dtype) / (num - 1), torch.ones(1, dtype=dtype)])


def _phi(r2: torch.Tensor, order: int) -> torch.Tensor:
  """`splines._phi`: the polyharmonic kernel of squared distance, safe at 0."""
  positive = r2 > _R2_EPS
  safe_r2 = torch.where(positive, r2, 1.0)
  if order == 1:
    value = torch.sqrt(safe_r2)
  elif order % 2 == 0:
    value = 0.5 * safe_r2 ** (order // 2) * torch.log(safe_r2)
  else:
    value = safe_r2 ** (0.5 * order)
  return torch.where(positive, value, 0.0)


def _evaluate(
  query: torch.Tensor, knots: torch.Tensor, w: torch.Tensor, v: torch.Tensor, order: int
) -> torch.Tensor:
  """`splines._evaluate` for 1-D knots `[P, T]` at `query [P, Q]` (or `[Q]`): `[P, Q, D]`."""
  if query.dim() == 1:
    query = query.expand(knots.shape[0], -1)
  rbf = _phi(torch.square(query[:, :, None] - knots[:, None, :]), order) @ w
  lin = torch.stack([query, torch.ones_like(query)], dim=-1)
  return rbf + lin @ v


def _interp(x: torch.Tensor, xp: torch.Tensor, fp: torch.Tensor) -> torch.Tensor:
  """`jnp.interp(x, xp, fp)` row by row: `x [P, Q]`, `xp [P, K]` sorted, `fp [K]`."""
  k = xp.shape[-1]
  i = torch.clamp(torch.searchsorted(xp.detach(), x.detach(), right=True), 1, k - 1)
  fp_i, fp_prev = fp[i], fp[i - 1]
  xp_i, xp_prev = torch.gather(xp, 1, i), torch.gather(xp, 1, i - 1)
  df = fp_i - fp_prev
  dx = xp_i - xp_prev
  delta = x - xp_prev
  epsilon = float(np.spacing(np.finfo(torch.finfo(xp.dtype).dtype).eps))
  dx0 = torch.abs(dx) <= epsilon
  f = torch.where(dx0, fp_prev, fp_prev + (delta / torch.where(dx0, 1.0, dx)) * df)
  f = torch.where(x < xp[:, :1], fp[0], f)
  return torch.where(x > xp[:, -1:], fp[-1], f)


def resample_paths(
  points: torch.Tensor,
  mask: torch.Tensor,
  num_points: int,
  *,
  order: int = 2,
  oversample: int = 8,
  merge_fraction: float = 0.25,
) -> torch.Tensor:
  """`splines.resample_path` of each of `P` paths, the spline systems solved as one batch.

  Args:
    points: `[P, T, D]` waypoints.
    mask: `[P, T]` bool real waypoints (at least two per path).
    num_points: `N` equidistant output points.
    order: polyharmonic order.
    oversample: dense samples per output point for the arc length.
    merge_fraction: merge distance as a fraction of `L / N` (0: keep all).

  Returns:
    `[P, N, D]`, the first and last points exactly the first and last real waypoints.
  """
  p, t_len, d = points.shape
  dtype = points.dtype
  rows = torch.arange(p)
  first, goal_idx = _ends(mask)
  # splines.spline_knots.
  if merge_fraction > 0:
    with torch.no_grad():
      chord, _ = _chords(points, mask)
      min_distance = merge_fraction * torch.sum(chord, dim=-1) / num_points
    mask = merge_close_waypoints(points.detach(), mask, min_distance)
  chord, has_prev = _chords(points, mask)
  floor = 1e-4 * torch.sum(chord, dim=-1, keepdim=True) + 1e-8
  seg = torch.where(has_prev, torch.maximum(chord, floor), 0.0)
  t = torch.cumsum(seg, dim=-1)
  t = t / t[:, -1:]
  knots = torch.where(mask, t, 1.0)
  # splines._system and _solve, with identity rows and columns for dropped knots.
  keep = mask.to(dtype)
  a = _phi(torch.square(knots[:, :, None] - knots[:, None, :]), order)
  eye = torch.eye(t_len, dtype=dtype)[None]
  a = a * (keep[:, :, None] * keep[:, None, :]) + eye * (1.0 - keep)[:, :, None]
  lin = torch.stack([knots, torch.ones_like(knots)], dim=-1) * keep[:, :, None]
  values = points * keep[:, :, None]
  lhs = torch.cat(
    [
      torch.cat([a, lin], dim=2),
      torch.cat([lin.transpose(1, 2), torch.zeros(p, 2, 2, dtype=dtype)], dim=2),
    ],
    dim=1,
  )
  rhs = torch.cat([values, torch.zeros(p, 2, d, dtype=dtype)], dim=1)
  wv = torch.linalg.solve(lhs, rhs)
  w, v = wv[:, :t_len], wv[:, t_len:]
  # Arc length on the dense samples, inverted piecewise linearly.
  dense_t = _linspace(oversample * num_points, dtype)
  dense = _evaluate(dense_t, knots, w, v, order)
  arc = torch.cat(
    [torch.zeros(p, 1, dtype=dtype), torch.cumsum(safe_norm(torch.diff(dense, dim=1)), dim=-1)],
    dim=-1,
  )
  targets = _linspace(num_points, dtype) * arc[:, -1:]
  out = _evaluate(_interp(targets, arc, dense_t), knots, w, v, order)
  start, goal = points[rows, first], points[rows, goal_idx]
  return torch.cat([start[:, None], out[:, 1:-1], goal[:, None]], dim=1)


def collision_term(paths: torch.Tensor, cloud: torch.Tensor) -> torch.Tensor:
  """`[P]` `sum_n sigmoid(-min_m ||p_n - o_m||)` of `paths [P, N, D]` for `cloud [M, D]`.

  The nearest point is chosen without gradient by a brute-force argmin of the
  matmul-form squared distances clamped at 0 (as `losses.nearest_distance`);
  the distance is the norm of the difference.
  """
  with torch.no_grad():
    sq = (
      torch.sum(torch.square(paths), dim=-1)[:, :, None]
      + torch.sum(torch.square(cloud), dim=-1)[None, None, :]
      - (2.0 * paths) @ cloud.T
    )
    nearest = cloud[torch.argmin(torch.clamp(sq, min=0.0), dim=-1)]
  return torch.sum(torch.sigmoid(-safe_norm(paths - nearest)), dim=-1)


def path_length(paths: torch.Tensor) -> torch.Tensor:
  """`[P]` polyline lengths of `paths [P, N, D]`."""
  return torch.sum(safe_norm(torch.diff(paths, dim=1)), dim=-1)


def resampled_rollouts(
  params: Sequence[torch.Tensor],
  task: dict[str, torch.Tensor],
  num_points: int,
  *,
  goal_tolerance: float,
  merge_fraction: float,
  rollout_steps: int,
  spline_order: int = 2,
  oversample: int = 8,
) -> torch.Tensor:
  """`[P, num_points, D]`: PNet's rollouts of the task, resampled equidistantly."""
  points, mask = rollout_batch(
    params,
    task["encoding"],
    task["starts"],
    task["goals"],
    num_steps=rollout_steps,
    goal_tolerance=goal_tolerance,
  )
  return resample_paths(
    points,
    mask,
    num_points,
    order=spline_order,
    oversample=oversample,
    merge_fraction=merge_fraction,
  )


def adapt_loss(
  params: Sequence[torch.Tensor],
  task: dict[str, torch.Tensor],
  *,
  rho: float,
  num_points: int,
  **rollout_options: Any,
) -> torch.Tensor:
  """`L_adapt`: mean over the paths of resampled length plus `rho` times the collision term.

  `rollout_options` are `resampled_rollouts`' keyword options.
  """
  paths = resampled_rollouts(params, task, num_points, **rollout_options)
  value = path_length(paths)
  if rho != 0:
    value = value + rho * collision_term(paths, task["cloud"])
  return torch.mean(value)


def meta_loss(
  params: Sequence[torch.Tensor], task: dict[str, torch.Tensor], **rollout_options: Any
) -> torch.Tensor:
  """`L_meta`: mean over the paths of the point-wise L2 to the expert, at its resolution.

  `rollout_options` are `resampled_rollouts`' keyword options.
  """
  expert = task["expert"]
  paths = resampled_rollouts(params, task, expert.shape[-2], **rollout_options)
  return torch.mean(torch.sum(safe_norm(paths - expert), dim=-1))


def clip_by_global_norm(grads: Sequence[torch.Tensor], max_norm: float) -> list[torch.Tensor]:
  """`optax.clip_by_global_norm`: `g / ||g|| * max_norm` when `||g|| >= max_norm`."""
  sq = sum(torch.sum(torch.square(g)) for g in grads)
  if not bool(torch.sqrt(sq) < max_norm):
    norm = torch.sqrt(sq)
    grads = [(g / norm) * max_norm for g in grads]
  return list(grads)


def torch_meta_step(
  params: Sequence[torch.Tensor],
  tasks: dict[str, torch.Tensor],
  *,
  order: int,
  inner_steps: int,
  lr: float,
  clip: float,
  rho: float,
  goal_tolerance: float,
  num_points: int,
  merge_fraction: float,
  rollout_steps: int,
  spline_order: int = 2,
  oversample: int = 8,
) -> tuple[torch.Tensor, list[torch.Tensor]]:
  """FOMAML (`order=1`) or MAML (`order=2`) meta-loss and meta-gradient over a batch of tasks.

  Per task, PNet is adapted with `inner_steps` steps of clipped SGD on
  `L_adapt`, and `L_meta` at the adapted parameters is differentiated with
  respect to `params` (through the inner gradients for MAML; FOMAML takes them
  at detached parameters). Loss and gradient are the means over the tasks.

  Args:
    params: PNet's tensors (`params_from_jax`); they need not require grad.
    tasks: tensors with a leading task axis (`tasks_from_jax`).
    order: 1 (FOMAML) or 2 (MAML).
    inner_steps: inner steps `A`.
    lr: inner SGD step size (`config.adapt.alpha`).
    clip: global-norm clip of the inner gradients (0: off).
    rho: collision weight of `L_adapt`.
    goal_tolerance: rollout goal tolerance.
    num_points: resampled points of `L_adapt`.
    merge_fraction: waypoint merge distance (see `resample_paths`).
    rollout_steps: PNet steps per rollout.
    spline_order: polyharmonic order.
    oversample: dense samples per output point for the arc length.

  Returns:
    `(meta_loss [] (detached), grads)`, `grads` shaped like `params`.
  """
  if order not in (1, 2):
    raise ValueError(f"order must be 1 (FOMAML) or 2 (MAML), got {order!r}.")
  params = [p.detach().requires_grad_(True) for p in params]
  spline = dict(
    goal_tolerance=goal_tolerance,
    merge_fraction=merge_fraction,
    rollout_steps=rollout_steps,
    spline_order=spline_order,
    oversample=oversample,
  )
  num_tasks = tasks["encoding"].shape[0]
  total_loss = torch.zeros((), dtype=params[0].dtype)
  total_grads = [torch.zeros_like(p) for p in params]
  for k in range(num_tasks):
    task = {f: x[k] for f, x in tasks.items()}
    theta = params
    for _ in range(inner_steps):
      at = theta if order == 2 else [p.detach().requires_grad_(True) for p in theta]
      loss = adapt_loss(at, task, rho=rho, num_points=num_points, **spline)
      grads = torch.autograd.grad(loss, at, create_graph=order == 2)
      if clip:
        grads = clip_by_global_norm(grads, clip)
      theta = [p + (-lr) * g for p, g in zip(theta, grads, strict=True)]
    outer = meta_loss(theta, task, **spline)
    grads = torch.autograd.grad(outer, params)
    total_loss += outer.detach()
    for acc, g in zip(total_grads, grads, strict=True):
      acc += g
  return total_loss / num_tasks, [g / num_tasks for g in total_grads]


# ---------------------------------------------------------------------------
# Measurement.


def _measure_arrays(
  method: str,
  params: Sequence[np.ndarray],
  tasks: dict[str, np.ndarray],
  options: dict[str, Any],
  *,
  repeats: int,
  warmup: int,
  num_threads: int | None,
) -> dict[str, Any]:
  """Times `torch_meta_step` on numpy inputs in this process (no JAX needed)."""
  if repeats < 1 or warmup < 0:
    raise ValueError(f"Need repeats >= 1 and warmup >= 0, got {repeats} and {warmup}.")
  num_threads = num_threads or os.cpu_count() or 1
  torch.set_num_threads(num_threads)
  t_params = [torch.from_numpy(np.asarray(p)) for p in params]
  t_tasks = {f: torch.from_numpy(np.asarray(x)) for f, x in tasks.items()}
  input_rss_gb = timers.peak_rss_gb()
  loss, grads = None, None
  for _ in range(warmup):
    loss, grads = torch_meta_step(t_params, t_tasks, **options)
  times, cpu, loads = [], [], []
  for _ in range(repeats):
    loads.append(os.getloadavg()[0])
    with timers.Stopwatch() as watch:
      loss, grads = torch_meta_step(t_params, t_tasks, **options)
    times.append(watch.wall)
    cpu.append(watch.cpu)
  grad_norm = float(torch.sqrt(sum(torch.sum(torch.square(g)) for g in grads)))
  return {
    "method": method,
    "order": options["order"],
    "seconds": statistics.median(times),
    "seconds_all": times,
    "peak_rss_gb": timers.peak_rss_gb(),
    "input_rss_gb": input_rss_gb,
    "cpu_seconds": statistics.median(cpu),
    "meta_loss": float(loss),
    "grad_norm": grad_norm,
    "torch_version": torch.__version__,
    "num_threads": torch.get_num_threads(),
    "dtype": str(t_params[0].dtype).removeprefix("torch."),
    "load_avg_1min": statistics.mean(loads),
  }


def _with_flops(record: dict[str, Any], workload: workload_lib.Workload) -> dict[str, Any]:
  """Adds the benchmark's analytic `gflop` and the achieved `gflops` to a record."""
  from experiments import workload as workload_lib

  w = workload
  gflop = (
    workload_lib.meta_step_flops(
      order=record["order"],
      num_tasks=w.num_tasks,
      num_paths=w.num_paths,
      rollout_steps=w.rollout_steps,
      inner_steps=w.inner_steps,
      forward_flops=workload_lib.pnet_forward_flops(workload_lib.pnet_layer_shapes(w.hidden)),
    )
    / 1e9
  )
  return {**record, "gflop": gflop, "gflops": gflop / record["seconds"]}


def measure_torch(
  method: str,
  workload: workload_lib.Workload,
  *,
  repeats: int = 3,
  warmup: int = 1,
  num_threads: int | None = None,
) -> dict[str, Any]:
  """Times the PyTorch meta-step of `method` on the JAX benchmark's data, in this process (f32).

  Args:
    method: 'fomaml' or 'maml'.
    workload: `workload.Workload` (sizes, PNet widths and seed; the JAX-only
      batching, remat and `cloud_grid` fields are ignored).
    repeats: timed meta-steps (the median is reported).
    warmup: untimed meta-steps first.
    num_threads: `torch.set_num_threads`; None uses `os.cpu_count()`.

  Returns:
    A record with `method`, `order`, `seconds` (median), `seconds_all`,
    `peak_rss_gb` (this process's peak so far: see `measure_torch_isolated`),
    `input_rss_gb` (the peak before the first step), `cpu_seconds` (median
    process CPU time per step), `meta_loss`, `grad_norm`, `torch_version`,
    `num_threads`, `dtype`, `load_avg_1min`, and the benchmark's analytic
    `gflop` with the achieved `gflops`.
  """
  params, tasks, options = jax_inputs(method, workload)
  record = _measure_arrays(
    method, params, tasks, options, repeats=repeats, warmup=warmup, num_threads=num_threads
  )
  return _with_flops(record, workload)


def _child_main(kwargs_json: str, inputs_path: str, out_path: str) -> None:
  """Entry point of an isolated run: `_measure_arrays` of the saved inputs to a JSON file."""
  kwargs = json.loads(kwargs_json)
  with np.load(inputs_path) as data:
    params = [data[f"param_{i}"] for i in range(kwargs.pop("num_params"))]
    tasks = {f: data[f"task_{f}"] for f in TASK_FIELDS}
  record = _measure_arrays(kwargs.pop("method"), params, tasks, kwargs.pop("options"), **kwargs)
  with open(out_path, "w") as f:
    json.dump(record, f)


# The isolated run's program (`python -c`): it imports this module, and so no JAX.
_CHILD_CODE = (
  "import sys; from experiments import torch_reference as t; t._child_main(*sys.argv[1:])"
)


def measure_torch_isolated(
  method: str,
  workload: workload_lib.Workload,
  *,
  repeats: int = 3,
  warmup: int = 1,
  num_threads: int | None = None,
) -> dict[str, Any]:
  """`measure_torch` in a fresh Python process, so that `peak_rss_gb` is the step's own.

  The inputs are built here (with JAX) and saved for the child, which imports
  only numpy, torch and `experiments.timers`: its peak RSS holds no JAX runtime. The arguments and
  the record are `measure_torch`'s.
  """
  params, tasks, options = jax_inputs(method, workload)
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  env = dict(os.environ)
  env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
  with tempfile.TemporaryDirectory() as tmp:
    inputs_path = os.path.join(tmp, "inputs.npz")
    out_path = os.path.join(tmp, "record.json")
    arrays = {f"param_{i}": p for i, p in enumerate(params)}
    arrays.update({f"task_{f}": x for f, x in tasks.items()})
    np.savez(inputs_path, **arrays)
    payload = json.dumps(
      {
        "method": method,
        "num_params": len(params),
        "options": options,
        "repeats": repeats,
        "warmup": warmup,
        "num_threads": num_threads,
      }
    )
    proc = subprocess.run(
      [sys.executable, "-c", _CHILD_CODE, payload, inputs_path, out_path], env=env, cwd=root
    )
    if proc.returncode != 0:
      raise RuntimeError(
        f"The isolated PyTorch run of {method!r} failed with exit code {proc.returncode}."
      )
    with open(out_path) as f:
      record = json.load(f)
  return _with_flops(record, workload)


def main(argv: Sequence[str] | None = None) -> None:
  """Times the PyTorch meta-step of each method on a workload, each in a fresh process."""
  import argparse
  import dataclasses

  from experiments import workload as workload_lib

  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--methods", default="fomaml,maml", help="Comma-separated subset of METHODS.")
  parser.add_argument("--repeats", type=int, default=1)
  parser.add_argument("--warmup", type=int, default=1)
  parser.add_argument("--num_threads", type=int, default=None)
  parser.add_argument("--pnet_hidden", default=None, help="Comma-separated PNet hidden widths.")
  parser.add_argument("--json_out", default=None)
  sizes = ("num_tasks", "num_paths", "rollout_steps", "inner_steps", "num_points", "cloud_size")
  defaults = workload_lib.Workload()
  for name in (*sizes, "seed"):
    parser.add_argument(f"--{name}", type=int, default=getattr(defaults, name))
  args = parser.parse_args(argv)
  hidden = tuple(int(h) for h in args.pnet_hidden.split(",")) if args.pnet_hidden else None
  workload = dataclasses.replace(
    defaults,
    **{name: getattr(args, name) for name in (*sizes, "seed")},
    **({"hidden": hidden} if hidden else {}),
  )
  records = []
  for method in args.methods.split(","):
    record = measure_torch_isolated(
      method, workload, repeats=args.repeats, warmup=args.warmup, num_threads=args.num_threads
    )
    print(json.dumps(record), flush=True)
    records.append(record)
  if args.json_out:
    with open(args.json_out, "w") as f:
      json.dump(records, f, indent=2)


if __name__ == "__main__":
  main()
