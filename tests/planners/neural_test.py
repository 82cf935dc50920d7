"""Tests for mpnet_jax.planners.neural with policies whose behaviour is known.

Every reported success is re-checked independently: by the float64 slab test
of `mpnet_jax.planners.classical` and by dense sampling of each segment against the
boxes in NumPy.
"""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax import planners
from mpnet_jax.planners import classical, lanes

BOUNDS_2D = np.array([[-20.0, 20.0], [-20.0, 20.0]])
BOX_C = np.array([[0.0, 0.0]])
BOX_S = np.array([[4.0, 4.0]])  # [-2, 2]^2


def greedy_nd(step: float, dim: int, noise: float = 0.0):
  """Greedy in `dim` dimensions; with a key, adds Gaussian noise (dropout-like randomness)."""

  def apply_fn(params, x, key=None):
    del params
    cur, tgt = x[-2 * dim : -dim], x[-dim:]
    delta = tgt - cur
    dist = jnp.linalg.norm(delta)
    nxt = cur + delta / jnp.maximum(dist, 1e-9) * jnp.minimum(step, dist)
    if key is not None and noise:
      nxt = nxt + noise * jax.random.normal(key, nxt.shape)
    return nxt

  return apply_fn


def greedy(step: float):
  """Steps `step` straight toward the target in 2D (deterministic)."""
  return greedy_nd(step, 2)


def detour(step: float):
  """Around the box [-2, 2]^2: while below y = 3 and blocked, head for (+-3, 3)."""
  blocked = planners.box_checker(BOX_C, BOX_S)

  def apply_fn(params, x, key=None):
    del params, key
    cur, tgt = x[-4:-2], x[-2:]
    via = jnp.array([jnp.sign(cur[0]) * 3.0, 3.0])
    aim = jnp.where(blocked(cur, tgt) & (cur[1] < 3.0 - 1e-6), via, tgt)
    delta = aim - cur
    dist = jnp.linalg.norm(delta)
    return cur + delta / jnp.maximum(dist, 1e-9) * jnp.minimum(step, dist)

  return apply_fn


def dense_hits(path: np.ndarray, centers: np.ndarray, sizes: np.ndarray, n: int = 2000) -> bool:
  """Brute force: n samples per segment, inside any closed box."""
  t = np.linspace(0.0, 1.0, n)[:, None]
  for a, b in zip(path[:-1], path[1:], strict=True):
    pts = a + t * (b - a)
    inside = np.all(np.abs(pts[:, None] - centers[None]) <= sizes[None] / 2, axis=-1)
    if inside.any():
      return True
  return False


def real(p: planners.Plan) -> np.ndarray:
  p = jax.device_get(p)
  return np.asarray(p.points)[np.asarray(p.mask)]


def assert_valid_success(p, start, goal, centers, sizes, bounds=None):
  """A success's path: exact ends, no segment in a closed box (float64 slab test and dense
  NumPy samples), every state within `bounds` (so every segment is: boxes are convex)."""
  path = np.asarray(real(p), np.float64)
  assert len(path) >= 2 and np.all(np.isfinite(path))
  np.testing.assert_array_equal(path[0], np.asarray(start, path.dtype))
  np.testing.assert_array_equal(path[-1], np.asarray(goal, path.dtype))
  assert not classical.segments_hit(path[:-1], path[1:], centers, sizes).any()
  assert not dense_hits(path, np.asarray(centers, np.float64), np.asarray(sizes, np.float64))
  if bounds is not None:
    bounds = np.asarray(bounds, np.float64)
    assert np.all((path >= bounds[:, 0]) & (path <= bounds[:, 1])), path


def steer(params, x, key=None):
  """`greedy` and `detour` in one policy whose behaviour is its (traced) parameters.

  `params = policy(...)`: steps `step` toward the target or, with `via`, around the box as
  `detour` does; with a key, adds `noise` times Gaussian noise (as `greedy_nd`); with `nan`,
  returns NaN. One function, so the plans of every test with the same options are one
  compiled program (`plan_2d`): the planner's compilation is what these tests spend.
  """
  cur, tgt = x[-4:-2], x[-2:]
  via = jnp.array([jnp.sign(cur[0]) * 3.0, 3.0])
  blocked = planners.box_checker(BOX_C, BOX_S)(cur, tgt) & (cur[1] < 3.0 - 1e-6)
  delta = jnp.where(params["via"] & blocked, via, tgt) - cur
  dist = jnp.linalg.norm(delta)
  nxt = cur + delta / jnp.maximum(dist, 1e-9) * jnp.minimum(params["step"], dist)
  if key is not None:  # Zero noise adds zeros: `greedy_nd`'s noise-free step.
    nxt = nxt + params["noise"] * jax.random.normal(key, nxt.shape)
  return jnp.where(params["nan"], jnp.nan, nxt)


