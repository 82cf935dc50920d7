"""A regression test of XLA:CPU in jaxlib 0.10.2, which miscompiles the arm's collision fraction.

With jaxlib 0.10.2, `metrics.evaluate_paths` on the Panda with a world (its
exact check runs the forward kinematics a second time in the same program)
returns wrong collision fractions. States are misclassified by margins of up
to 10 cm, and every compilation of the same optimised HLO is wrong its own way
(each executable repeats its own values). The fraction without the exact check
is right, and so are jaxlib 0.9.2, 0.10.0 and 0.10.1. `pyproject.toml`
therefore excludes 0.10.2, and `apply_cpu_workarounds()` warns when it runs on
it. On 0.10.2 this test failed at its first compilation in both runs (12 and
41 of 1,000 states near the cloud in one, 30 and 57 in the other, where
float64 finds 36 and 44); it guards an upgrade. With the suite's XLA flags
(`conftest.py`: optimisation level 0, no fusion emitters) it fails there too (21
and 47).
"""

import os

import jax
import numpy as np
import pytest

import tests.shared_data as shared_data
from mpnet_jax.core import metrics, splines
from mpnet_jax.data import mbm
from mpnet_jax.robots import body_spheres
from mpnet_jax.robots.panda import panda


@pytest.fixture(scope="module")
def arm_and_cloud():
  robot = panda(
    urdf=os.path.join(shared_data.PANDA_MBM, "panda_spherized.urdf"),
    srdf=os.path.join(shared_data.PANDA_MBM, "panda.srdf"),
  )
  problem = mbm.load_problems(shared_data.PANDA_MBM, families=("table_pick",))[0]
  cloud = np.asarray(mbm.sample_cloud(problem.world, 2000, seed=0), np.float32)
  return robot, problem.world, cloud


def _margin_f64(robot, q, cloud):
  """`[P, N]`: each state's least (distance to the cloud - radius) over its spheres, float64
  brute force, a block of states at a time (the whole `[P, N, B, M, 3]` would be 5.6 GB)."""
  centres, radii = body_spheres(robot, np.asarray(q, np.float64))
  cloud = np.asarray(cloud, np.float64)
  flat = centres.reshape(-1, *centres.shape[-2:])  # [P * N, B, 3]
  margins = []
  for block in np.array_split(flat, max(1, len(flat) // 50)):
    d = np.sqrt(((block[..., None, :] - cloud) ** 2).sum(-1)).min(-1)  # [n, B]
    margins.append((d - radii).min(-1))
  return np.concatenate(margins).reshape(centres.shape[:-2])


def test_evaluate_paths_collision_fraction_on_the_arm_is_float64_s(arm_and_cloud):
  robot, world, cloud = arm_and_cloud
  rng = np.random.default_rng(0)
  lower, upper = np.asarray(robot.lower), np.asarray(robot.upper)
  points = (lower + (upper - lower) * rng.random((2, 32, 7))).astype(np.float32)
  mask = np.ones((2, 32), bool)
  eps = np.float32(0.0128)
  n = 1000
  dense = jax.jit(jax.vmap(lambda p, m: splines.resample_path(p, n, m, 2)))(points, mask)
  margin = _margin_f64(robot, dense, cloud)
  near = margin <= float(eps)  # some sphere within eps of the cloud
  assert 0 < near.sum() < near.size  # both kinds of state are there
  # States within float32 rounding (1 um) of the threshold may go either way.
  surely = (margin <= float(eps) - 1e-6).sum(-1)
  maybe = (margin <= float(eps) + 1e-6).sum(-1)
  measure = lambda p, m: metrics.evaluate_paths(
    p,
    m,
    np.ones(2, bool),
    p,
    m,
    cloud,
    eps,
    num_points_collision=n,
    robot=robot,
    world=world,
    resolution=0.05,
  )
  for _ in range(2):  # each compilation of 0.10.2 went wrong its own way
    frac = jax.jit(measure)(points, mask).collision_fraction
    got = np.round(np.asarray(frac) * n).astype(int)
    assert np.all(surely <= got) and np.all(got <= maybe), (got, near.sum(-1))
    jax.clear_caches()
