"""Figures of a robot arm among 3D obstacles (e.g. the Panda in MotionBenchMaker's scenes).

- `plot_world_3d`: a `World`'s primitives (rotated boxes, cylinders, spheres)
  and its point cloud, with equal scaling of the three axes.
- `plot_arm`: the arm at one configuration as its collision spheres (true
  radii), those that meet an obstacle in red, over the world.
- `plot_arm_path`: a joint-space path as a few overlaid arms, evenly spaced
  along its joint-space length and fading in from start to goal, with the
  end-effector's trace.
- `plot_joint_angles`: each joint's angle against the path's cumulative
  joint-space length, with its limits.

Helpers they share: `sphere_hits` (which body spheres meet an obstacle),
`path_lengths` / `interpolate_path` (a path by joint-space length),
`end_effector_spheres` and `auto_view` (the default camera).

Each function takes an optional Axes (3D for the first three) and returns its
Figure; without one it builds a `matplotlib.figure.Figure` directly (no pyplot,
no global state). Red is kept for collisions: the cloud is drawn in grey. The
artists carry gids (`'box'`, `'cylinder'`, `'sphere'`, `'cloud'`,
`'arm_sphere'`, `'ee_trace'`) so they can be picked out of a figure. The
collision colouring is the float64 NumPy form of
`mpnet_jax.worlds.collision.obstacles_hit`, per sphere (self-collisions are
not coloured).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.figure import Figure

from mpnet_jax.robots.robot import Robot, body_spheres
from mpnet_jax.worlds.collision import obstacles_hit
from mpnet_jax.worlds.world import World

COLLISION_COLOUR = "red"
OBSTACLE_COLOUR = "0.6"
CLOUD_COLOUR = "0.25"
# Sphere meshes: points around (longitude) and from pole to pole (latitude).
_SPHERE_MESH = (13, 8)
_CYLINDER_SIDES = 24


def _axes_3d(ax: Any | None, figsize: tuple[float, float] = (6.5, 6.0)) -> Any:
  """`ax` when it is 3D; a new Figure's 3D Axes when None."""
  if ax is None:
    fig = Figure(figsize=figsize, layout="constrained")
    return fig.add_subplot(projection="3d")
  if getattr(ax, "name", None) != "3d":
    raise ValueError(f"`ax` must be a 3D Axes (projection='3d'), got {type(ax).__name__}.")
  return ax


def _sphere_mesh(centre: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """`x, y, z [V, U]` of a coarse mesh of the sphere `(centre [3], radius)`."""
  around, poles = _SPHERE_MESH
  u = np.linspace(0.0, 2.0 * np.pi, around)[None, :]
  v = np.linspace(0.0, np.pi, poles)[:, None]
  x = centre[0] + radius * np.sin(v) * np.cos(u)
  y = centre[1] + radius * np.sin(v) * np.sin(u)
  z = centre[2] + radius * np.cos(v) * np.ones_like(u)
  return x, y, z


def _draw_spheres(ax: Any, centres: np.ndarray, radii: np.ndarray, colours: list, **kw) -> None:
  """One `plot_surface` per sphere `(centres [S, 3], radii [S])`, in `colours[s]`."""
  for c, r, colour in zip(centres, radii, colours, strict=True):
    x, y, z = _sphere_mesh(c, r)
    ax.plot_surface(x, y, z, color=colour, linewidth=0, antialiased=False, shade=True, **kw)


def _box_faces(centre: np.ndarray, size: np.ndarray, rotation: np.ndarray) -> np.ndarray:
  """`[6, 4, 3]` faces of a box (columns of `rotation` are its axes), corners in loop order."""
  signs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64)  # a square, in order
  half = 0.5 * size
  faces = []
  for axis in range(3):
    a, b = [k for k in range(3) if k != axis]
    for side in (-1.0, 1.0):
      local = np.zeros((4, 3))
      local[:, axis] = side * half[axis]
      local[:, a] = signs[:, 0] * half[a]
      local[:, b] = signs[:, 1] * half[b]
      faces.append(local @ rotation.T + centre)
  return np.asarray(faces)


