"""Times one meta-step of FOMAML, MAML and Meta-SGD on MPNet's paper-sized 2D PNet.

    JAX_PLATFORMS=cpu python -m experiments.benchmark
    JAX_PLATFORMS=cpu python -m experiments.benchmark --methods=fomaml,maml \
        --task_batching=vmap --remat_rollout --json_out=/tmp/benchmark.json

One meta-step is one call of the jitted `mpnet_jax.core.meta.meta_value_and_grad`
(`L_adapt` inner loss, `L_meta` outer loss), timed after compilation as the
median of `--repeats` calls, each ended by `jax.block_until_ready`. Each method
runs in a fresh subprocess (unless `--noisolate`), so its peak resident set
size (`ru_maxrss`) is its own. XLA's compiled memory analysis (temp buffers) is
reported next to it.

Workload (the defaults): 4 tasks x 100 paths x 50 rollout steps x 5 inner
steps, resampled to 256 points, with a 1400-point cloud, on the 2D PNet
(encoding 28, D=2, hidden widths 1280, 1024, ..., 32). The data are random but
shaped like Simple2D: starts and goals uniform in [-20, 20]^2, the cloud uniform
in seven 5x5 boxes, the expert the straight start-goal segment sampled at 256
equidistant points, the encoding standard normal.

FLOP model (analytic; only PNet's matmuls are counted)
------------------------------------------------------
* One PNet forward pass on one sample costs `F = 2 * sum_l in_l * out_l` over
  its dense layers (a multiply and an add per weight). For the 2D PNet,
  `in = 28 + 2 + 2 = 32` and `F = 7.51 MFLOP`.
* A rollout batch of `S` steps on `P` paths is `P * S` forward passes:
  `R = P * S * F` (37.5 GFLOP at the default sizes).
* A backward pass costs twice its forward pass: each layer needs `dy @ W^T`
  (the input gradient is needed, since each prediction is the next input) and
  `x^T @ dy` (the weight gradient). One gradient of a loss through the rollout
  costs `G = R + 2R = 3R`.
* An inner step is one such gradient, `3R`. The outer (meta) loss and its
  gradient are another `3R`.
* FOMAML (order 1), and Meta-SGD with order 1: the inner gradients are
  `stop_gradient`ed, so the backward pass through the inner loop is free,
  giving `(A + 1) * 3R` per task for `A` inner steps.
* MAML (order 2), and Meta-SGD with order 2: the backward pass through each
  inner step is the VJP of the gradient computation. That computation holds
  three bilinear matmuls per layer and sample, and each transposes into two,
  so it costs `2 * 3R = 6R`. Each inner step then costs `3R + 6R = 9R`, giving
  `(9A + 3) * R` per task.
* The count is multiplied by the number of tasks `T`. The default workload
  comes to `72 R = 2.70 TFLOP` for FOMAML and `192 R = 7.21 TFLOP` for MAML.

Assumptions and exclusions: these are *model* FLOPs. Work that
rematerialisation repeats is not counted, so the ratio is a utilisation of
useful work: `jax.checkpoint` of the inner step (the library's default) makes
MAML recompute each inner step's `3R` on the backward pass (`252 R` executed
for `192 R` counted), and `--remat_rollout` recomputes rollout forward passes.
The spline resampling (a 55x55 solve and `(8 + 1) * 256 x 52` kernel
evaluations per path), the collision term (`256 x 1400` distances per path),
PReLU, the norm clipping and the optimiser updates are excluded. They add
under 2% in FLOPs, but as elementwise, memory-bound work they take far more
time per FLOP than a matmul (about a third of a FOMAML step on a 2-core CPU).

The matmul reference rates are measured in the same process, between the timed
meta-steps: a jitted `jnp.dot` of two square `--matmul_size` f32 matrices, and
PNet's layer matmuls at batch `P` (forward `x @ W`, and backward `dy @ W^T`
and `x^T @ dy`). The table gives the achieved rate as a ratio of both, and the
process CPU time per meta-step next to the wall time: on a machine shared with
other work, CPU time (up to cores x wall time) shows how much of the machine
the step actually got.

The parameters are a fresh PNet's. Its rollouts collapse onto a fixed point
after a step or two, so the spline systems are nearly singular and f32
gradients are noisy (task batchings or remat settings change `grad_norm`
noticeably; in f64 they agree). The timings do not depend on it: every shape,
and so every operation, is fixed.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from absl import app, flags

import mpnet_jax
from experiments.configs import simple2d
from mpnet_jax.core import adaptation, meta, models
from mpnet_jax.experiment import builders, tasks

METHODS = ("fomaml", "maml", "metasgd")
ENCODING_DIM = 28  # MPNet's 2D ENet code size.
DIM = 2
NUM_BOXES = 7  # Simple2D: seven 5x5 boxes.
BOX_SIZE = 5.0
BOUND = 20.0  # Workspace [-20, 20]^2.
# Targets of the performance issue, and the PyTorch reference's MAML meta-step.
TARGET_FOMAML_RATIO = 0.75  # Achieved over matmul GFLOP/s.
TARGET_MAML_PEAK_RSS_GB = 4.5
PYTORCH_MAML = {"seconds": 104.0, "peak_rss_gb": 10.1}

FLAGS = flags.FLAGS
flags.DEFINE_list("methods", list(METHODS), f"Methods to time, a subset of {METHODS}.")
flags.DEFINE_integer("num_tasks", 4, "Tasks (environments) per meta-step.")
flags.DEFINE_integer("num_paths", 100, "Start/goal pairs per task.")
flags.DEFINE_integer("rollout_steps", 50, "PNet steps per rollout.")
flags.DEFINE_integer("inner_steps", 5, "Inner adaptation steps A.")
flags.DEFINE_integer("num_points", 256, "Equidistant resampled points (and expert points).")
flags.DEFINE_integer("cloud_size", 1400, "Obstacle cloud points per task.")
flags.DEFINE_integer("repeats", 3, "Timed meta-steps per method (the median is reported).")
flags.DEFINE_integer("warmup", 1, "Untimed meta-steps after compilation.")
flags.DEFINE_enum("task_batching", "map", ["map", "vmap"], "How tasks are batched.")
flags.DEFINE_integer("task_batch_size", None, "With --task_batching=map, tasks per map step.")
flags.DEFINE_bool("remat_rollout", False, "jax.checkpoint each rollout step (RolloutSpec.remat).")
flags.DEFINE_bool("checkpoint_inner", True, "jax.checkpoint each inner step (meta's default).")
flags.DEFINE_bool("cloud_grid", True, "Grid search of nearest cloud points (rollout.cloud_grid).")
flags.DEFINE_enum(
  "remat_policy", "nothing", list(meta.REMAT_POLICIES), "What the checkpointed inner step saves."
)
flags.DEFINE_integer("metasgd_order", 1, "Order (1 or 2) of Meta-SGD.")
flags.DEFINE_integer("matmul_size", 2048, "Side of the square reference matmul.")
flags.DEFINE_list("pnet_hidden", None, "PNet hidden widths; MPNet's (1280, ..., 32) if unset.")
flags.DEFINE_bool("isolate", True, "Run each method in a fresh subprocess (own peak RSS).")
flags.DEFINE_integer("seed", 0, "Seed of the random data and parameters.")
flags.DEFINE_string("json_out", None, "Optional path for the records as JSON.")
flags.DEFINE_enum(
  "against",
  None,
  ["torch"],
  "Also time the same meta-step (FOMAML, MAML) in PyTorch (experiments/torch_reference.py, "
  "the `bench` extra), each right after its JAX run, and print the ratios.",
)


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
  """Analytic PNet-matmul FLOPs of one meta-step (see the module docstring).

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
    nearest-point grid over the workspace (`problems.cloud_grids`, as training).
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


