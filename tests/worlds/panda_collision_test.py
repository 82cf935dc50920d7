"""The Panda among MotionBenchMaker's scenes: the collision checks against a float64 brute force.

The reference below is written from first principles (signed distances to
rotated boxes and cylinders, every self pair, the limits, non-finite input),
over all (sphere, obstacle) pairs at once. `states_collide_f64` must equal it
exactly, at random configurations and at configurations within 1e-7 (joint
space) of a surface; the JAX float32 `state_collides` may differ only where
the configuration is within about 1e-6 m (or rad, at a limit) of a boundary.
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax import worlds
from mpnet_jax.data import mbm
from mpnet_jax.robots import panda as panda_lib
from tests.shared_data import PANDA_MBM

SCENES = (("bookshelf_tall", 3), ("cage", 7), ("table_pick", 12))
ROWS = 3300  # The configurations of a state test: 3000 random, 150 + 150 grazing.
GRAZE = 1e-6  # Within this of a boundary (m, or rad at a limit) float32 may disagree.

pytestmark = pytest.mark.skipif(
  not os.path.isfile(os.path.join(PANDA_MBM, "problems.tar.bz2")),
  reason=f"MotionBenchMaker's problems are not in {PANDA_MBM}",
)


@pytest.fixture(scope="module")
def robot():
  return panda_lib.panda(
    urdf=os.path.join(PANDA_MBM, "panda_spherized.urdf"),
    srdf=os.path.join(PANDA_MBM, "panda.srdf"),
  )


@pytest.fixture(scope="module")
def scenes():
  problems = mbm.load_problems(PANDA_MBM, families=tuple(f for f, _ in SCENES))
  by_key = {(p.family, p.index): p.world for p in problems}
  out = [by_key[key] for key in SCENES]
  assert sum(len(w.cylinder_radii) for w in out) > 0 and all(len(w.box_sizes) for w in out)
  return out


def _obstacle_gaps(world, centres, radii):
  """`[N, B, P]` distance from each sphere's surface to each obstacle (<= 0: they meet).

  All (sphere, obstacle) pairs at once; coordinates in each obstacle's frame are `R^T (x - c)`.
  """
  x = centres[..., None, :]  # [N, B, 1, 3]
  local = np.einsum("nbkw,kwv->nbkv", x - world.box_centers, world.box_rotations)
  q = np.abs(local) - 0.5 * world.box_sizes
  boxes = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
  local = np.einsum("nbkw,kwv->nbkv", x - world.cylinder_centers, world.cylinder_rotations)
  dr = np.hypot(local[..., 0], local[..., 1]) - world.cylinder_radii
  dz = np.abs(local[..., 2]) - 0.5 * world.cylinder_heights
  cylinders = np.minimum(np.maximum(dr, dz), 0) + np.hypot(np.maximum(dr, 0), np.maximum(dz, 0))
  spheres = np.linalg.norm(x - world.sphere_centers, axis=-1) - world.sphere_radii
  gaps = np.concatenate([boxes, cylinders, spheres], -1)
  return gaps - (radii[:, None] + world.margin)


def _reference(robot, world, q):
  """`(collides [N], clearance [N])` by brute force in float64 for `q [N, 7]`.

  `clearance` is how near `q` is to changing verdict: the smallest |gap| of any
  (sphere, obstacle) or self pair, or distance to a joint limit.
  """
  q = np.asarray(q, np.float64)
  finite = np.isfinite(q).all(-1)
  safe = np.where(finite[:, None], q, robot.lower)
  inside = np.all((safe >= robot.lower) & (safe <= robot.upper), axis=-1) & finite
  centres = robot.fk(safe)  # [N, B, 3] (its FK is tested against yourdfpy's)
  obstacle = _obstacle_gaps(world, centres, robot.radii).reshape(len(q), -1)
  i, j = robot.pairs.T
  self_gap = np.linalg.norm(centres[:, i] - centres[:, j], axis=-1) - (
    robot.radii[i] + robot.radii[j]
  )
  collides = ~inside | (obstacle <= 0).any(-1) | (self_gap < 0).any(-1)
  limit = np.minimum(np.abs(safe - robot.lower), np.abs(safe - robot.upper)).min(-1)
  clearance = np.minimum(np.minimum(np.abs(obstacle).min(-1), np.abs(self_gap).min(-1)), limit)
  return collides, np.where(finite, clearance, np.inf)


def _configurations(robot, rng, n):
  span = robot.upper - robot.lower
  q = rng.uniform(robot.lower, robot.upper, (n, 7))
  wide = slice(5, n // 5)  # A fifth reach 5% past the limits.
  q[wide] = rng.uniform(robot.lower - 0.05 * span, robot.upper + 0.05 * span, q[wide].shape)
  q[:3, 2] = [np.nan, np.inf, -np.inf]  # Non-finite input collides.
  q[3] = robot.lower  # The limits themselves are inside.
  q[4] = robot.upper
  return q


def _bisect(robot, world, free, hit, tol=1e-7):
  """Pairs `(lo, hi)` within `tol` (max-norm) on the segments `free -> hit`: lo free, hi not."""
  lo, hi = free.copy(), hit.copy()
  while np.abs(hi - lo).max() > tol:
    mid = 0.5 * (lo + hi)
    c, _ = _reference(robot, world, mid)
    lo = np.where(c[:, None], lo, mid)
    hi = np.where(c[:, None], mid, hi)
  return lo, hi


def _padded(world, boxes=11, cylinders=10, spheres=1):
  """`world` with far-away empty obstacles up to these counts: one shape, one compiled check."""
  return worlds.pad_world(world, boxes=boxes, cylinders=cylinders, spheres=spheres)


@pytest.fixture(scope="module")
def f32(robot):
  """The JAX float32 check, jitted once (worlds padded to one shape): `(world, q) -> [N]`."""
  check = jax.jit(lambda w, q: worlds.state_collides(robot, w, q))

  def run(world, q):
    rows = np.concatenate([q, np.repeat(q[-1:], max(ROWS - len(q), 0), 0)])  # One shape too.
    return np.asarray(check(_padded(world), jnp.asarray(rows, jnp.float32)))[: len(q)]

  return run


def _check_f32(f32, world, q, want, clearance):
  got = f32(world, q)
  wrong = got != want
  assert np.all(clearance[wrong] < GRAZE), np.sort(clearance[wrong])[-5:]
  return int(wrong.sum())


@pytest.mark.parametrize("scene", range(len(SCENES)))
def test_states_match_the_brute_force(robot, f32, scenes, scene):
  world = scenes[scene]
  rng = np.random.default_rng(scene)
  q = _configurations(robot, rng, 3000)
  want, clearance = _reference(robot, world, q)
  np.testing.assert_array_equal(want[:3], True)
  inside = np.all((q >= robot.lower) & (q <= robot.upper), axis=-1)
  # A mix of free and colliding configurations inside the limits.
  assert 150 < (want & inside).sum() and 300 < (~want).sum()
  np.testing.assert_array_equal(worlds.states_collide_f64(robot, world, q), want)

  # Grazing: bisect between free and colliding configurations to within 1e-7 of the boundary.
  free = q[~want][:150]
  hit = q[want & inside][:150]
  lo, hi = _bisect(robot, world, free, hit)
  want_lo, clear_lo = _reference(robot, world, lo)
  want_hi, clear_hi = _reference(robot, world, hi)
  assert not want_lo.any() and want_hi.all()
  assert np.median(clear_lo) < 1e-6 and np.median(clear_hi) < 1e-6  # Really at a surface.
  np.testing.assert_array_equal(worlds.states_collide_f64(robot, world, lo), False)
  np.testing.assert_array_equal(worlds.states_collide_f64(robot, world, hi), True)
  # Float32, in one call: it may differ only at grazing configurations.
  _check_f32(
    f32,
    world,
    np.concatenate([q, lo, hi]),
    np.concatenate([want, want_lo, want_hi]),
    np.concatenate([clearance, clear_lo, clear_hi]),
  )


def _with_point(world, point):
  """`world` with one more obstacle: a sphere of radius 0 at `point`."""
  return worlds.make_world(
    world.bounds,
    box_centers=world.box_centers,
    box_sizes=world.box_sizes,
    box_rotations=world.box_rotations,
    cylinder_centers=world.cylinder_centers,
    cylinder_rotations=world.cylinder_rotations,
    cylinder_radii=world.cylinder_radii,
    cylinder_heights=world.cylinder_heights,
    sphere_centers=np.asarray(point)[None],
    sphere_radii=[0.0],
  )


def test_a_point_obstacle_touching_one_sphere(robot, f32, scenes):
  """A point just inside one body sphere collides, just outside it does not (f64 and f32)."""
  world = scenes[1]
  q = _configurations(robot, np.random.default_rng(7), 400)[5:]
  want, clearance = _reference(robot, world, q)
  q = q[~want & (clearance > 0.01)][0]
  centres = robot.fk(q)
  hand = np.flatnonzero(np.array(robot.fk.link_names)[robot.fk.sphere_link] == "panda_hand")
  directions = np.array([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
  found = 0
  for b in hand:
    for u in directions:
      p = centres[b] + robot.radii[b] * u
      others = np.delete(np.arange(robot.num_spheres), b)
      near = np.linalg.norm(centres[others] - p, axis=-1) - robot.radii[others]
      if near.min() < 1e-3:
        continue  # Another sphere is there too.
      for delta, checks in ((1e-9, "f64"), (1e-5, "f32")):
        inner = _with_point(world, centres[b] + (robot.radii[b] - delta) * u)
        outer = _with_point(world, centres[b] + (robot.radii[b] + delta) * u)
        assert _reference(robot, inner, q[None])[0][0]
        assert not _reference(robot, outer, q[None])[0][0]
        if checks == "f64":
          assert worlds.states_collide_f64(robot, inner, q)
          assert not worlds.states_collide_f64(robot, outer, q)
        elif found < 2:
          assert f32(inner, q[None])[0]
          assert not f32(outer, q[None])[0]
      found += 1
  assert found >= 3


@pytest.mark.parametrize("scene", range(len(SCENES)))
def test_segments_are_the_dense_states_at_the_resolution(robot, scenes, scene):
  world = scenes[scene]
  rng = np.random.default_rng(10 + scene)
  resolution = 0.05
  a = rng.uniform(robot.lower, robot.upper, (120, 7))
  b = rng.uniform(robot.lower, robot.upper, (120, 7))
  b[:60] = a[:60] + rng.normal(size=(60, 7)) * 0.1  # Short segments, some leaving the limits.
  b[60] = a[60]  # A point.
  b[61, 3] = np.nan
  got = worlds.segments_collide_f64(robot, world, a, b, resolution=resolution)
  want = np.empty(len(a), bool)
  for s in range(len(a)):
    if not (np.isfinite(a[s]).all() and np.isfinite(b[s]).all()):
      want[s] = True
      continue
    n = max(int(np.ceil(np.abs(b[s] - a[s]).max() / resolution)), 1)
    t = np.arange(n + 1) / n
    states = a[s] + t[:, None] * (b[s] - a[s])
    states[-1] = b[s]
    want[s] = worlds.states_collide_f64(robot, world, states).any()
  np.testing.assert_array_equal(got, want)
  assert 10 < want.sum() < len(want) - 10


@pytest.mark.parametrize("scene", range(len(SCENES)))
def test_the_batched_check_equals_the_fixed_size_check(robot, scenes, scene):
  """`segments_collide_batch` tests the same states as `segment_collides`, in any chunking."""
  world = scenes[scene]
  rng = np.random.default_rng(20 + scene)
  a = rng.uniform(robot.lower, robot.upper, (90, 7))
  b = rng.uniform(robot.lower, robot.upper, (90, 7))
  b[:45] = a[:45] + rng.normal(size=(45, 7)) * rng.uniform(0.01, 0.5, (45, 1))
  b[45] = a[45]  # A point.
  b[46, 3] = np.nan
  a[47] = robot.upper + 0.2  # Outside the limits.
  a, b = a.astype(np.float32), b.astype(np.float32)
  live = rng.uniform(size=90) < 0.8
  live[45:48] = True
  one = lambda x, y: worlds.segment_collides(robot, world, x, y, resolution=0.05)
  fixed = jax.jit(jax.vmap(one))
  want = np.asarray(fixed(a, b)) & live
  assert 10 < want.sum() < live.sum() - 10 and want[46] and want[47]
  for chunk in (1, 5, 64, 4096):
    got = jax.jit(
      lambda x, y, m, chunk=chunk: worlds.segments_collide_batch(
        robot, world, x, y, m, resolution=0.05, chunk=chunk
      )
    )(a, b, live)
    np.testing.assert_array_equal(np.asarray(got), want, err_msg=f"chunk {chunk}")
