"""Figures of the study: each function returns a `matplotlib.figure.Figure`, never touching pyplot.

- `collision_vs_gamma`: collision rate against gamma, one curve per method
  (the seed's Figures 4.1, 4.3, 4.4).
- `learning_curves`: validation-loss curves from JSON-lines logs (4.2, 4.9).
- `collision_heatmap`: a per-point collision cost over the workspace, e.g. the
  analytic `sigmoid(-min distance)` (3.4) or CNet's prediction (4.10).
- `example_paths`: expert and predicted paths on the same problems, in 2D or
  3D axes (4.5-4.7).
- `success_vs_time`: planners' success rate against the time budget.
- `planned_path`: one planned path in its environment, beside the expert's.

`save(fig, path_without_suffix)` writes PNG and PDF. Nothing here touches
pyplot's global state, so it is safe in notebooks and worker processes.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from matplotlib.ticker import MaxNLocator


def save(fig: Figure, stem: str) -> list[str]:
  """Writes `stem.png` and `stem.pdf`; returns the paths."""
  os.makedirs(os.path.dirname(stem) or ".", exist_ok=True)
  paths = [f"{stem}.png", f"{stem}.pdf"]
  fig.savefig(paths[0], dpi=130, bbox_inches="tight")
  fig.savefig(paths[1], bbox_inches="tight")
  return paths


def collision_vs_gamma(
  records: Sequence[Mapping[str, Any]],
  *,
  split: str,
  rho: float | None = None,
  label_fn: Callable[[Mapping[str, Any]], str] | None = None,
  title: str | None = None,
) -> Figure:
  """Collision rate against gamma for every record of one split (and rho).

  Args:
    records: result records holding `collision_rate_by_gamma` ({gamma: rate}).
    split: 'seen' or 'unseen'.
    rho: keep only records with this rho (None keeps all).
    label_fn: record -> curve label (default: method and adapt steps).
    title: axes title.

  Returns:
    A Figure.
  """
  label_fn = label_fn or (
    lambda r: r["method"] + (f" (A={r['adapt_steps']})" if r.get("adapt_steps") else "")
  )
  fig = Figure(figsize=(5.5, 3.8))
  ax = fig.add_subplot()
  seen = set()
  for r in records:
    if r["split"] != split or (rho is not None and r.get("rho") not in (None, rho)):
      continue
    label = label_fn(r)
    if label in seen:
      continue
    seen.add(label)
    gammas = sorted(r["collision_rate_by_gamma"], key=float)
    ax.plot(
      [100 * float(g) for g in gammas],
      [r["collision_rate_by_gamma"][g] for g in gammas],
      marker="o",
      ms=3,
      label=label,
    )
  ax.set_xlabel("gamma (% of path points near the cloud)")
  ax.set_ylabel("collision rate")
  ax.set_ylim(bottom=0)
  ax.set_title(title or f"{split} environments" + ("" if rho is None else f", rho={rho:g}"))
  ax.legend(fontsize=7)
  ax.grid(alpha=0.3)
  return fig


def learning_curves(
  curves: Mapping[str, Sequence[Mapping[str, Any]]],
  *,
  key: str | Sequence[str],
  ylabel: str = "validation loss",
  title: str = "",
  x_key: str = "epoch",
  panels: Sequence[tuple[str, Sequence[str]]] | str | None = None,
  yscale: str | None = None,
) -> Figure:
  """One curve per label (and key) from JSON-lines log rows (rows lacking a key are skipped).

  The one learning-curve plotter: a stage's training and validation losses,
  the validation `L_meta` of several meta-learning runs, or both.

  Args:
    curves: label -> log rows.
    key: the logged value to plot, or several (then each label draws one
      curve per key, labelled by the key alone when there is one label).
    ylabel: y-axis label.
    title: figure title (the axes title when there is one panel).
    x_key: the logged x value.
    panels: optional `(panel title, labels)` per side-by-side axes, e.g. the
      seed's Figure 4.2 (MAML, FOMAML, Reptile) beside 4.9 (FOMAML with fixed
      rho, RNet, CNet); labels missing from `curves` are skipped, and so are
      panels left empty. `'by_key'` draws one panel per key with every label.
      None draws every curve on one axes.
    yscale: optional y-axis scale, e.g. 'log'.

  Returns:
    A Figure.
  """
  keys = (key,) if isinstance(key, str) else tuple(key)
  if panels == "by_key":
    panel_keys = [(k, list(curves), (k,)) for k in keys]
  else:
    if panels is None:
      panels = [(title, list(curves))]
    panel_keys = [(t, [lb for lb in labels if lb in curves], keys) for t, labels in panels]
    panel_keys = [(t, labels, keys) for t, labels, _ in panel_keys if labels] or [(title, [], keys)]
  fig = Figure(figsize=(5.5 * len(panel_keys), 3.8))
  axes = fig.subplots(1, len(panel_keys), squeeze=False)[0]
  for ax, (panel_title, labels, these) in zip(axes, panel_keys, strict=True):
    for label in labels:
      for k in these:
        pts = [(r[x_key], r[k]) for r in curves[label] if k in r and r[k] is not None]
        if pts:
          xs, ys = zip(*pts, strict=True)
          name = label if len(these) == 1 else (k if len(curves) == 1 else f"{label} {k}")
          ax.plot(xs, ys, marker="o", ms=3, label=name)
    ax.set_xlabel(x_key)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel(ylabel)
    if yscale:
      ax.set_yscale(yscale)
    ax.set_title(panel_title)
    if labels:
      ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
  if len(panel_keys) > 1 and title:
    fig.suptitle(title)
  return fig


def workspace_grid(
  bounds: np.ndarray, resolution: int, z: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """`(xs [R], ys [R], points [R*R, D])` of a grid over the first two axes.

  In 3D the grid is the slice at height `z`.
  """
  bounds = np.asarray(bounds, np.float64)
  xs = np.linspace(bounds[0, 0], bounds[0, 1], resolution)
  ys = np.linspace(bounds[1, 0], bounds[1, 1], resolution)
  gx, gy = np.meshgrid(xs, ys)
  cols = [gx.ravel(), gy.ravel()] + [np.full(gx.size, z)] * (bounds.shape[0] - 2)
  return xs, ys, np.stack(cols, axis=-1).astype(np.float32)


def collision_heatmap(
  values: np.ndarray,
  xs: np.ndarray,
  ys: np.ndarray,
  *,
  box_centers: np.ndarray | None = None,
  box_sizes: np.ndarray | None = None,
  title: str = "",
  ax_label: str = "collision cost",
) -> Figure:
  """A heatmap of per-point values `[R*R]` (or `[R, R]`) over a workspace grid."""
  fig = Figure(figsize=(4.8, 4.2))
  ax = fig.add_subplot()
  grid = np.asarray(values).reshape(len(ys), len(xs))
  im = ax.imshow(grid, origin="lower", extent=(xs[0], xs[-1], ys[0], ys[-1]), cmap="magma")
  fig.colorbar(im, ax=ax, label=ax_label)
  if box_centers is not None:
    for c, s in zip(np.asarray(box_centers), np.asarray(box_sizes), strict=True):
      ax.add_patch(Rectangle(c[:2] - s[:2] / 2, s[0], s[1], fill=False, ec="cyan", lw=0.8))
  ax.set_title(title)
  ax.set_aspect("equal")
  return fig


def example_paths(
  paths: Mapping[str, np.ndarray],
  *,
  box_centers: np.ndarray | None,
  box_sizes: np.ndarray | None,
  bounds: np.ndarray,
  cloud: np.ndarray | None = None,
  title: str = "",
) -> Figure:
  """Paths of several methods on the same problems.

  Args:
    paths: label -> `[P, N, D]` resampled paths (the expert's among them).
    box_centers: `[K, D]` boxes, or None.
    box_sizes: `[K, D]`.
    bounds: `[D, 2]` workspace bounds.
    cloud: optional `[M, D]` cloud, drawn faintly.
    title: figure title.

  Returns:
    A Figure with 2D axes, or 3D axes when D = 3.
  """
  dim = np.asarray(bounds).shape[0]
  fig = Figure(figsize=(7.4, 5.0))
  ax = fig.add_subplot(projection="3d" if dim == 3 else None)
  if cloud is not None:
    c = np.asarray(cloud)
    ax.scatter(*c.T[:dim], s=1, c="0.6", alpha=0.4)
  if box_centers is not None and dim == 2:
    for cen, s in zip(np.asarray(box_centers), np.asarray(box_sizes), strict=True):
      ax.add_patch(Rectangle(cen - s / 2, s[0], s[1], color="0.8", zorder=0))
  for (label, batch), (color, ls, lw) in zip(paths.items(), _path_styles(len(paths)), strict=True):
    for i, path in enumerate(np.asarray(batch)):
      ax.plot(*path.T[:dim], color=color, ls=ls, lw=lw, label=label if i == 0 else None)
  first = np.asarray(next(iter(paths.values())))
  ax.scatter(*first[:, 0].T[:dim], marker="s", c="g", s=18, zorder=5)
  ax.scatter(*first[:, -1].T[:dim], marker="*", c="r", s=40, zorder=5)
  b = np.asarray(bounds)
  ax.set_xlim(*b[0])
  ax.set_ylim(*b[1])
  if dim == 3:
    ax.set_zlim(*b[2])
  else:
    ax.set_aspect("equal")
  ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
  ax.set_title(title)
  return fig


def _path_styles(n: int) -> list[tuple[Any, str, float]]:
  """`(color, linestyle, width)` of `n` path sets: the first (the expert) thick
  black, the second dashed, then distinct colours (tab10, then tab20) for the rest."""
  from matplotlib import colormaps

  others = [colormaps["tab10"](i) for i in range(1, 10)]
  others += [colormaps["tab20"](i) for i in range(1, 20, 2)]
  styles = [("k", "-", 2.0), (colormaps["tab10"](0), "--", 1.2)]
  styles += [(others[i % len(others)], "-", 1.2) for i in range(max(n - 2, 0))]
  return styles[:n]


def success_vs_time(
  curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
  *,
  budget: float,
  title: str = "",
) -> Figure:
  """Success rate against time budget, one curve per planner (log time axis).

  Args:
    curves: label -> `(times [Q], solved [Q] bool)`; a query counts as solved
      within a budget `t` when it was solved in at most `t` seconds.
    budget: the largest time budget shown.
    title: axes title.

  Returns:
    A Figure.
  """
  fig = Figure(figsize=(6.8, 4.0))
  ax = fig.add_subplot()
  finite = [t[np.asarray(ok, bool)] for t, ok in curves.values()]
  finite = np.concatenate([np.asarray(f, float) for f in finite]) if finite else np.array([])
  finite = finite[np.isfinite(finite) & (finite > 0)]
  low = max(1e-5, float(finite.min()) / 2) if len(finite) else 1e-4
  grid = np.geomspace(low, max(budget, low * 10), 200)
  for (label, (times, ok)), (color, ls, lw) in zip(
    curves.items(), _path_styles(len(curves) + 1)[1:], strict=True
  ):
    times, ok = np.asarray(times, float), np.asarray(ok, bool)
    rate = [(ok & (times <= t)).mean() if len(ok) else 0.0 for t in grid]
    ax.plot(grid, rate, color=color, ls=ls, lw=lw, label=label)
  ax.set_xscale("log")
  ax.set_xlabel("time budget per query (s)")
  ax.set_ylabel("success rate")
  ax.set_ylim(0, 1.02)
  ax.grid(alpha=0.3, which="both")
  ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
  ax.set_title(title)
  return fig


def throughput_vs_lanes(rows: Sequence[Mapping[str, Any]]) -> Figure:
  """Batched queries per second against the number of lanes, one line per split (log-log).

  Args:
    rows: records with `split`, `lanes` and `throughput_qps`.

  Returns:
    A Figure.
  """
  fig = Figure(figsize=(5.2, 3.6))
  ax = fig.add_subplot()
  splits = list(dict.fromkeys(r["split"] for r in rows))
  for split, (color, ls, lw) in zip(splits, _path_styles(len(splits) + 1)[1:], strict=True):
    pts = sorted((r["lanes"], r["throughput_qps"]) for r in rows if r["split"] == split)
    ax.plot(*zip(*pts, strict=True), color=color, ls=ls, lw=lw, marker="o", label=split)
  ax.set_xscale("log", base=2)
  ax.set_yscale("log")
  ax.set_xlabel("lanes")
  ax.set_ylabel("batched queries / s")
  ax.grid(alpha=0.3, which="both")
  ax.legend(fontsize=8)
  ax.set_title("MPNet NR (PNet), one compiled pool")
  return fig


def planned_path(
  path: np.ndarray,
  *,
  box_centers: np.ndarray,
  box_sizes: np.ndarray,
  bounds: np.ndarray,
  cloud: np.ndarray | None = None,
  expert: np.ndarray | None = None,
  title: str = "",
) -> Figure:
  """The environment (boxes, cloud), a planned path and, when known, the expert path.

  Args:
    path: `[n, D]` planned waypoints.
    box_centers: `[K, D]`.
    box_sizes: `[K, D]`.
    bounds: `[D, 2]`.
    cloud: optional `[M, D]` obstacle cloud.
    expert: optional `[m, D]` expert path.
    title: axes title.

  Returns:
    A Figure with 2D axes, or 3D axes when D = 3.
  """
  from mpnet_jax.viz import plotting

  fig = plotting.plot_environment(
    box_centers, box_sizes, bounds=bounds, cloud=cloud, title=title, figsize=(6.0, 5.4)
  )
  ax = fig.axes[0]
  if expert is not None:
    ax.plot(*np.asarray(expert).T, color="k", lw=2.0, ls="--", label="expert")
  path = np.asarray(path)
  ax.plot(*path.T, color="tab:blue", lw=1.8, marker="o", ms=3, label="planned")
  ax.scatter(*path[0], marker="s", c="g", s=30, zorder=5, label="start")
  ax.scatter(*path[-1], marker="*", c="r", s=60, zorder=5, label="goal")
  ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
  return fig