def _timed_calls(fn, args, repeats: int, warmup: int) -> tuple[list[float], Any]:
  """Seconds of each of `repeats` calls of `fn(*args)` after `warmup` calls."""
  out = None
  for _ in range(warmup):
    out = jax.block_until_ready(fn(*args))
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - start)
  return times, out


_square_matmul = jax.jit(jnp.dot)


@jax.jit
def _layer_matmuls(xs, ws, dys):
  """PNet's layer matmuls: forward `x @ W`, backward `dy @ W^T` and `x^T @ dy`."""
  return [(x @ w, dy @ w.T, x.T @ dy) for x, w, dy in zip(xs, ws, dys, strict=True)]


def matmul_rates(
  *,
  num_paths: int,
  size: int = 2048,
  hidden: Sequence[int] = models.PNET_HIDDEN,
  repeats: int = 5,
) -> dict[str, float]:
  """This machine's f32 matmul GFLOP/s, square and PNet-shaped.

  Args:
    num_paths: batch of the PNet-shaped matmuls (paths per task).
    size: side of the square matmul.
    hidden: PNet's hidden widths.
    repeats: timed calls (the median is used).

  Returns:
    `{'matmul_gflops': square rate, 'pnet_matmul_gflops': rate of PNet's
    forward and backward layer matmuls at batch num_paths}`.
  """
  rng = np.random.default_rng(0)
  normal = lambda *shape: jnp.asarray(rng.standard_normal(shape), jnp.float32)
  a = normal(size, size)
  square, _ = _timed_calls(_square_matmul, (a, a), repeats, 1)
  shapes = pnet_layer_shapes(hidden)
  xs = [normal(num_paths, i) for i, _ in shapes]
  ws = [normal(i, o) for i, o in shapes]
  dys = [normal(num_paths, o) for _, o in shapes]
  pnet, _ = _timed_calls(_layer_matmuls, (xs, ws, dys), 5 * repeats, 1)
  pnet_flops = 3 * num_paths * pnet_forward_flops(shapes)
  return {
    "matmul_gflops": 2 * size**3 / statistics.median(square) / 1e9,
    "pnet_matmul_gflops": pnet_flops / statistics.median(pnet) / 1e9,
  }


