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

The pieces are modules of their own: the workload, its config, data,
parameters and FLOP count in `experiments.workload`, the JAX meta-step and its
timing in `experiments.jax_step`, the PyTorch meta-step in
`experiments.torch_reference`, and the clocks in `experiments.timers`. This
module is the program: its flags, the runs and the tables.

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
import os
from collections.abc import Sequence
from typing import Any

import jax
from absl import app, flags

import mpnet_jax
from experiments import jax_step
from experiments import workload as workload_lib
from mpnet_jax.core import meta, models

# Targets of the performance issue, and the PyTorch reference's MAML meta-step.
TARGET_FOMAML_RATIO = 0.75  # Achieved over matmul GFLOP/s.
TARGET_MAML_PEAK_RSS_GB = 4.5
PYTORCH_MAML = {"seconds": 104.0, "peak_rss_gb": 10.1}

FLAGS = flags.FLAGS
flags.DEFINE_list(
  "methods", list(jax_step.METHODS), f"Methods to time, a subset of {jax_step.METHODS}."
)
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
flags.DEFINE_bool(
  "batched_weight_grads",
  True,
  "Rollout weight gradients as one matmul over steps and paths (rollout.batched_weight_grads).",
)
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


_DEFAULT_WORKLOAD = workload_lib.Workload()


def run_benchmark(
  methods: Sequence[str] = jax_step.METHODS,
  workload: workload_lib.Workload = _DEFAULT_WORKLOAD,
  *,
  repeats: int = 3,
  warmup: int = 1,
  matmul_size: int = 2048,
  isolate: bool = True,
) -> list[dict[str, Any]]:
  """Times a meta-step of each method and relates it to this machine's matmul rate.

  Args:
    methods: a subset of `jax_step.METHODS`.
    workload: the meta-step's workload (MPNet's by default).
    repeats: timed meta-steps per method.
    warmup: untimed meta-steps after compilation.
    matmul_size: side of the square reference matmul.
    isolate: measure each method in a fresh subprocess.

  Returns:
    One record per method (see `jax_step.measure_method`).
  """
  unknown = [m for m in methods if m not in jax_step.METHODS]
  if unknown or not methods:
    raise ValueError(
      f"methods must be a non-empty subset of {jax_step.METHODS}, got {list(methods)}."
    )
  kwargs = dict(repeats=repeats, warmup=warmup, matmul_size=matmul_size)
  records = []
  for method in methods:
    if isolate:
      records.append(jax_step.measure_method_isolated(method, workload, kwargs))
    else:
      records.append(jax_step.measure_method(method, workload, **kwargs))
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
  workload: workload_lib.Workload,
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
  # Imported here: torch is the optional `bench` extra.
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
  names = [f.name for f in dataclasses.fields(workload_lib.Workload) if f.name != "hidden"]
  workload = workload_lib.Workload(hidden=hidden, **{name: getattr(FLAGS, name) for name in names})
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
    f"cloud_grid={w.cloud_grid}, batched_weight_grads={w.batched_weight_grads}; "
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
