"""What moves: robots as pytree records (`Robot`) with free pure functions over them.

- `Robot(lower, upper, fk, radii, self_pairs)`: limits, a body of spheres and
  the sphere pairs checked for self-collision;
- `body_spheres(robot, q)`: `q [..., n] -> (centres [..., B, W], radii [B])`;
- `point_robot(bounds)`: one sphere of radius 0 at `q` (Simple2D, Complex3D).
"""

from mpnet_jax.robots.robot import (
  Robot,
  array_namespace,
  body_spheres,
  free_point,
  make_robot,
  point_fk,
  point_robot,
  within_limits,
)

__all__ = (
  "Robot",
  "array_namespace",
  "body_spheres",
  "free_point",
  "make_robot",
  "point_fk",
  "point_robot",
  "within_limits",
)