def _cpu_seconds() -> float:
  usage = resource.getrusage(resource.RUSAGE_SELF)
  return usage.ru_utime + usage.ru_stime


def _device_peak_gb() -> float:
  """Peak bytes in use on the first device (GPU, TPU), in GB; NaN where not reported (CPU)."""
  try:
    stats = jax.devices()[0].memory_stats() or {}
  except (AttributeError, NotImplementedError, RuntimeError):
    stats = {}
  peak = stats.get("peak_bytes_in_use")
  return math.nan if peak is None else peak / 1e9


def _peak_rss_gb() -> float:
  # Linux reports ru_maxrss in KiB.
  return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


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
  metasgd_order: int = 1
  hidden: tuple[int, ...] = models.PNET_HIDDEN
  seed: int = 0

  def __post_init__(self):
    if self.metasgd_order not in (1, 2):
      raise ValueError(f"metasgd_order must be 1 or 2, got {self.metasgd_order!r}.")
    object.__setattr__(self, "hidden", tuple(self.hidden))


_DEFAULT_WORKLOAD = Workload()


def benchmark_config(method: str, workload: Workload):
  """The paper's Simple2D config with the workload's sizes and `method` in `config.meta`.

  The inner step size, clipping and rho are the paper's (`config.adapt`,
  `config.meta.rho`), as in training.
  """
  w = workload
  config = simple2d.get_config("paper")
  config.pnet.update(hidden=w.hidden, num_dropout_layers=0)
  config.rollout.update(num_steps=w.rollout_steps, num_points=w.num_points)
  config.meta.update(
    method=method, inner_steps=w.inner_steps, metasgd_order=w.metasgd_order, remat=w.remat_rollout
  )
  return config


