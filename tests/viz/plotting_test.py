"""Tests of mpnet_jax.viz.plotting: 2D and 3D figures render and hold the data."""

import io

import numpy as np
import pytest
from matplotlib.figure import Figure

from mpnet_jax import data
from mpnet_jax.viz import plotting


def test_plot_2d_draws_boxes_cloud_and_paths():
  env = data.simple2d_environment(0)
  cloud = env.sample_cloud(0)
  paths = np.array([[[-15.0, -15.0], [15.0, -15.0], [15.0, -15.0]]])
  fig = plotting.plot_environment(
    env.box_centers,
    env.box_sizes,
    bounds=env.bounds,
    cloud=cloud,
    paths=paths,
    path_lengths=[2],
    title="env 0",
  )
  assert isinstance(fig, Figure)
  (ax,) = fig.axes
  assert len(ax.patches) == 7
  # The path line holds exactly the real waypoints.
  np.testing.assert_array_equal(np.asarray(ax.lines[0].get_xydata()), paths[0, :2])
  np.testing.assert_array_equal(ax.collections[0].get_offsets(), cloud)
  assert ax.get_xlim() == (-20.0, 20.0)
  buf = io.BytesIO()
  fig.savefig(buf, format="png")
  assert buf.getvalue()[:4] == b"\x89PNG"


def test_plot_3d_draws_box_faces():
  env = data.complex3d_environment(0)
  paths = [np.array([[-19.0, -19.0, -19.0], [19.0, 19.0, 19.0]])]
  fig = plotting.plot_environment(
    env.box_centers, env.box_sizes, bounds=env.bounds, cloud=env.sample_cloud(0), paths=paths
  )
  (ax,) = fig.axes
  assert ax.name == "3d"
  fig.savefig(io.BytesIO(), format="png")  # 3D collections project when drawn.
  faces = [c for c in ax.collections if type(c).__name__ == "Poly3DCollection"]
  assert len(faces) == 1 and len(faces[0].get_paths()) == 60  # 10 boxes x 6 faces.


def test_box_faces_are_the_box_surface():
  faces = plotting._box_faces(np.array([1.0, 2.0, 3.0]), np.array([2.0, 4.0, 6.0]))
  assert len(faces) == 6
  for face in faces:
    # Each face is a loop of 4 distinct corners fixed in one coordinate.
    assert len({tuple(p) for p in face}) == 4
    assert sum(np.ptp(face[:, d]) == 0 for d in range(3)) == 1
    # Consecutive corners differ in exactly one coordinate (a loop, not a bow tie).
    for a, b in zip(face, np.roll(face, -1, axis=0), strict=True):
      assert np.count_nonzero(a != b) == 1


def test_plot_dataset_environment_and_errors(tmp_path):
  from experiments.configs import simple2d

  config = simple2d.get_config("tiny")
  config.data.num_seen_envs, config.data.num_unseen_envs = 1, 0
  config.data.num_enet_clouds = 0
  config.data.num_workers = 1
  data.generate_dataset(config, tmp_path, progress=False)
  fig = plotting.plot_dataset_environment(data.load_dataset(tmp_path), 0, num_paths=3)
  assert len(fig.axes[0].lines) == 3
  with pytest.raises(ValueError, match="2D or 3D"):
    plotting.plot_environment(np.zeros((1, 4)), np.ones((1, 4)))
