"""Tests for mpnet_jax.worlds.geometry: each test in JAX float32, NumPy float64 and brute force."""

import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax.worlds import geometry


def _rotation(rng, dim):
  q, r = np.linalg.qr(rng.normal(size=(dim, dim)))
  q = q * np.sign(np.diag(r))
  if np.linalg.det(q) < 0:
    q[:, 0] = -q[:, 0]
  return q


def _boxes(rng, k, dim):
  centers = rng.uniform(-5, 5, (k, dim))
  sizes = rng.uniform(0.5, 4, (k, dim))
  return centers, sizes


@pytest.mark.parametrize("dim", [2, 3])
def test_box_overlap_matches_the_clipped_closest_point_in_f64_and_f32(dim):
  rng = np.random.default_rng(dim)
  centers, sizes = _boxes(rng, 6, dim)
  lo, hi = centers - sizes / 2, centers + sizes / 2
  points = rng.uniform(-8, 8, (500, dim))
  radii = rng.uniform(0, 1.5, 500)
  radii[:100] = 0.0
  # Brute force: the closest point of an axis-aligned box is the clipped point.
  closest = np.clip(points[:, None, :], lo, hi)
  dist = np.linalg.norm(points[:, None, :] - closest, axis=-1)
  want = dist <= radii[:, None]
  got64 = geometry.box_overlap(np, points, radii, centers, sizes / 2)
  np.testing.assert_array_equal(got64, want)
  got32 = geometry.box_overlap(
    jnp,
    jnp.asarray(points, jnp.float32),
    jnp.asarray(radii, jnp.float32),
    jnp.asarray(centers, jnp.float32),
    jnp.asarray(sizes / 2, jnp.float32),
  )
  # Away from the boundary (where float32 rounding may decide), f32 agrees with f64.
  clear = np.abs(dist - radii[:, None]) > 1e-4
  np.testing.assert_array_equal(np.asarray(got32)[clear], want[clear])


@pytest.mark.parametrize("dim", [2, 3])
def test_a_rotated_box_is_the_axis_aligned_box_in_its_own_frame(dim):
  rng = np.random.default_rng(10 + dim)
  centers, sizes = _boxes(rng, 4, dim)
  rotations = np.stack([_rotation(rng, dim) for _ in range(4)])
  points = rng.uniform(-8, 8, (400, dim))
  radii = rng.uniform(0, 1.0, 400)
  got = geometry.box_overlap(np, points, radii, centers, sizes / 2, rotations)
  for k in range(4):
    local = (points - centers[k]) @ rotations[k]  # R^T (p - c), row by row.
    want = geometry.box_overlap(np, local, radii, np.zeros((1, dim)), sizes[k : k + 1] / 2)[:, 0]
    np.testing.assert_array_equal(got[:, k], want)
  np.testing.assert_array_equal(
    geometry.box_overlap(np, points, radii, centers, sizes / 2, np.stack([np.eye(dim)] * 4)),
    geometry.box_overlap(np, points, radii, centers, sizes / 2),
  )


def test_closed_boxes_count_touching_points():
  centers, half = np.zeros((1, 2)), np.ones((1, 2))
  points = np.array([[1.0, 0.0], [1.0, 1.0], [np.nextafter(1.0, 2.0), 0.0], [0.0, -1.0]])
  np.testing.assert_array_equal(
    geometry.box_overlap(np, points, 0.0, centers, half)[:, 0], [True, True, False, True]
  )