def build_meta_step(
  method: str, workload: Workload
) -> tuple[Any, tuple[Any, adaptation.PathTask], int]:
  """The meta-step of `method` and its arguments, ready to `jax.jit`.

  The losses, the inner loop (clipped SGD, or clipped Meta-SGD) and the
  meta-parameters come from `problems.make_meta_problem`, as in training. PNet
  is freshly initialised (dropout off, as in adaptation). Meta-SGD's learning
  rates start at the inner step size everywhere.

  Args:
    method: one of `METHODS`.
    workload: the sizes, batching and remat settings, and the seed.

  Returns:
    `(step, (params, tasks), order)`, where `step(params, tasks)` returns
    `meta_value_and_grad`'s `(meta_loss, grads)`.
  """
  if method not in METHODS:
    raise ValueError(f"method must be one of {METHODS}, got {method!r}.")
  w = workload
  config = benchmark_config(method, w)
  problem = builders.make_meta_problem(config)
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

  def step(params, tasks):
    return meta.meta_value_and_grad(
      problem.adapt_loss,
      problem.meta_loss,
      params,
      tasks,
      inner_tx=problem.split,
      num_steps=w.inner_steps,
      order=problem.order,
      checkpoint=w.checkpoint_inner,
      task_batching=w.task_batching,
      task_batch_size=w.task_batch_size,
      remat_policy=w.remat_policy,
    )

  return step, (params, tasks), problem.order


def measure_method(
  method: str,
  workload: Workload,
  *,
  repeats: int = 3,
  warmup: int = 1,
  matmul_size: int = 2048,
) -> dict[str, Any]:
  """Compiles and times one meta-step of `method` in this process.

  The machine's matmul rates are measured between the timed meta-steps, so that
  the load of a shared machine affects both alike.

  Args:
    method: one of `METHODS`.
    workload: the meta-step's workload.
    repeats: timed meta-steps.
    warmup: untimed meta-steps after compilation.
    matmul_size: side of the square reference matmul.

  Returns:
    A record with `method`, `order`, `task_batching`, `task_batch_size`,
    `remat_rollout` and `checkpoint_inner` (from `workload`), `seconds`
    (median), `seconds_all`, `compile_seconds`, `peak_rss_gb` (this process's
    peak so far), `device_peak_gb` (the accelerator's peak; NaN on CPU),
    `backend`, `device_kind`, `compile_rss_gb` (the peak after compilation), `xla_temp_gb`
    (XLA's temp buffers, NaN if unavailable), `gflop` (analytic), `gflops`
    (achieved), `cpu_seconds` (median process CPU time per meta-step; twice
    `seconds` when both cores of a 2-core machine are busy with it),
    `matmul_gflops` and `pnet_matmul_gflops` (medians of `repeats + 1`
    measurements taken between the meta-steps, with `_range`), `ratio` and
    `pnet_ratio` (achieved over each), `meta_loss`, `grad_norm` and
    `load_avg_1min` (the machine's load average, others' work included).
  """
  if repeats < 1 or warmup < 0:
    raise ValueError(f"Need repeats >= 1 and warmup >= 0, got {repeats} and {warmup}.")
  w = workload
  step, (params, tasks), order = build_meta_step(method, w)
  start = time.perf_counter()
  compiled = jax.jit(step).lower(params, tasks).compile()
  compile_seconds = time.perf_counter() - start
  compile_rss_gb = _peak_rss_gb()
  xla_temp_gb = math.nan
  try:
    stats = compiled.memory_analysis()
    if stats is not None:
      xla_temp_gb = stats.temp_size_in_bytes / 1e9
  except (AttributeError, NotImplementedError, RuntimeError):
    pass
  args = (params, tasks)
  rate = lambda: matmul_rates(num_paths=w.num_paths, size=matmul_size, hidden=w.hidden)
  loss, grads = None, None
  for _ in range(warmup):
    loss, grads = jax.block_until_ready(compiled(*args))
  # The matmul rates are sampled before and after every timed meta-step, so
  # that the load of a shared machine weighs on both sides of the ratio.
  rates, times, cpu, loads = [rate()], [], [], []
  for _ in range(repeats):
    loads.append(os.getloadavg()[0])
    start, cpu_start = time.perf_counter(), _cpu_seconds()
    loss, grads = jax.block_until_ready(compiled(*args))
    times.append(time.perf_counter() - start)
    cpu.append(_cpu_seconds() - cpu_start)
    rates.append(rate())
  peak_rss_gb = _peak_rss_gb()
  device_peak_gb = _device_peak_gb()
  seconds = statistics.median(times)
  gflop = (
    meta_step_flops(
      order=order,
      num_tasks=w.num_tasks,
      num_paths=w.num_paths,
      rollout_steps=w.rollout_steps,
      inner_steps=w.inner_steps,
      forward_flops=pnet_forward_flops(pnet_layer_shapes(w.hidden)),
    )
    / 1e9
  )
  record = {
    "method": method,
    "order": order,
    "task_batching": w.task_batching,
    "task_batch_size": w.task_batch_size,
    "remat_rollout": w.remat_rollout,
    "checkpoint_inner": w.checkpoint_inner,
    "remat_policy": w.remat_policy,
    "cloud_grid": w.cloud_grid,
    "seconds": seconds,
    "seconds_all": times,
    "compile_seconds": compile_seconds,
    "peak_rss_gb": peak_rss_gb,
    "device_peak_gb": device_peak_gb,
    "backend": jax.default_backend(),
    "device_kind": jax.devices()[0].device_kind,
    "compile_rss_gb": compile_rss_gb,
    "xla_temp_gb": xla_temp_gb,
    "gflop": gflop,
    "gflops": gflop / seconds,
    "cpu_seconds": statistics.median(cpu),
    "meta_loss": float(loss),
    "grad_norm": float(optax.tree.norm(grads)),
    "load_avg_1min": statistics.mean(loads),
  }
  for name in ("matmul_gflops", "pnet_matmul_gflops"):
    samples = [r[name] for r in rates]
    record[name] = statistics.median(samples)
    record[name + "_range"] = [min(samples), max(samples)]
  record["ratio"] = record["gflops"] / record["matmul_gflops"]
  record["pnet_ratio"] = record["gflops"] / record["pnet_matmul_gflops"]
  return record


