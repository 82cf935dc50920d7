"""Tests for mpnet_jax.planners.lanes: a query's Plan does not depend on its batch or lane.

The policy is a real PNet (flax MLP with dropout, so every call draws from the
query's own key) steering toward the goal, in random box worlds: its plans
march, contract, replan, splice and fail, so every phase of the state machine
runs in the pool.
"""

import functools
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax import planners
from mpnet_jax.core import models
from mpnet_jax.planners import lanes

OPTS = dict(max_steps=24, num_replans=4, replan_steps=12, replan_segments=2)


@functools.cache
def _policy():
  pnet = models.PNet(out_dim=2, hidden=(32, 32), num_dropout_layers=1, dropout_rate=0.3)
  params = pnet.init(jax.random.PRNGKey(0), jnp.zeros(8))["params"]

  def apply_fn(params, x, key=None):
    cur, tgt = x[-4:-2], x[-2:]
    if key is None:
      h = pnet.apply({"params": params}, x)
    else:
      h = pnet.apply({"params": params}, x, deterministic=False, rngs={"dropout": key})
    d = tgt - cur + 8.0 * h
    return cur + 3.0 * d / jnp.maximum(jnp.linalg.norm(d), 1e-6)

  return apply_fn, params


def _queries(num: int, seed: int = 0):
  """`num` free queries, 10 per random world of 8 boxes in [-20, 20]^2."""
  rng = np.random.default_rng(seed)
  centers, sizes, starts, goals = [], [], [], []
  while len(starts) < num:
    c, s = rng.uniform(-15, 15, (8, 2)), rng.uniform(2, 8, (8, 2))
    for _ in range(10):
      while True:
        p = rng.uniform(-19, 19, (2, 2))
        if not np.any(np.all(np.abs(p[:, None] - c[None]) <= s[None] / 2, -1)):
          break
      centers.append(c), sizes.append(s), starts.append(p[0]), goals.append(p[1])
  f32 = lambda x: jnp.asarray(np.stack(x[:num]), jnp.float32)
  bounds = jnp.asarray(np.tile([[-20.0, 20.0]], (num, 2, 1)), jnp.float32)
  encodings = jnp.asarray(rng.normal(size=(num, 4)), jnp.float32)
  keys = jax.random.split(jax.random.PRNGKey(seed + 1), num)
  return encodings, f32(starts), f32(goals), (f32(centers), f32(sizes), bounds), keys


def _rows(tree, sl):
  return jax.tree_util.tree_map(lambda x: x[sl], tree)


def _assert_plans_equal(a: planners.Plan, b: planners.Plan, what: str) -> None:
  """Every decision equal; the waypoints equal to float32 rounding.

  XLA:CPU's matmul rounds a row differently depending on how many rows it
  multiplies at once (one lane, a batch, a pool), so the network's outputs
  may differ in their last bits between batch sizes: the points agree to
  about 1e-6 of the workspace, and every decision they lead to is the same.
  """
  for field in planners.Plan._fields:
    x, y = np.asarray(getattr(a, field)), np.asarray(getattr(b, field))
    if field == "points":
      np.testing.assert_allclose(x, y, rtol=0, atol=1e-4, err_msg=f"{what}: {field}")
    else:
      np.testing.assert_array_equal(x, y, err_msg=f"{what}: {field}")


def test_a_query_plans_the_same_alone_in_a_batch_of_7_and_in_a_pool_of_200_on_16_lanes():
  apply_fn, params = _policy()
  encodings, starts, goals, geometry, keys = _queries(200)
  pool = jax.device_get(
    planners.batched_planner(apply_fn, lanes=16, **OPTS)(
      params, encodings, starts, goals, geometry, keys
    )
  )
  # Every phase ran: first plans, replanning rounds (some queries use all of them), failures.
  replans = np.asarray(pool.num_replans)
  assert 0.5 < pool.success.mean() < 1.0, pool.success.mean()
  assert (replans > 0).sum() >= 10 and (replans == OPTS["num_replans"]).any()
  # The collision checks (compared with every other field below): the start and goal at
  # least; each call's check, the first march's and a flag or more; each replanning
  # round a march's first check and a flag or more.
  calls, states = np.asarray(pool.num_calls), np.asarray(pool.num_state_checks)
  motions = np.asarray(pool.num_motion_checks)
  assert np.all(states >= 2) and np.all(motions >= calls + 2 + 2 * replans)
  assert np.any(states > 2) and len(np.unique(motions)) > 20
  batch = jax.device_get(
    planners.batched_planner(apply_fn, **OPTS)(
      params, *_rows((encodings, starts, goals, geometry, keys), slice(0, 7))
    )
  )
  _assert_plans_equal(batch, _rows(pool, slice(0, 7)), "batch of 7 vs pool")
  chk = jax.jit(
    lambda e, s, g, c, z, b, k: planners.plan(
      apply_fn, params, e, s, g, segment_collides=planners.box_checker(c, z), bounds=b, rng=k,
      **OPTS,
    )
  )  # fmt: skip
  # Alone: the 7 queries of the batch, and the pool's replanned queries up to 12.
  replanned = [int(i) for i in np.flatnonzero(replans > 0) if i >= 7][:5]
  for i in list(range(7)) + replanned:
    alone = chk(encodings[i], starts[i], goals[i], *_rows(geometry, i), keys[i])
    _assert_plans_equal(alone, _rows(pool, i), f"query {i} alone vs pool")


