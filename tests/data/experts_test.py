"""Tests of the expert planners: exact validity, endpoints, optimality, errors."""

import math

import numpy as np
import pytest

from mpnet_jax import data
from mpnet_jax.core import metrics

ONE_BOX = data.Environment("one_box", -1, [[-20, 20], [-20, 20]], [[0.0, 0.0]], [[5.0, 5.0]])


def _dense_hits(path, centers, sizes, per_segment=2000):
  """Independent reference: dense sampling along each segment, closed boxes."""
  path = np.asarray(path, np.float64)
  t = np.linspace(0, 1, per_segment)[:, None]
  for a, b in zip(path[:-1], path[1:], strict=True):
    pts = a + t * (b - a)
    if np.any(np.all(np.abs(pts[:, None] - centers[None]) <= sizes[None] / 2, axis=-1)):
      return True
  return False


def _assert_valid(env, paths, starts, goals, clearance=0.0):
  sizes = env.box_sizes + 2 * clearance
  for q, path in enumerate(paths):
    assert path is not None, f"query {q} unsolved"
    np.testing.assert_array_equal(path[0], starts[q])
    np.testing.assert_array_equal(path[-1], goals[q])
    assert not bool(np.asarray(metrics.path_in_collision(path, env.box_centers, sizes)))
    assert not bool(
      np.asarray(metrics.path_in_collision(path.astype(np.float32), env.box_centers, sizes))
    )
    assert not _dense_hits(path, env.box_centers, sizes)
    assert np.all(np.abs(path) <= 20)


def _queries(env, num, seed, margin=0.07):
  rng = np.random.default_rng(seed)
  return env.sample_free(rng, num, margin), env.sample_free(rng, num, margin)


def test_visibility_one_box_hand_optimum():
  path = data.VisibilityExpert(ONE_BOX).plan([[-10.0, 0.0]], [[10.0, 0.0]])[0]
  # Around a corner pair: two legs from (+-10, 0) to (+-2.5, 2.5) and the top side.
  optimum = 2 * math.hypot(7.5, 2.5) + 5.0
  length = data.path_cost(path)
  assert optimum <= length <= optimum + 0.01
  assert len(path) == 4
  _assert_valid(ONE_BOX, [path], [[-10.0, 0.0]], [[10.0, 0.0]])


def test_visibility_one_box_with_clearance():
  c = 1.0
  path = data.VisibilityExpert(ONE_BOX, clearance=c).plan([[-10.0, 0.0]], [[10.0, 0.0]])[0]
  optimum = 2 * math.hypot(7.5 - c, 2.5 + c) + 5.0 + 2 * c
  assert optimum <= data.path_cost(path) <= optimum + 0.01
  _assert_valid(ONE_BOX, [path], [[-10.0, 0.0]], [[10.0, 0.0]], clearance=c)


def test_visibility_straight_when_free():
  path = data.VisibilityExpert(ONE_BOX).plan([[-10.0, 5.0]], [[10.0, 5.0]])[0]
  np.testing.assert_array_equal(path, [[-10.0, 5.0], [10.0, 5.0]])


def test_visibility_grazing_edge_is_avoided():
  # The straight line runs along the top face (y = 2.5): closed box, collides.
  path = data.VisibilityExpert(ONE_BOX).plan([[-10.0, 2.5]], [[10.0, 2.5]])[0]
  assert len(path) > 2
  _assert_valid(ONE_BOX, [path], [[-10.0, 2.5]], [[10.0, 2.5]])
  assert data.path_cost(path) <= 20.0 + 0.01


def test_visibility_unreachable_goal_is_none():
  # Four boxes wall in the centre.
  walls = data.Environment(
    "walled",
    -1,
    [[-20, 20], [-20, 20]],
    [[0, 6], [0, -6], [6, 0], [-6, 0]],
    [[14, 2], [14, 2], [2, 14], [2, 14]],
  )
  assert data.VisibilityExpert(walls).plan([[0.0, 0.0]], [[15.0, 15.0]]) == [None]


def test_visibility_simple2d_valid_and_no_longer_than_others():
  env = data.simple2d_environment(0)
  starts, goals = _queries(env, 25, seed=1)
  vis = data.VisibilityExpert(env).plan(starts, goals)
  _assert_valid(env, vis, starts, goals)
  road = data.RoadmapExpert(env, num_nodes=400, seed=0).plan(starts, goals)
  rrt = data.RRTStarExpert(env, max_iterations=300, seed=0).plan(starts[:6], goals[:6])
  # Every query is solved by all three, so every comparison below runs.
  assert len(vis) == len(road) == 25 and len(rrt) == 6
  assert all(p is not None for p in road + rrt)
  blocked = 0
  for q in range(25):
    assert data.path_cost(vis[q]) <= data.path_cost(road[q]) + 1e-2
    # Every path is at least the straight-line distance, and is the straight line when
    # that is free (dense NumPy check).
    straight = np.stack([starts[q], goals[q]])
    assert data.path_cost(vis[q]) >= np.linalg.norm(goals[q] - starts[q]) - 1e-12
    if _dense_hits(straight, env.box_centers, env.box_sizes):
      blocked += 1
      assert len(vis[q]) > 2
    else:
      np.testing.assert_array_equal(vis[q], straight)
  assert 5 <= blocked < 25  # Both kinds of query are exercised.
  for q in range(6):
    assert data.path_cost(vis[q]) <= data.path_cost(rrt[q]) + 1e-2


