"""Checkpoints of training state and JSON metadata; the one module that uses Orbax.

A `Checkpointer` owns one directory and keeps one sub-directory per saved step.
Each step holds two items:

* `state`: an arbitrary pytree of arrays (a NamedTuple or `flax.struct.dataclass`
  `TrainState` with params, optax state, step counter and PRNG key);
* `metadata`: a JSON object, typically `config.to_dict()`.

Usage::

  with checkpointing.Checkpointer(workdir / 'checkpoints' / 'pnet', max_to_keep=3) as ckpt:
    if ckpt.latest_step() is not None:
      state = ckpt.restore(jax.eval_shape(init_state, rng))
    ...
    ckpt.save(step, state, metadata=config.to_dict())

Semantics, chosen to stay simple:

* **Synchronous.** `save` returns only once the checkpoint is finalised on disk
  (Orbax's asynchronous mode is off and `save` waits for completion anyway).
* **Atomic.** Orbax writes a step into `<step>.orbax-checkpoint-tmp[-<time>]`
  and renames it to `<step>` when complete. Only finalised step directories
  are listed, so a run killed in mid-save leaves a temporary directory that
  `latest_step` and `restore` ignore; saving that step again replaces it.
* **Intervals.** `save` skips (and returns False) a step that is not a multiple
  of `save_interval_steps` (the first save of an empty directory is always
  taken) or that is not after `latest_step()`, unless `force=True`. Pass
  `force=True` for the final step of a run.
* **Restore against a target.** `restore` takes a pytree of the expected
  structure, usually abstract (`jax.eval_shape` of the state initialiser), and
  returns a pytree of that very type. Before reading any array it compares the
  target with the saved tree and raises a `ValueError` naming the directory,
  the step and each offending leaf path (missing or unexpected leaves, shape or
  dtype differences). No silent casting, padding or truncation is done.
* **PRNG keys.** Raw `uint32` keys (`jax.random.PRNGKey`) are ordinary arrays.
  Typed keys (`jax.random.key`) are stored as their `jax.random.key_data` and
  re-wrapped with the target leaf's key dtype on restore.
* **Damage.** A finalised step that cannot be read (a file of it deleted or
  truncated, or an empty step folder) raises `DamagedCheckpointError` (a
  `ValueError` naming the directory and the step) from `restore`,
  `restore_metadata` and `verify`, never a bare Orbax or TensorStore error;
  callers (`mpnet_jax.experiment.layout`) fall back to an older step. A target that does
  not match an intact step is a plain `ValueError`, not damage.
* **Devices.** Every restored leaf is a `jax.Array`. A target leaf without a
  sharding is placed on the first local device, so a checkpoint written on a
  GPU can be read on a CPU-only machine and vice versa.
"""

from __future__ import annotations

import json
import operator
import os
import pathlib
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

PyTree = Any

_STATE = "state"
_METADATA = "metadata"


class DamagedCheckpointError(ValueError):
  """A finalised checkpoint step that cannot be read: a file missing or truncated, or no files."""


def _damaged(directory: pathlib.Path, step: int, what: str, err: BaseException):
  reason = str(err).strip().split("\n")[0][:300] or type(err).__name__
  return DamagedCheckpointError(
    f"Checkpoint step {step} in {str(directory)!r} is damaged: its {what} cannot be read "
    f"({type(err).__name__}: {reason})."
  )


