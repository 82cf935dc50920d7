"""Tests for mpnet_jax.robots.panda: FK against yourdfpy's, limits, self pairs, bad URDFs."""

import itertools
import logging
import os
import xml.etree.ElementTree as ET

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax import worlds
from mpnet_jax.robots import panda as panda_lib
from mpnet_jax.worlds import collision
from tests.shared_data import PANDA_MBM

URDF = os.path.join(PANDA_MBM, "panda_spherized.urdf")
SRDF = os.path.join(PANDA_MBM, "panda.srdf")
JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))

pytestmark = pytest.mark.skipif(
  not os.path.isfile(URDF), reason=f"the Panda model is not in {PANDA_MBM}"
)


@pytest.fixture(scope="module")
def robot():
  return panda_lib.panda(urdf=URDF, srdf=SRDF)


@pytest.fixture(scope="module")
def reference():
  """yourdfpy's own model of the URDF, with its scene graph (forward kinematics)."""
  import yourdfpy

  logging.getLogger("yourdfpy").setLevel(logging.ERROR)
  return yourdfpy.URDF.load(
    URDF, build_scene_graph=True, load_meshes=False, load_collision_meshes=False
  )


def _urdf_limits():
  """`(lower, upper)` of panda_joint1..7, read from the URDF's `<limit>` elements."""
  joints = {j.get("name"): j for j in ET.parse(URDF).getroot().iter("joint")}
  lower = [float(joints[name].find("limit").get("lower")) for name in JOINTS]
  upper = [float(joints[name].find("limit").get("upper")) for name in JOINTS]
  return np.array(lower), np.array(upper)


def _reference_spheres(model, q):
  """`{link: ([k, 3] centres, [k] radii)}` from yourdfpy's FK, in the URDF's collision order."""
  model.update_cfg(dict(zip(JOINTS, q, strict=True)))
  out = {}
  for link in model.robot.links:
    if not link.collisions:
      continue
    to_base = model.get_transform(link.name, model.base_link)  # One transform per link.
    centres = [(to_base @ col.origin)[:3, 3] for col in link.collisions]
    radii = [col.geometry.sphere.radius for col in link.collisions]
    out[link.name] = (np.array(centres), np.array(radii))
  return out


def _by_link(chain, centres):
  """`{link: [k, 3]}` of the chain's sphere centres `[B, 3]`, in the chain's order per link."""
  out = {}
  for i, name in enumerate(chain.link_names):
    idx = np.flatnonzero(chain.sphere_link == i)
    if idx.size:
      out[name] = centres[idx]
  return out


def test_dof_spheres_and_limits_are_the_urdfs(robot, reference):
  assert robot.dof == 7
  assert robot.num_spheres == 59
  assert robot.workspace_dim == 3
  lower, upper = _urdf_limits()
  np.testing.assert_array_equal(robot.lower, lower)
  np.testing.assert_array_equal(robot.upper, upper)
  # The radii, link by link in the URDF's collision order.
  ref = _reference_spheres(reference, np.zeros(7))
  chain = robot.fk
  got = {}
  for i, name in enumerate(chain.link_names):
    idx = np.flatnonzero(chain.sphere_link == i)
    if idx.size:
      got[name] = robot.radii[idx]
  assert set(got) == set(ref)
  for name, (_, radii) in ref.items():
    np.testing.assert_array_equal(got[name], radii, err_msg=name)


def test_fk_matches_yourdfpy_at_random_configurations(robot, reference):
  lower, upper = _urdf_limits()
  q = np.random.default_rng(0).uniform(lower, upper, (1000, 7))
  want = [_reference_spheres(reference, qi) for qi in q]
  chain = robot.fk

  got64 = chain(q)  # NumPy float64 in, NumPy float64 out.
  assert isinstance(got64, np.ndarray) and got64.dtype == np.float64
  assert got64.shape == (1000, 59, 3)
  got32 = jax.jit(chain)(jnp.asarray(q, jnp.float32))
  assert isinstance(got32, jax.Array) and got32.dtype == jnp.float32
  got32 = np.asarray(got32, np.float64)

  err64 = err32 = 0.0
  for k in range(q.shape[0]):
    for got, name in ((got64, "f64"), (got32, "f32")):
      mine = _by_link(chain, got[k])
      assert set(mine) == set(want[k]), name
      err = max(np.abs(mine[n] - want[k][n][0]).max() for n in mine)
      if name == "f64":
        err64 = max(err64, err)
      else:
        err32 = max(err32, err)
  assert err64 < 1e-9, err64
  assert err32 < 1e-5, err32


