"""What moves: the `Robot` record (limits, spheres, self-collision pairs) and its free functions.

A robot is a pytree record, as brax's `System`; operations on it are free
pure functions (`body_spheres(robot, q)`), so a robot can be closed over, passed
through `jax.jit` or mapped with `jax.vmap` like any other pytree.

The body is a set of B collision spheres whose centres are a pure function of
the configuration, `fk(q [n]) -> centres [B, W]` in the W-dimensional workspace.
`fk` is written against the array namespace of its input (`numpy` in, `numpy`
out; `jax.numpy` in, `jax.numpy` out), so the same forward kinematics serves the
jitted float32 checks and the float64 NumPy re-checks on the host.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

FkFn = Callable[[Any], Any]


def array_namespace(*xs: Any):
  """`jax.numpy` if any of `xs` is a JAX array (or tracer), else `numpy`."""
  return jnp if any(isinstance(x, jax.Array) for x in xs) else np


@struct.dataclass
class Robot:
  """A robot: joint limits, a body of spheres, and the sphere pairs checked for self-collision.

  The limits and radii are pytree leaves; `fk`, the self pairs, the name and the
  largest joint range are static, so a robot may be closed over or passed to
  `jax.jit` as an argument alike.

  Attributes:
    lower: `[n]` lower joint limits (n = DOF).
    upper: `[n]` upper joint limits.
    fk: static, pure `q [n] -> centres [B, W]` of the body's spheres in the
      workspace; it must broadcast over leading axes (`q [..., n] ->
      [..., B, W]`, checked by `make_robot`) and follow its input's array
      namespace (see `array_namespace`). `point_fk` is a point: its one
      sphere has radius 0.
    radii: `[B]` sphere radii (0 for a point).
    self_pairs: `[P, 2]` int sphere-index pairs checked against each other
      (`[0, 2]` for none); held static, as a tuple of pairs.
    name: a label for messages and tables (static).
    span: the largest joint range `max(upper - lower)` (static; `make_robot`
      sets it), which sizes the discretised segment checks.
    groups: static `[B]` rigid group of each sphere (a link), or `()` for
      none. The float64 host checks test a group's bounding sphere first and
      its member spheres only where it is near an obstacle or another group.
    group_radii: static `[G]` radius of each group's bounding sphere about
      its member centres' mean (`make_robot` computes it and checks that each
      group is rigid).
  """

  lower: Any  # [n]
  upper: Any  # [n]
  fk: FkFn = struct.field(pytree_node=False)
  radii: Any  # [B]
  self_pairs: Any = struct.field(pytree_node=False)  # [P, 2] int, as a tuple of pairs
  name: str = struct.field(pytree_node=False, default="robot")
  span: float = struct.field(pytree_node=False, default=math.nan)
  groups: tuple = struct.field(pytree_node=False, default=())
  group_radii: tuple = struct.field(pytree_node=False, default=())

  def __post_init__(self):
    if not isinstance(self.self_pairs, tuple):
      pairs = np.asarray(self.self_pairs, np.int64).reshape(-1, 2)
      object.__setattr__(self, "self_pairs", tuple((int(i), int(j)) for i, j in pairs))

  @property
  def pairs(self) -> np.ndarray:
    """`self_pairs` as a `[P, 2]` int32 array."""
    return np.asarray(self.self_pairs, np.int32).reshape(-1, 2)

  @property
  def dof(self) -> int:
    """The configuration dimension n."""
    return int(np.shape(self.lower)[-1])

  @property
  def num_spheres(self) -> int:
    """The number of body spheres B."""
    return int(np.shape(self.radii)[-1])

  @property
  def workspace_dim(self) -> int:
    """The workspace dimension W of the sphere centres."""
    return int(jax.eval_shape(self.fk, jax.ShapeDtypeStruct((self.dof,), jnp.float32)).shape[-1])

  @property
  def is_point(self) -> bool:
    """Whether the robot is a point of its workspace (`point_robot`): exact segment tests apply."""
    return self.fk is point_fk


def make_robot(
  lower: Any,
  upper: Any,
  fk: FkFn,
  radii: Any,
  self_pairs: Any = None,
  *,
  name: str = "robot",
  groups: Any = None,
) -> Robot:
  """Builds a `Robot` from host arrays, checking every shape and value.

  Args:
    lower: `[n]` finite lower limits.
    upper: `[n]` finite upper limits, each > its lower limit.
    fk: forward kinematics, `q [..., n] -> [..., B, W]` (see `Robot`).
    radii: `[B]` radii >= 0.
    self_pairs: `[P, 2]` int indices into the spheres, or None for none.
    name: a label.
    groups: optional `[B]` int rigid group (link) of each sphere, for the host
      checks' bounding spheres; the distances within a group must not depend
      on `q`.

  Returns:
    The `Robot`, its arrays float64 / int32 NumPy.

  Raises:
    ValueError: naming the field, the shape or value seen and the one expected.
  """
  lower = np.asarray(lower, np.float64)
  upper = np.asarray(upper, np.float64)
  if lower.ndim != 1 or lower.shape != upper.shape or lower.size == 0:
    raise ValueError(
      f"`lower` {lower.shape} and `upper` {upper.shape} must both have shape [n] with n >= 1."
    )
  if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
    raise ValueError("`lower` and `upper` must be finite.")
  bad = np.flatnonzero(~(upper > lower))
  if bad.size:
    j = int(bad[0])
    raise ValueError(f"joint {j}: `upper` {upper[j]} must exceed `lower` {lower[j]}.")
  radii = np.asarray(radii, np.float64)
  if radii.ndim != 1 or radii.size == 0:
    raise ValueError(f"`radii` must have shape [B] with B >= 1, got {radii.shape}.")
  if not np.all(np.isfinite(radii)) or np.any(radii < 0):
    raise ValueError("`radii` must be finite and >= 0.")
  if fk is point_fk and np.any(radii != 0):
    raise ValueError("`point_fk` is a point (radius 0); a ball needs an `fk` of its own.")
  mid = 0.5 * (lower + upper)
  centres = np.asarray(fk(mid))
  if centres.ndim != 2 or centres.shape[0] != radii.size or centres.shape[1] not in (2, 3):
    raise ValueError(
      f"`fk(q)` returned shape {centres.shape}; expected [B, W] = [{radii.size}, 2 or 3]."
    )
  batch = np.stack([lower, mid])
  batched = np.asarray(fk(batch))
  if batched.shape != (2, *centres.shape) or not np.allclose(batched[1], centres):
    raise ValueError(
      f"`fk` must broadcast over leading axes: `fk(q [2, n])` returned shape {batched.shape} "
      f"(expected {(2, *centres.shape)}) or values other than `fk(q)`'s."
    )
  if self_pairs is None:
    self_pairs = np.zeros((0, 2), np.int32)
  self_pairs = np.asarray(self_pairs).astype(np.int32).reshape(-1, 2)
  if self_pairs.size and (self_pairs.min() < 0 or self_pairs.max() >= radii.size):
    raise ValueError(f"`self_pairs` must index the {radii.size} spheres.")
  span = float(np.max(upper - lower))
  group_ids, group_radii = _groups(groups, radii, [centres, np.asarray(batched[0])])
  return Robot(
    lower,
    upper,
    fk,
    radii,
    self_pairs,
    name=name,
    span=span,
    groups=group_ids,
    group_radii=group_radii,
  )


def _groups(groups: Any, radii: np.ndarray, poses: list[np.ndarray]) -> tuple[tuple, tuple]:
  """`(groups, bounding radii)`, checking that each group is rigid across `poses`."""
  if groups is None:
    return (), ()
  ids = np.asarray(groups)
  if ids.shape != radii.shape or not np.issubdtype(ids.dtype, np.integer) or ids.min() < 0:
    raise ValueError(f"`groups` must be [B] = [{radii.size}] ints >= 0, got {ids.shape}.")
  ids = np.unique(ids, return_inverse=True)[1].reshape(-1)
  bounds = []
  for pose in poses:
    per = []
    for g in range(ids.max() + 1):
      members = pose[ids == g]
      mean = members.mean(axis=0)
      per.append(np.max(np.linalg.norm(members - mean, axis=-1) + radii[ids == g]))
    bounds.append(per)
  bounds = np.asarray(bounds)
  if np.max(np.abs(bounds - bounds[0])) > 1e-9:
    raise ValueError("`groups` must be rigid: a group's sphere distances change with `q`.")
  return tuple(int(i) for i in ids), tuple(float(r) for r in bounds.max(axis=0))


def point_fk(q: Any) -> Any:
  """The point robot's forward kinematics: one sphere at `q` (`[..., W] -> [..., 1, W]`)."""
  return q[..., None, :]


