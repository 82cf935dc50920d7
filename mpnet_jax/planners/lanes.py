"""MPNet's planner as a state machine over lanes: one `lax.while_loop` for a pool of queries.

`mpnet_jax.planners.neural.plan` is MPNet's planner written as nested loops:
a bidirectional march, lazy states contraction (LSC), and replanning rounds of
marches and LSC. Under `vmap` every such loop runs until its slowest query is
done, so one query that needs ten replanning rounds makes a whole batch do ten.
Here the same algorithm is one step function. Each lane holds one query and a
`phase`; one step advances every lane by one unit of its phase:

- `MARCH`: one network call on each of the lane's marches, and the check of
  the segment between the march's two ends (the first march has one march, a
  replanning round `replan_segments`);
- `SUB_LSC`: one LSC step on each connected replanning march;
- `DROP`: states in collision are dropped;
- `LSC`: one LSC step on the path;
- `FLAGS`: the path's segments are checked; the lane then starts a replanning
  round, or stores its `Plan` and loads the next query of the pool (`IDLE`
  once the pool is empty).

A fixed number of lanes works through the pool; no lane waits for another
query to finish. Each step makes one network call for each active march (up
to one per lane, all in one batched matmul), then runs the other kind of work
that the most lanes wait for, on all of them (`lax.switch`: the other kinds
cost nothing that step). Each query keeps its own PRNG key and budgets, and
every decision depends only on its own state, so its `Plan` is the same alone,
in any batch and in any lane, and the same as the nested-loop algorithm's
(same keys, same order of operations). One caveat, of float32 and not of the
algorithm: XLA:CPU's matmul can round a row differently depending on how many
rows it multiplies at once, so the network's outputs, and so the waypoints,
may differ in their last bits between batch sizes (2.4e-5 at most on 200
queries of a 256-wide PNet, every decision the same).

The checks of a step are the pool's, not each lane's: a kind of work that
checks segments first lists the rows it needs on every lane (none on a lane
that does not take part), and all of them go through one call. With a
batched checker (`plan_pool`'s `pool_collides`, which `neural.robot_planner`
gives: `mpnet_jax.worlds.segments_collide_batch` with each row in its lane's
world) that call costs the states the live rows need, so a step with many
lanes costs about what their own work does, not the lanes times the longest
segment.

Each lane also counts its query's collision checks (`Plan.num_state_checks`
and `Plan.num_motion_checks`): these count what the algorithm needs, not the
padded rows and lanes that the vectorised code also evaluates.

On a CPU the batch buys less than on an accelerator: with a point robot's
exact checks a step's cost grows about linearly with the lanes there (the
network with dropout, the segment checks), so a few lanes plan the most
queries per second; `config.planner.lanes_sweep` measures it. The arm, whose
pooled checks cost the work and whose steps cost mostly their fixed
overhead, is the other way: there many lanes plan several times the
single-problem rate (the README's lanes table).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

# The phases of a lane.
MARCH, SUB_LSC, DROP, LSC, FLAGS, LOAD, IDLE = range(7)


SegmentFn = Callable[[jax.Array, jax.Array], jax.Array]


class Plan(NamedTuple):
  """A planned path in a fixed-size buffer.

  Attributes:
    points: `[W, D]` waypoints; the first `sum(mask)` rows run from exactly
      `start` to exactly `goal`, the remaining rows repeat the goal.
    mask: `[W]` bool, True for the real waypoints (a prefix).
    success: `[]` bool, every segment between real waypoints is free.
    free: `[W]` bool, `free[k]` is True when the segment from real waypoint
      `k` to real waypoint `k + 1` is free (False from the last real one on).
    num_replans: `[]` int32 replanning rounds used (0 when the first plan was
      feasible).
    num_calls: `[]` int32 network calls made.
    num_fallbacks: `[]` int32 segments handed to a classical planner
      (`plan_hybrid` only; 0 for `plan`).
    num_state_checks: `[]` int32 state checks made for the query: its start
      and goal once, and each time states in collision are dropped from a
      path of `n` waypoints, its `n - 2` interior states.
    num_motion_checks: `[]` int32 segment checks made for the query: the
      segment between a march's two ends when the march starts and after
      each of its network calls; in each LSC step from state `i` of `n`
      (of the path, or of a replanning march being contracted), the
      segments from `i` to every state `k` with `i + 2 <= k < n`, all of
      which the step evaluates (it jumps to the furthest free one; state
      `i + 1` is taken unchecked when none is); and the `n - 1` segments of
      each path whose flags are computed. A replanning march's first check
      repeats its segment's flag check, and counts again. Only real operands
      count, not the padding of the fixed-size buffers, nor the unused
      marches and the idle lanes (`plan_hybrid` adds its own checks).
  """

  points: Any  # [W, D]
  mask: Any  # [W]
  success: Any  # []
  free: Any  # [W]
  num_replans: Any  # []
  num_calls: Any  # []
  num_fallbacks: Any = 0  # []
  num_state_checks: Any = 0  # []
  num_motion_checks: Any = 0  # []


class Options(NamedTuple):
  """The planner's static budgets (see `mpnet_jax.planners.neural.plan`)."""

  max_steps: int
  num_replans: int
  replan_steps: int
  replan_segments: int
  width: int
  goal_tolerance: float