def _child_main(kwargs_json: str, out_path: str) -> None:
  """Entry point of an isolated run: `measure_method` of the JSON arguments to a JSON file."""
  kwargs = json.loads(kwargs_json)
  workload = Workload(**kwargs.pop("workload"))  # Makes JSON's list `hidden` a tuple again.
  record = measure_method(kwargs.pop("method"), workload, **kwargs)
  with open(out_path, "w") as f:
    json.dump(record, f)


def _measure_isolated(method: str, workload: Workload, kwargs: dict[str, Any]) -> dict[str, Any]:
  """`measure_method(method, workload, **kwargs)` in a fresh Python process (own peak RSS)."""
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  env = dict(os.environ)
  env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
  code = (
    "import sys, mpnet_jax; mpnet_jax.apply_cpu_workarounds(); "
    "from experiments import benchmark; benchmark._child_main(*sys.argv[1:])"
  )
  with tempfile.TemporaryDirectory() as tmp:
    out_path = os.path.join(tmp, "record.json")
    payload = json.dumps({"method": method, "workload": dataclasses.asdict(workload), **kwargs})
    proc = subprocess.run([sys.executable, "-c", code, payload, out_path], env=env, cwd=root)
    if proc.returncode != 0:
      raise RuntimeError(f"The isolated run of {method!r} failed with exit code {proc.returncode}.")
    with open(out_path) as f:
      return json.load(f)


