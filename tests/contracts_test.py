"""The names that outside checks call (`../shared/DESIGN.md`, "Contracts") stay reachable."""

import importlib
import inspect

import pytest

CONTRACTS = {
  "mpnet_jax.splines": ("interpolate_spline", "resample_path"),
  "mpnet_jax.rollout": ("rollout",),
  "mpnet_jax.losses": ("path_length", "collision_term"),
  "mpnet_jax.metrics": ("collision_percentage", "collision_rate"),
  "mpnet_jax.meta": ("meta_value_and_grad", "meta_sgd", "msl_weights"),
  "mpnet_jax.planner": ("box_checker", "cloud_checker", "robot_checker", "plan", "plan_hybrid"),
  "mpnet_jax.data": (
    "simple2d_environment",
    "complex3d_environment",
    "read_mpnet_cloud",
    "read_mpnet_path",
    "write_mpnet_path",
    "load_dataset",
  ),
  "mpnet_jax.robots": ("Robot", "body_spheres", "point_robot"),
  "mpnet_jax.worlds": ("World", "box_world", "state_collides", "segment_collides"),
}


@pytest.mark.parametrize("alias", sorted(CONTRACTS))
def test_contract_names_are_reachable_from_the_package(alias):
  package, _, name = alias.rpartition(".")
  module = getattr(importlib.import_module(package), name)  # `from mpnet_jax import splines`
  for attr in CONTRACTS[alias]:
    assert callable(getattr(module, attr)), f"{alias}.{attr}"


def test_contract_signatures():
  from mpnet_jax import meta, planner, robots, rollout, splines, worlds

  def params(fn):
    return list(inspect.signature(fn).parameters)

  assert params(splines.interpolate_spline)[:5] == [
    "train_points",
    "train_values",
    "query_points",
    "order",
    "regularization_weight",
  ]
  assert params(splines.resample_path)[:4] == ["points", "num_points", "mask", "order"]
  assert params(rollout.rollout)[:5] == ["apply_fn", "params", "encoding", "start", "goal"]
  assert {"inner_tx", "num_steps", "order", "msl_weights"} <= set(params(meta.meta_value_and_grad))
  assert params(planner.robot_checker) == ["robot", "world", "resolution"]
  assert params(worlds.segment_collides) == ["robot", "world", "a", "b", "resolution"]
  assert params(worlds.box_world) == ["bounds", "centers", "sizes", "cloud"]
  assert [f.name for f in robots.Robot.__dataclass_fields__.values()][:5] == [
    "lower",
    "upper",
    "fk",
    "radii",
    "self_pairs",
  ]