def test_roadmap_valid_2d_and_3d():
  env = data.simple2d_environment(1)
  starts, goals = _queries(env, 20, seed=2)
  paths = data.RoadmapExpert(env, num_nodes=400, seed=3).plan(starts, goals)
  assert sum(p is None for p in paths) <= 1
  ok = [q for q, p in enumerate(paths) if p is not None]
  _assert_valid(env, [paths[q] for q in ok], starts[ok], goals[ok])
  env3 = data.complex3d_environment(1)
  starts, goals = _queries(env3, 15, seed=4, margin=0.31)
  paths = data.RoadmapExpert(env3, num_nodes=500, seed=5, clearance=0.3).plan(starts, goals)
  ok = [q for q, p in enumerate(paths) if p is not None]
  assert len(ok) >= 12
  _assert_valid(env3, [paths[q] for q in ok], starts[ok], goals[ok], clearance=0.3)


def test_roadmap_is_deterministic_from_seed():
  env = data.simple2d_environment(2)
  starts, goals = _queries(env, 5, seed=6)
  a = data.RoadmapExpert(env, num_nodes=200, seed=9).plan(starts, goals)
  b = data.RoadmapExpert(env, num_nodes=200, seed=9).plan(starts, goals)
  for p, q in zip(a, b, strict=True):
    np.testing.assert_array_equal(p, q)


def test_rrt_star_valid_and_deterministic():
  env = data.simple2d_environment(4)
  starts, goals = _queries(env, 4, seed=7)
  a = data.RRTStarExpert(env, max_iterations=300, seed=1).plan(starts, goals)
  b = data.RRTStarExpert(env, max_iterations=300, seed=1).plan(starts, goals)
  ok = [q for q, p in enumerate(a) if p is not None]
  assert len(ok) >= 3
  _assert_valid(env, [a[q] for q in ok], starts[ok], goals[ok])
  for p, q in zip(a, b, strict=True):
    if p is None:
      assert q is None
    else:
      np.testing.assert_array_equal(p, q)


def test_rrt_star_3d_valid():
  env = data.complex3d_environment(3)
  starts, goals = _queries(env, 2, seed=8)
  paths = data.RRTStarExpert(env, max_iterations=300, seed=2).plan(starts, goals)
  assert len(paths) == 2 and all(p is not None for p in paths)  # Both solved.
  _assert_valid(env, paths, starts, goals)
  for q, path in enumerate(paths):
    assert path.shape[1] == 3 and np.all(np.abs(path) <= 20)
    assert data.path_cost(path) >= np.linalg.norm(goals[q] - starts[q]) - 1e-12


@pytest.mark.parametrize("name", ["visibility", "roadmap", "rrt_star"])
def test_bad_queries_raise(name):
  env = data.simple2d_environment(0)
  options = {"roadmap": {"num_nodes": 50}, "rrt_star": {"max_iterations": 10}}.get(name, {})
  expert = data.make_expert(name, env, options=options)
  free = env.sample_free(0, 1, 0.1)
  with pytest.raises(ValueError, match=r"starts\[0\].*inside an obstacle"):
    expert.plan(env.box_centers[:1], free)
  with pytest.raises(ValueError, match=r"goals\[0\].*outside the bounds"):
    expert.plan(free, [[25.0, 0.0]])
  with pytest.raises(ValueError, match="shape"):
    expert.plan(free, [[1.0, 2.0, 3.0]])


def test_make_expert_errors():
  env3 = data.complex3d_environment(0)
  with pytest.raises(ValueError, match="2D only"):
    data.make_expert("visibility", env3)
  with pytest.raises(ValueError, match="Unknown expert"):
    data.make_expert("astar", env3)
  with pytest.raises(ValueError, match="Unknown options"):
    data.make_expert("roadmap", env3, options={"nodes": 10})
  with pytest.raises(ValueError, match="max_iterations"):
    data.make_expert("rrt_star", env3, options={"max_iterations": 0, "time_limit": 0.0})


def test_shortcut_straightens_free_zigzag():
  zigzag = np.array([[-10.0, -10.0], [-5.0, 5.0], [0.0, -5.0], [5.0, 5.0], [10.0, 10.0]])
  out = data.shortcut_paths([zigzag], np.array([[0.0, 15.0]]), np.array([[1.0, 1.0]]))[0]
  np.testing.assert_array_equal(out, [[-10.0, -10.0], [10.0, 10.0]])


def test_shortcut_never_longer_and_stays_valid():
  detour = np.array([[-10.0, 0.0], [-10.0, 10.0], [10.0, 10.0], [10.0, 0.0]])
  sizes = np.array([[5.0, 5.0]])
  out = data.shortcut_paths([detour], np.zeros((1, 2)), sizes)[0]
  assert data.path_cost(out) < data.path_cost(detour)
  # At least the optimum around the box.
  assert data.path_cost(out) >= 2 * math.hypot(7.5, 2.5) + 5.0
  assert not bool(np.asarray(metrics.path_in_collision(out, np.zeros((1, 2)), sizes)))