def policy(step: float = 1.0, *, noise: float = 0.0, via: bool = False, nan: bool = False):
  """`steer`'s parameters: `policy(s)` is `greedy(s)`, `policy(s, via=True)` `detour(s)`."""
  return dict(step=np.float32(step), noise=np.float32(noise), via=np.bool_(via), nan=np.bool_(nan))


@functools.cache
def _plan_2d_program(stochastic: bool, bounded: bool, options: tuple):
  def run(params, start, goal, key, bounds):
    return planners.plan(
      steer,
      params,
      jnp.zeros(3),
      start,
      goal,
      segment_collides=planners.box_checker(BOX_C, BOX_S),
      rng=key if stochastic else None,
      bounds=bounds if bounded else None,
      **dict(options),
    )

  return jax.jit(run)


def plan_2d(params, start, goal, *, rng=None, bounds=None, **options):
  """`planner.plan` of `steer` with `params` in the one-box world, deterministic unless `rng`
  is given; jitted, one program per set of options (`test_jit_equals_eager`: the same plans)."""
  run = _plan_2d_program(rng is not None, bounds is not None, tuple(sorted(options.items())))
  return run(
    params,
    jnp.asarray(start, jnp.float32),
    jnp.asarray(goal, jnp.float32),
    jax.random.PRNGKey(0) if rng is None else rng,
    None if bounds is None else jnp.asarray(bounds, jnp.float32),
  )


def test_greedy_policy_in_free_space_gives_two_waypoints():
  # (3 rounds, unused here: `test_blocked_policy_fails_without_hybrid_and_succeeds_with_it`'s
  # program. The default budgets are the batched tests' and the hybrid planners'.)
  p = plan_2d(policy(1.0), [-5.0, 3.0], [5.0, 3.0], num_replans=3)
  chex.assert_shape(p.points, (82, 2))
  chex.assert_shape(p.mask, (82,))
  assert bool(p.success)
  np.testing.assert_array_equal(real(p), [[-5.0, 3.0], [5.0, 3.0]])
  assert int(p.num_calls) == 0  # The ends see each other before any call.
  assert int(p.num_replans) == 0


def test_lsc_contracts_a_far_marched_line_to_two_points():
  # Without an obstacle in between but with a short reach, the march must take
  # steps; LSC then keeps only the states the reach allows.
  p = plan_2d(policy(1.0), [-5.0, 5.0], [5.0, 5.0], goal_tolerance=4.5)
  path = real(p)
  assert bool(p.success)
  # Greedy from both ends: A at -4, -3, -2 and B at 4, 3, 2 (6 calls); they
  # connect when at most 4.5 apart; LSC then jumps as far as 4.5 allows:
  # -5 -> -2 -> 2 -> 5.
  steps = np.linalg.norm(np.diff(path, axis=0), axis=-1)
  assert np.all(steps <= 4.5 + 1e-5)
  np.testing.assert_allclose(path[:, 0], [-5.0, -2.0, 2.0, 5.0], atol=1e-6)
  assert int(p.num_calls) == 6


def test_march_then_lsc_of_a_greedy_policy_in_free_space_is_two_points():
  # The march is forced to take steps (a reach of 1.5); LSC with MPNet's
  # unlimited steering then contracts the marched line to its two ends.
  fn = greedy(1.0)
  policy = lambda cur, tgt, key: fn(None, jnp.concatenate([jnp.zeros(3), cur, tgt]))
  chk = planners.box_checker(BOX_C, BOX_S)
  a, b = jnp.array([-5.0, 5.0]), jnp.array([5.0, 5.0])
  points, count, connected, calls = lanes.march(
    policy, lanes.free_fn(chk, 1.5), a, b, jax.random.PRNGKey(0), 80
  )
  # The gap of 10 shrinks by 1 a call: free (at most 1.5) after 9 calls, 11 states.
  assert bool(connected) and int(calls) == 9 and int(count) == 11
  pts, n = lanes.contract(points, count, lanes.free_fn(chk, np.inf), b)
  assert int(n) == 2
  np.testing.assert_array_equal(np.asarray(pts[:2]), [[-5.0, 5.0], [5.0, 5.0]])


def test_detour_policy_is_connected_by_the_bidirectional_march():
  start, goal = jnp.array([-5.0, 0.0]), jnp.array([5.0, 0.0])
  p = plan_2d(policy(1.0, via=True), start, goal, num_replans=3)  # (The program above.)
  assert bool(p.success)
  assert int(p.num_replans) == 0
  assert_valid_success(p, start, goal, BOX_C, BOX_S)
  path = real(p)
  assert np.max(path[:, 1]) >= 2.0  # It went over the box.
  assert 3 <= len(path) <= 5
  assert bool(np.all(np.asarray(p.free)[: len(path) - 1]))