def test_fk_broadcasts_jits_and_vmaps(robot):
  q = np.random.default_rng(1).uniform(robot.lower, robot.upper, (4, 3, 7))
  chain = robot.fk
  batched = chain(q)
  assert batched.shape == (4, 3, 59, 3)
  np.testing.assert_allclose(batched[2, 1], chain(q[2, 1]), rtol=0, atol=1e-12)
  q32 = jnp.asarray(q.reshape(12, 7), jnp.float32)
  vm = jax.jit(jax.vmap(chain))(q32)
  np.testing.assert_allclose(vm, jax.jit(chain)(q32), rtol=0, atol=1e-6)
  np.testing.assert_allclose(vm, batched.reshape(12, 59, 3), rtol=0, atol=1e-5)


def test_fk_jacobian_matches_central_differences(robot, x64):
  chain = robot.fk
  q = np.random.default_rng(2).uniform(robot.lower, robot.upper, (5, 7))
  jac = np.asarray(jax.jit(jax.vmap(jax.jacfwd(chain)))(jnp.asarray(q, jnp.float64)))
  assert jac.shape == (5, 59, 3, 7) and jac.dtype == np.float64
  h = 1e-6
  fd = np.empty_like(jac)
  for j in range(7):
    step = np.zeros(7)
    step[j] = h
    fd[..., j] = (chain(q + step) - chain(q - step)) / (2 * h)
  scale = np.abs(jac).max()
  assert scale > 0.1
  assert np.abs(jac - fd).max() <= 1e-6 * scale, np.abs(jac - fd).max() / scale


def _sphere_links():
  """Links of the URDF that carry collision spheres, and each link's parent link."""
  root = ET.parse(URDF).getroot()
  carriers = [link.get("name") for link in root.iter("link") if link.find("collision") is not None]
  parent = {j.find("child").get("link"): j.find("parent").get("link") for j in root.iter("joint")}
  return carriers, parent


def _expected_link_pairs():
  """The link pairs checked for self-collision: not disabled by the SRDF, not adjacent."""
  carriers, parent = _sphere_links()
  disabled = set()
  for entry in ET.parse(SRDF).getroot().iter("disable_collisions"):
    disabled.add(frozenset((entry.get("link1"), entry.get("link2"))))
  adjacent = set()
  for link in carriers:
    up = parent.get(link)
    while up is not None and up not in carriers:  # A link without spheres passes its parent on.
      up = parent.get(up)
    if up is not None:
      adjacent.add(frozenset((link, up)))
  assert frozenset(("panda_link7", "panda_hand")) in adjacent  # Through the sphere-less link8.
  assert frozenset(("panda_link6", "panda_link7")) in adjacent
  pairs = {frozenset(p) for p in itertools.combinations(carriers, 2)}
  return pairs - disabled - adjacent, disabled, adjacent


def _pair_links(robot):
  chain = robot.fk
  names = [chain.link_names[i] for i in chain.sphere_link]
  return [frozenset((names[i], names[j])) for i, j in robot.pairs]


def test_self_pairs_are_the_non_adjacent_non_disabled_link_pairs(robot):
  expected, disabled, adjacent = _expected_link_pairs()
  pairs = robot.pairs
  assert pairs.shape[1] == 2 and pairs.shape[0] > 0
  assert len({tuple(sorted(p)) for p in pairs.tolist()}) == pairs.shape[0]  # No repeats.
  links = _pair_links(robot)
  assert all(len(p) == 2 for p in links)  # No sphere is paired with its own link.
  assert not set(links) & disabled
  assert not set(links) & adjacent
  assert frozenset(("panda_link7", "panda_hand")) not in set(links)
  assert set(links) == expected
  # Every sphere pair of every checked link pair is present.
  chain = robot.fk
  count = {name: int(np.sum(chain.sphere_link == i)) for i, name in enumerate(chain.link_names)}
  for pair in expected:
    a, b = sorted(pair)
    assert links.count(pair) == count[a] * count[b], pair
  assert pairs.shape[0] == sum(count[a] * count[b] for a, b in map(sorted, expected))


def _reference_self_collides(robot, q):
  """`[...]` bool: brute force over every sphere pair of the expected link pairs (float64)."""
  expected, _, _ = _expected_link_pairs()
  chain = robot.fk
  names = np.array([chain.link_names[i] for i in chain.sphere_link])
  i, j = np.triu_indices(robot.num_spheres, 1)
  keep = np.array([frozenset((names[a], names[b])) in expected for a, b in zip(i, j, strict=True)])
  i, j = i[keep], j[keep]
  centres = chain(np.asarray(q, np.float64))
  gap = np.linalg.norm(centres[..., i, :] - centres[..., j, :], axis=-1)
  depth = robot.radii[i] + robot.radii[j] - gap  # > 0: overlapping
  return (depth > 0).any(-1), depth.max(-1)


