"""A planar 3-link arm written outside the library: the robot the library has never seen.

Links of length 1 from a base at the origin, joints in [-pi, pi], four spheres
of radius 0.15 along each link. `fk` follows its input's array namespace, so
the same function serves JAX and float64 NumPy.
"""

import numpy as np

from mpnet_jax import robots

LINK = 1.0
RADIUS = 0.15
FRACTIONS = np.array([0.25, 0.5, 0.75, 1.0])


def fk(q):
  """`q [..., 3] -> centres [..., 12, 2]`."""
  xp = robots.array_namespace(q)
  angles = xp.cumsum(q, axis=-1)  # [..., 3]
  steps = LINK * xp.stack([xp.cos(angles), xp.sin(angles)], axis=-1)  # [..., 3, 2]
  joints = xp.cumsum(steps, axis=-2) - steps  # Each link's base.
  fractions = xp.asarray(FRACTIONS, q.dtype)
  spheres = joints[..., :, None, :] + fractions[:, None] * steps[..., :, None, :]  # [..., 3, 4, 2]
  return spheres.reshape(*q.shape[:-1], 12, 2)


def arm():
  """The arm as a `Robot`; the first and last links' spheres are a self pair set."""
  pairs = [(i, j) for i in range(4) for j in range(8, 12)]
  return robots.make_robot(
    -np.pi * np.ones(3), np.pi * np.ones(3), fk, np.full(12, RADIUS), pairs, name="planar3"
  )


def fk_reference(q):
  """Brute force float64 forward kinematics, one configuration at a time."""
  out = []
  x = y = angle = 0.0
  for j in range(3):
    angle += float(q[j])
    for f in FRACTIONS:
      out.append((x + f * LINK * np.cos(angle), y + f * LINK * np.sin(angle)))
    x += LINK * np.cos(angle)
    y += LINK * np.sin(angle)
  return np.array(out)
