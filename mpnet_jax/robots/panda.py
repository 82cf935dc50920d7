"""The Franka Panda in joint space: a `Robot` read from a sphere-model URDF and MoveIt's SRDF.

`panda(urdf=..., srdf=...)` parses the URDF with `yourdfpy` (a maintained URDF
library) and builds a `Robot` whose `fk` is pure forward kinematics of the
joint chain, written against the input's array namespace: `numpy` float64 for
the host re-checks and OMPL, `jax.numpy` for jitted, vmapped and
differentiated code. The body is the URDF's collision spheres (59 for
`panda_spherized.urdf`); the self pairs are the sphere pairs of links that the
SRDF does not exempt and that are not adjacent.

The chain is general (fixed origins with revolute, continuous or fixed joints
about any axis), so `kinematic_chain(...)` serves any serial arm whose
collision model is spheres; joints not named in `joints` are held at 0.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np

from mpnet_jax.robots.robot import Robot, array_namespace, make_robot

PANDA_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
# The joints a revolute chain may hold; anything else in the chain is fixed at 0.
_REVOLUTE = ("revolute", "continuous")


@dataclasses.dataclass(frozen=True, eq=False)
class KinematicChain:
  """Forward kinematics of a tree of links to the centres of their collision spheres.

  Links are in topological order (every parent before its children). Link `l`
  has the fixed transform `(rotations[l], translations[l])` from its parent's
  frame, then, when `joint_of[l] >= 0`, a rotation by `q[joint_of[l]]` about
  `axes[l]`. Sphere `b` sits at `local_centres[b]` in the frame of
  `sphere_link[b]`. Calling it maps `q [..., n] -> [..., B, 3]` in the input's
  array namespace. Equality and hashing go by content, so equal chains share
  compiled programs.
  """

  parents: tuple[int, ...]  # [L] parent link index, -1 for the root
  rotations: np.ndarray  # [L, 3, 3]
  translations: np.ndarray  # [L, 3]
  axes: np.ndarray  # [L, 3] unit axes (unused where joint_of < 0)
  joint_of: tuple[int, ...]  # [L] index into q, or -1 for a fixed joint
  sphere_link: np.ndarray  # [B] int
  local_centres: np.ndarray  # [B, 3]
  link_names: tuple[str, ...]

  def _key(self) -> bytes:
    h = hashlib.sha256()
    for part in (self.parents, self.joint_of, self.link_names):
      h.update(repr(part).encode())
    for arr in (self.rotations, self.translations, self.axes, self.sphere_link, self.local_centres):
      h.update(np.ascontiguousarray(arr).tobytes())
    return h.digest()

  def __hash__(self) -> int:
    return hash(self._key())

  def __eq__(self, other: object) -> bool:
    return isinstance(other, KinematicChain) and self._key() == other._key()

  def link_transforms(self, q: Any) -> tuple[list[Any], list[Any]]:
    """Per link, `(R [3, 3, ...], p [3, ...])` of its frame in the root frame at `q [..., n]`.

    The batch axes are *last*: the products of 3 x 3 factors then vectorise
    over the batch (on CPU a trailing axis of size 3 does not).
    """
    xp = array_namespace(q)
    qt = xp.moveaxis(q, -1, 0)  # [n, ...]
    ones = xp.ones(q.shape[:-1], q.dtype)
    rots: list[Any] = []
    trans: list[Any] = []
    for link, parent in enumerate(self.parents):
      r0 = self.rotations[link]
      pad = (slice(None), slice(None)) + (None,) * (q.ndim - 1)
      j = self.joint_of[link]
      if j >= 0:
        k = self.axes[link]
        skew = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        c, s = xp.cos(qt[j]), xp.sin(qt[j])
        # R0 R(theta), with Rodrigues' R(theta) = cos I + sin [k]x + (1 - cos) k k^T.
        kk = r0 @ np.outer(k, k)
        local = (
          c * xp.asarray(r0 - kk, q.dtype)[pad]
          + s * xp.asarray(r0 @ skew, q.dtype)[pad]
          + xp.asarray(kk, q.dtype)[pad]
        )
      else:
        local = xp.asarray(r0, q.dtype)[pad] * ones
      p0 = xp.asarray(self.translations[link], q.dtype)[pad[1:]]
      if parent < 0:
        rot, pos = local, p0 * ones
      else:
        up = rots[parent]
        rot = xp.sum(up[:, :, None] * local[None], axis=1)
        pos = trans[parent] + xp.sum(up * p0[None], axis=1)
      rots.append(rot)
      trans.append(pos)
    return rots, trans

  def __call__(self, q: Any) -> Any:
    xp = array_namespace(q)
    rots, trans = self.link_transforms(q)
    pad = (None,) * (q.ndim - 1)
    per_link, order = [], []
    for link in dict.fromkeys(self.sphere_link.tolist()):
      idx = np.flatnonzero(self.sphere_link == link)
      local = xp.asarray(self.local_centres[idx], q.dtype)  # [b, 3]
      # R c + p for the link's spheres, batch last: [b, 3, ...].
      rot, pos = rots[link], trans[link]
      per_link.append(
        _sum3(rot[None, :, j] * local[(slice(None), j, None) + pad] for j in range(3)) + pos[None]
      )
      order.append(idx)
    centres = xp.concatenate(per_link, axis=0)  # [B, 3, ...] in the links' order
    order = np.concatenate(order)
    if not np.array_equal(order, np.arange(order.size)):
      centres = centres[np.argsort(order)]
    return xp.moveaxis(xp.moveaxis(centres, 0, -1), 0, -1)  # [..., B, 3]


def _sum3(terms) -> Any:
  a, b, c = terms
  return a + b + c


def _bad(path: str, field: str, message: str) -> ValueError:
  return ValueError(f"{path}: {field}: {message}")


def kinematic_chain(urdf: str, joints: tuple[str, ...]) -> tuple[KinematicChain, Any, Any]:
  """Reads a URDF's links, joints and sphere collision geometry into a `KinematicChain`.

  Args:
    urdf: path of the URDF.
    joints: the names of the joints that `q` drives, in order; each must be a
      revolute or continuous joint of the URDF with limits.

  Returns:
    `(chain, lower [n], upper [n])`.

  Raises:
    ValueError: naming the file and the field, for a missing or non-revolute
      joint, a joint without limits, or collision geometry other than spheres.
  """
  import yourdfpy  # A heavy import (trimesh); only robots read from URDF need it.

  logging.getLogger("yourdfpy").setLevel(logging.ERROR)
  if not os.path.isfile(urdf):
    raise FileNotFoundError(f"URDF not found: {urdf}")
  try:
    # yourdfpy's parser recovers from malformed XML (a truncated file loads as a partial tree).
    ET.parse(urdf)
  except ET.ParseError as e:
    raise ValueError(f"{urdf}: not readable XML ({e})") from e
  try:
    model = yourdfpy.URDF.load(
      urdf,
      load_meshes=False,
      build_scene_graph=False,
      load_collision_meshes=False,
      build_collision_scene_graph=False,
    )
  except Exception as e:  # yourdfpy raises lxml's and its own errors alike.
    raise ValueError(f"{urdf}: not a readable URDF ({type(e).__name__}: {e})") from e
  robot = model.robot
  by_child = {j.child: j for j in robot.joints}
  known = {j.name: j for j in robot.joints}
  lower, upper = [], []
  for name in joints:
    joint = known.get(name)
    if joint is None:
      raise _bad(urdf, f"joint {name!r}", f"missing (the URDF has {sorted(known)})")
    if joint.type not in _REVOLUTE:
      raise _bad(urdf, f"joint {name!r}", f"type {joint.type!r}, expected revolute")
    if joint.limit is None or joint.limit.lower is None or joint.limit.upper is None:
      raise _bad(urdf, f"joint {name!r}", "has no <limit lower upper>")
    lower.append(joint.limit.lower)
    upper.append(joint.limit.upper)
  # After the joints: a URDF missing a joint of `q` is split in two trees, and the joint names it.
  names = [link.name for link in robot.links]
  roots = [n for n in names if n not in by_child]
  if len(roots) != 1:
    raise _bad(urdf, "links", f"expected one root link, found {roots}")
  # Topological order from the root, children in file order.
  children: dict[str, list[str]] = {}
  for j in robot.joints:
    children.setdefault(j.parent, []).append(j.child)
  order, stack = [], [roots[0]]
  while stack:
    link = stack.pop(0)
    order.append(link)
    stack = children.get(link, []) + stack
  index = {n: i for i, n in enumerate(order)}
  links = {link.name: link for link in robot.links}
  parents, rotations, translations, axes, joint_of = [], [], [], [], []
  sphere_link, local_centres, radii = [], [], []
  for i, name in enumerate(order):
    joint = by_child.get(name)
    origin = np.eye(4) if joint is None or joint.origin is None else np.asarray(joint.origin)
    parents.append(-1 if joint is None else index[joint.parent])
    rotations.append(origin[:3, :3])
    translations.append(origin[:3, 3])
    drives = joint is not None and joint.name in joints
    axis = np.asarray(joint.axis if drives and joint.axis is not None else (0, 0, 1), float)
    axes.append(axis / np.linalg.norm(axis))
    joint_of.append(joints.index(joint.name) if drives else -1)
    for c, col in enumerate(links[name].collisions):
      sphere = col.geometry.sphere
      if sphere is None:
        raise _bad(urdf, f"link {name!r} collision {c}", "only sphere collision geometry is read")
      at = np.eye(4) if col.origin is None else np.asarray(col.origin)
      sphere_link.append(i)
      local_centres.append(at[:3, 3])
      radii.append(float(sphere.radius))
  if not radii:
    raise _bad(urdf, "collision", "no sphere collision geometry")
  chain = KinematicChain(
    tuple(parents),
    np.asarray(rotations, np.float64),
    np.asarray(translations, np.float64),
    np.asarray(axes, np.float64),
    tuple(joint_of),
    # int32, as `Robot.pairs`: JAX caches the device copy of a NumPy index by identity, so an
    # int64 index used once without x64 breaks the same chain under `jax.enable_x64`.
    np.asarray(sphere_link, np.int32),
    np.asarray(local_centres, np.float64),
    tuple(order),
  )
  return chain, (np.asarray(lower), np.asarray(upper)), np.asarray(radii)


def disabled_link_pairs(srdf: str) -> set[frozenset[str]]:
  """The link pairs of an SRDF's `<disable_collisions>` entries (never checked)."""
  if not os.path.isfile(srdf):
    raise FileNotFoundError(f"SRDF not found: {srdf}")
  try:
    root = ET.parse(srdf).getroot()
  except ET.ParseError as e:
    raise ValueError(f"{srdf}: not readable XML ({e})") from e
  pairs = set()
  for k, entry in enumerate(root.iter("disable_collisions")):
    a, b = entry.get("link1"), entry.get("link2")
    if not a or not b:
      raise _bad(srdf, f"disable_collisions[{k}]", "needs link1 and link2")
    pairs.add(frozenset((a, b)))
  return pairs