def test_blocked_policy_fails_without_hybrid_and_succeeds_with_it():
  start, goal = jnp.array([-5.0, 0.0]), jnp.array([5.0, 0.0])
  p = plan_2d(policy(1.0), start, goal, num_replans=3)
  assert not bool(p.success)
  assert int(p.num_replans) == 3
  assert int(p.num_calls) == 80 + 3 * 50
  path = real(p)
  # The segment left in collision is flagged.
  assert not np.asarray(p.free)[: len(path) - 1].all()
  pytest.importorskip("ompl")
  h = planners.plan_hybrid(
    greedy(1.0),
    None,
    jnp.zeros(3),
    start,
    goal,
    box_centers=BOX_C,
    box_sizes=BOX_S,
    bounds=BOUNDS_2D,
    rng=None,
    num_replans=3,
  )
  assert bool(h.success)
  assert int(h.num_fallbacks) >= 1
  assert_valid_success(h, start, goal, BOX_C, BOX_S)


def test_nan_policy_never_succeeds():
  # (3 rounds: `test_blocked_policy_fails_without_hybrid_and_succeeds_with_it`'s program.)
  p = plan_2d(policy(nan=True), [-5.0, 0.0], [5.0, 0.0], num_replans=3)
  assert not bool(p.success)
  assert np.all(np.isfinite(real(p)))  # No NaN state is ever kept.


def test_start_inside_obstacle_returns_failure():
  # (3 rounds: `test_jit_equals_eager`'s program.)
  p = plan_2d(policy(1.0), [0.5, 0.5], [5.0, 5.0], rng=jax.random.PRNGKey(0), num_replans=3)
  assert not bool(p.success)
  assert int(p.num_replans) == 0  # No replanning when an end is in collision.


@pytest.mark.parametrize(
  "kwargs, match",
  [
    (dict(start=jnp.array([jnp.nan, 0.0])), "start"),
    (dict(goal=jnp.zeros(3)), "same"),
    (dict(encoding=jnp.zeros((2, 3))), "encoding"),
    (dict(max_steps=0), "max_steps"),
    (dict(max_waypoints=10), "max_waypoints"),
    (dict(goal_tolerance=0.0), "goal_tolerance"),
  ],
)
def test_bad_input_raises_value_error(kwargs, match):
  args = dict(encoding=jnp.zeros(3), start=jnp.array([-5.0, 0.0]), goal=jnp.array([5.0, 0.0]))
  opts = {k: v for k, v in kwargs.items() if k not in args}
  args.update({k: v for k, v in kwargs.items() if k in args})
  with pytest.raises(ValueError, match=match):
    planners.plan(
      greedy(1.0),
      None,
      args["encoding"],
      args["start"],
      args["goal"],
      segment_collides=planners.box_checker(BOX_C, BOX_S),
      rng=None,
      **opts,
    )


def _random_world(rng, dim, num_boxes):
  centers = rng.uniform(-10, 10, (num_boxes, dim))
  sizes = rng.uniform(2, 6, (num_boxes, dim))
  return centers, sizes


def _free_queries(rng, centers, sizes, n, dim):
  out = []
  while len(out) < n:
    q = rng.uniform(-15, 15, (2, dim))
    if not classical.points_hit(q, centers, sizes).any():
      out.append(q)
  q = np.stack(out)
  return q[:, 0], q[:, 1]


@pytest.mark.parametrize("dim", [2, 3])
def test_vmap_equals_per_query_plans_and_every_success_is_exact(dim):
  rng = np.random.default_rng(dim)
  centers, sizes = _random_world(rng, dim, 6 if dim == 2 else 8)
  starts, goals = _free_queries(rng, centers, sizes, 12, dim)
  fn = greedy_nd(1.5, dim, noise=0.7)
  opts = dict(max_steps=30, num_replans=4, replan_steps=20)
  key = jax.random.PRNGKey(3)
  batched = planners.plan_queries(
    fn,
    None,
    np.zeros((12, 4)),
    starts,
    goals,
    box_centers=centers,
    box_sizes=sizes,
    rng=key,
    **opts,
  )
  keys = jax.random.split(key, 12)
  chk = planners.box_checker(centers.astype(np.float32), sizes.astype(np.float32))
  one = jax.jit(
    lambda s, g, k: planners.plan(fn, None, jnp.zeros(4), s, g, segment_collides=chk, rng=k, **opts)
  )
  successes = 0
  for q in range(12):
    p = one(jnp.asarray(starts[q], jnp.float32), jnp.asarray(goals[q], jnp.float32), keys[q])
    for field in planners.Plan._fields:
      np.testing.assert_allclose(
        np.asarray(getattr(batched, field)[q]), np.asarray(getattr(p, field)), atol=1e-5
      )
    if bool(p.success):
      successes += 1
      assert_valid_success(
        p, starts[q].astype(np.float32), goals[q].astype(np.float32), centers, sizes
      )
  assert successes >= 6  # The noisy greedy policy with replanning solves most of these.
  pytest.importorskip("ompl")
  bounds = np.tile([-20.0, 20.0], (dim, 1))
  for q in range(12):
    row = jax.tree_util.tree_map(lambda x, q=q: np.asarray(x)[q], batched)
    h = planners.plan_hybrid(
      fn,
      None,
      None,
      starts[q],
      goals[q],
      box_centers=centers,
      box_sizes=sizes,
      bounds=bounds,
      rng=None,
      neural=row,
    )
    assert bool(h.success), q  # Free start and goal: hybrid planning always succeeds.
    assert_valid_success(h, starts[q], goals[q], centers, sizes)
    # The neural plan's checks, then its own in float64: the n - 2 interior states, the
    # segments between the states kept and the two ends; after a fallback also OMPL's,
    # LSC's and the spliced path's segments.
    path = real(row)
    n, kept = len(path), 2 + int(np.sum(~classical.points_hit(path[1:-1], centers, sizes, bounds)))
    states = int(h.num_state_checks) - int(row.num_state_checks)
    motions = int(h.num_motion_checks) - int(row.num_motion_checks)
    if bool(row.success):  # Nothing to repair: the neural path is kept as it is.
      assert int(h.num_fallbacks) == 0
      np.testing.assert_allclose(real(h), real(row), atol=1e-5)
      assert kept == n and (states, motions) == (n, n - 1), q
    else:
      assert int(h.num_fallbacks) >= 1
      assert states >= n and motions >= kept, q