def test_lane_count_changes_nothing_and_grouped_parameters_match_per_query_ones():
  apply_fn, params = _policy()
  encodings, starts, goals, geometry, keys = _queries(12, seed=3)
  args = (encodings, starts, goals, geometry, keys)
  # Two "environments" of six queries, each with its own (scaled) parameters.
  scale = jnp.array([1.0, 0.5])
  per_env = jax.tree_util.tree_map(lambda x: x[None] * scale.reshape(2, *[1] * x.ndim), params)
  per_query = jax.tree_util.tree_map(lambda x: jnp.repeat(x, 6, axis=0), per_env)
  reference = None
  for lanes_ in (1, 5):
    out = planners.batched_planner(apply_fn, params_axis=0, lanes=lanes_, **OPTS)(per_query, *args)
    reference = out if reference is None else reference
    _assert_plans_equal(out, reference, f"{lanes_} lanes")
  blocks = jax.tree_util.tree_map(lambda x: x.reshape(2, 6, *x.shape[1:]), args)
  grouped = planners.batched_planner(apply_fn, params_axis="env", lanes=4, **OPTS)(per_env, *blocks)
  _assert_plans_equal(
    jax.tree_util.tree_map(lambda x: x.reshape(12, *x.shape[2:]), grouped), reference, "grouped"
  )
  # The two parameter sets plan differently, so the grouping is not vacuous.
  shared = planners.batched_planner(apply_fn, lanes=4, **OPTS)(params, *args)
  assert not np.array_equal(np.asarray(shared.points[6:]), np.asarray(reference.points[6:]))
  _assert_plans_equal(_rows(shared, slice(0, 6)), _rows(reference, slice(0, 6)), "shared, env 0")


def test_march_and_contraction_steps_match_their_whole_loops():
  apply_fn, params = _policy()
  chk = planners.box_checker(np.array([[0.0, 0.0]]), np.array([[6.0, 6.0]]))
  free = lanes.free_fn(chk, np.inf)
  policy = lambda cur, tgt, key: apply_fn(params, jnp.concatenate([jnp.zeros(4), cur, tgt]), key)
  a, b = jnp.array([-8.0, 0.5]), jnp.array([8.0, -0.5])
  points, count, connected, calls = lanes.march(policy, free, a, b, jax.random.PRNGKey(2), 30)
  assert bool(connected) and 2 < int(count) <= 32 and int(calls) == int(count) - 2
  # By hand, one step at a time (eagerly), with a larger buffer: the same march.
  m = lanes.march_init(a, b, jax.random.PRNGKey(2), 30, True, free, 40)
  steps = 0
  while bool(lanes.march_active(m)):
    m = lanes.march_step(m, policy, free)
    steps += 1
  pts2, count2, _ = lanes.march_points(m)
  assert steps == int(calls) and int(count2) == int(count)
  # Op by op here, fused in the compiled loop: equal to float32 rounding.
  np.testing.assert_allclose(
    np.asarray(pts2[: int(count)]), np.asarray(points[: int(count)]), atol=1e-5
  )
  # A step past the end changes nothing.
  same = lanes.march_step(m, policy, free)
  for x, y in zip(jax.tree_util.tree_leaves(same), jax.tree_util.tree_leaves(m), strict=True):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  out, n = lanes.contract(points, count, free, b)
  assert 2 <= int(n) < int(count)
  for k in range(int(n) - 1):  # Every kept segment is free; the path still runs a -> b.
    assert bool(free(out[k], out[k + 1]))
  np.testing.assert_array_equal(np.asarray(out[0]), np.asarray(a))
  np.testing.assert_array_equal(np.asarray(out[int(n) - 1]), np.asarray(b))


@pytest.mark.parametrize("value", [-3, 2.5, True])
def test_bad_lane_counts_are_refused(value):
  apply_fn, _ = _policy()
  with pytest.raises(ValueError, match="lanes"):
    planners.batched_planner(apply_fn, lanes=value, **OPTS)


def test_unknown_planner_options_are_refused():
  apply_fn, _ = _policy()
  with pytest.raises(TypeError, match="max_step"):
    planners.batched_planner(apply_fn, max_step=3)


