"""Figures of an environment: its boxes, point cloud and some paths, in 2D or 3D.

Figures are built with `matplotlib.figure.Figure` directly (no pyplot, no global
state, any backend such as Agg works); the caller saves them with
`fig.savefig(path)`.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure


def _box_faces(center: np.ndarray, size: np.ndarray) -> list[np.ndarray]:
  """The six `[4, 3]` faces of a 3D box."""
  lo, hi = center - size / 2, center + size / 2
  corners = np.array(list(itertools.product(*zip(lo, hi, strict=True))))  # [8, 3]
  faces = []
  for axis in range(3):
    for side in (0, 1):
      idx = [i for i in range(8) if (i >> (2 - axis)) & 1 == side]
      quad = corners[idx]  # 4 corners of one face, reorder into a loop.
      faces.append(quad[[0, 1, 3, 2]])
  return faces


def plot_environment(
  box_centers: np.ndarray,
  box_sizes: np.ndarray,
  *,
  bounds: np.ndarray | None = None,
  cloud: np.ndarray | None = None,
  paths: Sequence[np.ndarray] | np.ndarray | None = None,
  path_lengths: Sequence[int] | np.ndarray | None = None,
  title: str | None = None,
  figsize: tuple[float, float] = (5.0, 5.0),
) -> Figure:
  """Draws boxes, a cloud and paths.

  Args:
    box_centers: `[K, D]` box centres, D = 2 or 3 (or None with `cloud` only).
    box_sizes: `[K, D]` box sizes.
    bounds: `[D, 2]` workspace bounds for the axis limits.
    cloud: `[M, D]` obstacle points.
    paths: `[P, W, D]` padded paths or a list of `[W_p, D]` paths.
    path_lengths: `[P]` waypoint counts for padded `paths`.
    title: Axes title.
    figsize: Figure size in inches.

  Returns:
    The `matplotlib.figure.Figure`.

  Raises:
    ValueError: for a dimension other than 2 or 3 or inconsistent shapes.
  """
  arrays = [a for a in (box_centers, cloud) if a is not None]
  if not arrays:
    raise ValueError("Need `box_centers` or `cloud` to plot.")
  dim = np.shape(arrays[0])[-1]
  if dim not in (2, 3):
    raise ValueError(f"Can plot 2D or 3D environments, got dimension {dim}.")
  if box_centers is not None and np.shape(box_sizes) != np.shape(box_centers):
    raise ValueError(
      f"`box_sizes` has shape {np.shape(box_sizes)}; expected "
      f"{np.shape(box_centers)} like `box_centers`."
    )
  fig = Figure(figsize=figsize)
  ax = fig.add_subplot(projection="3d" if dim == 3 else None)
  if box_centers is not None:
    centers, sizes = np.asarray(box_centers), np.asarray(box_sizes)
    if dim == 2:
      from matplotlib.patches import Rectangle

      for c, s in zip(centers, sizes, strict=True):
        ax.add_patch(Rectangle(c - s / 2, s[0], s[1], facecolor="0.6", edgecolor="0.2", alpha=0.6))
    else:
      from mpl_toolkits.mplot3d.art3d import Poly3DCollection

      faces = [f for c, s in zip(centers, sizes, strict=True) for f in _box_faces(c, s)]
      ax.add_collection3d(Poly3DCollection(faces, facecolor="0.6", edgecolor="0.3", alpha=0.25))
  if cloud is not None:
    cloud = np.asarray(cloud)
    ax.scatter(*cloud.T, s=1, color="tab:red", alpha=0.5, label="cloud")
  if paths is not None:
    for p, path in enumerate(paths):
      path = np.asarray(path)
      if path_lengths is not None:
        path = path[: int(path_lengths[p])]
      if len(path) == 0:
        continue
      line = ax.plot(*path.T, marker="o", markersize=2, linewidth=1.2)[0]
      ax.scatter(*path[0], marker="s", color=line.get_color(), s=20)
      ax.scatter(*path[-1], marker="*", color=line.get_color(), s=40)
  if bounds is not None:
    bounds = np.asarray(bounds)
    ax.set_xlim(*bounds[0])
    ax.set_ylim(*bounds[1])
    if dim == 3:
      ax.set_zlim(*bounds[2])
  if dim == 2:
    ax.set_aspect("equal")
  if title:
    ax.set_title(title)
  return fig


def plot_dataset_environment(dataset, env_id: int, num_paths: int = 5, split: str = "train"):
  """Draws environment `env_id` of a `Dataset` with its first paths of `split`.

  Args:
    dataset: A `mpnet_jax.data.Dataset`.
    env_id: Environment id (not row).
    num_paths: How many paths to draw.
    split: 'train', 'val' or 'test' (unseen environments have no 'train').

  Returns:
    The `matplotlib.figure.Figure`.
  """
  row = dataset.row(env_id)
  k = ("train", "val", "test").index(split)
  start = int(dataset.split_counts[row, :k].sum())
  count = min(int(dataset.split_counts[row, k]), num_paths)
  sel = slice(start, start + count)
  return plot_environment(
    None if dataset.box_centers is None else dataset.box_centers[row],
    None if dataset.box_sizes is None else dataset.box_sizes[row],
    bounds=dataset.bounds,
    cloud=dataset.clouds[row],
    paths=dataset.paths[row, sel],
    path_lengths=dataset.path_lengths[row, sel],
    title=f"environment {env_id} ({split})",
  )
