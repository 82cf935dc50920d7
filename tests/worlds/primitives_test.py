"""Tests for the segment tests of rotated boxes and cylinders, and for `World.margin`.

Each exact test is checked against a float64 brute force (dense sampling along
the segment, signed distances from first principles) in NumPy and
`jax.numpy`, plus touching and grazing cases designed analytically.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax import robots, worlds
from mpnet_jax.worlds import collision, geometry

SAMPLES = 2001


def _rotation(rng):
  q, r = np.linalg.qr(rng.normal(size=(3, 3)))
  q = q * np.sign(np.diag(r))
  if np.linalg.det(q) < 0:
    q[:, 0] = -q[:, 0]
  return q


# A signed permutation (a rotation, det +1) whose products are exact in any precision.
PERMUTATION = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
assert np.linalg.det(PERMUTATION) == 1.0


def _box_sdf(p, centre, half, rot):
  q = np.abs((p - centre) @ rot) - half
  return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


def _cylinder_sdf(p, centre, rot, radius, half_height):
  local = (p - centre) @ rot
  dr = np.hypot(local[..., 0], local[..., 1]) - radius
  dz = np.abs(local[..., 2]) - half_height
  return np.minimum(np.maximum(dr, dz), 0) + np.hypot(np.maximum(dr, 0), np.maximum(dz, 0))


def _reference(sdf, starts, ends, margin):
  """`[S, K]` brute-force verdicts: 1 a clear hit, 0 a clear miss, -1 too close to call.

  The signed distance is 1-Lipschitz, so between samples `step` apart it dips at
  most `step / 2` below the sampled values; the ends are sampled exactly.
  """
  t = np.linspace(0.0, 1.0, SAMPLES)
  pts = starts[:, None, :] + t[None, :, None] * (ends - starts)[:, None, :]
  pts[:, 0], pts[:, -1] = starts, ends
  d = sdf(pts)  # [S, T, K]
  low = d.min(axis=1)
  step = np.linalg.norm(ends - starts, axis=-1)[:, None] / (SAMPLES - 1)
  out = np.full(low.shape, -1)
  out[low <= -margin] = 1
  out[low >= step / 2 + margin] = 0
  return out


def _random_segments(rng, n, reach):
  starts = rng.uniform(-reach, reach, (n, 3))
  ends = starts + rng.normal(size=(n, 3)) * rng.choice([0.3, 2.0, 6.0], (n, 1))
  ends[:20] = starts[:20]  # Points.
  return starts, ends


def _check_against_reference(fn, sdf, args, starts, ends):
  want = _reference(sdf, starts, ends, margin=1e-4)
  clear = want >= 0
  assert (want == 1).sum() >= 100 and (want == 0).sum() >= 100 and clear.mean() > 0.95
  got64 = fn(np, starts, ends, *args)
  assert got64.shape == want.shape
  np.testing.assert_array_equal(got64[clear], want[clear] == 1)
  got32 = jax.jit(functools.partial(fn, jnp))(
    jnp.asarray(starts, jnp.float32),
    jnp.asarray(ends, jnp.float32),
    *[jnp.asarray(a, jnp.float32) for a in args],
  )
  np.testing.assert_array_equal(np.asarray(got32)[clear], want[clear] == 1)


def test_segment_box_hits_match_the_brute_force():
  rng = np.random.default_rng(0)
  centres = rng.uniform(-3, 3, (6, 3))
  half = rng.uniform(0.25, 1.5, (6, 3))
  rots = np.stack([_rotation(rng) for _ in range(6)])
  starts, ends = _random_segments(rng, 600, reach=3.5)

  def sdf(p):
    return np.stack([_box_sdf(p, *b) for b in zip(centres, half, rots, strict=True)], -1)

  _check_against_reference(geometry.segment_box_hits, sdf, (centres, half, rots), starts, ends)


def test_segment_cylinder_hits_match_the_brute_force():
  rng = np.random.default_rng(1)
  centres = rng.uniform(-3, 3, (6, 3))
  rots = np.stack([_rotation(rng) for _ in range(6)])
  radii = rng.uniform(0.5, 1.5, 6)
  halves = rng.uniform(0.5, 2.0, 6)
  starts, ends = _random_segments(rng, 600, reach=3.5)
  # Segments along the axes (no radial motion) and across them (no axial motion).
  axis = rots[0][:, 2]
  starts[20:40] = centres[0] + rng.uniform(-1, 1, (20, 3)) * 1.2 * radii[0]
  ends[20:40] = starts[20:40] + axis * rng.uniform(-4, 4, (20, 1))
  ends[40:60] = starts[40:60] + np.cross(axis, rng.normal(size=(20, 3)))

  def sdf(p):
    return np.stack(
      [_cylinder_sdf(p, *c) for c in zip(centres, rots, radii, halves, strict=True)], -1
    )

  _check_against_reference(
    geometry.segment_cylinder_hits, sdf, (centres, rots, radii, halves), starts, ends
  )


# Designed cases, in a frame where the box is [-1, 1] x [-0.5, 0.5] x [-0.25, 0.25] and the
# cylinder has radius 0.5 and half-height 1 about z; `e` is a small outward offset.
def _box_cases(e):
  return [
    ((1, -2, 0), (1, 2, 0), True),  # In the plane of a face, across it.
    ((1 + e, -2, 0), (1 + e, 2, 0), False),
    ((2, -0.5, 0), (0, 1.5, 0), True),  # Touches the edge x = 1, y = 0.5 only.
    ((2 + e, -0.5, 0), (e, 1.5, 0), False),
    ((3, 0, 0), (1, 0, 0), True),  # Ends on a face.
    ((3, 0, 0), (1 + e, 0, 0), False),
    ((-3, 0.5, 0.25), (3, 0.5, 0.25), True),  # Along an edge (no motion in y or z).
    ((-3, 0.5 + e, 0.25), (3, 0.5 + e, 0.25), False),
    ((1, 0.5, 0.25), (1, 0.5, 0.25), True),  # A point at a corner.
    ((1, 0.5, 0.25 + e), (1, 0.5, 0.25 + e), False),
    ((0.5, 0.1, 0), (-0.5, -0.1, 0.1), True),  # Inside throughout.
    ((-3, -3, -3), (3, 3, 3), True),  # Through the centre.
    ((1, 0.5, 0.25), (3, 3, 3), True),  # Leaves from a corner.
    ((1 + e, 0.5, 0.25), (3, 3, 3), False),
  ]


def _cylinder_cases(e):
  return [
    ((0.5, 0, -3), (0.5, 0, 3), True),  # Along the side (no radial motion).
    ((0.5 + e, 0, -3), (0.5 + e, 0, 3), False),
    ((0.5, -2, 0), (0.5, 2, 0), True),  # Tangent to the side (a zero discriminant).
    ((0.5 + e, -2, 0), (0.5 + e, 2, 0), False),
    ((-2, 0, 1), (2, 0, 1), True),  # In the plane of a cap (no axial motion).
    ((-2, 0, 1 + e), (2, 0, 1 + e), False),
    ((0.5, -2, 1), (0.5, 2, 1), True),  # Tangent to a rim.
    ((0.5 + e, -2, 1), (0.5 + e, 2, 1), False),
    ((0, 0, 2), (1, 0, 0), True),  # Crosses the rim's circle at one point.
    ((0, 0, 2 + 2 * e), (1, 0, 2 * e), False),
    ((-2, 0, 1.5), (2, 0, 1.5), False),  # Through the infinite cylinder, above the cap.
    ((2, 0, 0), (0.5, 0, 0), True),  # Ends on the side.
    ((2, 0, 0), (0.5 + e, 0, 0), False),
    ((0.1, 0.1, -0.5), (-0.1, 0.2, 0.5), True),  # Inside throughout.
    ((0, 0.5, -1), (0, 0.5, -1), True),  # A point on the bottom rim.
    ((0, 0.5, -1 - e), (0, 0.5, -1 - e), False),
  ]


BOX_HALF = np.array([1.0, 0.5, 0.25])
CENTRE = np.array([0.25, -0.5, 1.0])


@pytest.mark.parametrize("rotated", [False, True])
@pytest.mark.parametrize("xp, dtype, e", [(np, np.float64, 1e-9), (jnp, jnp.float32, 1e-5)])
def test_touching_and_grazing_segments(rotated, xp, dtype, e):
  rot = PERMUTATION if rotated else np.eye(3)
  box_hits = functools.partial(geometry.segment_box_hits, xp)
  cylinder_hits = functools.partial(geometry.segment_cylinder_hits, xp)
  if xp is jnp:
    box_hits, cylinder_hits = jax.jit(box_hits), jax.jit(cylinder_hits)

  def world_frame(cases):
    a = np.array([c[0] for c in cases], float) @ rot.T + CENTRE
    b = np.array([c[1] for c in cases], float) @ rot.T + CENTRE
    return xp.asarray(a, dtype), xp.asarray(b, dtype), np.array([c[2] for c in cases])

  a, b, want = world_frame(_box_cases(e))
  box = [xp.asarray(x, dtype) for x in (CENTRE[None], BOX_HALF[None], rot[None])]
  np.testing.assert_array_equal(np.asarray(box_hits(a, b, *box))[:, 0], want)
  # Reversed segments give the same verdicts.
  np.testing.assert_array_equal(np.asarray(box_hits(b, a, *box))[:, 0], want)

  a, b, want = world_frame(_cylinder_cases(e))
  cyl = [xp.asarray(x, dtype) for x in (CENTRE[None], rot[None], [0.5], [1.0])]
  np.testing.assert_array_equal(np.asarray(cylinder_hits(a, b, *cyl))[:, 0], want)
  np.testing.assert_array_equal(np.asarray(cylinder_hits(b, a, *cyl))[:, 0], want)


def test_grazing_segments_of_a_general_rotation_f64():
  rng = np.random.default_rng(2)
  rot = _rotation(rng)
  e = 1e-7

  def world_frame(cases):
    a = np.array([c[0] for c in cases], float) @ rot.T + CENTRE
    b = np.array([c[1] for c in cases], float) @ rot.T + CENTRE
    return a, b, np.array([c[2] for c in cases])

  # The touching cases are exact only up to rounding: keep the ones offset inwards or outwards.
  inward = [((1 - e, -2, 0), (1 - e, 2, 0), True), ((3, 0, 0), (1 - e, 0, 0), True)]
  cases = [c for c in _box_cases(e) if not c[2]] + inward
  a, b, want = world_frame(cases)
  got = geometry.segment_box_hits(np, a, b, CENTRE[None], BOX_HALF[None], rot[None])
  np.testing.assert_array_equal(got[:, 0], want)
  inward = [((0.5 - e, -2, 0), (0.5 - e, 2, 0), True), ((-2, 0, 1 - e), (2, 0, 1 - e), True)]
  cases = [c for c in _cylinder_cases(e) if not c[2]] + inward
  a, b, want = world_frame(cases)
  got = geometry.segment_cylinder_hits(
    np, a, b, CENTRE[None], rot[None], np.array([0.5]), np.array([1.0])
  )
  np.testing.assert_array_equal(got[:, 0], want)


# ---------------------------------------------------------------------------
# World.margin.


def _ball_fk(q):
  return q[..., None, :]


def _ball(radius):
  return robots.make_robot([-5.0] * 3, [5.0] * 3, _ball_fk, [radius], name="ball")


@pytest.mark.parametrize("rotated", [False, True])
def test_margin_pads_every_obstacle(rotated):
  r, margin = 0.25, 0.125
  ball = _ball(r)
  rot = PERMUTATION if rotated else np.eye(3)
  half = np.array([0.5, 0.75, 1.0])  # Local half-extents; in the world frame, rot @ half.
  kw = dict(box_centers=[CENTRE], box_sizes=[2 * half], box_rotations=[rot])
  padded = worlds.make_world(np.array([[-5.0, 5.0]] * 3), margin=margin, **kw)
  bare = worlds.make_world(np.array([[-5.0, 5.0]] * 3), **kw)
  # Distances d from the box along a face normal and from a corner (diagonally).
  d = np.array([0.0, 0.2, 0.3, 0.375, 0.375 - 1e-9, 0.375 + 1e-9, 0.5, 1.0])
  face = np.zeros((d.size, 3))
  face[:, 0] = half[0] + d
  diag = np.array([1.0, 2.0, 2.0]) / 3.0
  corner = half + d[:, None] * diag
  for local in (face, corner):
    q = local @ rot.T + CENTRE
    want = d <= r + margin
    np.testing.assert_array_equal(worlds.states_collide_f64(ball, padded, q), want)
    np.testing.assert_array_equal(worlds.states_collide_f64(ball, bare, q), d <= r)
    got = collision.obstacles_hit(np, padded, ball.fk(q), ball.radii)
    np.testing.assert_array_equal(got, want)
    # JAX float32 away from the boundary (1e-9 is below its resolution).
    far = np.abs(d - (r + margin)) > 1e-6
    got32 = jax.jit(functools.partial(worlds.state_collides, ball, padded))(
      jnp.asarray(q, jnp.float32)
    )
    np.testing.assert_array_equal(np.asarray(got32)[far], want[far])


def test_margin_pads_spheres_and_cylinders():
  r, margin = 0.25, 0.125
  ball = _ball(r)
  kw = dict(
    sphere_centers=[[0.0, 0.0, 0.0]],
    sphere_radii=[0.5],
    cylinder_centers=[[3.0, 0.0, 0.0]],
    cylinder_rotations=[np.eye(3)],
    cylinder_radii=[0.5],
    cylinder_heights=[1.0],
  )
  padded = worlds.make_world(np.array([[-5.0, 5.0]] * 3), margin=margin, **kw)
  d = np.array([0.3, 0.375 - 1e-9, 0.375, 0.375 + 1e-9, 0.4])
  want = d <= r + margin
  on_sphere = np.stack([np.zeros_like(d), -(0.5 + d), np.zeros_like(d)], -1)
  on_side = np.stack([3.0 + 0.5 + d, np.zeros_like(d), np.zeros_like(d)], -1)
  on_cap = np.stack([np.full_like(d, 3.0), np.zeros_like(d), 0.5 + d], -1)
  for q in (on_sphere, on_side, on_cap):
    np.testing.assert_array_equal(worlds.states_collide_f64(ball, padded, q), want)
  with pytest.raises(ValueError, match="margin"):
    worlds.make_world(np.array([[-5.0, 5.0]] * 3), margin=-0.1, **kw)
