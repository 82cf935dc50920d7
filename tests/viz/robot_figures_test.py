"""Tests for mpnet_jax.viz.robot_figures: the Panda among MotionBenchMaker obstacles.

Each figure is drawn for the first `table_pick` problem with the straight
path start -> goal (20 states), counted by artist gid, and saved to PNG. The
data is `../shared/panda_mbm` (the environment variable `PANDA_MBM_DIR`
overrides it, or `tests.shared_data.PANDA_MBM` when it exists).
"""

import os

import numpy as np
import pytest
from matplotlib.figure import Figure

import tests.shared_data as shared_data
from mpnet_jax.data import mbm
from mpnet_jax.robots import body_spheres
from mpnet_jax.robots.panda import panda
from mpnet_jax.viz import robot_figures as rf
from mpnet_jax.worlds import collision

_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PANDA_MBM = getattr(shared_data, "PANDA_MBM", None) or os.environ.get(
  "PANDA_MBM_DIR", os.path.join(os.path.dirname(_ROOT), "shared", "panda_mbm")
)


@pytest.fixture(scope="module")
def scene():
  """`(robot, problem, world with cloud, path [20, 7], q_hit)`; q_hit leans into the table."""
  robot = panda(
    urdf=os.path.join(PANDA_MBM, "panda_spherized.urdf"),
    srdf=os.path.join(PANDA_MBM, "panda.srdf"),
  )
  problem = mbm.load_problems(PANDA_MBM, families=("table_pick",))[0]
  world = problem.world.with_cloud(mbm.sample_cloud(problem.world, 300, seed=0))
  path = np.linspace(problem.start, problem.goal, 20)
  q_hit = problem.start.copy()
  q_hit[[0, 1, 3]] = np.pi / 2, 1.2, -0.5  # turned to the table and bent down into it
  return robot, problem, world, path, q_hit


def _gid(ax, gid):
  return [c for c in ax.collections if c.get_gid() == gid]


def _is_red(coll) -> bool:
  # Shading scales the RGB of a face, so red stays (r, 0, 0); tab:blue never has g = b = 0.
  rgb = np.asarray(coll.get_facecolor())[:, :3]
  return bool(np.all(rgb[:, 0] > 0) and np.all(rgb[:, 1:] == 0))


def _expected_hits(robot, world, q):
  """Per sphere, obstacles_hit of that sphere alone (float64)."""
  centres, radii = body_spheres(robot, np.asarray(q, np.float64))
  return np.array(
    [
      bool(collision.obstacles_hit(np, world, centres[b : b + 1], radii[b : b + 1]))
      for b in range(robot.num_spheres)
    ]
  )


def _save(fig, tmp_path, name):
  out = tmp_path / f"{name}.png"
  fig.savefig(out, dpi=40)
  assert out.stat().st_size > 1000


def _assert_equal_scale(ax):
  ranges = np.array([np.ptp(ax.get_xlim()), np.ptp(ax.get_ylim()), np.ptp(ax.get_zlim())])
  aspect = np.asarray(ax.get_box_aspect())
  np.testing.assert_allclose(aspect / aspect.max(), ranges / ranges.max(), rtol=1e-6)


def test_scene_has_free_ends_and_a_colliding_state(scene):
  robot, problem, world, path, q_hit = scene
  assert not collision.states_collide_f64(robot, world, path).any()
  assert collision.states_collide_f64(robot, world, q_hit[None])[0]
  assert _expected_hits(robot, world, q_hit).any()
  np.testing.assert_array_equal(
    rf.sphere_hits(robot, world, q_hit), _expected_hits(robot, world, q_hit)
  )


def test_plot_world_3d_draws_each_primitive_and_the_cloud(scene, tmp_path):
  _, _, world, _, _ = scene
  fig = rf.plot_world_3d(world)
  assert isinstance(fig, Figure) and len(fig.axes) == 1
  ax = fig.axes[0]
  assert ax.name == "3d"
  assert len(_gid(ax, "box")) == world.box_sizes.shape[0] == 10
  assert len(_gid(ax, "cylinder")) == world.cylinder_radii.shape[0] == 2
  assert len(_gid(ax, "sphere")) == world.sphere_radii.shape[0]
  (cloud,) = _gid(ax, "cloud")
  assert len(cloud.get_offsets()) == 300
  _assert_equal_scale(ax)
  # Everything drawn is inside the limits.
  pts = rf._world_points(world, cloud=True)
  for k, lim in enumerate((ax.get_xlim(), ax.get_ylim(), ax.get_zlim())):
    assert lim[0] <= pts[:, k].min() and pts[:, k].max() <= lim[1]
  _save(fig, tmp_path, "world")
  assert not _gid(rf.plot_world_3d(world, cloud=False).axes[0], "cloud")