class Checkpointer:
  """Saves and restores step-numbered checkpoints in one directory.

  Attributes:
    directory: Absolute path of the checkpoint directory.
  """

  def __init__(
    self,
    directory: str | os.PathLike[str],
    *,
    max_to_keep: int | None = None,
    save_interval_steps: int = 1,
  ):
    """Creates a checkpointer; the directory is created on the first save.

    Args:
      directory: Where the step sub-directories live, e.g.
        `<workdir>/checkpoints/<stage>`. It need not exist yet.
      max_to_keep: Keep only this many most recent checkpoints (None: all).
      save_interval_steps: Save only steps that are multiples of this (the
        first save into an empty directory is always taken); `force=True`
        overrides it.

    Raises:
      ValueError: If `directory` is an existing non-directory, or an option is
        not a positive integer.
    """
    path = pathlib.Path(os.fspath(directory)).expanduser().absolute()
    if path.exists() and not path.is_dir():
      raise ValueError(f"`directory` must be a directory, but {str(path)!r} is a file.")
    if max_to_keep is not None and (not _is_int(max_to_keep) or max_to_keep < 1):
      raise ValueError(f"`max_to_keep` must be None or an integer >= 1, got {max_to_keep!r}.")
    if not _is_int(save_interval_steps) or save_interval_steps < 1:
      raise ValueError(
        f"`save_interval_steps` must be an integer >= 1, got {save_interval_steps!r}."
      )
    self.directory = path
    registry = ocp.handlers.DefaultCheckpointHandlerRegistry()
    state_handler = ocp.StandardCheckpointHandler()
    registry.add(_STATE, ocp.args.StandardSave, state_handler)
    registry.add(_STATE, ocp.args.StandardRestore, state_handler)
    json_handler = ocp.JsonCheckpointHandler()
    registry.add(_METADATA, ocp.args.JsonSave, json_handler)
    registry.add(_METADATA, ocp.args.JsonRestore, json_handler)
    # `max_to_keep` is documented as superseded by `preservation_policy`, but it
    # maps onto `LatestN` and works on every Orbax version this project allows.
    options = ocp.CheckpointManagerOptions(
      max_to_keep=max_to_keep,
      save_interval_steps=int(save_interval_steps),
      # Created in `save`, so that reading a missing directory does not create it.
      create=False,
      enable_async_checkpointing=False,
    )
    self._manager = ocp.CheckpointManager(
      os.fspath(path), options=options, handler_registry=registry
    )

  def __enter__(self) -> Checkpointer:
    return self

  def __exit__(self, *exc_info: object) -> None:
    self.close()

  def all_steps(self) -> list[int]:
    """Returns the finalised steps on disk, ascending (temporary dirs excluded)."""
    if not self.directory.is_dir():
      return []
    self._manager.reload()  # Another process may have written or deleted steps.
    return sorted(int(s) for s in self._manager.all_steps())

  def latest_step(self) -> int | None:
    """Returns the newest finalised step, or None when there is none."""
    steps = self.all_steps()
    return steps[-1] if steps else None

  def save(
    self,
    step: int,
    state: PyTree,
    *,
    metadata: Mapping[str, Any] | None = None,
    force: bool = False,
  ) -> bool:
    """Saves `state` and `metadata` as checkpoint `step`, and waits for it.

    Args:
      step: Non-negative integer step number (the directory name).
      state: Pytree whose leaves are arrays or numbers; numbers and NumPy
        arrays are stored as `jnp.asarray(leaf)`.
      metadata: JSON-serialisable mapping, e.g. `config.to_dict()`; None
        stores `{}`. Tuples come back as lists.
      force: Save even if `step` is off the save interval or not after
        `latest_step()`.

    Returns:
      True if a checkpoint was written, False if the step was skipped.

    Raises:
      ValueError: If `step`, `state` or `metadata` is invalid, or `force=True`
        and a checkpoint for `step` already exists.
    """
    step = _check_step(step)
    storage = _to_storage(state)
    metadata = _check_metadata(metadata)
    if force and step in self.all_steps():
      raise ValueError(
        f"A checkpoint for step {step} already exists in {str(self.directory)!r}; "
        "expected a step that has not been saved."
      )
    self.directory.mkdir(parents=True, exist_ok=True)
    saved = self._manager.save(
      step,
      args=ocp.args.Composite(
        **{_STATE: ocp.args.StandardSave(storage), _METADATA: ocp.args.JsonSave(metadata)}
      ),
      force=force,
    )
    self._manager.wait_until_finished()
    return bool(saved)

  def restore(self, target: PyTree, step: int | None = None) -> PyTree:
    """Restores the state saved at `step` into the structure of `target`.

    Args:
      target: Pytree of the expected structure whose leaves are
        `jax.ShapeDtypeStruct`s (e.g. `jax.eval_shape(init_state, rng)`) or
        arrays; only shapes, dtypes and shardings are used.
      step: Step to restore; None means `latest_step()`.

    Returns:
      A pytree of the same type and structure as `target`, with `jax.Array`
      leaves bit-equal to the saved ones.

    Raises:
      FileNotFoundError: If there is no such (finalised) checkpoint.
      DamagedCheckpointError: If the step's files cannot be read.
      ValueError: If `target` differs from the saved tree: the message names
        the directory, the step and every offending leaf path.
    """
    step = self._resolve_step(step)
    treedef = jax.tree_util.tree_structure(target)
    paths_and_leaves = jax.tree_util.tree_flatten_with_path(target)[0]
    abstract = [(_path_str(p), _abstract_leaf(p, x)) for p, x in paths_and_leaves]
    stored = [(name, _stored_abstract(leaf)) for name, leaf in abstract]
    self._check_against_saved(step, stored)
    stored_target = jax.tree_util.tree_unflatten(treedef, [leaf for _, leaf in stored])
    try:
      restored = self._manager.restore(
        step,
        args=ocp.args.Composite(**{_STATE: ocp.args.StandardRestore(stored_target)}),
      )[_STATE]
    except Exception as e:  # Orbax and TensorStore raise many kinds on a damaged file.
      raise _damaged(self.directory, step, f"{_STATE!r} item", e) from e
    leaves = treedef.flatten_up_to(restored)
    leaves = [_from_storage(x, leaf) for x, (_, leaf) in zip(leaves, abstract, strict=True)]
    return jax.tree_util.tree_unflatten(treedef, leaves)

  def restore_metadata(self, step: int | None = None) -> dict[str, Any]:
    """Returns the JSON metadata saved with `step` (None: `latest_step()`).

    Raises:
      FileNotFoundError: If there is no such (finalised) checkpoint.
      DamagedCheckpointError: If its metadata item is missing or unreadable.
    """
    step = self._resolve_step(step)
    try:
      restored = self._manager.restore(
        step, args=ocp.args.Composite(**{_METADATA: ocp.args.JsonRestore()})
      )
      metadata = restored[_METADATA]
      if not isinstance(metadata, Mapping):
        raise ValueError(f"the item holds a {type(metadata).__name__}, not a JSON object")
    except Exception as e:
      raise _damaged(self.directory, step, f"{_METADATA!r} item", e) from e
    return dict(metadata)

  def verify(self, step: int | None = None) -> None:
    """Reads every saved array and the metadata of `step` (None: `latest_step()`).

    Needs no target: the arrays are restored as saved and dropped.

    Raises:
      FileNotFoundError: If there is no such (finalised) checkpoint.
      DamagedCheckpointError: If any of its files cannot be read.
    """
    step = self._resolve_step(step)
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    try:
      item = self._manager.item_metadata(step)[_STATE]
      # The saved tree as its own target, on this machine's first device (the
      # saved shardings may name devices that this machine does not have).
      target = jax.tree.map(
        lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=device),
        getattr(item, "tree", item),
      )
      self._manager.restore(
        step, args=ocp.args.Composite(**{_STATE: ocp.args.StandardRestore(target)})
      )
    except Exception as e:
      raise _damaged(self.directory, step, f"{_STATE!r} item", e) from e
    self.restore_metadata(step)

  def wait(self) -> None:
    """Blocks until pending writes finish (saves are already synchronous)."""
    self._manager.wait_until_finished()

  def close(self) -> None:
    """Waits for pending writes and releases Orbax's resources."""
    self._manager.close()

  def _resolve_step(self, step: int | None) -> int:
    steps = self.all_steps()
    if step is None:
      if not steps:
        reason = "" if self.directory.is_dir() else " (the directory does not exist)"
        raise FileNotFoundError(
          f"No finalised checkpoint in {str(self.directory)!r}{reason}; expected at "
          "least one saved step."
        )
      return steps[-1]
    step = _check_step(step)
    if step not in steps:
      raise FileNotFoundError(
        f"No finalised checkpoint for step {step} in {str(self.directory)!r}; "
        f"available steps: {steps}."
      )
    return step

  def _saved_leaves(self, step: int) -> dict[str, Any]:
    """`{leaf path: array metadata}` of the saved state of `step`."""
    try:
      item = self._manager.item_metadata(step)[_STATE]
      tree = getattr(item, "tree", item)
      if tree is None:
        raise ValueError(f"no {_STATE!r} item")
      return {
        "/".join(str(k) for k in key): leaf
        for key, leaf in ocp.tree.to_flat_dict(tree).items()
        if leaf is not None
      }
    except Exception as e:  # A KeyError for an empty step folder, a JSON error when truncated.
      raise _damaged(self.directory, step, f"{_STATE!r} item", e) from e

  def _check_against_saved(self, step: int, expected: list[tuple[str, Any]]) -> None:
    """Raises ValueError unless `expected` matches the saved leaves exactly."""
    saved = self._saved_leaves(step)
    wanted = dict(expected)
    problems = [
      f"  {name}: expected by the target but missing from the checkpoint"
      for name in wanted
      if name not in saved
    ]
    problems += [
      f"  {name}: in the checkpoint but missing from the target"
      for name in saved
      if name not in wanted
    ]
    for name, want in wanted.items():
      if name not in saved:
        continue
      have = saved[name]
      have_shape = tuple(getattr(have, "shape", ()))
      if have_shape != tuple(want.shape):
        problems.append(f"  {name}: saved shape {have_shape}, expected shape {tuple(want.shape)}")
      elif getattr(have, "dtype", None) is not None and np.dtype(have.dtype) != want.dtype:
        problems.append(
          f"  {name}: saved dtype {np.dtype(have.dtype)}, expected dtype {want.dtype}"
        )
    if problems:
      raise ValueError(
        f"Cannot restore checkpoint step {step} from {str(self.directory)!r}: the target "
        f"pytree does not match the saved one ({len(problems)} problem(s)):\n" + "\n".join(problems)
      )