def run_benchmark(
  methods: Sequence[str] = METHODS,
  workload: Workload = _DEFAULT_WORKLOAD,
  *,
  repeats: int = 3,
  warmup: int = 1,
  matmul_size: int = 2048,
  isolate: bool = True,
) -> list[dict[str, Any]]:
  """Times a meta-step of each method and relates it to this machine's matmul rate.

  Args:
    methods: a subset of `METHODS`.
    workload: the meta-step's workload (MPNet's by default).
    repeats: timed meta-steps per method.
    warmup: untimed meta-steps after compilation.
    matmul_size: side of the square reference matmul.
    isolate: measure each method in a fresh subprocess.

  Returns:
    One record per method (see `measure_method`).
  """
  unknown = [m for m in methods if m not in METHODS]
  if unknown or not methods:
    raise ValueError(f"methods must be a non-empty subset of {METHODS}, got {list(methods)}.")
  kwargs = dict(repeats=repeats, warmup=warmup, matmul_size=matmul_size)
  records = []
  for method in methods:
    if isolate:
      records.append(_measure_isolated(method, workload, kwargs))
    else:
      records.append(measure_method(method, workload, **kwargs))
  return records


def format_table(records: Sequence[dict[str, Any]]) -> str:
  """A plain-text table of the records."""
  columns = (
    ("method", "method", "s"),
    ("s/step", "seconds", ".2f"),
    ("peak RSS GB", "peak_rss_gb", ".2f"),
    ("XLA temp GB", "xla_temp_gb", ".2f"),
    ("GFLOP", "gflop", ".0f"),
    ("GFLOP/s", "gflops", ".1f"),
    ("matmul GFLOP/s", "matmul_gflops", ".1f"),
    ("ratio", "ratio", ".2f"),
    ("PNet mm GFLOP/s", "pnet_matmul_gflops", ".1f"),
    ("PNet ratio", "pnet_ratio", ".2f"),
    ("CPU s", "cpu_seconds", ".1f"),
    ("compile s", "compile_seconds", ".1f"),
    ("load", "load_avg_1min", ".1f"),
  )
  rows = [[name for name, _, _ in columns]]
  rows += [[format(r[key], fmt) for _, key, fmt in columns] for r in records]
  widths = [max(len(row[i]) for row in rows) for i in range(len(columns))]
  lines = ["  ".join(cell.rjust(w) for cell, w in zip(row, widths, strict=True)) for row in rows]
  lines.insert(1, "  ".join("-" * w for w in widths))
  return "\n".join(lines)


def against_torch(
  records: Sequence[dict[str, Any]],
  workload: Workload,
  *,
  repeats: int = 3,
  warmup: int = 1,
) -> list[dict[str, Any]]:
  """The PyTorch reference's record for each FOMAML / MAML record, with the ratios.

  Each method runs in a fresh process (`torch_reference.measure_torch_isolated`)
  on the same data and parameters. Every returned record carries
  `jax_seconds`, `torch_seconds`, `speedup` (PyTorch's time over JAX's), and
  both peak RSS.
  """
  # torch_reference imports this module by name; run as `python -m`, this module is
  # `__main__`, and a second copy would define the absl flags again.
  sys.modules.setdefault("experiments.benchmark", sys.modules[__name__])
  from experiments import torch_reference

  out = []
  for r in records:
    if r["method"] not in torch_reference.METHODS:
      continue
    t = torch_reference.measure_torch_isolated(
      r["method"], workload, repeats=repeats, warmup=warmup
    )
    out.append(
      {
        "method": r["method"],
        "jax_seconds": r["seconds"],
        "torch_seconds": t["seconds"],
        "speedup": t["seconds"] / r["seconds"],
        "jax_peak_rss_gb": r["peak_rss_gb"],
        "torch_peak_rss_gb": t["peak_rss_gb"],
        "jax_ratio": r["ratio"],
        "torch_ratio": t["gflops"] / r["matmul_gflops"],
        "jax_meta_loss": r["meta_loss"],
        "torch_meta_loss": t["meta_loss"],
        "torch_version": t["torch_version"],
        "torch_threads": t["num_threads"],
        "load_avg_1min": t["load_avg_1min"],
      }
    )
  return out