def test_self_collision_ready_is_free_and_a_folded_arm_collides(robot):
  empty = worlds.make_world(np.array([[-2.0, 2.0]] * 3))
  ready = {}
  for state in ET.parse(SRDF).getroot().iter("group_state"):
    if state.get("name") == "ready":
      ready = {j.get("name"): float(j.get("value")) for j in state.iter("joint")}
  q_ready = np.array([ready[name] for name in JOINTS])
  assert not worlds.states_collide_f64(robot, empty, q_ready)
  assert not bool(worlds.state_collides(robot, empty, jnp.asarray(q_ready, jnp.float32)))
  hits, _ = _reference_self_collides(robot, q_ready)
  assert not hits

  # The library's self check equals the brute force at random configurations, some of them folded.
  q = np.random.default_rng(3).uniform(robot.lower, robot.upper, (2000, 7))
  want, depth = _reference_self_collides(robot, q)
  centres, radii = robot.fk(q), robot.radii
  got = collision.self_hit(np, robot, centres, radii)
  np.testing.assert_array_equal(got, want)
  assert want.sum() >= 20, want.sum()
  # The most folded one (deepest self overlap): in limits, no obstacles, yet it collides.
  folded = q[np.argmax(depth)]
  assert depth.max() > 0.01
  assert np.all((folded >= robot.lower) & (folded <= robot.upper))
  assert worlds.states_collide_f64(robot, empty, folded)
  assert bool(worlds.state_collides(robot, empty, jnp.asarray(folded, jnp.float32)))
  free = q[~want]
  np.testing.assert_array_equal(worlds.states_collide_f64(robot, empty, free), False)


def _write(path, text):
  path.write_text(text)
  return str(path)


def test_a_urdf_without_panda_joint7_names_the_file_and_the_joint(tmp_path):
  text = open(URDF).read()
  start = text.index('<joint name="panda_joint7"')
  end = text.index("</joint>", start) + len("</joint>")
  removed = _write(tmp_path / "removed.urdf", text[:start] + text[end:])
  with pytest.raises(ValueError, match=r"removed\.urdf.*panda_joint7"):
    panda_lib.panda(urdf=removed, srdf=SRDF)
  renamed = _write(tmp_path / "renamed.urdf", text.replace('"panda_joint7"', '"other_joint"'))
  with pytest.raises(ValueError, match=r"renamed\.urdf.*panda_joint7"):
    panda_lib.panda(urdf=renamed, srdf=SRDF)


def test_non_sphere_collision_geometry_is_refused(tmp_path):
  text = open(URDF).read()
  link3 = text.index('<link name="panda_link3">')
  sphere = text.index("<sphere", link3)
  close = text.index("</sphere>", sphere) + len("</sphere>")
  boxed = text[:sphere] + '<box size="0.1 0.1 0.1"></box>' + text[close:]
  path = _write(tmp_path / "boxed.urdf", boxed)
  with pytest.raises(ValueError, match=r"boxed\.urdf.*panda_link3.*sphere"):
    panda_lib.panda(urdf=path, srdf=SRDF)


def test_unreadable_and_missing_files(tmp_path):
  text = open(URDF).read()
  truncated = _write(tmp_path / "truncated.urdf", text[: len(text) // 2])
  with pytest.raises(ValueError, match=r"truncated\.urdf"):
    panda_lib.panda(urdf=truncated, srdf=SRDF)
  garbage = _write(tmp_path / "garbage.urdf", "not <xml at all")
  with pytest.raises(ValueError, match=r"garbage\.urdf"):
    panda_lib.panda(urdf=garbage, srdf=SRDF)
  bad_srdf = _write(tmp_path / "bad.srdf", "<robot><disable_collisions link1=")
  with pytest.raises(ValueError, match=r"bad\.srdf"):
    panda_lib.panda(urdf=URDF, srdf=bad_srdf)
  with pytest.raises(FileNotFoundError, match="nowhere.urdf"):
    panda_lib.panda(urdf=str(tmp_path / "nowhere.urdf"), srdf=SRDF)
  with pytest.raises(FileNotFoundError, match="nowhere.srdf"):
    panda_lib.panda(urdf=URDF, srdf=str(tmp_path / "nowhere.srdf"))