def test_replanning_with_dropout_keys_repairs_a_noisy_policy():
  # Deterministic noise-free greedy is blocked by the box; with keys the noise
  # gives each replanning round new states, and some round finds a way around.
  start, goal = jnp.array([-5.0, 0.0]), jnp.array([5.0, 0.0])
  # (3 rounds: `test_jit_equals_eager`'s program.)
  p = plan_2d(policy(1.0, noise=1.5), start, goal, rng=jax.random.PRNGKey(0), num_replans=3)
  assert bool(p.success)
  assert_valid_success(p, start, goal, BOX_C, BOX_S)


def test_splice_overflow_keeps_the_path_valid():
  # A tiny buffer: replanning marches cannot all fit; the path must stay a
  # valid start-to-goal sequence with the overflowing segments unconnected.
  p = plan_2d(
    policy(0.5, noise=1.0),
    [-5.0, 0.0],
    [5.0, 0.0],
    rng=jax.random.PRNGKey(1),
    max_steps=6,
    max_waypoints=8,
    replan_steps=20,
    num_replans=3,
  )
  path = real(p)
  np.testing.assert_array_equal(path[0], [-5.0, 0.0])
  np.testing.assert_array_equal(path[-1], [5.0, 0.0])
  assert len(path) <= 8
  flags = np.asarray(p.free)[: len(path) - 1]
  hits = classical.segments_hit(path[:-1], path[1:], BOX_C, BOX_S)
  np.testing.assert_array_equal(flags, ~hits)
  assert bool(p.success) == (not hits.any())


def test_cloud_checker_matches_brute_force_sampling():
  rng = np.random.default_rng(0)
  cloud = rng.uniform(-3, 3, (200, 2)).astype(np.float32)
  radius = 0.3
  chk = jax.jit(planners.cloud_checker(cloud, radius))
  t = np.linspace(0, 1, 20001)
  for _ in range(200):
    a, b = rng.uniform(-5, 5, (2, 2)).astype(np.float32)
    # The distance of 20001 equidistant samples of the segment to the cloud. A cloud
    # point's squared distance to a + t (b - a) is convex in t: its nearest sample is one
    # of the two around its projection, so those give every sample's minimum.
    d = (b - a).astype(np.float64)
    proj = np.clip((cloud - a) @ d / (d @ d), 0.0, 1.0)
    i = np.minimum(np.floor(proj * (len(t) - 1)).astype(int), len(t) - 2)
    pts = a + t[np.stack([i, i + 1])][..., None] * (b - a)  # [2, M, 2]
    dist = np.sqrt(((pts - cloud[None]) ** 2).sum(-1)).min()
    if abs(dist - radius) < 1e-3:
      continue  # Too close to call with sampling.
    assert bool(chk(a, b)) == (dist <= radius)
  # A zero-length segment is a point test.
  assert bool(chk(cloud[0], cloud[0]))


def test_box_checker_matches_classical_float64_slab():
  rng = np.random.default_rng(1)
  centers, sizes = _random_world(rng, 3, 5)
  chk = jax.jit(planners.box_checker(centers, sizes))
  a = rng.uniform(-15, 15, (300, 3))
  b = rng.uniform(-15, 15, (300, 3))
  got = np.array([bool(chk(x, y)) for x, y in zip(a, b, strict=True)])
  np.testing.assert_array_equal(got, classical.segments_hit(a, b, centers, sizes))
  assert 0 < got.sum() < 300


