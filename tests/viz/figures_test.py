"""Tests for mpnet_jax.viz.figures: the right curves, grids and files."""

import numpy as np
from matplotlib.colors import to_rgba

from mpnet_jax.viz import figures


def _records():
  base = {"split": "seen", "rho": 1.0}
  return [
    dict(base, method="PNet", adapt_steps=0, collision_rate_by_gamma={"0": 0.5, "0.05": 0.2}),
    dict(
      base, method="Adapted PNet", adapt_steps=5, collision_rate_by_gamma={"0": 0.4, "0.05": 0.1}
    ),
    dict(base, split="unseen", method="PNet", adapt_steps=0, collision_rate_by_gamma={"0": 0.9}),
  ]


def test_collision_vs_gamma_one_curve_per_method_of_the_split(tmp_path):
  fig = figures.collision_vs_gamma(_records(), split="seen")
  lines = fig.axes[0].get_lines()
  assert [ln.get_label() for ln in lines] == ["PNet", "Adapted PNet (A=5)"]
  np.testing.assert_allclose(lines[1].get_xdata(), [0.0, 5.0])
  np.testing.assert_allclose(lines[1].get_ydata(), [0.4, 0.1])
  paths = figures.save(fig, str(tmp_path / "sub" / "gamma"))
  assert all(p.endswith(ext) for p, ext in zip(paths, (".png", ".pdf"), strict=True))
  assert all((tmp_path / "sub" / f"gamma{ext}").stat().st_size > 1000 for ext in (".png", ".pdf"))


def test_learning_curves_skip_rows_without_the_key():
  rows = [{"epoch": 0, "val": 3.0}, {"epoch": 1, "train": 1.0}, {"epoch": 2, "val": 1.0}]
  fig = figures.learning_curves({"fomaml": rows}, key="val")
  (line,) = fig.axes[0].get_lines()
  np.testing.assert_array_equal(line.get_xdata(), [0, 2])


def test_learning_curves_several_keys_and_panels_by_key():
  rows = [{"epoch": 0, "val": 3.0}, {"epoch": 1, "train": 2.0, "val": 1.0}]
  # One log, several keys: one curve per key, named by the key (a stage's curve).
  fig = figures.learning_curves({"pnet": rows}, key=("train", "val"), yscale="log")
  assert [ln.get_label() for ln in fig.axes[0].get_lines()] == ["train", "val"]
  assert fig.axes[0].get_yscale() == "log"
  # Several logs: one panel per key, one curve per log (the meta runs' curves).
  fig = figures.learning_curves({"a": rows, "b": rows}, key=("train", "val"), panels="by_key")
  assert [ax.get_title() for ax in fig.axes] == ["train", "val"]
  assert [ln.get_label() for ln in fig.axes[1].get_lines()] == ["a", "b"]
  np.testing.assert_array_equal(fig.axes[0].get_lines()[0].get_xdata(), [1])


def test_workspace_grid_and_heatmap():
  xs, ys, pts = figures.workspace_grid(np.array([[-2.0, 2.0], [0.0, 4.0], [-1.0, 1.0]]), 5, z=0.5)
  assert pts.shape == (25, 3)
  np.testing.assert_allclose(pts[:5, 0], [-2, -1, 0, 1, 2])
  np.testing.assert_allclose(pts[::5, 1], [0, 1, 2, 3, 4])
  np.testing.assert_array_equal(pts[:, 2], 0.5)
  fig = figures.collision_heatmap(
    pts[:, 0], xs, ys, box_centers=np.zeros((1, 3)), box_sizes=np.ones((1, 3))
  )
  image = fig.axes[0].get_images()[0].get_array()
  np.testing.assert_allclose(image[0], [-2, -1, 0, 1, 2])


def test_example_paths_2d_and_3d():
  p2 = {"expert": np.zeros((2, 4, 2)), "PNet": np.ones((2, 4, 2))}
  fig = figures.example_paths(
    p2, box_centers=np.zeros((1, 2)), box_sizes=np.ones((1, 2)), bounds=np.array([[-2, 2], [-2, 2]])
  )
  assert len(fig.axes[0].get_lines()) == 4
  p3 = {"expert": np.zeros((1, 4, 3))}
  fig = figures.example_paths(p3, box_centers=None, box_sizes=None, bounds=np.array([[-1, 1]] * 3))
  assert fig.axes[0].name == "3d"


def test_learning_curves_panels_side_by_side():
  rows = [{"epoch": 0, "val": 3.0}, {"epoch": 1, "val": 2.0}]
  curves = {"MAML": rows, "FOMAML": rows, "FOMAML + RNet": rows}
  panels = [("methods", ["MAML", "FOMAML", "Reptile"]), ("collision", ["FOMAML", "FOMAML + RNet"])]
  fig = figures.learning_curves(curves, key="val", panels=panels, title="seen")
  assert [ax.get_title() for ax in fig.axes] == ["methods", "collision"]
  # Labels without logs (Reptile) are skipped; a label may appear in both panels.
  assert [ln.get_label() for ln in fig.axes[0].get_lines()] == ["MAML", "FOMAML"]
  assert [ln.get_label() for ln in fig.axes[1].get_lines()] == ["FOMAML", "FOMAML + RNet"]
  # Panels left empty are dropped.
  fig = figures.learning_curves(curves, key="val", panels=[("a", ["MAML"]), ("b", ["Reptile"])])
  assert len(fig.axes) == 1


def test_example_paths_give_every_method_its_own_style():
  paths = {f"m{i}": np.full((1, 4, 2), float(i)) for i in range(12)}
  fig = figures.example_paths(
    paths, box_centers=None, box_sizes=None, bounds=np.array([[-2, 12], [-2, 12]])
  )
  lines = fig.axes[0].get_lines()
  styles = {(to_rgba(ln.get_color()), ln.get_linestyle()) for ln in lines}
  assert len(styles) == 12
  assert lines[0].get_color() == "k" and lines[0].get_linewidth() > lines[2].get_linewidth()


def test_success_vs_time_is_the_solved_fraction_within_each_budget():
  curves = {
    "a": (np.array([0.01, 0.1, 1.0, 0.5]), np.array([True, True, False, True])),
    "b": (np.array([0.001, 0.002]), np.array([True, True])),
  }
  fig = figures.success_vs_time(curves, budget=2.0, title="seen")
  line_a, line_b = fig.axes[0].get_lines()
  assert line_a.get_label() == "a" and fig.axes[0].get_xscale() == "log"
  x, y = line_a.get_xdata(), line_a.get_ydata()
  # At t = 0.2: queries 0 and 1 are solved (query 2 failed, query 3 took 0.5 s).
  np.testing.assert_allclose(y[np.searchsorted(x, 0.2) - 1], 0.5)
  assert y[-1] == 0.75 and line_b.get_ydata()[-1] == 1.0
  assert x[-1] == 2.0


def test_planned_path_draws_plan_expert_and_ends():
  fig = figures.planned_path(
    np.array([[-5.0, 0.0], [0.0, 4.0], [5.0, 0.0]]),
    expert=np.array([[-5.0, 0.0], [5.0, 0.0]]),
    box_centers=np.array([[0.0, 0.0]]),
    box_sizes=np.array([[2.0, 2.0]]),
    bounds=np.array([[-10.0, 10.0], [-10.0, 10.0]]),
  )
  labels = [ln.get_label() for ln in fig.axes[0].get_lines()]
  assert labels == ["expert", "planned"]
  np.testing.assert_array_equal(fig.axes[0].get_lines()[1].get_ydata(), [0.0, 4.0, 0.0])