def point_robot(bounds: Any, *, name: str = "point") -> Robot:
  """A point of the workspace: one sphere of radius 0 at `q`, limited to `bounds`.

  Simple2D and Complex3D use it; for it, a configuration is a point of the
  workspace and segment checks are exact (`mpnet_jax.worlds.segment_collides`).

  Args:
    bounds: `[W, 2]` low and high per axis (W = 2 or 3).
    name: a label.

  Returns:
    The `Robot`, with `lower = bounds[:, 0]`, `upper = bounds[:, 1]`.
  """
  bounds = np.asarray(bounds, np.float64)
  if bounds.ndim != 2 or bounds.shape[1] != 2 or bounds.shape[0] not in (2, 3):
    raise ValueError(f"`bounds` must have shape [W, 2] with W = 2 or 3, got {bounds.shape}.")
  return make_robot(bounds[:, 0], bounds[:, 1], point_fk, np.zeros(1), None, name=name)


def free_point(dim: int, bounds: Any | None = None) -> Robot:
  """A point robot of a `dim`-dimensional space, unchecked: the checkers' internal point.

  Unlike `point_robot`, `bounds` may have any number of rows and be traced;
  without `bounds` the limits are infinite (no limit check).
  """
  lim = np.tile(np.array([[-np.inf, np.inf]]), (dim, 1)) if bounds is None else bounds
  return Robot(lim[:, 0], lim[:, 1], point_fk, np.zeros(1), ())


def body_spheres(robot: Robot, q: Any) -> tuple[Any, Any]:
  """The body's spheres at configurations `q`.

  Args:
    robot: the robot.
    q: `[..., n]` configurations (NumPy or JAX; the result follows).

  Returns:
    `(centres [..., B, W], radii [B])`.
  """
  if np.shape(q)[-1:] != (robot.dof,):
    raise ValueError(f"`q` has shape {np.shape(q)}; expected [..., {robot.dof}] for {robot.name}.")
  xp = array_namespace(q)
  centres = robot.fk(q)
  return centres, xp.asarray(robot.radii, centres.dtype)


def within_limits(robot: Robot, q: Any) -> Any:
  """`[...]` bool: every joint of `q [..., n]` lies in `[lower, upper]` (NaN is outside)."""
  xp = array_namespace(q)
  lower = xp.asarray(robot.lower, q.dtype)
  upper = xp.asarray(robot.upper, q.dtype)
  return xp.all((q >= lower) & (q <= upper), axis=-1)