def test_box_and_cylinder_faces_follow_the_rotations(scene):
  _, _, world, _, _ = scene
  assert world.box_rotations is not None  # table_pick's boxes are turned about z.
  for c, size, rot in rf._boxes(world):
    local = (rf._box_faces(c, size, rot).reshape(-1, 3) - c) @ rot  # R^T (v - c)
    np.testing.assert_allclose(np.abs(local), np.broadcast_to(size / 2, local.shape), atol=1e-12)
  for c, rot, r, h in rf._cylinders(world):
    faces = rf._cylinder_faces(c, rot, r, h)
    assert faces.shape == (3 * rf._CYLINDER_SIDES, 4, 3)  # one array: no ragged padding
    local = (faces.reshape(-1, 3) - c) @ rot
    rim = np.hypot(local[:, 0], local[:, 1])
    on_axis = rim < 1e-12  # the caps' centres
    assert on_axis.sum() == 2 * rf._CYLINDER_SIDES
    np.testing.assert_allclose(rim[~on_axis], r, atol=1e-12)
    np.testing.assert_allclose(np.abs(local[:, 2]), h / 2, atol=1e-12)


def test_limits_ignore_what_numpy_empty_leaves(scene, monkeypatch):
  # matplotlib pads a ragged face list with np.empty; garbage there once gave CI an
  # infinite z-limit. Fill np.empty with huge numbers: the limits must still fit the world.
  _, _, world, _, _ = scene
  real_empty = np.empty

  def huge_empty(shape, *args, **kwargs):
    out = real_empty(shape, *args, **kwargs)
    if out.dtype.kind == "f":
      out.fill(np.finfo(out.dtype).max)
    return out

  monkeypatch.setattr(np, "empty", huge_empty)
  ax = rf.plot_world_3d(world, cloud=False).axes[0]
  lims = np.array([ax.get_xlim(), ax.get_ylim(), ax.get_zlim()])
  assert np.all(np.isfinite(lims)) and np.abs(lims).max() < 10.0


def test_sphere_mesh_has_the_true_radius():
  x, y, z = rf._sphere_mesh(np.array([1.0, -2.0, 0.5]), 0.07)
  d = np.sqrt((x - 1.0) ** 2 + (y + 2.0) ** 2 + (z - 0.5) ** 2)
  np.testing.assert_allclose(d, 0.07, atol=1e-12)


def test_plot_arm_one_sphere_surface_each_red_exactly_where_it_hits(scene, tmp_path):
  robot, problem, world, _, q_hit = scene
  fig = rf.plot_arm(robot, world, problem.start)
  ax = fig.axes[0]
  spheres = _gid(ax, "arm_sphere")
  assert len(spheres) == robot.num_spheres == 59
  assert not any(_is_red(s) for s in spheres)
  assert len(_gid(ax, "box")) == 10 and len(_gid(ax, "cloud")) == 1
  _assert_equal_scale(ax)
  _save(fig, tmp_path, "arm_free")

  fig = rf.plot_arm(robot, world, q_hit, cloud=False)
  spheres = _gid(fig.axes[0], "arm_sphere")
  red = np.array([_is_red(s) for s in spheres])
  np.testing.assert_array_equal(red, _expected_hits(robot, world, q_hit))
  assert 0 < red.sum() < robot.num_spheres
  _save(fig, tmp_path, "arm_hit")