def test_contract_matches_the_pure_planners_lsc():
  # A path that zig-zags below a box: LSC in float64 and the planner agree.
  path = np.array([[-5.0, 0.0], [-4.0, -3.0], [-1.0, -3.0], [1.0, -3.0], [4.0, -3.0], [5.0, 0.0]])
  out = classical.contract(path, BOX_C, BOX_S)
  # From (-5, 0) the line to (1, -3) crosses x = -2 at y = -1.5 (inside the
  # box), the one to (-1, -3) at y = -2.25 (below it); from (-1, -3) the line to
  # the goal crosses x = 2 at y = -1.5, the one to (4, -3) stays at y = -3.
  np.testing.assert_array_equal(out, [[-5.0, 0.0], [-1.0, -3.0], [4.0, -3.0], [5.0, 0.0]])
  w = 8
  pts = jnp.asarray(np.concatenate([path, np.repeat(path[-1:], w - len(path), 0)]), jnp.float32)
  free = lanes.free_fn(planners.box_checker(BOX_C, BOX_S), np.inf)
  got, m = lanes.contract(pts, jnp.int32(len(path)), free, pts[-1])
  np.testing.assert_allclose(np.asarray(got[: int(m)]), out)


def test_env_grouped_batching_equals_per_query_parameters():
  # A noisy detour policy whose step size is its parameter; two environments of three
  # queries, each across the box, so that every plan calls the policy.
  blocked = planners.box_checker(BOX_C, BOX_S)

  def fn(step, x, key=None):
    cur, tgt = x[-4:-2], x[-2:]
    via = jnp.array([jnp.sign(cur[0]) * 3.0, 3.0])
    delta = jnp.where(blocked(cur, tgt) & (cur[1] < 3.0 - 1e-6), via, tgt) - cur
    dist = jnp.linalg.norm(delta)
    nxt = cur + delta / jnp.maximum(dist, 1e-9) * jnp.minimum(step, dist)
    return nxt if key is None else nxt + 0.3 * jax.random.normal(key, (2,))

  starts = np.array([[-5, 0.5], [-5, -1.0], [-4, 1.5], [-5, 0.0], [-4.5, -0.5], [-5, 1.0]])
  goals = starts * [-1, 1]
  steps = jnp.array([0.7, 1.3])
  env_pos = np.array([0, 0, 0, 1, 1, 1])
  keys = jax.random.split(jax.random.PRNGKey(2), 6)
  geometry = tuple(jnp.asarray(np.broadcast_to(b, (6, 1, 2)), jnp.float32) for b in (BOX_C, BOX_S))
  enc = jnp.zeros((6, 3))
  s32, g32 = jnp.asarray(starts, jnp.float32), jnp.asarray(goals, jnp.float32)
  opts = dict(max_steps=20, num_replans=3, replan_steps=10)
  per_query = planners.batched_planner(fn, params_axis=0, **opts)(
    steps[env_pos], enc, s32, g32, geometry, keys
  )
  blocks = lambda tree: jax.tree_util.tree_map(lambda x: x.reshape(2, 3, *x.shape[1:]), tree)
  grouped = planners.batched_planner(fn, params_axis="env", **opts)(
    steps, *blocks((enc, s32, g32)), blocks(geometry), blocks(keys)
  )
  for field in planners.Plan._fields:
    got = np.asarray(getattr(grouped, field))
    np.testing.assert_allclose(got.reshape(6, *got.shape[2:]), getattr(per_query, field), atol=1e-5)
  # Every success of either batching is a real path, checked on its own.
  flat = jax.tree_util.tree_map(lambda x: np.asarray(x).reshape(6, *x.shape[2:]), grouped)
  for plans in (per_query, flat):
    ok = np.asarray(plans.success)
    assert ok.sum() >= 5, ok
    for q in np.flatnonzero(ok):
      row = jax.tree_util.tree_map(lambda x, q=q: np.asarray(x)[q], plans)
      assert_valid_success(row, s32[q], g32[q], BOX_C, BOX_S)
  # Every plan called the policy, so each query used its environment's step size.
  assert np.all(np.asarray(per_query.num_calls) > 0), per_query.num_calls
  with pytest.raises(ValueError, match="params_axis"):
    planners.batched_planner(fn, params_axis=1)


def test_jit_equals_eager():
  # The jitted plan is `plan_2d`'s (the program of the other keyed tests with 3 rounds).
  kwargs = dict(segment_collides=planners.box_checker(BOX_C, BOX_S), num_replans=3)
  params = policy(1.0, noise=0.8)
  args = (jnp.zeros(3), jnp.array([-5.0, 0.5]), jnp.array([5.0, -0.5]))
  key = jax.random.PRNGKey(2)  # Solved in the last of the 3 rounds.
  eager = planners.plan(steer, params, *args, rng=key, **kwargs)
  jitted = plan_2d(params, *args[1:], rng=key, num_replans=3)
  for a, b in zip(eager, jitted, strict=True):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
  # The plan they agree on is a real success, found by replanning.
  assert bool(eager.success) and int(eager.num_replans) == 3
  assert_valid_success(eager, args[1], args[2], BOX_C, BOX_S)


