"""The benchmark's JAX meta-step: `build_meta_step`, and its timing in this or a fresh process.

One meta-step is one call of the jitted `mpnet_jax.core.meta.meta_value_and_grad`
(`L_adapt` inner loss, `L_meta` outer loss) on an `experiments.workload`
workload, built by `builders.make_meta_problem` as in training.
`measure_method` compiles and times it, with this machine's matmul reference
rates measured between the timed meta-steps; `measure_method_isolated` runs
that in a fresh Python process, so that its peak RSS is its own. The program
`experiments.benchmark` drives them (its docstring has the FLOP model).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from experiments import timers
from experiments import workload as workload_lib
from mpnet_jax.core import adaptation, meta, models
from mpnet_jax.experiment import builders

METHODS = ("fomaml", "maml", "metasgd")


def build_meta_step(
  method: str, workload: workload_lib.Workload
) -> tuple[Any, tuple[Any, adaptation.PathTask], int]:
  """The meta-step of `method` and its arguments, ready to `jax.jit`.

  The losses, the inner loop (clipped SGD, or clipped Meta-SGD) and the
  meta-parameters come from `builders.make_meta_problem`, as in training. PNet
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
  config = workload_lib.benchmark_config(method, w)
  problem = builders.make_meta_problem(config)
  params, tasks = workload_lib.build_inputs(config, w)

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
  block = jax.block_until_ready
  square, _ = timers.timed_calls(_square_matmul, (a, a), repeats, 1, block=block)
  shapes = workload_lib.pnet_layer_shapes(hidden)
  xs = [normal(num_paths, i) for i, _ in shapes]
  ws = [normal(i, o) for i, o in shapes]
  dys = [normal(num_paths, o) for _, o in shapes]
  pnet, _ = timers.timed_calls(_layer_matmuls, (xs, ws, dys), 5 * repeats, 1, block=block)
  pnet_flops = 3 * num_paths * workload_lib.pnet_forward_flops(shapes)
  return {
    "matmul_gflops": 2 * size**3 / statistics.median(square) / 1e9,
    "pnet_matmul_gflops": pnet_flops / statistics.median(pnet) / 1e9,
  }


def _device_peak_gb() -> float:
  """Peak bytes in use on the first device (GPU, TPU), in GB; NaN where not reported (CPU)."""
  try:
    stats = jax.devices()[0].memory_stats() or {}
  except (AttributeError, NotImplementedError, RuntimeError):
    stats = {}
  peak = stats.get("peak_bytes_in_use")
  return math.nan if peak is None else peak / 1e9


def measure_method(
  method: str,
  workload: workload_lib.Workload,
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
  with timers.Stopwatch() as compiling:
    compiled = jax.jit(step).lower(params, tasks).compile()
  compile_seconds = compiling.wall
  compile_rss_gb = timers.peak_rss_gb()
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
    with timers.Stopwatch() as watch:
      loss, grads = jax.block_until_ready(compiled(*args))
    times.append(watch.wall)
    cpu.append(watch.cpu)
    rates.append(rate())
  peak_rss_gb = timers.peak_rss_gb()
  device_peak_gb = _device_peak_gb()
  seconds = statistics.median(times)
  gflop = (
    workload_lib.meta_step_flops(
      order=order,
      num_tasks=w.num_tasks,
      num_paths=w.num_paths,
      rollout_steps=w.rollout_steps,
      inner_steps=w.inner_steps,
      forward_flops=workload_lib.pnet_forward_flops(workload_lib.pnet_layer_shapes(w.hidden)),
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
    "batched_weight_grads": w.batched_weight_grads,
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
  # Makes JSON's list `hidden` a tuple again.
  workload = workload_lib.Workload(**kwargs.pop("workload"))
  record = measure_method(kwargs.pop("method"), workload, **kwargs)
  with open(out_path, "w") as f:
    json.dump(record, f)


def measure_method_isolated(
  method: str, workload: workload_lib.Workload, kwargs: dict[str, Any]
) -> dict[str, Any]:
  """`measure_method(method, workload, **kwargs)` in a fresh Python process (own peak RSS)."""
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  env = dict(os.environ)
  env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
  code = (
    "import sys, mpnet_jax; mpnet_jax.apply_cpu_workarounds(); "
    "from experiments import jax_step; jax_step._child_main(*sys.argv[1:])"
  )
  with tempfile.TemporaryDirectory() as tmp:
    out_path = os.path.join(tmp, "record.json")
    payload = json.dumps({"method": method, "workload": dataclasses.asdict(workload), **kwargs})
    proc = subprocess.run([sys.executable, "-c", code, payload, out_path], env=env, cwd=root)
    if proc.returncode != 0:
      raise RuntimeError(f"The isolated run of {method!r} failed with exit code {proc.returncode}.")
    with open(out_path) as f:
      return json.load(f)