def _cylinder_faces(centre, rotation, radius, height) -> np.ndarray:
  """`[3 T, 4, 3]` faces of a cylinder (its axis: local z): T side quads and 2 T cap triangles.

  Every face has 4 vertices (a cap's triangle repeats its last), so matplotlib
  takes them as one array: a ragged list makes it pad with `np.empty`, whose
  garbage then enters the Axes' autoscaling (an infinite limit, at random).
  """
  t = np.linspace(0.0, 2.0 * np.pi, _CYLINDER_SIDES + 1)
  ring = np.stack([radius * np.cos(t), radius * np.sin(t), np.zeros_like(t)], -1)  # [T+1, 3]
  lo = ring + np.array([0.0, 0.0, -0.5 * height])
  hi = ring + np.array([0.0, 0.0, 0.5 * height])
  sides = np.stack([lo[:-1], lo[1:], hi[1:], hi[:-1]], 1)  # [T, 4, 3]
  caps = [  # [T, 4, 3] each: (the cap's centre, ring[i], ring[i+1], ring[i+1])
    np.stack([np.broadcast_to([0.0, 0.0, z], end[:-1].shape), end[:-1], end[1:], end[1:]], 1)
    for z, end in ((-0.5 * height, lo), (0.5 * height, hi))
  ]
  return np.concatenate([sides, *caps]) @ rotation.T + centre


def _boxes(world: World) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
  """`(centre, size, rotation)` of each box (identity rotations for axis-aligned boxes)."""
  centres, sizes = np.asarray(world.box_centers), np.asarray(world.box_sizes)
  rots = world.box_rotations
  rots = np.tile(np.eye(3), (centres.shape[0], 1, 1)) if rots is None else np.asarray(rots)
  return list(zip(centres, sizes, rots, strict=True))


def _cylinders(world: World) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
  """`(centre, rotation, radius, height)` of each cylinder."""
  return list(
    zip(
      np.asarray(world.cylinder_centers),
      np.asarray(world.cylinder_rotations),
      np.asarray(world.cylinder_radii),
      np.asarray(world.cylinder_heights),
      strict=True,
    )
  )


def _world_points(world: World, *, cloud: bool) -> np.ndarray:
  """`[P, 3]` points spanning everything `plot_world_3d` draws (for the axis limits)."""
  pts = [np.zeros((0, 3))]
  for c, size, rot in _boxes(world):
    pts.append(_box_faces(c, size, rot).reshape(-1, 3))
  for c, r in zip(np.asarray(world.sphere_centers), np.asarray(world.sphere_radii), strict=True):
    pts.append(c + r * np.array([[-1.0, -1, -1], [1, 1, 1]]))
  for c, rot, r, h in _cylinders(world):
    pts.append(np.concatenate(_cylinder_faces(c, rot, r, h)))
  if cloud and world.cloud is not None:
    pts.append(np.asarray(world.cloud, np.float64))
  return np.concatenate(pts)


def _equal_axes(ax: Any, points: np.ndarray, pad: float = 0.03) -> None:
  """Limits around `points [P, 3]` with one scale on all three axes (box aspect = ranges)."""
  points = points[np.all(np.isfinite(points), axis=1)]
  if points.shape[0] == 0:
    return
  lo, hi = points.min(0), points.max(0)
  span = np.maximum(hi - lo, 1e-3)
  margin = pad * span.max()
  lo, hi = lo - margin, hi + margin
  ax.set_xlim(lo[0], hi[0])
  ax.set_ylim(lo[1], hi[1])
  ax.set_zlim(lo[2], hi[2])
  ax.set_box_aspect(tuple(hi - lo))
  ax.set_xlabel("x (m)")
  ax.set_ylabel("y (m)")
  ax.set_zlabel("z (m)")


def auto_view(world: World) -> tuple[float, float]:
  """`(elev, azim)` looking over the robot's base (the origin) at the obstacles, 40 deg aside.

  The camera sits opposite the centroid of the obstacle centres, seen from
  the origin, turned 40 degrees about the vertical, 25 degrees up: the arm
  stands in front of what it reaches for, seen half from the side.
  """
  centres = [np.asarray(world.box_centers), np.asarray(world.sphere_centers)]
  centres.append(np.asarray(world.cylinder_centers))
  centres = np.concatenate([c.reshape(-1, 3) for c in centres])
  if centres.shape[0] == 0:
    return 25.0, -60.0
  c = centres.mean(0)
  if np.hypot(c[0], c[1]) < 1e-6:
    return 25.0, -60.0
  return 25.0, float(np.degrees(np.arctan2(-c[1], -c[0]))) - 40.0


def _set_view(ax: Any, world: World, view: tuple[float, float] | None) -> None:
  elev, azim = auto_view(world) if view is None else view
  ax.view_init(elev=elev, azim=azim)


