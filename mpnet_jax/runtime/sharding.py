"""Data parallelism over devices and hosts: one mesh axis, batches split along it.

A 1-D `jax.sharding.Mesh` over every device (all hosts' devices after
`jax.distributed.initialize()`) with axis `AXIS`. Pre-training batches are
split along their sample axis and the jitted step is partitioned by XLA (the
parameters are replicated, so each device computes its shard's part of the
mean gradient and XLA all-reduces them). Meta-training splits the meta-batch's
tasks: `task_parallel` wraps a task-batched function in `jax.shard_map`, each
device runs its own tasks through `lax.map`, and the means over tasks are
`lax.pmean`-reduced across devices, so the result equals the one-device mean.

Every host builds the same global batch (batches depend only on the seed and
the step), and `shard_batch` places on each device the rows it owns, so one
code path serves one device, several local devices and several hosts.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "devices"


def make_mesh(num_devices: int | None = None) -> Mesh:
  """A 1-D mesh with axis `AXIS` over the first `num_devices` devices (None or 0: all).

  After `jax.distributed.initialize()`, `jax.devices()` lists every host's
  devices, so the mesh spans the cluster.

  Raises:
    ValueError: when more devices are asked for than there are.
  """
  devices = jax.devices()
  if num_devices is None or num_devices == 0:
    num_devices = len(devices)
  if not 1 <= num_devices <= len(devices):
    raise ValueError(
      f"num_devices is {num_devices}, but there are {len(devices)} devices "
      f"({devices[0].platform}); on CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N "
      "makes N."
    )
  return Mesh(np.asarray(devices[:num_devices]), (AXIS,))


def config_mesh(config) -> Mesh | None:
  """The mesh of `config.num_devices` (0: every device), or None for one device."""
  mesh = make_mesh(config.get("num_devices", 0))
  return mesh if mesh.size > 1 else None


def replicated(mesh: Mesh) -> NamedSharding:
  """Every device holds the whole array."""
  return NamedSharding(mesh, P())


def split_along(mesh: Mesh, axis: int = 0) -> NamedSharding:
  """Axis `axis` of each array is split over the mesh's devices."""
  return NamedSharding(mesh, P(*([None] * axis), AXIS))


def check_divisible(size: int, mesh: Mesh, what: str) -> None:
  """Raises a clear ValueError unless `size` splits evenly over the mesh."""
  if size % mesh.size:
    raise ValueError(
      f"{what} is {size}, which does not split evenly over {mesh.size} devices; "
      f"make it a multiple of {mesh.size} (or run on fewer devices with --config.num_devices)."
    )


def shard_batch(batch: Any, mesh: Mesh, *, axis: int = 0, what: str = "the batch size") -> Any:
  """Places a host pytree on the mesh, split along `axis` (replicated leaves stay whole).

  Every host passes the same global `batch`; each device receives its rows
  (`jax.make_array_from_callback`), so the same call serves several hosts.
  Leaves with fewer than `axis + 1` dimensions are replicated.

  Raises:
    ValueError: when a split axis does not divide over the devices.
  """

  def put(leaf):
    if leaf is None:
      return None
    leaf = np.asarray(leaf)
    if leaf.ndim <= axis:
      sharding = replicated(mesh)
    else:
      check_divisible(leaf.shape[axis], mesh, what)
      sharding = split_along(mesh, axis)
    return jax.make_array_from_callback(leaf.shape, sharding, lambda index: leaf[index])

  return jax.tree_util.tree_map(put, batch)


def replicate(tree: Any, mesh: Mesh) -> Any:
  """Places a pytree whole on every device of the mesh (for parameters and optimiser state)."""
  sharding = replicated(mesh)
  return jax.tree_util.tree_map(
    lambda x: jax.make_array_from_callback(np.shape(x), sharding, lambda i: np.asarray(x)[i]),
    jax.device_get(tree),
  )


def task_parallel(
  fn: Callable[..., Any],
  mesh: Mesh,
  *,
  task_argnums: Sequence[int] = (1,),
  num_per_task_outputs: int = 0,
) -> Callable[..., Any]:
  """Runs a task-batched `fn` on each device's tasks and averages across devices.

  `fn(*args)` takes tasks with a leading `[T, ...]` axis at `task_argnums`
  (the other arguments are replicated) and returns means over its tasks (a
  loss, gradients). Each device calls it on its `T / num_devices` tasks, and
  every output leaf is `lax.pmean`-ed over the devices: equal shards make that
  the mean over all `T` tasks. With `num_per_task_outputs = k > 0`, `fn`
  returns a tuple whose last `k` elements keep their task axis (per-task
  adapted parameters, say); those are concatenated across devices instead.

  With a one-device mesh, `fn` is returned unchanged.

  Raises:
    ValueError: (when called) if the task axis does not split over the devices.
  """
  if mesh.size == 1:
    return fn
  k = num_per_task_outputs

  def local(*args):
    out = fn(*args)
    if not k:
      return jax.lax.pmean(out, AXIS)
    return (*jax.lax.pmean(tuple(out[:-k]), AXIS), *out[-k:])

  def wrapped(*args):
    for i in task_argnums:
      leaves = jax.tree_util.tree_leaves(args[i])
      if leaves:
        check_divisible(np.shape(leaves[0])[0], mesh, "The number of tasks per step")
    in_specs = tuple(P(AXIS) if i in task_argnums else P() for i in range(len(args)))
    out_specs = P()
    if k:
      num_out = len(jax.eval_shape(fn, *args))
      out_specs = (P(),) * (num_out - k) + (P(AXIS),) * k
    return jax.shard_map(local, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)(
      *args
    )

  return wrapped
