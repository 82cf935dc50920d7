"""Tests for mpnet_jax.stages.benchmark_planners's config checks, statistics and tables.

The loops themselves run end to end through the launcher in
`experiments_pipeline_test.py` (`--mode=plan`, `--mode=benchmark_planners`).
"""

import math

import numpy as np
import pytest

from experiments.configs import simple2d
from mpnet_jax.stages import benchmark_planners
from mpnet_jax.viz import reporting


@pytest.mark.parametrize(
  "field, value",
  [
    ("max_steps", 0),
    ("num_replans", -1),
    ("max_waypoints", 10),
    ("fallback", "prm"),
    ("classical", ("rrt_star", "astar")),
    ("classical_time", 0.0),
    ("cost_target", -1.0),
    ("cloud_radius", -0.5),
    ("queries_per_env", -1),
  ],
)
def test_bad_planner_config_names_the_field(field, value):
  config = simple2d.get_config("tiny")
  config.planner[field] = value
  with pytest.raises(ValueError, match=f"config.planner.{field}"):
    benchmark_planners.check_planner_config(config)


def test_default_planner_config_is_mpnets():
  config = simple2d.get_config("paper")
  benchmark_planners.check_planner_config(config)
  opts = benchmark_planners.plan_options(config)
  assert opts == dict(
    max_steps=80, num_replans=10, replan_steps=50, replan_segments=2, max_waypoints=None
  )
  assert config.planner.queries_per_env == 0 and config.planner.classical_time == 5.0


def test_record_statistics_are_over_solved_queries():
  times = [0.1, 0.2, 10.0, 0.3]
  ok = [True, True, False, True]
  costs = [11.0, 12.0, math.inf, 13.0]
  expert = np.array([10.0, 10.0, 10.0, 13.0])
  r = benchmark_planners._record("mpnet_nr", "PNet", "seen", times, ok, costs, expert)
  assert r["num_queries"] == 4 and r["success_rate"] == 0.75
  np.testing.assert_allclose(r["time_mean_s"], 0.2)
  np.testing.assert_allclose(r["time_median_s"], 0.2)
  np.testing.assert_allclose(r["time_p95_s"], np.percentile([0.1, 0.2, 0.3], 95))
  np.testing.assert_allclose(r["cost_ratio"], np.mean([1.1, 1.2, 1.0]))
  none = benchmark_planners._record(
    "bit_star", "first solution", "seen", times, [False] * 4, costs, expert
  )
  assert none["success_rate"] == 0.0 and math.isnan(none["time_median_s"])


def test_planners_table_has_a_row_per_record_and_the_expert():
  r = benchmark_planners._record("mpnet_hr", "PNet", "seen", [0.5], [True], [2.0], np.array([2.0]))
  md = reporting.planners_table([r])
  lines = md.strip().splitlines()
  assert lines[0].startswith("| planner | model / target | split | queries | success |")
  assert lines[2] == "| mpnet_hr | PNet | seen | 1 | 1 | 0.5 | 0.5 | 0.5 | 1 |  |  |"
  assert lines[3].startswith("| expert | dataset (2.000 mean cost) | seen | 1 |")


def test_common_cost_ratio_is_over_the_queries_every_planner_solved():
  expert = np.array([10.0, 10.0, 10.0])
  curves = [
    benchmark_planners._Curve(
      "MPNet NR, PNet", np.zeros(3), np.array([True, False, True]), np.array([11.0, np.inf, 15.0])
    ),
    benchmark_planners._Curve(
      "bit_star", np.zeros(3), np.array([True, True, True]), np.array([10.0, 30.0, 12.0])
    ),
  ]
  records = [
    {"planner": "mpnet_nr", "model": "PNet", "split": "seen", "target": "first", "checker": "box"},
    {
      "planner": "bit_star",
      "model": "first solution",
      "split": "seen",
      "target": "first",
      "checker": "box",
    },
    {
      "planner": "bit_star",
      "model": "1.05x expert cost",
      "split": "seen",
      "target": "x",
      "checker": "box",
    },
  ]
  benchmark_planners._add_common_cost_ratio(records, "seen", curves, expert)
  np.testing.assert_allclose(records[0]["cost_ratio_common"], 1.3)  # Queries 0 and 2 only.
  np.testing.assert_allclose(records[1]["cost_ratio_common"], 1.1)
  assert records[0]["num_common"] == 2 and "cost_ratio_common" not in records[2]


def test_lanes_sweep_records_throughput_and_equal_plans_at_every_lane_count(tmp_path):
  """`lanes_sweep` on a greedy policy around one box: rows, table and figure."""
  import jax
  import jax.numpy as jnp

  def apply_fn(params, x, key=None):
    cur, tgt = x[-4:-2], x[-2:]
    step = tgt - cur + (0.0 if key is None else 8.0 * jax.random.normal(key, (2,)))
    return cur + 2.0 * step / jnp.maximum(jnp.linalg.norm(step), 1e-6)

  rng = np.random.default_rng(0)
  num = 9
  starts = np.column_stack([rng.uniform(-18, -6, num), rng.uniform(-10, 10, num)])
  goals = np.column_stack([rng.uniform(6, 18, num), rng.uniform(-10, 10, num)])
  box = lambda v: np.broadcast_to(np.asarray(v, float), (num, 1, 2))
  queries = benchmark_planners.Queries(
    env_row=np.zeros(num, int), env_ids=np.zeros(num, int), starts=starts, goals=goals,
    expert=[np.stack([s, g]) for s, g in zip(starts, goals, strict=True)],
    expert_cost=np.linalg.norm(goals - starts, axis=1), encodings=np.zeros((num, 3)),
    box_centers=box([[0.0, 0.0]]), box_sizes=box([[6.0, 10.0]]),
    clouds=np.zeros((num, 1, 2)), radius=np.zeros(num),
  )  # fmt: skip
  config = simple2d.get_config("tiny")
  config.planner.update(lanes_sweep=(1, 4, 16, 32), max_steps=20, num_replans=3, replan_steps=10)
  model = benchmark_planners.PlanningModel("pnet", "PNet", None, None)
  bounds = np.array([[-20.0, 20.0], [-20.0, 20.0]])
  rows = benchmark_planners.lanes_sweep(
    apply_fn, model, queries, "seen", config, jax.random.PRNGKey(0), bounds
  )
  assert [r["lanes"] for r in rows] == [1, 4, 9]  # At most one lane per query, each once.
  assert all(r["same_decisions"] and r["throughput_qps"] > 0 for r in rows)
  assert all(r["max_point_difference"] < 1e-4 for r in rows)
  # The wall (x in [-3, 3], |y| <= 5) needs replanning: some queries solve it, and
  # every success passed the float64 re-check against the box.
  assert 0 < rows[0]["success_rate"] <= 1 and len({r["success_rate"] for r in rows}) == 1
  written = reporting.write_lanes_results(str(tmp_path), rows)
  table = (tmp_path / "results" / "planner_lanes.md").read_text()
  assert table.count("\n") == 2 + len(rows) and "| seen | 16 |" not in table
  assert any(w.endswith(".png") for w in written)
