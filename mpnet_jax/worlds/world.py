"""What a robot moves among: the `World` record (bounds, obstacle primitives, point cloud).

A world is a pytree record. Obstacles are primitives: boxes (axis-aligned, or
rotated by `box_rotations`), spheres and cylinders (3D only); the point cloud
is what a sensor sees of them, the input of ENet and of the collision term.
Arrays are host NumPy (float64) when built here; jitted code casts them to
the dtype of the configurations it checks.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from flax import struct


@struct.dataclass
class World:
  """A workspace with obstacle primitives and a point cloud.

  Attributes:
    bounds: `[W, 2]` workspace low and high per axis.
    box_centers: `[K, W]` box centres.
    box_sizes: `[K, W]` full edge lengths (>= 0).
    box_rotations: `[K, W, W]` rotation of each box (columns: its axes in the
      world frame), or None for axis-aligned boxes.
    sphere_centers: `[S, W]`.
    sphere_radii: `[S]`.
    cylinder_centers: `[C, 3]` (`[0, W]` in 2D).
    cylinder_rotations: `[C, 3, 3]`; the cylinder's axis is its local z.
    cylinder_radii: `[C]`.
    cylinder_heights: `[C]` full lengths along the axis.
    cloud: `[M, W]` obstacle points, or None.
    margin: static padding of every obstacle (a body sphere collides within
      `margin` of one); 0 by default. A sphere of radius r against a padded
      obstacle is the sphere of radius `r + margin` against the obstacle, so
      the tests stay exact.
  """

  bounds: Any  # [W, 2]
  box_centers: Any  # [K, W]
  box_sizes: Any  # [K, W]
  box_rotations: Any  # [K, W, W] or None
  sphere_centers: Any  # [S, W]
  sphere_radii: Any  # [S]
  cylinder_centers: Any  # [C, 3]
  cylinder_rotations: Any  # [C, 3, 3]
  cylinder_radii: Any  # [C]
  cylinder_heights: Any  # [C]
  cloud: Any = None  # [M, W]
  margin: float = struct.field(pytree_node=False, default=0.0)

  @property
  def dim(self) -> int:
    """The workspace dimension W."""
    return int(np.shape(self.bounds)[0])

  @property
  def only_axis_aligned_boxes(self) -> bool:
    """True when every obstacle is an axis-aligned box (the point robot's exact slab case)."""
    return (
      self.box_rotations is None
      and np.shape(self.sphere_radii)[0] == 0
      and np.shape(self.cylinder_radii)[0] == 0
    )

  def with_cloud(self, cloud: Any) -> World:
    """The same world with point cloud `cloud [M, W]`."""
    cloud = np.asarray(cloud, np.float64)
    if cloud.ndim != 2 or cloud.shape[1] != self.dim:
      raise ValueError(f"`cloud` must have shape [M, {self.dim}], got {cloud.shape}.")
    return self.replace(cloud=cloud)


def _array(name: str, value: Any, shape: tuple, *, nonneg: bool = False) -> np.ndarray:
  arr = np.asarray(value, np.float64)
  if arr.size == 0:
    arr = arr.reshape(shape)
  if arr.shape != shape:
    raise ValueError(f"`{name}` has shape {arr.shape}, expected {shape}.")
  if not np.all(np.isfinite(arr)):
    raise ValueError(f"`{name}` must be finite.")
  if nonneg and np.any(arr < 0):
    raise ValueError(f"`{name}` must be >= 0, got min {arr.min()}.")
  return arr


def _rotations(name: str, value: Any, count: int, dim: int) -> np.ndarray:
  rot = _array(name, value, (count, dim, dim))
  err = np.abs(np.einsum("kij,kil->kjl", rot, rot) - np.eye(dim)).max(initial=0.0)
  if err > 1e-6:
    raise ValueError(f"`{name}` must hold rotation matrices (R^T R = I); off by {err:.3g}.")
  return rot


def make_world(
  bounds: Any,
  *,
  box_centers: Any = (),
  box_sizes: Any = (),
  box_rotations: Any | None = None,
  sphere_centers: Any = (),
  sphere_radii: Any = (),
  cylinder_centers: Any = (),
  cylinder_rotations: Any = (),
  cylinder_radii: Any = (),
  cylinder_heights: Any = (),
  cloud: Any | None = None,
  margin: float = 0.0,
) -> World:
  """Builds a `World`, checking every shape and value (float64 NumPy arrays).

  Raises:
    ValueError: naming the field, the shape or value seen and the one expected.
  """
  bounds = np.asarray(bounds, np.float64)
  if bounds.ndim != 2 or bounds.shape[1] != 2 or bounds.shape[0] not in (2, 3):
    raise ValueError(f"`bounds` must have shape [W, 2] with W = 2 or 3, got {bounds.shape}.")
  if not np.all(bounds[:, 1] > bounds[:, 0]):
    raise ValueError(f"`bounds` must have low < high in every row, got {bounds.tolist()}.")
  w = bounds.shape[0]
  k = int(np.size(box_centers) // w)
  centers = _array("box_centers", box_centers, (k, w))
  sizes = _array("box_sizes", box_sizes, (k, w), nonneg=True)
  rotations = None if box_rotations is None else _rotations("box_rotations", box_rotations, k, w)
  s = int(np.size(sphere_radii))
  s_centers = _array("sphere_centers", sphere_centers, (s, w))
  s_radii = _array("sphere_radii", sphere_radii, (s,), nonneg=True)
  c = int(np.size(cylinder_radii))
  if c and w != 3:
    raise ValueError("cylinders need a 3D workspace.")
  c_centers = _array("cylinder_centers", cylinder_centers, (c, 3))
  c_rot = _rotations("cylinder_rotations", cylinder_rotations, c, 3)
  c_radii = _array("cylinder_radii", cylinder_radii, (c,), nonneg=True)
  c_heights = _array("cylinder_heights", cylinder_heights, (c,), nonneg=True)
  margin = float(margin)
  if not (np.isfinite(margin) and margin >= 0):
    raise ValueError(f"`margin` must be finite and >= 0, got {margin}.")
  world = World(
    bounds,
    centers,
    sizes,
    rotations,
    s_centers,
    s_radii,
    c_centers,
    c_rot,
    c_radii,
    c_heights,
    margin=margin,
  )
  return world if cloud is None else world.with_cloud(cloud)


def box_world(bounds: Any, centers: Any, sizes: Any, *, cloud: Any | None = None) -> World:
  """A world of closed axis-aligned boxes.

  Args:
    bounds: `[W, 2]` workspace bounds.
    centers: `[K, W]` box centres.
    sizes: `[K, W]` full edge lengths.
    cloud: optional `[M, W]` point cloud.

  Returns:
    The `World`.
  """
  return make_world(bounds, box_centers=centers, box_sizes=sizes, cloud=cloud)


# Where `pad_world` puts its empty obstacles: far outside any workspace (m or units).
PAD_DISTANCE = 1e4


def pad_world(world: World, *, boxes: int = 0, spheres: int = 0, cylinders: int = 0) -> World:
  """`world` with empty obstacles (size 0, `PAD_DISTANCE` away) up to these counts.

  Worlds of one padded shape share one compiled check (for example a batch
  of MotionBenchMaker scenes of several families); the padding meets no
  body within `PAD_DISTANCE / 2` of the origin, whatever the margin.

  Raises:
    ValueError: when the world already has more obstacles of a kind.
  """
  dim = world.dim
  have = {
    "boxes": np.shape(world.box_sizes)[0],
    "spheres": np.shape(world.sphere_radii)[0],
    "cylinders": np.shape(world.cylinder_radii)[0],
  }
  want = {"boxes": boxes, "spheres": spheres, "cylinders": cylinders}
  for kind in have:
    if want[kind] < have[kind]:
      raise ValueError(f"The world has {have[kind]} {kind}, more than the {want[kind]} asked for.")
  if cylinders and dim != 3:
    raise ValueError("cylinders need a 3D workspace.")
  far = lambda n, w: np.full((n, w), PAD_DISTANCE)
  nb, ns, nc = (want[k] - have[k] for k in ("boxes", "spheres", "cylinders"))
  eye = lambda n, w: np.tile(np.eye(w), (n, 1, 1))
  rot = world.box_rotations
  return world.replace(
    box_centers=np.concatenate([world.box_centers, far(nb, dim)]),
    box_sizes=np.concatenate([world.box_sizes, np.zeros((nb, dim))]),
    box_rotations=None if rot is None else np.concatenate([rot, eye(nb, dim)]),
    sphere_centers=np.concatenate([world.sphere_centers, far(ns, dim)]),
    sphere_radii=np.concatenate([world.sphere_radii, np.zeros(ns)]),
    cylinder_centers=np.concatenate([world.cylinder_centers, far(nc, 3)]),
    cylinder_rotations=np.concatenate([world.cylinder_rotations, eye(nc, 3)]),
    cylinder_radii=np.concatenate([world.cylinder_radii, np.zeros(nc)]),
    cylinder_heights=np.concatenate([world.cylinder_heights, np.zeros(nc)]),
  )


def select_obstacles(world: World, *, boxes: Any, spheres: Any, cylinders: Any) -> World:
  """`world` with only the obstacles each `[K]` bool mask (per primitive kind) keeps."""
  rot = world.box_rotations
  return world.replace(
    box_centers=np.asarray(world.box_centers)[boxes],
    box_sizes=np.asarray(world.box_sizes)[boxes],
    box_rotations=None if rot is None else np.asarray(rot)[boxes],
    sphere_centers=np.asarray(world.sphere_centers)[spheres],
    sphere_radii=np.asarray(world.sphere_radii)[spheres],
    cylinder_centers=np.asarray(world.cylinder_centers)[cylinders],
    cylinder_rotations=np.asarray(world.cylinder_rotations)[cylinders],
    cylinder_radii=np.asarray(world.cylinder_radii)[cylinders],
    cylinder_heights=np.asarray(world.cylinder_heights)[cylinders],
  )


def unpad_world(world: World) -> World:
  """`world` without `pad_world`'s empty obstacles (size 0, `PAD_DISTANCE` away), for drawing."""
  far = lambda c: np.all(np.abs(np.asarray(c)) >= PAD_DISTANCE / 2, axis=-1)
  return select_obstacles(
    world,
    boxes=~(far(world.box_centers) & np.all(np.asarray(world.box_sizes) == 0, axis=-1)),
    spheres=~(far(world.sphere_centers) & (np.asarray(world.sphere_radii) == 0)),
    cylinders=~(far(world.cylinder_centers) & (np.asarray(world.cylinder_radii) == 0)),
  )


def stack_worlds(worlds: Any) -> World:
  """One `World` with a leading `[E]` axis on every array, from E worlds of one dimension.

  Each world is first padded (`pad_world`) to the most boxes, spheres and
  cylinders of any of them, so that one compiled check serves every row
  (`jax.tree_util.tree_map(lambda a: a[e], stacked)` is world `e`, padded).
  Axis-aligned boxes get identity rotations when another world's are rotated.
  Clouds are stacked when every world has one of the same size, else dropped.

  Raises:
    ValueError: for no worlds, or worlds of different dimensions or margins.
  """
  worlds = list(worlds)
  if not worlds:
    raise ValueError("`stack_worlds` needs at least one world.")
  dims = {w.dim for w in worlds}
  margins = {w.margin for w in worlds}
  if len(dims) != 1 or len(margins) != 1:
    raise ValueError(
      f"The worlds must share one dimension and margin; got dimensions {sorted(dims)} and "
      f"margins {sorted(margins)}."
    )
  counts = {
    kind: max(np.shape(getattr(w, field))[0] for w in worlds)
    for kind, field in (
      ("boxes", "box_sizes"),
      ("spheres", "sphere_radii"),
      ("cylinders", "cylinder_radii"),
    )
  }
  rotated = any(w.box_rotations is not None for w in worlds)
  dim = dims.pop()
  eye = lambda w: np.tile(np.eye(dim), (np.shape(w.box_sizes)[0], 1, 1))
  clouds = {None if w.cloud is None else np.shape(w.cloud) for w in worlds}
  keep_cloud = len(clouds) == 1 and None not in clouds
  padded = []
  for w in worlds:
    if rotated and w.box_rotations is None:
      w = w.replace(box_rotations=eye(w))
    if not keep_cloud:
      w = w.replace(cloud=None)
    padded.append(pad_world(w, **counts))
  return jax.tree_util.tree_map(lambda *a: np.stack(a), *padded)
