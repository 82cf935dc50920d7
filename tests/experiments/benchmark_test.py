"""Tests for experiments/benchmark.py and its workload: golden FLOP counts and tiny smoke runs."""

import dataclasses
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from experiments import benchmark
from experiments import workload as workload_lib

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

TINY_WORKLOAD = dict(
  num_tasks=2, num_paths=3, rollout_steps=3, inner_steps=2, num_points=8, cloud_size=14
)
TINY_RUN = dict(repeats=2, warmup=0, matmul_size=64)
POSITIVE_FIELDS = (
  "seconds",
  "compile_seconds",
  "peak_rss_gb",
  "compile_rss_gb",
  "xla_temp_gb",
  "gflop",
  "gflops",
  "cpu_seconds",
  "matmul_gflops",
  "pnet_matmul_gflops",
  "ratio",
  "pnet_ratio",
)


def _check_record(record, method):
  assert record["method"] == method
  for field in POSITIVE_FIELDS:
    value = record[field]
    assert math.isfinite(value) and value > 0, (method, field, value)
  assert math.isfinite(record["meta_loss"]) and math.isfinite(record["grad_norm"])
  assert record["peak_rss_gb"] >= record["compile_rss_gb"]
  assert len(record["seconds_all"]) == TINY_RUN["repeats"]
  assert record["gflops"] == pytest.approx(record["gflop"] / record["seconds"])


def test_pnet_forward_flops_golden():
  # 32*1280 + 1280*1024 + 1024*896 + 896*768 + 768*512 + 512*384 + 384*256
  # + 256*256 + 256*128 + 128*64 + 64*32 + 32*2 = 3,754,048 weights.
  shapes = workload_lib.pnet_layer_shapes()
  assert shapes[0] == (32, 1280) and shapes[-1] == (32, 2) and len(shapes) == 12
  assert workload_lib.pnet_forward_flops(shapes) == 2 * 3_754_048


def test_meta_step_flops_golden():
  # R = P * S * F = 2 * 3 * 10 = 60 with T = 2 tasks and A = 3 inner steps.
  # Order 1: T * (A + 1) * 3R = 2 * 4 * 180 = 1440.
  # Order 2: T * (9A + 3) * R = 2 * 30 * 60 = 3600.
  sizes = dict(num_tasks=2, num_paths=2, rollout_steps=3, inner_steps=3, forward_flops=10)
  assert workload_lib.meta_step_flops(order=1, **sizes) == 1440
  assert workload_lib.meta_step_flops(order=2, **sizes) == 3600
  with pytest.raises(ValueError, match="order"):
    workload_lib.meta_step_flops(order=3, **sizes)


def test_make_tasks_shapes_and_ranges():
  tasks = workload_lib.make_tasks(0, num_tasks=2, num_paths=5, num_points=7, cloud_size=15)
  assert tasks.encoding.shape == (2, 28)
  assert tasks.cloud.shape == (2, 15, 2)
  assert tasks.starts.shape == tasks.goals.shape == (2, 5, 2)
  assert tasks.expert.shape == (2, 5, 7, 2)
  assert float(abs(tasks.starts).max()) <= workload_lib.BOUND
  # The expert is the straight segment from start to goal, equally spaced.
  np.testing.assert_allclose(tasks.expert[:, :, 0], tasks.starts, atol=1e-6)
  np.testing.assert_allclose(tasks.expert[:, :, -1], tasks.goals, atol=1e-5)
  steps = np.linalg.norm(np.diff(np.asarray(tasks.expert), axis=2), axis=-1)
  np.testing.assert_allclose(steps, np.broadcast_to(steps[..., :1], steps.shape), rtol=1e-4)
  # The cloud lies in 5x5 boxes inside the workspace.
  assert float(abs(tasks.cloud).max()) <= workload_lib.BOUND


def test_run_benchmark_tiny_in_process():
  # FOMAML runs in test_main_isolated_subprocess; compilation dominates here.
  methods = ["maml", "metasgd"]
  workload = workload_lib.Workload(hidden=(16, 8), **TINY_WORKLOAD)
  records = benchmark.run_benchmark(methods, workload, isolate=False, **TINY_RUN)
  assert [r["method"] for r in records] == methods
  for record, method in zip(records, methods, strict=True):
    _check_record(record, method)
  assert [r["order"] for r in records] == [2, 1]
  flops = workload_lib.pnet_forward_flops(workload_lib.pnet_layer_shapes((16, 8)))
  sizes = {k: TINY_WORKLOAD[k] for k in ("num_tasks", "num_paths", "rollout_steps", "inner_steps")}
  for record in records:
    expected = workload_lib.meta_step_flops(order=record["order"], forward_flops=flops, **sizes)
    assert record["gflop"] == pytest.approx(expected / 1e9)
  table = benchmark.format_table(records)
  assert len(table.splitlines()) == 2 + len(records)
  assert any(line.startswith("MAML peak RSS") for line in benchmark.target_summary(records))


def test_run_benchmark_rejects_unknown_method():
  with pytest.raises(ValueError, match="methods"):
    benchmark.run_benchmark(["reptile"], isolate=False, **TINY_RUN)


def test_workload_validates_and_round_trips_json():
  with pytest.raises(ValueError, match="metasgd_order"):
    workload_lib.Workload(metasgd_order=3)
  workload = workload_lib.Workload(hidden=[16, 8], **TINY_WORKLOAD)
  assert workload.hidden == (16, 8)
  payload = json.loads(json.dumps(dataclasses.asdict(workload)))
  assert workload_lib.Workload(**payload) == workload


def test_main_isolated_subprocess_against_torch(tmp_path):
  # The real command line, in its own process (absl flags stay untouched here);
  # the method itself runs in a further, isolated subprocess, then PyTorch's.
  pytest.importorskip("torch")  # The `bench` extra, which `make test` installs.
  out = tmp_path / "records.json"
  argv = [sys.executable, "-m", "experiments.benchmark", "--methods=fomaml", "--pnet_hidden=16,8"]
  argv += [f"--{k}={v}" for k, v in {**TINY_WORKLOAD, **TINY_RUN}.items()]
  argv += [f"--json_out={out}", "--against=torch"]
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  proc = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
  assert proc.returncode == 0, proc.stderr[-2000:]
  out = json.loads(out.read_text())
  records, rows = out["jax"], out["torch"]
  assert len(records) == 1 and len(rows) == 1
  _check_record(records[0], "fomaml")
  assert records[0]["pnet_matmul_gflops"] > 0
  assert records[0]["cloud_grid"] and records[0]["backend"] == "cpu"
  row = rows[0]
  assert row["method"] == "fomaml" and row["torch_seconds"] > 0 and row["torch_peak_rss_gb"] > 0
  assert row["speedup"] == pytest.approx(row["torch_seconds"] / row["jax_seconds"])
  # The same meta-step on the same data (f32; a fresh PNet's rollouts are noisy).
  assert row["torch_meta_loss"] == pytest.approx(row["jax_meta_loss"], rel=1e-3)
  assert "| fomaml |" in proc.stdout