# ---------------------------------------------------------------------------
# Checks.


BatchFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


def batch_of(fn: SegmentFn) -> BatchFn:
  """`fn`'s batched form: `(a [S, D], b [S, D], live [S]) -> [S]`, False where not `live`.

  A segment function may carry its own as `fn.batch` (`neural.robot_checker`'s
  tests only the states each live segment needs); otherwise `fn` is vmapped
  over every row.
  """
  own = getattr(fn, "batch", None)
  if own is not None:
    return own
  return lambda a, b, live: jax.vmap(fn)(a, b) & live


def _ends_ok(a, b, reach: float):
  """`[...]` bool: both ends finite and (with a finite reach) at most `reach` apart."""
  ok = jnp.all(jnp.isfinite(a), axis=-1) & jnp.all(jnp.isfinite(b), axis=-1)
  if math.isfinite(reach):
    ok = ok & (jnp.sum(jnp.square(b - a), axis=-1) <= reach * reach)
  return ok


def _free_rows(collides: BatchFn, reach: float, a, b, live):
  """`[S]` bool: the live rows whose segments are finite, short enough and free."""
  ok = live & _ends_ok(a, b, reach)
  safe_a, safe_b = jnp.where(ok[:, None], a, 0.0), jnp.where(ok[:, None], b, 0.0)
  return ok & ~collides(safe_a, safe_b, ok)


def free_fn(segment_collides: SegmentFn, reach: float) -> SegmentFn:
  """`free(a, b)`: finite, not colliding, and (with a finite reach) short enough.

  `free.batch(a [S, D], b [S, D], live [S])` is the same test on the live rows
  (False elsewhere), through `batch_of(segment_collides)`.
  """

  def free(a, b):
    ok = _ends_ok(a, b, reach)
    safe_a, safe_b = jnp.where(ok, a, 0.0), jnp.where(ok, b, 0.0)
    return ok & ~segment_collides(safe_a, safe_b)

  many = batch_of(segment_collides)
  free.batch = lambda a, b, live: _free_rows(many, reach, a, b, live)
  return free


def _inside(bounds, p):
  """`[...]` bool: `p [..., D]` lies within `bounds [D, 2]` (True without bounds)."""
  if bounds is None:
    return jnp.ones(p.shape[:-1], bool)
  return jnp.all((p >= bounds[:, 0]) & (p <= bounds[:, 1]), axis=-1)


# ---------------------------------------------------------------------------
# The bidirectional march, one network call at a time.


class March(NamedTuple):
  """One bidirectional march between `a` and `b` (buffers for at most `S` calls)."""

  a: jax.Array  # [D]
  b: jax.Array  # [D]
  tree_a: jax.Array  # [S + 1, D] states grown from a (a first)
  tree_b: jax.Array  # [S + 1, D] states grown from b (b first)
  na: jax.Array  # [] int32 rows of tree_a
  nb: jax.Array  # [] int32 rows of tree_b
  end_a: jax.Array  # [D]
  end_b: jax.Array  # [D]
  connected: jax.Array  # [] bool: the segment between the two ends is free
  step: jax.Array  # [] int32 network calls made
  broken: jax.Array  # [] bool: the network returned a non-finite state
  key: jax.Array  # PRNG key
  limit: jax.Array  # [] int32 call budget
  valid: jax.Array  # [] bool: the march is in use


def march_init(a, b, key, limit, valid, free, size: int, *, connected=None) -> March:
  """A march with buffers for `size` calls, connected at once when `a` sees `b`.

  `connected`, when given, is that check's result already (`free` is not called,
  and may be None).
  """
  if connected is None and free is None:
    raise ValueError("`march_init` needs `free` or `connected`.")
  dim = a.shape[0]
  one = jnp.ones((), jnp.int32)
  return March(
    a=a,
    b=b,
    tree_a=jnp.zeros((size + 1, dim), a.dtype).at[0].set(a),
    tree_b=jnp.zeros((size + 1, dim), a.dtype).at[0].set(b),
    na=one,
    nb=one,
    end_a=a,
    end_b=b,
    connected=free(a, b) if connected is None else jnp.asarray(connected, bool),
    step=jnp.zeros((), jnp.int32),
    broken=jnp.array(False),
    key=key,
    limit=jnp.asarray(limit, jnp.int32),
    valid=jnp.asarray(valid, bool),
  )


def march_active(m: March) -> jax.Array:
  return m.valid & ~m.connected & ~m.broken & (m.step < m.limit)