def test_plot_arm_path_frames_fade_and_the_trace_joins_the_ends(scene, tmp_path):
  robot, _, world, path, q_hit = scene
  fig = rf.plot_arm_path(robot, world, path, frames=5)
  assert len(fig.axes) == 1
  ax = fig.axes[0]
  spheres = _gid(ax, "arm_sphere")
  assert len(spheres) == 5 * robot.num_spheres
  assert not any(_is_red(s) for s in spheres)
  alphas = [spheres[f * robot.num_spheres].get_alpha() for f in range(5)]
  assert np.all(np.diff(alphas) > 0)  # fading in from start to goal
  (trace,) = [ln for ln in ax.get_lines() if ln.get_gid() == "ee_trace"]
  xs, ys, zs = trace.get_data_3d()
  ee = np.stack([xs, ys, zs], -1)
  assert ee.shape == (200, 3)
  hand = rf.end_effector_spheres(robot)
  assert len(hand) == 22  # panda_hand's 18 spheres and the fingers' 2 + 2
  for q, end in ((path[0], ee[0]), (path[-1], ee[-1])):
    np.testing.assert_allclose(body_spheres(robot, q)[0][hand].mean(0), end, atol=1e-9)
  _assert_equal_scale(ax)
  _save(fig, tmp_path, "path")

  # Start -> q_hit: the start frame is free, the last frame has the hitting spheres in red.
  fig = rf.plot_arm_path(robot, world, np.stack([path[0], q_hit]), frames=2, cloud=False)
  spheres = _gid(fig.axes[0], "arm_sphere")
  red = np.array([_is_red(s) for s in spheres]).reshape(2, robot.num_spheres)
  assert not red[0].any()
  np.testing.assert_array_equal(red[1], _expected_hits(robot, world, q_hit))


def test_frames_are_evenly_spaced_along_the_joint_space_length():
  path = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [3.0, 10.0]])
  np.testing.assert_allclose(rf.path_lengths(path), [0.0, 5.0, 5.0, 11.0])
  np.testing.assert_allclose(
    rf.interpolate_path(path, [0.0, 2.5, 8.0, 11.0]), [[0, 0], [1.5, 2], [3, 7], [3, 10]]
  )


def test_plot_joint_angles_one_subplot_per_joint_with_limits(scene, tmp_path):
  robot, _, _, path, _ = scene
  fig = rf.plot_joint_angles(robot, path)
  assert len(fig.axes) == robot.dof == 7
  s = rf.path_lengths(path)
  for j, ax in enumerate(fig.axes):
    data, *limits = ax.get_lines()
    np.testing.assert_allclose(data.get_xdata(), s)
    np.testing.assert_allclose(data.get_ydata(), path[:, j])
    assert [ln.get_linestyle() for ln in limits] == ["--", "--"]
    np.testing.assert_allclose(
      [ln.get_ydata()[0] for ln in limits], [robot.lower[j], robot.upper[j]]
    )
  _save(fig, tmp_path, "joints")

  # Into one given Axes: 7 curves and 14 limit lines.
  one = Figure()
  ax = one.add_subplot()
  assert rf.plot_joint_angles(robot, path, ax) is one
  assert len(ax.get_lines()) == 7 * 3


def test_bad_inputs_name_the_problem(scene):
  robot, problem, world, path, _ = scene
  with pytest.raises(ValueError, match="3D Axes"):
    rf.plot_arm(robot, world, problem.start, Figure().add_subplot())
  with pytest.raises(ValueError, match=r"`q` has shape \(6,\)"):
    rf.plot_arm(robot, world, problem.start[:6])
  with pytest.raises(ValueError, match="`path` has shape"):
    rf.plot_arm_path(robot, world, path[:, :6])
  with pytest.raises(ValueError, match="`frames`"):
    rf.plot_arm_path(robot, world, path, frames=0)
  with pytest.raises(ValueError, match="no finite waypoint"):
    rf.plot_joint_angles(robot, np.full_like(path, np.nan))


def test_a_diverged_path_is_drawn_from_its_finite_waypoints(scene, tmp_path):
  # A rollout that blew up (inf, then NaN waypoints, as a tiny meta-learned PNet made in
  # the Panda study test): the figures show the finite ones, with finite axis limits.
  robot, _, world, path, _ = scene
  broken = np.concatenate([path, np.full((1, 7), np.inf), np.full((1, 7), np.nan)])
  fig = rf.plot_arm_path(robot, world, broken, frames=3)
  ax = fig.axes[0]
  (trace,) = [ln for ln in ax.get_lines() if ln.get_gid() == "ee_trace"]
  ee = np.stack(trace.get_data_3d(), -1)
  hand = rf.end_effector_spheres(robot)
  np.testing.assert_allclose(ee[-1], body_spheres(robot, path[-1])[0][hand].mean(0), atol=1e-9)
  assert all(np.isfinite(lim).all() for lim in (ax.get_xlim(), ax.get_ylim(), ax.get_zlim()))
  joints = rf.plot_joint_angles(robot, broken)
  np.testing.assert_allclose(joints.axes[0].get_lines()[0].get_ydata(), path[:, 0])
  _save(fig, tmp_path, "diverged")