def self_collision_pairs(chain: KinematicChain, disabled: set[frozenset[str]]) -> np.ndarray:
  """`[P, 2]` sphere pairs of links that are neither exempt nor adjacent.

  Adjacency is over the links that carry spheres: a link without spheres
  (such as the Panda's `link8`) passes its parent on to its children, so the
  hand is adjacent to `link7`.
  """
  has = set(chain.sphere_link.tolist())

  def carrier(link: int) -> int:
    # The nearest ancestor-or-self that carries spheres (-1 if none).
    while link >= 0 and link not in has:
      link = chain.parents[link]
    return link

  adjacent = set()
  for link, parent in enumerate(chain.parents):
    if link in has and parent >= 0:
      up = carrier(parent)
      if up >= 0:
        adjacent.add(frozenset((link, up)))
  names = chain.link_names
  pairs = []
  links = sorted(has)
  for x, la in enumerate(links):
    for lb in links[x + 1 :]:
      if frozenset((la, lb)) in adjacent or frozenset((names[la], names[lb])) in disabled:
        continue
      ia = np.flatnonzero(chain.sphere_link == la)
      ib = np.flatnonzero(chain.sphere_link == lb)
      pairs.extend((int(i), int(j)) for i in ia for j in ib)
  return np.asarray(pairs, np.int64).reshape(-1, 2)


def panda(*, urdf: str, srdf: str, joints: tuple[str, ...] = PANDA_JOINTS) -> Robot:
  """The Franka Panda arm: 7 joints, the sphere model's collision spheres, SRDF self pairs.

  Args:
    urdf: `panda_spherized.urdf` (MotionBenchMaker's, see `../shared/panda_mbm/`).
    srdf: `panda.srdf`, whose `<disable_collisions>` pairs are exempt.
    joints: the joints of `q`, in order.

  Returns:
    A `Robot` with `dof == 7`, the URDF's joint limits, `fk` a `KinematicChain`
    (`q [..., 7] -> [..., 59, 3]`) and the self pairs.

  Raises:
    ValueError: a URDF without the expected joints, or an unreadable file,
      naming the file and the field.
  """
  chain, (lower, upper), radii = kinematic_chain(urdf, tuple(joints))
  pairs = self_collision_pairs(chain, disabled_link_pairs(srdf))
  return make_robot(lower, upper, chain, radii, pairs, name="panda", groups=chain.sphere_link)