def _draw_world(ax: Any, world: World, *, cloud: bool, alpha: float) -> None:
  from mpl_toolkits.mplot3d.art3d import Poly3DCollection

  if world.dim != 3:
    raise ValueError(f"`world` must be 3D, got dimension {world.dim}.")
  for c, size, rot in _boxes(world):
    poly = Poly3DCollection(
      _box_faces(c, size, rot),
      facecolors=OBSTACLE_COLOUR,
      edgecolors="0.35",
      linewidth=0.4,
      alpha=alpha,
      shade=True,
    )
    poly.set_gid("box")
    ax.add_collection3d(poly)
  for c, rot, r, h in _cylinders(world):
    poly = Poly3DCollection(
      _cylinder_faces(c, rot, r, h),
      facecolors=OBSTACLE_COLOUR,
      linewidth=0,
      alpha=alpha,
      shade=True,
    )
    poly.set_gid("cylinder")
    ax.add_collection3d(poly)
  centres, radii = np.asarray(world.sphere_centers), np.asarray(world.sphere_radii)
  if radii.shape[0]:
    _draw_spheres(ax, centres, radii, [OBSTACLE_COLOUR] * radii.shape[0], alpha=alpha, gid="sphere")
  if cloud and world.cloud is not None:
    pts = np.asarray(world.cloud)
    ax.scatter(*pts.T, s=0.5, color=CLOUD_COLOUR, alpha=0.5, depthshade=False, gid="cloud")


def plot_world_3d(
  world: World,
  ax: Any | None = None,
  *,
  cloud: bool = True,
  alpha: float = 0.3,
  view: tuple[float, float] | None = None,
):
  """A 3D world's obstacle primitives and point cloud, the three axes to one scale.

  Boxes (rotated by `world.box_rotations`, if any) and cylinders are
  `Poly3DCollection`s (one per primitive, gids `'box'`, `'cylinder'`); spheres
  are surfaces (gid `'sphere'`); the cloud, when present and `cloud`, is small
  grey points (gid `'cloud'`). The axis limits span what is drawn (obstacles
  may reach outside `world.bounds`).

  Args:
    world: a 3D `World`.
    ax: a 3D Axes to draw into; None makes a new Figure.
    cloud: draw `world.cloud` when it is not None.
    alpha: the obstacles' opacity.
    view: `(elev, azim)` in degrees; None: `auto_view(world)`.

  Returns:
    The Figure of `ax`.

  Raises:
    ValueError: a world that is not 3D, or an `ax` that is not 3D.
  """
  ax = _axes_3d(ax)
  _draw_world(ax, world, cloud=cloud, alpha=alpha)
  _equal_axes(ax, _world_points(world, cloud=cloud))
  _set_view(ax, world, view)
  return ax.figure


def _configuration(robot: Robot, q: Any, name: str) -> np.ndarray:
  q = np.asarray(q, np.float64)
  if q.shape != (robot.dof,):
    raise ValueError(f"`{name}` has shape {q.shape}; expected [{robot.dof}] for {robot.name}.")
  return q


def _path(robot: Robot, path: Any) -> np.ndarray:
  """`path` as float64 `[N, n]`, its non-finite waypoints (a diverged rollout's) left out."""
  path = np.asarray(path, np.float64)
  if path.ndim != 2 or path.shape[1] != robot.dof or path.shape[0] < 1:
    raise ValueError(
      f"`path` has shape {path.shape}; expected [N, {robot.dof}] with N >= 1 for {robot.name}."
    )
  finite = np.all(np.isfinite(path), axis=1)
  if not finite.any():
    raise ValueError(f"`path` has no finite waypoint (all {len(path)} hold NaN or inf).")
  return path[finite]


def sphere_hits(robot: Robot, world: World, q: Any) -> np.ndarray:
  """`[B]` bool: body sphere b of `robot` at `q [n]` meets an obstacle of `world` (float64)."""
  centres, radii = body_spheres(robot, _configuration(robot, q, "q"))
  centres, radii = np.asarray(centres, np.float64), np.asarray(radii, np.float64)
  # Each sphere as its own body of one sphere: centres [B, 1, 3], radii [B, 1].
  return np.asarray(obstacles_hit(np, world, centres[:, None, :], radii[:, None]))


def _draw_arm(ax: Any, robot: Robot, world: World, q: np.ndarray, colour: Any, alpha: float):
  """Draws the arm's spheres at `q` (colliding ones red); returns their centres `[B, 3]`."""
  centres, radii = body_spheres(robot, q)
  centres, radii = np.asarray(centres, np.float64), np.asarray(radii, np.float64)
  if centres.shape[-1] != 3:
    raise ValueError(f"{robot.name} moves in {centres.shape[-1]}D; these figures are 3D.")
  hits = sphere_hits(robot, world, q)
  colours = [COLLISION_COLOUR if h else colour for h in hits]
  _draw_spheres(ax, centres, radii, colours, alpha=alpha, gid="arm_sphere")
  return np.concatenate([centres - radii[:, None], centres + radii[:, None]])