def test_goal_inside_obstacle_or_outside_bounds_fails_without_replanning():
  # A noisy policy (each round would differ) with up to 10 rounds or none.
  fn = greedy_nd(1.0, 2, noise=0.5)
  chk = planners.box_checker(BOX_C, BOX_S, bounds=[[-6.0, 6.0], [-6.0, 6.0]])
  plan = {
    r: jax.jit(
      lambda s, g, b, r=r: planners.plan(
        fn,
        None,
        jnp.zeros(3),
        s,
        g,
        segment_collides=chk,
        rng=jax.random.PRNGKey(0),
        bounds=b,
        num_replans=r,
      )
    )
    for r in (10, 0)
  }
  room = np.array([[-6.0, 6.0], [-6.0, 6.0]])
  cases = {
    "goal in the box": ([-5.0, 5.0], [0.0, 0.0], room),
    "goal outside the checker's bounds": ([-5.0, 5.0], [7.0, 5.0], room),
    "goal outside the planner's bounds": ([-5.0, 5.0], [5.5, 5.0], room - [[0, 1], [0, 0]]),
  }
  for name, (start, goal, bounds) in cases.items():
    args = (jnp.asarray(start), jnp.asarray(goal), jnp.asarray(bounds, jnp.float32))
    p, none = plan[10](*args), plan[0](*args)
    assert not bool(p.success) and int(p.num_replans) == 0, name
    # No round ran: the first march's calls only (at most max_steps = 80), and the plan
    # is the one made with replanning turned off.
    assert int(p.num_calls) <= 80, name
    for a, b in zip(p, none, strict=True):
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
  # The control: the box between free ends in bounds, and rounds do run.
  args = (jnp.array([-5.0, 0.0]), jnp.array([5.0, 0.0]), jnp.asarray(room, jnp.float32))
  p = plan[10](*args)
  assert int(p.num_replans) >= 1 and int(p.num_calls) > int(plan[0](*args).num_calls)


def test_plan_bounds_drop_states_outside_the_workspace():
  # A detour policy that swings wide (via y = 3) in a workspace capped at y = 2.2:
  # every state above the cap is dropped, so it must fail; with room it succeeds.
  for top, ok in ((2.2, False), (6.0, True)):
    bounds = np.array([[-6.0, 6.0], [-6.0, top]])
    p = plan_2d(policy(1.0, via=True), [-5.0, 0.0], [5.0, 0.0], bounds=bounds, num_replans=2)
    assert bool(p.success) == ok
    assert np.all(real(p)[:, 1] <= top)
    if ok:
      assert_valid_success(p, [-5.0, 0.0], [5.0, 0.0], BOX_C, BOX_S, bounds)
      assert np.max(real(p)[:, 1]) > 2.2  # The room was needed: it went over the cap.
    else:  # It did try: all the replanning rounds ran.
      assert int(p.num_replans) == 2
  with pytest.raises(ValueError, match="bounds"):
    plan_2d(policy(1.0, via=True), [-5.0, 0.0], [5.0, 0.0], bounds=np.zeros((3, 2)))


def test_box_checker_bounds_and_bad_sizes():
  chk = planners.box_checker(BOX_C, BOX_S, bounds=[[-6.0, 6.0], [-6.0, 6.0]])
  assert not bool(chk(jnp.array([-5.0, 5.0]), jnp.array([5.0, 5.0])))
  assert bool(chk(jnp.array([-5.0, 5.0]), jnp.array([6.5, 5.0])))
  with pytest.raises(ValueError, match="box_sizes"):
    planners.box_checker(BOX_C, -BOX_S)
  with pytest.raises(ValueError, match="bounds"):
    planners.box_checker(BOX_C, BOX_S, bounds=[[-6.0, 6.0]])


def test_wrong_policy_output_shape_is_a_clear_error():
  bad = lambda params, x, key=None: jnp.zeros(3)
  with pytest.raises(ValueError, match="apply_fn` returned shape"):
    planners.plan(
      bad,
      None,
      jnp.zeros(3),
      jnp.array([-5.0, 0.0]),
      jnp.array([5.0, 0.0]),
      segment_collides=planners.box_checker(BOX_C, BOX_S),
      rng=None,
    )