def march_step(m: March, policy, free) -> March:
  """One network call: the end whose turn it is moves; then the two ends are checked."""
  moved, active = march_move(m, policy)
  return march_checked(m, moved, active, free(moved.end_a, moved.end_b))


def march_checked(m: March, moved: March, active, connected) -> March:
  """`march_move`'s march with its ends' check, where it was active (else `m`)."""
  new = moved._replace(connected=connected)
  return jax.tree_util.tree_map(lambda x, y: jnp.where(active, x, y), new, m)


def march_move(m: March, policy) -> tuple[March, jax.Array]:
  """`(march, active)`: one network call of `m` when active; its ends are not yet checked."""
  size = m.tree_a.shape[0] - 1
  turn_a = m.step % 2 == 0
  current = jnp.where(turn_a, m.end_a, m.end_b)
  target = jnp.where(turn_a, m.end_b, m.end_a)
  nxt = policy(current, target, jax.random.fold_in(m.key, m.step)).astype(m.a.dtype)
  broken = ~jnp.all(jnp.isfinite(nxt))
  end_a = jnp.where(turn_a, nxt, m.end_a)
  end_b = jnp.where(turn_a, m.end_b, nxt)
  tree_a = jnp.where(turn_a, m.tree_a.at[jnp.minimum(m.na, size)].set(nxt), m.tree_a)
  tree_b = jnp.where(turn_a, m.tree_b, m.tree_b.at[jnp.minimum(m.nb, size)].set(nxt))
  new = m._replace(
    tree_a=tree_a,
    tree_b=tree_b,
    na=m.na + turn_a.astype(jnp.int32),
    nb=m.nb + (~turn_a).astype(jnp.int32),
    end_a=end_a,
    end_b=end_b,
    step=m.step + 1,
    broken=broken,
  )
  return new, march_active(m)


def march_points(m: March) -> tuple[jax.Array, jax.Array, jax.Array]:
  """`(points [S + 2, D], count, connected)`: a, tree A, reversed tree B, b; then b repeated."""
  size = m.tree_a.shape[0] - 1
  k = jnp.arange(size + 2)
  count = m.na + m.nb
  from_b = m.tree_b[jnp.clip(count - 1 - k, 0, size)]
  pts = jnp.where((k < m.na)[:, None], m.tree_a[jnp.clip(k, 0, size)], from_b)
  pts = jnp.where((k < count)[:, None], pts, m.b)
  return pts, count, m.connected & ~m.broken


# ---------------------------------------------------------------------------
# Buffers: dropping states and lazy states contraction, one jump at a time.