def plot_arm(
  robot: Robot,
  world: World,
  q: Any,
  ax: Any | None = None,
  *,
  colour: Any = "tab:blue",
  alpha: float = 0.9,
  cloud: bool = True,
  world_alpha: float = 0.3,
  view: tuple[float, float] | None = None,
):
  """The arm at configuration `q` as its collision spheres, over `plot_world_3d`.

  Each body sphere is a coarse surface of its true radius (gid
  `'arm_sphere'`, in sphere order), in `colour`, or in red where it meets an
  obstacle (`sphere_hits`).

  Args:
    robot: a robot whose spheres move in 3D (e.g. `mpnet_jax.robots.panda.panda`).
    world: a 3D `World`.
    q: `[n]` configuration.
    ax: a 3D Axes to draw into; None makes a new Figure.
    colour: the colour of free spheres.
    alpha: the spheres' opacity.
    cloud: draw the world's cloud.
    world_alpha: the obstacles' opacity.
    view: `(elev, azim)` in degrees; None: `auto_view(world)`.

  Returns:
    The Figure of `ax`.

  Raises:
    ValueError: a `q` of the wrong shape, a 2D robot or world, or an `ax` that is not 3D.
  """
  q = _configuration(robot, q, "q")
  ax = _axes_3d(ax)
  _draw_world(ax, world, cloud=cloud, alpha=world_alpha)
  extent = _draw_arm(ax, robot, world, q, colour, alpha)
  _equal_axes(ax, np.concatenate([_world_points(world, cloud=cloud), extent]))
  _set_view(ax, world, view)
  return ax.figure


def path_lengths(path: Any) -> np.ndarray:
  """`[N]` cumulative joint-space (Euclidean) length of `path [N, n]` at each waypoint."""
  path = np.asarray(path, np.float64)
  steps = np.linalg.norm(np.diff(path, axis=0), axis=-1)
  return np.concatenate([[0.0], np.cumsum(steps)])


def interpolate_path(path: Any, s: Any) -> np.ndarray:
  """`[M, n]` states of `path [N, n]` at joint-space lengths `s [M]` (piecewise linear)."""
  path = np.asarray(path, np.float64)
  at = path_lengths(path)
  s = np.clip(np.asarray(s, np.float64), 0.0, at[-1])
  if at[-1] == 0:
    return np.repeat(path[:1], s.shape[0], axis=0)
  return np.stack([np.interp(s, at, path[:, j]) for j in range(path.shape[1])], axis=-1)


def end_effector_spheres(robot: Robot) -> np.ndarray:
  """The indices of the spheres whose mean is the end effector.

  For a `KinematicChain` robot, the spheres of links named like a hand or a
  finger (the Panda's `panda_hand` and fingers); otherwise (or if none) the
  last sphere.
  """
  fk = robot.fk
  names, links = getattr(fk, "link_names", None), getattr(fk, "sphere_link", None)
  if names is not None and links is not None:
    hand = [i for i, n in enumerate(names) if "hand" in n or "finger" in n]
    idx = np.flatnonzero(np.isin(np.asarray(links), hand))
    if idx.size:
      return idx
  return np.array([robot.num_spheres - 1])


