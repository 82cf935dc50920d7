"""Tests of the expert-comparison study, `experiments/compare_experts.py`."""

import numpy as np

from experiments import compare_experts
from mpnet_jax import data


def _queries(env, num, seed, margin=0.07):
  rng = np.random.default_rng(seed)
  return env.sample_free(rng, num, margin), env.sample_free(rng, num, margin)


def test_compare_experts_reports_shared_means():
  env = data.simple2d_environment(5)
  starts, goals = _queries(env, 6, seed=9)
  report = compare_experts.compare_experts(
    env,
    starts,
    goals,
    {"visibility": {}, "roadmap": {"num_nodes": 300}, "rrt_star": {"max_iterations": 300}},
  )
  assert set(report) == {"visibility", "roadmap", "rrt_star"}
  assert report["visibility"]["solved"] == 1.0
  n = report["visibility"]["num_shared"]
  assert n >= 4 and all(r["num_shared"] == n for r in report.values())
  vis = report["visibility"]["mean_length"]
  assert vis <= report["roadmap"]["mean_length"] + 1e-2
  assert vis <= report["rrt_star"]["mean_length"] + 1e-2