def format_against(rows: Sequence[dict[str, Any]]) -> str:
  """A Markdown table of `against_torch`'s rows."""
  lines = [
    "| method | JAX s | PyTorch s | speedup | JAX peak RSS GB | PyTorch peak RSS GB "
    "| JAX / matmul rate | PyTorch / matmul rate | load |",
    "|---|---|---|---|---|---|---|---|---|",
  ]
  for r in rows:
    lines.append(
      f"| {r['method']} | {r['jax_seconds']:.2f} | {r['torch_seconds']:.2f} | "
      f"{r['speedup']:.2f}x | {r['jax_peak_rss_gb']:.2f} | {r['torch_peak_rss_gb']:.2f} | "
      f"{r['jax_ratio']:.2f} | {r['torch_ratio']:.2f} | {r['load_avg_1min']:.1f} |"
    )
  return "\n".join(lines)


def target_summary(records: Sequence[dict[str, Any]]) -> list[str]:
  """One line per target of the issue that `records` can decide."""
  lines = []
  for r in records:
    if r["method"] == "fomaml":
      met = min(r["ratio"], r["pnet_ratio"]) >= TARGET_FOMAML_RATIO
      lines.append(
        f"FOMAML at >= {TARGET_FOMAML_RATIO:.0%} of the matmul rate: {r['ratio']:.0%} of the "
        f"square matmul, {r['pnet_ratio']:.0%} of PNet-shaped matmuls -> "
        f"{'met' if met else 'NOT met'}."
      )
    if r["method"] == "maml":
      met = r["peak_rss_gb"] <= TARGET_MAML_PEAK_RSS_GB
      lines.append(
        f"MAML peak RSS <= {TARGET_MAML_PEAK_RSS_GB:g} GB: {r['peak_rss_gb']:.2f} GB -> "
        f"{'met' if met else 'NOT met'} (PyTorch reference: "
        f"{PYTORCH_MAML['peak_rss_gb']} GB, {PYTORCH_MAML['seconds']:.0f} s; here "
        f"{r['seconds']:.1f} s)."
      )
  return lines


def main(argv: Sequence[str]) -> None:
  if len(argv) > 1:
    raise app.UsageError(f"Unexpected arguments: {argv[1:]}.")
  mpnet_jax.apply_cpu_workarounds()
  try:
    hidden = tuple(int(w) for w in FLAGS.pnet_hidden) if FLAGS.pnet_hidden else models.PNET_HIDDEN
  except ValueError as e:
    raise app.UsageError(f"--pnet_hidden must be integers, got {FLAGS.pnet_hidden}.") from e
  # The flags are named after the workload's fields, but for --pnet_hidden.
  names = [f.name for f in dataclasses.fields(Workload) if f.name != "hidden"]
  workload = Workload(hidden=hidden, **{name: getattr(FLAGS, name) for name in names})
  # Method by method, each JAX run followed by its PyTorch run (with --against),
  # so that a shared machine's load weighs on both sides of a ratio alike.
  records, rows = [], []
  for method in FLAGS.methods:
    kw = dict(repeats=FLAGS.repeats, warmup=FLAGS.warmup)
    records += run_benchmark(
      [method], workload, matmul_size=FLAGS.matmul_size, isolate=FLAGS.isolate, **kw
    )
    if FLAGS.against == "torch":
      rows += against_torch(records[-1:], workload, **kw)
  w = workload
  print(
    f"{w.num_tasks} tasks x {w.num_paths} paths x {w.rollout_steps} steps x "
    f"{w.inner_steps} inner steps, {w.num_points} points, cloud {w.cloud_size}; "
    f"task_batching={w.task_batching}, remat_rollout={w.remat_rollout}, "
    f"checkpoint_inner={w.checkpoint_inner}, remat_policy={w.remat_policy}, "
    f"cloud_grid={w.cloud_grid}; "
    f"PNet hidden {list(w.hidden)}; "
    f"{jax.devices()[0].device_kind}, {os.cpu_count()} CPUs"
  )
  print(format_table(records))
  for line in target_summary(records):
    print(line)
  out: Any = records
  if FLAGS.against == "torch":
    print(format_against(rows))
    out = {"jax": records, "torch": rows}
  if FLAGS.json_out:
    with open(FLAGS.json_out, "w") as f:
      json.dump(out, f, indent=2)


if __name__ == "__main__":
  app.run(main)