def test_cloud_checker_inside_batched_planning():
  # A dense cloud filling the box: the cloud-checked plans go around it too.
  g = np.linspace(-2.0, 2.0, 21)
  cloud = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
  starts = np.array([[-5.0, 0.0], [-5.0, 5.0]])
  goals = np.array([[5.0, 0.0], [5.0, 5.0]])
  out = planners.plan_queries(
    detour(1.0), None, np.zeros((2, 3)), starts, goals, cloud=cloud, radius=0.15, rng=None
  )
  assert np.asarray(out.success).all()
  for q in range(2):
    row = jax.tree_util.tree_map(lambda x, q=q: np.asarray(x)[q], out)
    assert_valid_success(row, starts[q], goals[q], BOX_C, BOX_S)
  with pytest.raises(ValueError, match="either"):
    planners.plan_queries(detour(1.0), None, np.zeros((2, 3)), starts, goals, rng=None)


def test_a_connecting_replan_march_is_contracted_to_fit_a_small_buffer():
  # Two calls cannot get around the box, so the first plan is [start, goal];
  # the replanning march connects with 8 states, more than the 4 free slots,
  # but contracted it needs only 2 of them.
  p = plan_2d(
    policy(1.0, via=True),
    [-5.0, 0.0],
    [5.0, 0.0],
    max_steps=2,
    max_waypoints=6,
    replan_steps=20,
    num_replans=1,
  )
  assert bool(p.success) and int(p.num_replans) == 1
  assert_valid_success(p, [-5.0, 0.0], [5.0, 0.0], BOX_C, BOX_S)


def test_plan_hybrid_start_in_obstacle_fails_and_enclosed_state_falls_back_to_whole_query():
  pytest.importorskip("ompl")
  # (3 rounds, none of which runs: the program of the hybrid plan of
  # `test_blocked_policy_fails_without_hybrid_and_succeeds_with_it`, compiled once.)
  kwargs = dict(box_centers=BOX_C, box_sizes=BOX_S, bounds=BOUNDS_2D, rng=None, num_replans=3)
  h = planners.plan_hybrid(greedy(1.0), None, jnp.zeros(3), [0.5, 0.5], [5.0, 5.0], **kwargs)
  assert not bool(h.success)
  # A free state enclosed by four walls: no classical plan reaches it, so the
  # whole query is planned classically.
  walls_c = np.array([[0.0, 3.0], [0.0, -3.0], [3.0, 0.0], [-3.0, 0.0]])
  walls_s = np.array([[8.0, 2.0], [8.0, 2.0], [2.0, 8.0], [2.0, 8.0]])
  start, goal = np.array([-10.0, -10.0]), np.array([10.0, 10.0])
  w = 82
  points = np.concatenate([start[None], [[0.0, 0.0]], np.repeat(goal[None], w - 2, 0)])
  neural = planners.Plan(
    points=points,
    mask=np.arange(w) < 3,
    success=np.asarray(False),
    free=np.zeros(w, bool),
    num_replans=np.asarray(0),
    num_calls=np.asarray(0),
  )
  h = planners.plan_hybrid(
    None,
    None,
    None,
    start,
    goal,
    box_centers=walls_c,
    box_sizes=walls_s,
    bounds=BOUNDS_2D,
    rng=None,
    neural=neural,
    fallback_time=0.2,
  )
  assert bool(h.success) and int(h.num_fallbacks) == 3  # Two segments, then the whole query.
  assert_valid_success(h, start, goal, walls_c, walls_s)
  np.testing.assert_array_equal(neural.points[1], [0.0, 0.0])  # The caller's plan is unchanged.


def test_collision_checks_by_hand():
  # Free space, the start sees the goal: its start and goal; the first march's start-goal
  # segment; then the path [start, goal] has no interior state to drop, LSC from state 0
  # has no state past state 1 to try (1 is taken unchecked), and one segment is flagged.
  # (The programs of the tests above.)
  p = plan_2d(policy(1.0), [-5.0, 3.0], [5.0, 3.0], num_replans=3)
  assert (int(p.num_state_checks), int(p.num_motion_checks)) == (2, 2)
  # A reach of 4.5: the start-goal segment, then 6 calls each followed by the check of the
  # two ends; the 8 states x = -5, -4, -3, -2, 2, 3, 4, 5: 6 interior states checked; LSC
  # from 0 tries states 2..7 (6), jumps to -2 (3), tries 5..7 (3), none within reach, so
  # takes 2 (4) and tries 6..7 (2) to reach 5; the 3 segments of -5, -2, 2, 5 are flagged.
  p = plan_2d(policy(1.0), [-5.0, 5.0], [5.0, 5.0], goal_tolerance=4.5)
  assert int(p.num_calls) == 6 and len(real(p)) == 4
  assert int(p.num_state_checks) == 2 + 6
  assert int(p.num_motion_checks) == 1 + 6 + (6 + 3 + 2) + 3
  # Blocked: the first march and each of the 3 rounds' marches use all their calls, so
  # the path stays [start, goal]: each march's first check and one per call, one flag per
  # plan; nothing to drop or contract.
  p = plan_2d(policy(1.0), [-5.0, 0.0], [5.0, 0.0], num_replans=3)
  assert int(p.num_replans) == 3 and len(real(p)) == 2
  assert int(p.num_state_checks) == 2
  assert int(p.num_motion_checks) == (1 + 80 + 1) + 3 * (1 + 50 + 1)


