"""The planners: MPNet's neural planner (pure, jittable), its host-side hybrid, and OMPL's planners.

- `neural`: `plan`, `plan_queries`, `batched_planner`, `robot_planner` (joint space,
  one world per query) and the segment checkers
  (`robot_checker`, `box_checker`, `cloud_checker`); pure and jittable.
- `lanes`: the planner's state machine, whose one `lax.while_loop` runs a pool of
  queries on a fixed number of lanes (`plan` is its one-lane case).
- `hybrid`: `plan_hybrid`, host side: `plan`, then OMPL on every segment left
  unconnected, then the float64 re-check.
- `classical`: OMPL's RRT-Connect, RRT*, Informed-RRT* and BIT* (host side).

`mpnet_jax.planner` is this package: its names are those of `neural` and
`hybrid`. OMPL itself is imported on first use only.
"""

from mpnet_jax.planners.hybrid import plan_hybrid
from mpnet_jax.planners.neural import (
  CHECKERS,
  Plan,
  batched_planner,
  box_checker,
  cloud_checker,
  default_lanes,
  plan,
  plan_queries,
  robot_checker,
  robot_planner,
)

__all__ = (
  "CHECKERS",
  "Plan",
  "batched_planner",
  "box_checker",
  "cloud_checker",
  "default_lanes",
  "plan",
  "plan_hybrid",
  "plan_queries",
  "robot_checker",
  "robot_planner",
)