def test_default_lanes_are_one_on_cpu_and_zero_means_the_default():
  assert planners.default_lanes("cpu") == 1 and planners.default_lanes("gpu") == 64
  apply_fn, params = _policy()
  # 7 queries: `fn` is then the program of the batch of 7 of
  # `test_a_query_plans_the_same_alone_in_a_batch_of_7_and_in_a_pool_of_200_on_16_lanes` (the
  # session's compilation cache holds it), which one lane is (`lanes=None`), and which
  # `lanes=0` must give.
  encodings, starts, goals, geometry, keys = _queries(7, seed=5)
  fn = planners.batched_planner(apply_fn, lanes=0, **OPTS)
  steps = lambda lanes_: lanes.plan_pool(
    planners.neural._policy(apply_fn, True, params),
    lambda g: (planners.box_checker(*g[:2]), g[2]),
    (None, encodings, starts, goals, geometry, keys),
    num_queries=7,
    lanes=lanes_,
    opts=planners.neural._options(**OPTS),
    return_steps=True,
  )
  # One lane works through the queries one after another: more steps than three lanes.
  (one, n1), (three, n3) = steps(1), steps(3)
  assert int(n1) > int(n3)
  _assert_plans_equal(one, three, "1 vs 3 lanes")
  _assert_plans_equal(fn(params, encodings, starts, goals, geometry, keys), one, "lanes=0")


def test_a_planner_with_a_capacity_plans_every_batch_up_to_it_with_one_program():
  base, params = _policy()
  traces = []

  def apply_fn(params, x, key=None):
    traces.append(1)  # Runs when a program is traced, never when it runs.
    return base(params, x, key)

  encodings, starts, goals, geometry, keys = _queries(12, seed=5)
  args = (encodings, starts, goals, geometry, keys)
  exact = planners.batched_planner(base, lanes=2, **OPTS)(params, *args)
  padded = planners.batched_planner(apply_fn, lanes=2, capacity=16, **OPTS)
  assert padded.capacity == 16
  _assert_plans_equal(padded(params, *args), exact, "capacity 16 vs exact, 12 queries")
  first = len(traces)
  _assert_plans_equal(padded(params, *_rows(args, slice(0, 7))), _rows(exact, slice(0, 7)), "7")
  compiled = padded.compile(params, *_rows(args, slice(0, 3)))
  _assert_plans_equal(compiled(params, *_rows(args, slice(2, 5))), _rows(exact, slice(2, 5)), "AOT")
  assert len(traces) == first  # Batches of 12, 7 and 3: one traced program.
  # Per-query and per-environment parameters are padded too.
  per_query = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 12), params)
  own = planners.batched_planner(base, params_axis=0, lanes=2, capacity=16, **OPTS)
  _assert_plans_equal(own(per_query, *args), exact, "per-query parameters")
  blocks = jax.tree_util.tree_map(lambda x: x.reshape(3, 4, *x.shape[1:]), args)
  per_env = jax.tree_util.tree_map(lambda x: x[:3], per_query)
  grouped = planners.batched_planner(base, params_axis="env", lanes=2, capacity=16, **OPTS)
  out = jax.tree_util.tree_map(lambda x: x.reshape(12, *x.shape[2:]), grouped(per_env, *blocks))
  _assert_plans_equal(out, exact, "per-environment parameters")
  with pytest.raises(ValueError, match="a planner of capacity 8 takes 1 to 8"):
    planners.batched_planner(base, capacity=8, **OPTS)(params, *args)
  for bad in (-1, 2.5, True):
    with pytest.raises(ValueError, match="capacity"):
      planners.batched_planner(base, capacity=bad, **OPTS)


_TWO_DEVICES = textwrap.dedent(
  """
  import jax, numpy as np
  from mpnet_jax import planners
  from tests.planners import lanes_test as t
  assert len(jax.devices()) == 2
  apply_fn, params = t._policy()
  args = t._queries(25, seed=7)  # 25: the second device's pool is filled with a repeat
  one = planners.batched_planner(apply_fn, lanes=2, **t.OPTS)(params, *args)
  two = planners.batched_planner(apply_fn, lanes=2, num_devices=2, **t.OPTS)(params, *args)
  assert len(two.points.sharding.device_set) == 2
  t._assert_plans_equal(jax.device_get(two), jax.device_get(one), "2 devices vs 1")
  assert 0 < float(np.mean(one.success)) < 1
  # With a capacity (31: rounded up to 32, 16 a device) the second pool holds 9 real queries.
  padded = planners.batched_planner(apply_fn, lanes=2, num_devices=2, capacity=31, **t.OPTS)
  assert padded.capacity == 32
  t._assert_plans_equal(jax.device_get(padded(params, *args)), jax.device_get(one), "capacity")
  print("two devices ok")
  """
)


def test_a_pool_split_over_two_devices_plans_as_one_device():
  root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
  env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
  env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
  proc = subprocess.run(
    [sys.executable, "-c", _TWO_DEVICES], cwd=root, env=env, capture_output=True, text=True,
    timeout=600,
  )  # fmt: skip
  assert proc.returncode == 0, proc.stderr[-4000:]
  assert "two devices ok" in proc.stdout