def test_sphere_and_cylinder_overlap_against_sampled_surfaces():
  rng = np.random.default_rng(3)
  # Spheres: exact distance between centres.
  a, b = rng.uniform(-3, 3, (300, 3)), rng.uniform(-3, 3, (5, 3))
  ra, rb = rng.uniform(0, 1, 300), rng.uniform(0, 1, 5)
  want = np.linalg.norm(a[:, None] - b[None], axis=-1) <= ra[:, None] + rb
  np.testing.assert_array_equal(geometry.sphere_overlap(np, a, ra, b, rb), want)
  # A cylinder: sample it densely (surface and axis) and compare distances.
  c, rot = np.array([[0.5, -0.2, 0.3]]), _rotation(rng, 3)[None]
  radius, half_h = np.array([0.7]), np.array([1.2])
  u, v = rng.uniform(0, 2 * np.pi, 20000), rng.uniform(-1, 1, 20000)
  shell = np.stack([radius * np.cos(u), radius * np.sin(u), half_h * v], -1)
  caps = rng.uniform(-1, 1, (20000, 3)) * [1, 1, 0]
  caps = caps[np.linalg.norm(caps, axis=-1) <= 1] * [radius[0], radius[0], 1]
  caps[:, 2] = np.where(np.arange(len(caps)) % 2, half_h[0], -half_h[0])
  samples = np.concatenate([shell, caps]) @ rot[0].T + c[0]
  points = rng.uniform(-3, 3, (300, 3))
  r = rng.uniform(0, 1, 300)
  dist = np.min(np.linalg.norm(points[:, None] - samples[None], axis=-1), axis=-1)
  local = (points - c[0]) @ rot[0]
  inside = (np.hypot(local[:, 0], local[:, 1]) <= radius[0]) & (np.abs(local[:, 2]) <= half_h[0])
  want = inside | (dist <= r)
  got = geometry.cylinder_overlap(np, points, r, c, rot, radius, half_h)[:, 0]
  clear = inside | (np.abs(dist - r) > 0.03)  # The samples are about 0.02 apart.
  np.testing.assert_array_equal(got[clear], want[clear])
  got32 = geometry.cylinder_overlap(
    jnp, *(jnp.asarray(x, jnp.float32) for x in (points, r, c, rot, radius, half_h))
  )[:, 0]
  np.testing.assert_array_equal(np.asarray(got32)[clear], want[clear])


@pytest.mark.parametrize("dim", [2, 3])
def test_slab_hits_match_dense_sampling_and_f32(dim):
  rng = np.random.default_rng(20 + dim)
  centers, sizes = _boxes(rng, 5, dim)
  lo, hi = centers - sizes / 2, centers + sizes / 2
  a, b = rng.uniform(-8, 8, (400, dim)), rng.uniform(-8, 8, (400, dim))
  b[:40] = a[:40]  # Points.
  b[40:80, 0] = a[40:80, 0]  # Axis-parallel motion.
  got = geometry.slab_hits(np, a, b, lo, hi)
  t = np.linspace(0, 1, 2001)
  pts = a[:, None, None] + t[None, :, None, None] * (b - a)[:, None, None]  # [S, T, 1, D]
  gap = np.min(np.linalg.norm(pts - np.clip(pts, lo, hi), axis=-1), axis=1)  # [S, K]
  # Sampling can only miss a hit, never invent one; a missed hit is a graze
  # within one sample step of the box.
  assert np.all(got[gap == 0])
  step = np.linalg.norm(b - a, axis=-1)[:, None] / 2000
  assert np.all((gap <= step + 1e-12)[got])
  got32 = geometry.slab_hits(jnp, *(jnp.asarray(x, jnp.float32) for x in (a, b, lo, hi)))
  clear = gap > 1e-3
  np.testing.assert_array_equal(np.asarray(got32)[clear], got[clear])


def test_segment_sphere_hits_match_the_closest_point_by_sampling():
  rng = np.random.default_rng(4)
  a, b = rng.uniform(-3, 3, (300, 3)), rng.uniform(-3, 3, (300, 3))
  b[:20] = a[:20]
  centers, radii = rng.uniform(-3, 3, (6, 3)), rng.uniform(0, 1, 6)
  t = np.linspace(0, 1, 20001)
  pts = a[:, None] + t[None, :, None] * (b - a)[:, None]
  dist = np.min(np.linalg.norm(pts[:, :, None] - centers, axis=-1), axis=1)  # [S, K]
  got = geometry.segment_sphere_hits(np, a, b, centers, radii)
  clear = np.abs(dist - radii) > 1e-3
  np.testing.assert_array_equal(got[clear], (dist <= radii)[clear])
  # A negative radius never hits (padding).
  assert not geometry.segment_sphere_hits(np, a, b, centers, -np.ones(6)).any()
