"""The one jit/vmap-equivalence check of the test suite (imported by the `*_test.py` files)."""

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def _assert_trees_close(got: Any, want: Any, *, rtol: float, atol: float, what: str) -> None:
  got_leaves, got_def = jax.tree_util.tree_flatten(got)
  want_leaves, want_def = jax.tree_util.tree_flatten(want)
  assert got_def == want_def, f"{what}: tree {got_def} != {want_def}"
  for g, w in zip(got_leaves, want_leaves, strict=True):
    g, w = np.asarray(g), np.asarray(w)
    assert g.shape == w.shape, f"{what}: shape {g.shape} != {w.shape}"
    if np.issubdtype(w.dtype, np.inexact):
      np.testing.assert_allclose(g, w, rtol=rtol, atol=atol, err_msg=what)
    else:
      np.testing.assert_array_equal(g, w, err_msg=what)


def assert_transforms_agree(
  fn: Callable[..., Any],
  args: Sequence[Any],
  *,
  vmap_axes: int | Sequence[int | None] | None = None,
  rtol: float = 1e-5,
  atol: float = 1e-6,
) -> tuple[Any, Any]:
  """Checks that `jax.jit(fn)` equals `fn` on `args`, and (with `vmap_axes`) vmap equals a loop.

  Args:
    fn: the function under test.
    args: its arguments (batched along `vmap_axes` when given).
    vmap_axes: None checks `jax.jit(fn)(*args) == fn(*args)`. Otherwise
      `jax.vmap(fn, vmap_axes)(*args)` and `jax.jit(jax.vmap(fn, vmap_axes))(*args)`
      must both equal the stacked outputs of `fn` on each slice of the mapped
      arguments, and `jax.jit(fn)` must equal `fn` on the first slice.
    rtol: relative tolerance (integers and booleans must be equal).
    atol: absolute tolerance.

  Returns:
    `fn(*args)` (vmap_axes None) or the loop's stacked outputs, and the
    vmapped output (None without vmap_axes).
  """
  close = lambda got, want, what: _assert_trees_close(got, want, rtol=rtol, atol=atol, what=what)
  if vmap_axes is None:
    eager = fn(*args)
    close(jax.jit(fn)(*args), eager, "jit vs eager")
    return eager, None
  axes = (vmap_axes,) * len(args) if isinstance(vmap_axes, int) else tuple(vmap_axes)
  size = next(jnp.shape(a)[ax] for a, ax in zip(args, axes, strict=True) if ax is not None)
  pairs = list(zip(args, axes, strict=True))
  take = lambda i: [a if ax is None else jnp.take(a, i, axis=ax) for a, ax in pairs]
  outs = [fn(*take(i)) for i in range(size)]
  close(jax.jit(fn)(*take(0)), outs[0], "jit vs eager")
  loop = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *outs)
  vmapped = jax.vmap(fn, in_axes=axes)(*args)
  close(vmapped, loop, "vmap vs loop")
  close(jax.jit(jax.vmap(fn, in_axes=axes))(*args), loop, "jit(vmap) vs loop")
  return loop, vmapped