def plot_arm_path(
  robot: Robot,
  world: World,
  path: Any,
  ax: Any | None = None,
  *,
  frames: int = 5,
  colour: Any | None = None,
  alpha: tuple[float, float] = (0.2, 0.9),
  cloud: bool = True,
  world_alpha: float = 0.25,
  trace_points: int = 200,
  view: tuple[float, float] | None = None,
):
  """A joint-space path as `frames` overlaid arms and the end effector's trace.

  The frames are the path's states at `frames` evenly spaced joint-space
  lengths, start and goal included (interpolated between waypoints); their
  opacity rises linearly from `alpha[0]` at the start to `alpha[1]` at the
  goal. Each is drawn as in `plot_arm` (gid `'arm_sphere'`, colliding spheres
  red). The end effector (the mean of `end_effector_spheres`) is traced over
  `trace_points` states evenly spaced along the path (gid `'ee_trace'`), with a
  square at the start and a star at the goal.

  Args:
    robot: a robot whose spheres move in 3D.
    world: a 3D `World`.
    path: `[N, n]` joint-space waypoints; non-finite ones (a diverged rollout's)
      are left out.
    ax: a 3D Axes to draw into; None makes a new Figure.
    frames: how many arms to draw (>= 1; 1 draws the start).
    colour: the colour of free spheres; None: each frame its own, from
      viridis' blue (start) to green (goal).
    alpha: opacity of the first and the last frame.
    cloud: draw the world's cloud.
    world_alpha: the obstacles' opacity.
    trace_points: states of the end-effector trace (>= 2).
    view: `(elev, azim)` in degrees; None: `auto_view(world)`.

  Returns:
    The Figure of `ax`.

  Raises:
    ValueError: a `path` of the wrong shape or without a finite waypoint, `frames < 1`,
      or an `ax` that is not 3D.
  """
  path = _path(robot, path)
  if frames < 1:
    raise ValueError(f"`frames` must be >= 1, got {frames}.")
  ax = _axes_3d(ax)
  _draw_world(ax, world, cloud=cloud, alpha=world_alpha)
  total = path_lengths(path)[-1]
  states = interpolate_path(path, np.linspace(0.0, total, frames))
  opacities = np.linspace(alpha[0], alpha[1], frames) if frames > 1 else [alpha[1]]
  extents = [_world_points(world, cloud=cloud)]
  if colour is None:
    from matplotlib import colormaps

    colours = [colormaps["viridis"](t) for t in np.linspace(0.25, 0.7, frames)]
  else:
    colours = [colour] * frames
  for q, c, a in zip(states, colours, opacities, strict=True):
    extents.append(_draw_arm(ax, robot, world, q, c, float(a)))
  dense = interpolate_path(path, np.linspace(0.0, total, max(trace_points, 2)))
  centres, _ = body_spheres(robot, dense)
  ee = np.asarray(centres, np.float64)[:, end_effector_spheres(robot)].mean(axis=1)  # [T, 3]
  # Lines are drawn above the depth-sorted surfaces (mplot3d sorts only collections).
  top = dict(zorder=1e6, linestyle="none")
  ax.plot(*ee.T, color="k", lw=1.8, gid="ee_trace", label="end effector", zorder=1e6)
  ax.plot(*ee[:1].T, marker="s", color="tab:green", ms=7, mec="k", label="start", **top)
  ax.plot(*ee[-1:].T, marker="*", color="gold", ms=12, mec="k", label="goal", **top)
  ax.legend(fontsize=7, loc="upper left")
  extents.append(ee)
  _equal_axes(ax, np.concatenate(extents))
  _set_view(ax, world, view)
  return ax.figure


def plot_joint_angles(robot: Robot, path: Any, ax: Any | None = None):
  """Each joint's angle against the path's cumulative joint-space length, with its limits.

  Without `ax`: one subplot per joint (sharing the length axis), the limits
  dashed. With `ax`: all joints on that Axes, one colour each, their limits
  dashed in the same colour.

  Args:
    robot: the robot (its `lower` and `upper` limits are drawn).
    path: `[N, n]` joint-space waypoints; non-finite ones are left out.
    ax: a 2D Axes for all joints; None makes a Figure with n subplots.

  Returns:
    The Figure.

  Raises:
    ValueError: a `path` of the wrong shape or without a finite waypoint.
  """
  from matplotlib import colormaps

  path = _path(robot, path)
  s = path_lengths(path)
  lower, upper = np.asarray(robot.lower), np.asarray(robot.upper)
  n = robot.dof
  colours = [colormaps["tab10"](j % 10) for j in range(n)]
  if ax is not None:
    for j in range(n):
      ax.plot(s, path[:, j], color=colours[j], lw=1.4, marker="o", ms=2, label=f"joint {j + 1}")
      ax.axhline(lower[j], color=colours[j], ls="--", lw=0.8)
      ax.axhline(upper[j], color=colours[j], ls="--", lw=0.8)
    ax.set_xlabel("joint-space length (rad)")
    ax.set_ylabel("angle (rad)")
    ax.legend(fontsize=7, ncol=2)
    return ax.figure
  fig = Figure(figsize=(6.0, 0.9 + 1.1 * n), layout="constrained")
  axes = np.atleast_1d(fig.subplots(n, 1, sharex=True))
  for j, a in enumerate(axes):
    a.plot(s, path[:, j], color=colours[j], lw=1.4, marker="o", ms=2)
    a.axhline(lower[j], color="k", ls="--", lw=0.8)
    a.axhline(upper[j], color="k", ls="--", lw=0.8)
    pad = 0.08 * (upper[j] - lower[j])
    a.set_ylim(min(lower[j], path[:, j].min()) - pad, max(upper[j], path[:, j].max()) + pad)
    a.set_ylabel(f"q{j + 1} (rad)", fontsize=8)
    a.tick_params(labelsize=7)
  axes[-1].set_xlabel("joint-space length (rad)")
  return fig