def _is_int(x: Any) -> bool:
  return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _check_step(step: Any) -> int:
  """Returns `step` as a Python int, or raises ValueError."""
  if isinstance(step, (bool, np.bool_)):
    raise ValueError(f"`step` must be a non-negative integer, got {step!r}.")
  try:
    value = operator.index(step)
  except TypeError:
    raise ValueError(
      f"`step` must be a non-negative integer, got {step!r} of type {type(step).__name__}."
    ) from None
  if value < 0:
    raise ValueError(f"`step` must be a non-negative integer, got {value}.")
  return value


def _check_metadata(metadata: Mapping[str, Any] | None) -> dict[str, Any]:
  """Returns `metadata` as a JSON round-tripped dict, or raises ValueError."""
  if metadata is None:
    return {}
  if not isinstance(metadata, Mapping):
    raise ValueError(
      f"`metadata` must be a mapping (e.g. `config.to_dict()`), got {type(metadata).__name__}."
    )
  try:
    return json.loads(json.dumps(dict(metadata)))
  except (TypeError, ValueError) as e:
    raise ValueError(f"`metadata` must be JSON-serialisable: {e}") from e


def _path_str(path: tuple[Any, ...]) -> str:
  """Formats a jax key path the way Orbax names leaves, joined by '/'."""
  parts = []
  for key in path:
    if isinstance(key, jax.tree_util.DictKey):
      parts.append(str(key.key))
    elif isinstance(key, jax.tree_util.GetAttrKey):
      parts.append(key.name)
    elif isinstance(key, jax.tree_util.SequenceKey):
      parts.append(str(key.idx))
    elif isinstance(key, jax.tree_util.FlattenedIndexKey):
      parts.append(str(key.key))
    else:
      parts.append(str(key))
  return "/".join(parts)