def _checks_in_loops(params, start, goal, *, rng=None, **options):
  """`plan_2d` as plain Python loops, counting each check it calls.

  MPNet's planner, one check at a time: the march (each end in turn, then the check of
  the two ends), dropping states, LSC (from state i, the furthest later state it sees
  past i + 1, else i + 1), the flags, and the replanning rounds whose contracted marches
  are spliced in while the buffer has room. The same keys as `plan` draw the noise.

  Returns:
    `(path, state checks, motion checks, network calls, rounds)`.
  """
  opts = planners.neural._options(**options)
  check = jax.jit(lanes.free_fn(planners.box_checker(BOX_C, BOX_S), np.inf))
  stochastic = rng is not None
  call = jax.jit(
    lambda cur, tgt, key: steer(
      params, jnp.concatenate([jnp.zeros(3), cur, tgt]), key if stochastic else None
    )
  )
  counts = dict(state=0, motion=0, calls=0)

  def free(a, b):
    counts["motion"] += 1
    return bool(check(a, b))

  def state_free(p):
    counts["state"] += 1
    return bool(check(p, p))

  def march(a, b, key, limit):
    ends, trees = [a, b], [[a], [b]]
    connected, step = free(a, b), 0
    while not connected and step < limit:
      turn = step % 2
      nxt = call(ends[turn], ends[1 - turn], jax.random.fold_in(key, step))
      counts["calls"] += 1
      step += 1
      ends[turn] = nxt
      trees[turn].append(nxt)
      connected = free(ends[0], ends[1])
      if not np.all(np.isfinite(nxt)):
        return None
    return trees[0] + trees[1][::-1] if connected else None

  def contract(path):
    out, i = [path[0]], 0
    while i < len(path) - 1:
      i = max((k for k in range(i + 2, len(path)) if free(path[i], path[k])), default=i + 1)
      out.append(path[i])
    return out

  start, goal = jnp.asarray(start, jnp.float32), jnp.asarray(goal, jnp.float32)
  key0, key_rounds = jax.random.split(jax.random.PRNGKey(0) if rng is None else rng)
  ends_free = state_free(start) & state_free(goal)
  path = march(start, goal, key0, opts.max_steps) or [start, goal]
  rounds = 0
  while True:
    path = contract([path[0], *(p for p in path[1:-1] if state_free(p)), path[-1]])
    flags = [free(a, b) for a, b in zip(path[:-1], path[1:], strict=True)]
    if all(flags) or not ends_free or rounds == opts.num_replans:
      return path, counts["state"], counts["motion"], counts["calls"], rounds
    bad = [k for k, ok in enumerate(flags) if not ok][: opts.replan_segments]
    keys = jax.random.split(jax.random.fold_in(key_rounds, rounds), opts.replan_segments)
    rounds += 1
    room, spliced = opts.width - len(path), {}
    for j, k in enumerate(bad):
      found = march(path[k], path[k + 1], keys[j], opts.replan_steps)
      states = [] if found is None else contract(found)[1:-1]
      if len(states) <= room:
        room -= len(states)
        spliced[k] = states
    path = [p for k, q in enumerate(path) for p in [q, *spliced.get(k, [])]]


@pytest.mark.parametrize(
  "params, start, goal, options",
  [
    # A replanning round whose deterministic detour connects (a small buffer).
    (policy(1.0, via=True), [-5.0, 0.0], [5.0, 0.0],
     dict(max_steps=2, max_waypoints=6, replan_steps=20, num_replans=1)),
    # Noisy replanning, solved in the last of 3 rounds (`test_jit_equals_eager`'s query).
    (policy(1.0, noise=0.8), [-5.0, 0.5], [5.0, -0.5],
     dict(rng=jax.random.PRNGKey(2), num_replans=3)),
    # Replanning marches that overflow a tiny buffer (`test_splice_overflow_...`'s query).
    (policy(0.5, noise=1.0), [-5.0, 0.0], [5.0, 0.0],
     dict(rng=jax.random.PRNGKey(1), max_steps=6, max_waypoints=8, replan_steps=20,
          num_replans=3)),
  ],
)  # fmt: skip
def test_collision_checks_equal_those_of_plain_loops(params, start, goal, options):
  p = plan_2d(params, start, goal, **options)
  path, states, motions, calls, rounds = _checks_in_loops(params, start, goal, **options)
  # The same decisions (so the loops replay the plan), then the same checks.
  np.testing.assert_allclose(real(p), np.stack(path), atol=1e-5)
  assert (int(p.num_calls), int(p.num_replans)) == (calls, rounds) and rounds >= 1
  assert (int(p.num_state_checks), int(p.num_motion_checks)) == (states, motions)