def compact(points: jax.Array, keep: jax.Array, fill: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Moves the kept rows to the front (order kept); the rest become `fill`."""
  order = jnp.argsort(~keep, stable=True)
  n = jnp.sum(keep).astype(jnp.int32)
  out = jnp.where((jnp.arange(points.shape[0]) < n)[:, None], points[order], fill)
  return out, n


def _interior(points, n):
  k = jnp.arange(points.shape[0])
  return (k > 0) & (k < n - 1)


def drop_apply(points, n, goal, ok):
  """Drops the interior states not `ok [W]` (in collision, or not finite)."""
  k = jnp.arange(points.shape[0])
  keep = (k < n) & ((k == 0) | (k == n - 1) | ok)
  return compact(points, keep, goal)


class Contraction(NamedTuple):
  """LSC of `points[:n]` under way: `out[:m]` holds the kept states, the last at `i`."""

  i: jax.Array  # [] int32
  out: jax.Array  # [W, D]
  m: jax.Array  # [] int32


def contract_init(points, goal) -> Contraction:
  out = jnp.broadcast_to(goal, points.shape).at[0].set(points[0])
  return Contraction(jnp.zeros((), jnp.int32), out, jnp.ones((), jnp.int32))


def contract_step(c: Contraction, points, n, free) -> Contraction:
  """From state `i`, jump to the furthest later state that `i` sees (at least `i + 1`)."""
  return contract_apply(c, points, n, batch_of(free)(*contract_request(c, points, n)))


def contract_request(c: Contraction, points, n):
  """`(a [W, D], b [W, D], live [W])`: the segments `contract_step` checks, `i` to each `k`."""
  k = jnp.arange(points.shape[0])
  wanted = (k > c.i + 1) & (k < n) & (c.i < n - 1)
  return jnp.broadcast_to(points[c.i], points.shape), points, wanted


def contract_apply(c: Contraction, points, n, sees) -> Contraction:
  """`contract_step` given `sees [W]`, the checks of `contract_request`."""
  k = jnp.arange(points.shape[0])
  ok = sees | (k == c.i + 1)
  j = jnp.max(jnp.where(ok, k, -1))
  new = Contraction(j, c.out.at[c.m].set(points[j]), c.m + 1)
  return jax.tree_util.tree_map(lambda x, y: jnp.where(c.i < n - 1, x, y), new, c)


def contract_checks(c: Contraction, n) -> jax.Array:
  """`[]` int32 segments `contract_step` checks from `c`: `i` to each `k` in `[i + 2, n)`."""
  return jnp.where(c.i < n - 1, n - c.i - 2, 0).astype(jnp.int32)


def contract(points, n, free, goal):
  """Lazy states contraction of `points[:n]`, to its end: `(points, n)`."""
  c = jax.lax.while_loop(
    lambda c: c.i < n - 1, lambda c: contract_step(c, points, n, free), contract_init(points, goal)
  )
  return c.out, c.m


def march(policy, free, a, b, key, num_steps: int):
  """A whole bidirectional march of at most `num_steps` calls.

  Returns:
    `(points, count, connected, calls)`.
  """
  m = march_init(a, b, key, num_steps, True, free, num_steps)
  m = jax.lax.while_loop(march_active, lambda m: march_step(m, policy, free), m)
  pts, count, connected = march_points(m)
  return pts, count, connected, m.step


def flags_request(points, n):
  """`(a, b, live)`: the segments between consecutive real waypoints."""
  nxt = jnp.concatenate([points[1:], points[-1:]], axis=0)
  return points, nxt, jnp.arange(points.shape[0]) < n - 1


def _rows(points: jax.Array, width: int, fill: jax.Array) -> jax.Array:
  """The first `width` rows of `points`, padded with `fill`."""
  if points.shape[0] >= width:
    return points[:width]
  return jnp.concatenate([points, jnp.broadcast_to(fill, (width - points.shape[0], fill.shape[0]))])


# ---------------------------------------------------------------------------
# One lane.


class Lane(NamedTuple):
  """One lane's query and where its plan stands (leading `[L]` axis in the pool)."""

  qid: jax.Array  # [] int32 the query's index in the pool (the pool size when idle)
  phase: jax.Array  # [] int32
  params: Any  # the query's network parameters (None when every query shares them)
  encoding: jax.Array  # [E]
  start: jax.Array  # [D]
  goal: jax.Array  # [D]
  geometry: Any  # the query's obstacles (a pytree)
  key_rounds: jax.Array  # PRNG key of the replanning rounds
  ends_free: jax.Array  # [] bool
  first: jax.Array  # [] bool: the first march (not a replanning round)
  rounds: jax.Array  # [] int32 replanning rounds started
  calls: jax.Array  # [] int32 network calls made
  state_checks: jax.Array  # [] int32 (`Plan.num_state_checks`)
  motion_checks: jax.Array  # [] int32 (`Plan.num_motion_checks`)
  points: jax.Array  # [W, D]
  n: jax.Array  # [] int32
  flags: jax.Array  # [W] bool
  feasible: jax.Array  # [] bool
  marches: March  # leading [R]
  sel: jax.Array  # [R] int32 the segments the marches replan
  sub_n: jax.Array  # [R] int32 rows of each march to contract (2: not spliced)
  sub_points: jax.Array  # [R, S + 2, D]
  sub: Contraction  # leading [R]
  lsc: Contraction


def _where(mask, new, old):
  return jax.tree_util.tree_map(lambda x, y: jnp.where(mask, x, y), new, old)


class _Machine:
  """The step functions of one lane, given its checks and the policy.

  A kind of work that checks segments is a pair: `*_request(lane, active)`
  returns the rows `(a [S, D], b [S, D], live [S])` it needs (none live
  unless `active`), and `*_apply(lane, ok)` takes their results (`ok`: live
  and free; the pool keeps the result only on the lanes that took part).
  The pool checks every lane's rows at once (`free_lanes`, `free_rows`), so
  a batched checker costs the states the live rows need, whatever the
  lanes.
  """

  def __init__(self, policy, make_checks, opts: Options, pool_collides=None):
    self.policy = policy  # (params, encoding, current, target, key) -> [D]
    self.make_checks = make_checks  # geometry -> (segment_collides, bounds)
    self.opts = opts
    self.size = max(opts.max_steps, opts.replan_steps)
    self.pool_collides = pool_collides

  def bounds(self, lane: Lane):
    return self.make_checks(lane.geometry)[1]

  def free_rows(self, geometry, owner, a, b, live):
    """`[N]` ok: row `i`'s segment in the geometry of lane `owner[i]` (`geometry`: `[L]` lanes)."""
    reach = self.opts.goal_tolerance
    if self.pool_collides is not None:
      collides = lambda x, y, on: self.pool_collides(geometry, owner, x, y, on)
      return _free_rows(collides, reach, a, b, live)

    def one(g, x, y, on):
      return free_fn(self.make_checks(g)[0], reach)(x, y) & on

    take = jax.tree_util.tree_map(lambda x: x[owner], geometry)
    return jax.vmap(one)(take, a, b, live)

  def free_lanes(self, geometry, a, b, live):
    """`[L, S]` ok: lane `l`'s rows `[l]` in its own geometry."""
    lanes, rows = live.shape
    if self.pool_collides is not None:
      flat = lambda x: x.reshape(lanes * rows, *x.shape[2:])
      owner = jnp.repeat(jnp.arange(lanes), rows)
      ok = self.free_rows(geometry, owner, flat(a), flat(b), flat(live))
      return ok.reshape(lanes, rows)

    def one(g, x, y, on):
      return free_fn(self.make_checks(g)[0], self.opts.goal_tolerance).batch(x, y, on)

    return jax.vmap(one)(geometry, a, b, live)

  def lane_policy(self, lane: Lane):
    return lambda current, target, key: self.policy(
      lane.params, lane.encoding, current, target, key
    )

  def load(self, lane: Lane, qid, phase, query) -> Lane:
    """The lane with `query` loaded and its first march set up (`load_request` checks it)."""
    params, encoding, start, goal, geometry, key = query
    lane = lane._replace(
      qid=qid, phase=phase, params=params, encoding=encoding, start=start, goal=goal,
      geometry=geometry,
    )  # fmt: skip
    key0, key_rounds = jax.random.split(key)
    r = self.opts.replan_segments
    # One march, the first; none for an idle lane (no query left), which makes no calls.
    marches = jax.vmap(
      lambda valid: march_init(
        start, goal, key0, self.opts.max_steps, valid, None, self.size, connected=False
      )
    )((jnp.arange(r) == 0) & (phase == MARCH))
    return lane._replace(
      key_rounds=key_rounds,
      first=jnp.array(True),
      rounds=jnp.zeros((), jnp.int32),
      calls=jnp.zeros((), jnp.int32),
      state_checks=jnp.int32(2),  # The start and the goal.
      motion_checks=jnp.int32(1),  # The first march's start-goal segment.
      marches=marches,
    )

  def load_request(self, lane: Lane, active):
    """The start and the goal (zero-length segments), and the start-goal segment."""
    on = active & (lane.phase == MARCH)
    bounds = self.bounds(lane)
    start, goal = lane.start, lane.goal
    live = jnp.stack([on & _inside(bounds, start), on & _inside(bounds, goal), on])
    return jnp.stack([start, goal, start]), jnp.stack([start, goal, goal]), live

  def load_apply(self, lane: Lane, ok) -> Lane:
    m = lane.marches
    return lane._replace(ends_free=ok[0] & ok[1], marches=m._replace(connected=m.valid & ok[2]))

  def march_done(self, lane: Lane) -> Lane:
    """After the lane's marches: the first plan's path, or the replanning marches' LSC."""
    w, goal = self.opts.width, lane.goal
    pts, count, connected = jax.vmap(march_points)(lane.marches)
    m = lane.marches
    # The first march: its path when it connected, else the straight start-goal segment.
    direct = jnp.concatenate([lane.start[None], jnp.broadcast_to(goal, (w - 1, goal.shape[0]))])
    first_points = jnp.where(connected[0], _rows(pts[0], w, goal), direct)
    first_n = jnp.where(connected[0], count[0], 2).astype(jnp.int32)
    # Each network call was followed by one check of the segment between the march's ends.
    first = lane._replace(
      phase=jnp.int32(DROP),
      points=first_points,
      n=first_n,
      calls=lane.calls + m.step[0],
      motion_checks=lane.motion_checks + m.step[0],
    )
    # A replanning round: each connecting march is contracted on its own first, so it
    # needs as few slots as it can; one that did not connect is not spliced.
    use = m.valid & connected
    sub_n = jnp.where(use, count, 2).astype(jnp.int32)
    sub = jax.vmap(contract_init)(pts, m.b)
    sub = sub._replace(i=jnp.where(use, 0, 1).astype(jnp.int32))
    calls = jnp.sum(jnp.where(m.valid, m.step, 0))
    again = lane._replace(
      phase=jnp.int32(SUB_LSC),
      calls=lane.calls + calls,
      motion_checks=lane.motion_checks + calls,
      sub_n=sub_n,
      sub_points=pts,
      sub=sub,
    )
    return _where(lane.first, first, again)

  def sub_lsc_request(self, lane: Lane, active):
    """One LSC step of each replanning march: `[R * (S + 2)]` rows."""
    a, b, live = jax.vmap(contract_request)(lane.sub, lane.sub_points, lane.sub_n)
    flat = lambda x: x.reshape(-1, *x.shape[2:])
    return flat(a), flat(b), flat(live) & active

  def sub_lsc_apply(self, lane: Lane, ok) -> Lane:
    sees = ok.reshape(lane.sub_points.shape[:2])
    sub = jax.vmap(contract_apply)(lane.sub, lane.sub_points, lane.sub_n, sees)
    checks = jnp.sum(jax.vmap(contract_checks)(lane.sub, lane.sub_n))
    return lane._replace(sub=sub, motion_checks=lane.motion_checks + checks)

  def splice(self, lane: Lane) -> Lane:
    """The contracted marches spliced into the path in order, while the buffer has room."""
    w, steps, goal = self.opts.width, self.opts.replan_steps, lane.goal
    k = jnp.arange(w)
    m = lane.marches
    use = m.valid & m.connected & ~m.broken
    inserted = jnp.where(use, lane.sub.m - 2, 0)

    # A march that does not fit stays unconnected for the next round (after LSC has
    # freed space), and a later one that fits still goes in.
    def fit(room, size):
      take = size <= room
      return room - jnp.where(take, size, 0), jnp.where(take, size, 0)

    _, inserted = jax.lax.scan(fit, w - lane.n, inserted)
    added = jnp.zeros((w,), jnp.int32).at[lane.sel].add(inserted)
    dest = k + jnp.cumsum(added) - added
    out = jnp.broadcast_to(goal, lane.points.shape)
    out = out.at[jnp.where(k < lane.n, dest, w)].set(lane.points, mode="drop")
    j = jnp.arange(steps)
    dest_new = dest[lane.sel][:, None] + 1 + j[None, :]
    dest_new = jnp.where(j[None, :] < inserted[:, None], dest_new, w)
    out = out.at[dest_new].set(lane.sub.out[:, 1 : steps + 1], mode="drop")
    return lane._replace(phase=jnp.int32(DROP), points=out, n=lane.n + jnp.sum(inserted))

  def drop_request(self, lane: Lane, active):
    """The interior states (zero-length segments) inside the bounds."""
    live = active & _interior(lane.points, lane.n) & _inside(self.bounds(lane), lane.points)
    return lane.points, lane.points, live

  def drop_apply(self, lane: Lane, ok) -> Lane:
    points, n = drop_apply(lane.points, lane.n, lane.goal, ok)
    return lane._replace(
      phase=jnp.int32(LSC),
      points=points,
      n=n,
      lsc=contract_init(points, lane.goal),
      state_checks=lane.state_checks + lane.n - 2,  # The interior states (n >= 2).
    )

  def lsc_request(self, lane: Lane, active):
    a, b, live = contract_request(lane.lsc, lane.points, lane.n)
    return a, b, live & active

  def lsc_apply(self, lane: Lane, ok) -> Lane:
    c = contract_apply(lane.lsc, lane.points, lane.n, ok)
    lane = lane._replace(motion_checks=lane.motion_checks + contract_checks(lane.lsc, lane.n))
    done = c.i >= lane.n - 1
    finished = lane._replace(phase=jnp.int32(FLAGS), points=c.out, n=c.m, lsc=c)
    return _where(done, finished, lane._replace(lsc=c))

  def flags_request(self, lane: Lane, active):
    a, b, live = flags_request(lane.points, lane.n)
    return a, b, live & active

  def flags_apply(self, lane: Lane, flags) -> Lane:
    """The path's segment flags; then the next replanning round's marches (phase MARCH)."""
    w, r = self.opts.width, self.opts.replan_segments
    k = jnp.arange(w)
    feasible = jnp.all(flags | (k >= lane.n - 1))
    bad = ~flags & (k < lane.n - 1)
    (sel,) = jnp.nonzero(bad, size=r, fill_value=w - 1)
    valid = jnp.arange(r) < jnp.sum(bad)
    a, b = lane.points[sel], lane.points[jnp.minimum(sel + 1, w - 1)]
    keys = jax.random.split(jax.random.fold_in(lane.key_rounds, lane.rounds), r)
    limit = self.opts.replan_steps
    # A march's first check is its segment's flag, just found colliding.
    marches = jax.vmap(
      lambda a, b, key, v: march_init(a, b, key, limit, v, None, self.size, connected=False)
    )(a, b, keys, valid)
    replan = ~feasible & lane.ends_free & (lane.rounds < self.opts.num_replans)
    # The n - 1 segments, and the first check of each replanning march (counted as the
    # algorithm makes it, though its result is the flag just computed).
    checks = lane.n - 1 + jnp.where(replan, jnp.sum(valid), 0)
    return lane._replace(
      phase=jnp.where(replan, MARCH, LOAD).astype(jnp.int32),  # LOAD: done, to be stored.
      motion_checks=lane.motion_checks + checks.astype(jnp.int32),
      flags=flags,
      feasible=feasible,
      first=jnp.array(False),
      rounds=lane.rounds + replan.astype(jnp.int32),
      marches=_where(replan, marches, lane.marches),
      sel=sel,
    )

  def result(self, lane: Lane) -> Plan:
    k = jnp.arange(self.opts.width)
    return Plan(
      points=lane.points,
      mask=k < lane.n,
      success=lane.feasible & lane.ends_free & (lane.n >= 2),
      free=lane.flags,
      num_replans=lane.rounds,
      num_calls=lane.calls,
      num_fallbacks=jnp.zeros((), jnp.int32),
      num_state_checks=lane.state_checks,
      num_motion_checks=lane.motion_checks,
    )


def _where_lanes(mask: jax.Array, new, old):
  def pick(x, y):
    m = mask.reshape(mask.shape + (1,) * (x.ndim - 1))
    return jnp.where(m, x, y)

  return jax.tree_util.tree_map(pick, new, old)


def plan_pool(
  policy: Callable,
  make_checks: Callable,
  queries: tuple,
  *,
  num_queries: int,
  lanes: int,
  opts: Options,
  params_table: Any = None,
  return_steps: bool = False,
  count: jax.typing.ArrayLike | None = None,
  pool_collides: Callable | None = None,
) -> Plan | tuple[Plan, jax.Array]:
  """Plans a pool of queries on `lanes` lanes in one `lax.while_loop`.

  Each step makes the network calls of up to `lanes` active marches (one
  batched matmul), then runs the other kind of work that the most lanes wait
  for. A lane whose query is done stores its `Plan` and loads the next query
  of the pool.

  Args:
    policy: `(params, encoding [E], current [D], target [D], key) -> [D]`;
      `params` is the query's row of `params_table` (None when shared).
    make_checks: `geometry -> (segment_collides, bounds [D, 2] or None)`, for
      one query's geometry.
    queries: `(params_index [Q] int or None, encodings [Q, E], starts [Q, D],
      goals [Q, D], geometry (leading [Q]), keys [Q])`.
    num_queries: Q (static).
    lanes: the number of lanes (static, at most Q).
    opts: the budgets.
    params_table: a pytree with a leading axis that `params_index` indexes,
      or None.
    return_steps: also return the number of steps the loop took.
    count: how many of the Q queries to plan (traced; None: all Q). The
      others are padding: never loaded, their `Plan`s left zero. One program
      then serves every pool of up to Q queries.
    pool_collides: optional `(geometry, owner [N], a [N, D], b [N, D],
      live [N]) -> [N] bool`, segment `i` in the geometry of lane
      `owner[i]` (`geometry`: the lanes', leading `[L]`), False where not
      live; a step's segments of every lane then go through it in one call
      (`neural.robot_planner`'s tests only the states the live rows need).
      None checks each lane with `make_checks`.

  Returns:
    The `Plan`s, with a leading `[Q]` axis, in the pool's order (and the
    steps, with `return_steps`).
  """
  machine = _Machine(policy, make_checks, opts, pool_collides)
  index, encodings, starts, goals, geometry, keys = queries
  q, r = num_queries, opts.replan_segments
  count = q if count is None else jnp.minimum(jnp.asarray(count, jnp.int32), q)

  def query(i):
    i = jnp.minimum(i, q - 1)
    take = lambda tree: jax.tree_util.tree_map(lambda x: x[i], tree)
    params = (
      None if params_table is None else jax.tree_util.tree_map(lambda x: x[index[i]], params_table)
    )
    return params, encodings[i], starts[i], goals[i], take(geometry), keys[i]

  def blank(_):
    """A lane waiting for a query (phase LOAD, no query: `qid = Q`)."""
    params, encoding, start, goal, geom, key = query(jnp.int32(0))
    w, d, s = opts.width, start.shape[0], machine.size
    never = lambda a, b: jnp.array(False)
    marches = jax.vmap(lambda v: march_init(start, goal, key, 0, v, never, s))(
      jnp.zeros((r,), bool)
    )
    pts = jnp.broadcast_to(goal, (r, s + 2, d))
    return Lane(
      qid=jnp.int32(q), phase=jnp.int32(LOAD), params=params, encoding=encoding, start=start,
      goal=goal, geometry=geom, key_rounds=key, ends_free=jnp.array(False),
      first=jnp.array(True), rounds=jnp.zeros((), jnp.int32), calls=jnp.zeros((), jnp.int32),
      state_checks=jnp.zeros((), jnp.int32), motion_checks=jnp.zeros((), jnp.int32),
      points=jnp.broadcast_to(goal, (w, d)), n=jnp.int32(2), flags=jnp.zeros((w,), bool),
      feasible=jnp.array(False), marches=marches, sel=jnp.zeros((r,), jnp.int32),
      sub_n=jnp.full((r,), 2, jnp.int32), sub_points=pts,
      sub=jax.vmap(contract_init)(pts, jnp.broadcast_to(goal, (r, d))),
      lsc=contract_init(jnp.broadcast_to(goal, (w, d)), goal),
    )  # fmt: skip

  def load(lane, qid):
    phase = jnp.where(qid < count, MARCH, IDLE).astype(jnp.int32)
    return machine.load(lane, jnp.minimum(qid, q).astype(jnp.int32), phase, query(qid))

  def checked(request, apply):
    """A kind of work that checks segments: every lane's rows in one check, then `apply`."""

    def kind(mask, state):
      a, b, live = jax.vmap(request)(state, mask)
      ok = machine.free_lanes(state.geometry, a, b, live)
      return _where_lanes(mask, jax.vmap(apply)(state, ok), state)

    return kind

  state = jax.vmap(blank)(jnp.arange(lanes))
  template = jax.eval_shape(machine.result, jax.tree_util.tree_map(lambda x: x[0], state))
  results = jax.tree_util.tree_map(lambda s: jnp.zeros((q, *s.shape), s.dtype), template)

  def flat(m):  # [L, R, ...] -> [L * R, ...]
    return jax.tree_util.tree_map(lambda x: x.reshape(lanes * r, *x.shape[2:]), m)

  def march_calls(state):
    """One call of each of the first `lanes` active marches (of any lanes): one matmul."""
    active = jax.vmap(jax.vmap(march_active))(state.marches).reshape(-1)
    (idx,) = jnp.nonzero(active, size=lanes, fill_value=lanes * r)
    at = lambda tree, i, n: jax.tree_util.tree_map(lambda x: x[jnp.minimum(i, n - 1)], tree)

    def run(marches):
      m, owner = at(marches, idx, lanes * r), jnp.minimum(idx // r, lanes - 1)
      call = lambda march, lane: march_move(march, machine.lane_policy(lane))
      moved, on = jax.vmap(call)(m, at(state, owner, lanes))
      on = on & (idx < lanes * r)
      ok = machine.free_rows(state.geometry, owner, moved.end_a, moved.end_b, on)
      new = jax.vmap(march_checked)(m, moved, on, ok)
      return jax.tree_util.tree_map(lambda x, y: x.at[idx].set(y, mode="drop"), marches, new)

    marches = jax.lax.cond(jnp.any(active), run, lambda m: m, flat(state.marches))
    return jax.tree_util.tree_map(lambda x: x.reshape(lanes, r, *x.shape[1:]), marches)

  def everywhere(fn):
    """`fn` on every lane, kept where `mask`."""
    return lambda mask, state, *args: _where_lanes(mask, jax.vmap(fn)(state, *args), state)

  load_checks = checked(machine.load_request, machine.load_apply)

  def load_next(mask, state, next_id):
    qid = jnp.where(mask, next_id + jnp.cumsum(mask.astype(jnp.int32)) - 1, q)
    loaded = everywhere(load)(mask, state, qid.astype(jnp.int32))
    return load_checks(mask, loaded)

  kinds = (
    lambda mask, state: state._replace(marches=march_calls(state)),
    everywhere(machine.march_done),
    checked(machine.sub_lsc_request, machine.sub_lsc_apply),
    everywhere(machine.splice),
    checked(machine.drop_request, machine.drop_apply),
    checked(machine.lsc_request, machine.lsc_apply),
    checked(machine.flags_request, machine.flags_apply),
  )

  def step(carry):
    """The network calls, then the other kind of work that the most lanes wait for."""
    state, next_id, results = carry
    marching = jnp.any(jax.vmap(jax.vmap(march_active))(state.marches), axis=-1)
    contracted = jnp.all(state.sub.i >= state.sub_n - 1, axis=-1)
    masks = jnp.stack(
      [
        (state.phase == MARCH) & marching,
        (state.phase == MARCH) & ~marching,
        (state.phase == SUB_LSC) & ~contracted,
        (state.phase == SUB_LSC) & contracted,
        state.phase == DROP,
        state.phase == LSC,
        state.phase == FLAGS,
      ]
    )
    # The network calls run whenever a march is active; then the other kind that the most
    # lanes wait for.
    state = jax.lax.cond(jnp.any(masks[0]), lambda st: kinds[0](masks[0], st), lambda st: st, state)
    counts = jnp.sum(masks[1:], axis=1)
    others = [lambda st, k=k: kinds[k](masks[k], st) for k in range(1, len(kinds))]
    state = jax.lax.cond(
      jnp.any(counts > 0),
      lambda st: jax.lax.switch(jnp.argmax(counts), others, st),
      lambda st: st,
      state,
    )
    # A lane whose query is done stores its plan and loads the next query of the pool
    # (IDLE once the pool is empty).
    done = state.phase == LOAD

    def store_and_load(args):
      state, next_id, results = args
      plans = jax.vmap(machine.result)(state)
      slot = jnp.where(done & (state.qid < count), state.qid, q)
      results = jax.tree_util.tree_map(lambda x, p: x.at[slot].set(p, mode="drop"), results, plans)
      state = load_next(done, state, next_id)
      return state, next_id + jnp.sum(done).astype(jnp.int32), results

    return jax.lax.cond(jnp.any(done), store_and_load, lambda a: a, (state, next_id, results))

  def busy(carry):
    return jnp.any(carry[0].phase != IDLE)

  def counted(carry):
    inner, steps = carry
    return step(inner), steps + 1

  init = ((state, jnp.int32(0), results), jnp.zeros((), jnp.int32))
  (_, _, results), steps = jax.lax.while_loop(lambda carry: busy(carry[0]), counted, init)
  return (results, steps) if return_steps else results