def _is_key(x: Any) -> bool:
  return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _to_storage(state: PyTree) -> PyTree:
  """Converts leaves to jax arrays, typed PRNG keys to their key data."""

  def convert(path: tuple[Any, ...], x: Any) -> jax.Array:
    if not isinstance(x, jax.Array):
      try:
        x = jnp.asarray(x)
      except TypeError:
        raise ValueError(
          f"`state` leaf {_path_str(path)!r} must be an array or a number, got {type(x).__name__}."
        ) from None
    return jax.random.key_data(x) if _is_key(x) else x

  if not jax.tree_util.tree_leaves(state):
    raise ValueError("`state` must be a pytree with at least one array leaf, got no leaves.")
  return jax.tree_util.tree_map_with_path(convert, state)


def _abstract_leaf(path: tuple[Any, ...], x: Any) -> jax.ShapeDtypeStruct:
  """Returns the `ShapeDtypeStruct` of a target leaf, placed on a device."""
  if isinstance(x, jax.ShapeDtypeStruct):
    shape, dtype, sharding = x.shape, x.dtype, x.sharding
  elif isinstance(x, jax.Array):
    shape, dtype, sharding = x.shape, x.dtype, x.sharding
  else:
    try:
      x = jax.eval_shape(jnp.asarray, x)
    except TypeError:
      raise ValueError(
        f"`target` leaf {_path_str(path)!r} must be a jax.ShapeDtypeStruct, an array or a "
        f"number, got {type(x).__name__}."
      ) from None
    shape, dtype, sharding = x.shape, x.dtype, None
  if sharding is None:
    sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
  return jax.ShapeDtypeStruct(shape, dtype, sharding=sharding)


def _stored_abstract(leaf: jax.ShapeDtypeStruct) -> jax.ShapeDtypeStruct:
  """Returns how `leaf` is stored: typed PRNG keys become their uint32 key data."""
  if not _is_key(leaf):
    return leaf
  data = jax.eval_shape(jax.random.key_data, jax.ShapeDtypeStruct(leaf.shape, leaf.dtype))
  return jax.ShapeDtypeStruct(data.shape, data.dtype, sharding=leaf.sharding)


def _from_storage(x: jax.Array, leaf: jax.ShapeDtypeStruct) -> jax.Array:
  """Inverse of `_to_storage` for one leaf, given the target's abstract leaf."""
  return jax.random.wrap_key_data(x, dtype=leaf.dtype) if _is_key(leaf) else x
