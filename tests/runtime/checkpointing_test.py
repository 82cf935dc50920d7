"""Tests for `mpnet_jax.runtime.checkpointing` against the real installed Orbax."""

from __future__ import annotations

import shutil
from typing import Any, NamedTuple

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from mpnet_jax.runtime import checkpointing

_TX = optax.adam(1e-3)


class TrainState(NamedTuple):
  params: Any  # {'dense': {'w': [3, H], 'b': [H]}}
  opt_state: Any  # optax.adam state
  step: jax.Array  # [] int32
  rng: jax.Array  # [2] uint32 raw key


@flax.struct.dataclass
class KeyedState:
  params: Any  # {'w': [2, 3]}
  keys: jax.Array  # [3] typed keys
  key: jax.Array  # [] typed key


def _init_state(rng: jax.Array, hidden: int = 4) -> TrainState:
  w_rng, b_rng = jax.random.split(rng)
  params = {
    "dense": {
      "w": jax.random.normal(w_rng, (3, hidden)),
      "b": jax.random.normal(b_rng, (hidden,)),
    }
  }
  return TrainState(params, _TX.init(params), jnp.asarray(0, jnp.int32), rng)


def _trained_state(seed: int = 0, hidden: int = 4, num_updates: int = 2) -> TrainState:
  """A state with non-trivial adam moments, a non-zero step and a split key."""
  state = _init_state(jax.random.PRNGKey(seed), hidden)
  for _ in range(num_updates):
    grads = jax.tree.map(lambda p: jnp.sin(p) + 0.5, state.params)
    updates, opt_state = _TX.update(grads, state.opt_state, state.params)
    state = TrainState(
      optax.apply_updates(state.params, updates),
      opt_state,
      state.step + 1,
      jax.random.split(state.rng)[0],
    )
  return state


def _abstract(hidden: int = 4) -> TrainState:
  return jax.eval_shape(lambda: _init_state(jax.random.PRNGKey(0), hidden))


def _assert_bit_equal(actual: Any, expected: Any) -> None:
  assert jax.tree_util.tree_structure(actual) == jax.tree_util.tree_structure(expected)
  for a, e in zip(jax.tree.leaves(actual), jax.tree.leaves(expected), strict=True):
    assert isinstance(a, jax.Array)
    assert a.dtype == e.dtype and a.shape == e.shape
    np.testing.assert_array_equal(np.asarray(a), np.asarray(e))


def test_round_trip_named_tuple_with_adam_state_is_bit_equal(tmp_path):
  state = _trained_state()
  with checkpointing.Checkpointer(tmp_path / "ckpt") as ckpt:
    assert ckpt.save(2, state)
  # A fresh checkpointer, as in a resumed run.
  with checkpointing.Checkpointer(tmp_path / "ckpt") as ckpt:
    restored = ckpt.restore(_abstract())
  assert type(restored) is TrainState
  assert type(restored.opt_state[0]) is optax.ScaleByAdamState
  assert type(restored.opt_state[1]) is optax.EmptyState
  _assert_bit_equal(restored, state)
  assert int(restored.step) == 2
  assert restored.rng.dtype == jnp.uint32
  # The restored state keeps training exactly like the original.
  grads = jax.tree.map(jnp.cos, state.params)
  np.testing.assert_array_equal(
    _TX.update(grads, restored.opt_state, restored.params)[0]["dense"]["w"],
    _TX.update(grads, state.opt_state, state.params)[0]["dense"]["w"],
  )


def test_typed_prng_keys_and_flax_dataclass_round_trip(tmp_path):
  state = KeyedState(
    params={"w": jnp.arange(6.0).reshape(2, 3)},
    keys=jax.random.split(jax.random.key(7), 3),
    key=jax.random.key(11, impl="rbg"),
  )
  ckpt = checkpointing.Checkpointer(tmp_path)
  ckpt.save(0, state)
  for target in (jax.eval_shape(lambda: state), state):  # abstract or concrete target
    restored = ckpt.restore(target)
    assert type(restored) is KeyedState
    assert restored.keys.dtype == state.keys.dtype and restored.keys.shape == (3,)
    assert restored.key.dtype == state.key.dtype
    assert jax.random.key_impl(restored.key) == jax.random.key_impl(state.key)
    np.testing.assert_array_equal(
      jax.random.key_data(restored.keys), jax.random.key_data(state.keys)
    )
    np.testing.assert_array_equal(jax.random.key_data(restored.key), jax.random.key_data(state.key))
    np.testing.assert_array_equal(
      jax.random.uniform(restored.keys[1], (4,)), jax.random.uniform(state.keys[1], (4,))
    )
    np.testing.assert_array_equal(restored.params["w"], state.params["w"])
  ckpt.close()


def test_latest_step_and_max_to_keep(tmp_path):
  ckpt = checkpointing.Checkpointer(tmp_path / "c", max_to_keep=2)
  assert ckpt.latest_step() is None
  assert ckpt.all_steps() == []
  for step in (1, 2, 3, 4):
    assert ckpt.save(step, _trained_state(seed=step))
    assert ckpt.latest_step() == step
  assert ckpt.all_steps() == [3, 4]
  assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["3", "4"]
  _assert_bit_equal(ckpt.restore(_abstract(), step=3), _trained_state(seed=3))
  _assert_bit_equal(ckpt.restore(_abstract()), _trained_state(seed=4))
  with pytest.raises(FileNotFoundError, match=r"step 1 .*available steps: \[3, 4\]"):
    ckpt.restore(_abstract(), step=1)
  ckpt.close()


def test_metadata_round_trip(tmp_path):
  config = ml_collections.ConfigDict(
    {"meta": {"inner_steps": 5, "rho": 0.1, "method": "maml"}, "hidden": (1280, 1024)}
  )
  with checkpointing.Checkpointer(tmp_path) as ckpt:
    ckpt.save(1, _trained_state(), metadata=config.to_dict())
    ckpt.save(2, _trained_state(), metadata={"note": "second"})
    ckpt.save(3, _trained_state())
    assert ckpt.restore_metadata(step=1) == {
      "meta": {"inner_steps": 5, "rho": 0.1, "method": "maml"},
      "hidden": [1280, 1024],
    }
    assert ml_collections.ConfigDict(ckpt.restore_metadata(1)).meta.inner_steps == 5
    assert ckpt.restore_metadata(2) == {"note": "second"}
    assert ckpt.restore_metadata() == {}  # latest step, saved without metadata
    with pytest.raises(ValueError, match="`metadata` must be JSON-serialisable"):
      ckpt.save(4, _trained_state(), metadata={"array": np.ones(2)})
    with pytest.raises(ValueError, match="`metadata` must be a mapping"):
      ckpt.save(4, _trained_state(), metadata=[1, 2])
    assert ckpt.latest_step() == 3


def test_shape_mismatch_names_directory_leaf_paths_and_both_shapes(tmp_path):
  directory = tmp_path / "pnet"
  with checkpointing.Checkpointer(directory) as ckpt:
    ckpt.save(7, _trained_state(hidden=4))
    with pytest.raises(ValueError) as excinfo:
      ckpt.restore(_abstract(hidden=5))
  message = str(excinfo.value)
  assert str(directory) in message
  assert "step 7" in message
  assert "params/dense/w: saved shape (3, 4), expected shape (3, 5)" in message
  assert "params/dense/b: saved shape (4,), expected shape (5,)" in message
  assert "opt_state/0/mu/dense/w: saved shape (3, 4), expected shape (3, 5)" in message
  assert "step:" not in message and "rng:" not in message  # Matching leaves are not listed.


def test_structure_and_dtype_mismatch_errors(tmp_path):
  with checkpointing.Checkpointer(tmp_path) as ckpt:
    ckpt.save(1, _trained_state())
    abstract = _abstract()
    params = {"dense": {"w": abstract.params["dense"]["w"]}, "extra": abstract.params["dense"]["b"]}
    with pytest.raises(ValueError) as excinfo:
      ckpt.restore(abstract._replace(params=params))
    message = str(excinfo.value)
    assert str(tmp_path) in message
    assert "params/extra: expected by the target but missing from the checkpoint" in message
    assert "params/dense/b: in the checkpoint but missing from the target" in message
    assert "params/dense/w" not in message

    # A target with a different container (no optimiser state) is rejected too.
    with pytest.raises(ValueError, match="opt_state/0/count: in the checkpoint but missing"):
      ckpt.restore({"params": abstract.params, "step": abstract.step, "rng": abstract.rng})

    wrong_dtype = abstract._replace(step=jax.ShapeDtypeStruct((), jnp.float32))
    with pytest.raises(ValueError, match="step: saved dtype int32, expected dtype float32"):
      ckpt.restore(wrong_dtype)


def test_half_written_temporary_checkpoint_is_ignored(tmp_path):
  directory = tmp_path / "ckpt"
  with checkpointing.Checkpointer(directory) as ckpt:
    for step in range(1, 6):
      ckpt.save(step, _trained_state(seed=step))
  # What a run killed in mid-save leaves behind, in the names this Orbax uses
  # (`<step>.orbax-checkpoint-tmp`) and older ones used (`...-tmp-<timestamp>`):
  # a copy of a real checkpoint with its array manifest missing.
  for name in ("6.orbax-checkpoint-tmp", "7.orbax-checkpoint-tmp-1718000000"):
    shutil.copytree(directory / "5", directory / name)
    manifests = list((directory / name / "state").rglob("manifest.ocdbt"))
    assert manifests
    for manifest in manifests:
      manifest.unlink()
  with checkpointing.Checkpointer(directory) as ckpt:
    assert ckpt.latest_step() == 5
    assert ckpt.all_steps() == [1, 2, 3, 4, 5]
    _assert_bit_equal(ckpt.restore(_abstract()), _trained_state(seed=5))
    with pytest.raises(FileNotFoundError, match="step 6"):
      ckpt.restore(_abstract(), step=6)
    # Resuming and saving the interrupted step again replaces the leftover.
    assert ckpt.save(6, _trained_state(seed=6))
    assert ckpt.latest_step() == 6
    _assert_bit_equal(ckpt.restore(_abstract()), _trained_state(seed=6))
  assert not (directory / "6.orbax-checkpoint-tmp").exists()


def test_resume_with_save_interval_returns_latest_saved_step(tmp_path):
  with checkpointing.Checkpointer(tmp_path, save_interval_steps=2) as ckpt:
    saved = [ckpt.save(step, _trained_state(seed=step)) for step in range(1, 6)]
  # The first save of an empty directory is always taken, then multiples of 2.
  assert saved == [True, True, False, True, False]
  with checkpointing.Checkpointer(tmp_path, save_interval_steps=2) as ckpt:
    assert ckpt.all_steps() == [1, 2, 4]
    assert ckpt.latest_step() == 4
    _assert_bit_equal(ckpt.restore(_abstract()), _trained_state(seed=4))
    assert not ckpt.save(3, _trained_state(seed=3))  # Not after latest_step().
    assert ckpt.save(5, _trained_state(seed=5), force=True)  # The final step of a run.
    assert ckpt.latest_step() == 5
    _assert_bit_equal(ckpt.restore(_abstract()), _trained_state(seed=5))
    with pytest.raises(ValueError, match="step 5 already exists"):
      ckpt.save(5, _trained_state(), force=True)


def test_missing_directory_and_empty_directory_errors(tmp_path):
  missing = tmp_path / "does" / "not" / "exist"
  ckpt = checkpointing.Checkpointer(missing)
  assert ckpt.latest_step() is None
  with pytest.raises(FileNotFoundError, match="does not exist") as excinfo:
    ckpt.restore(_abstract())
  assert str(missing) in str(excinfo.value)
  with pytest.raises(FileNotFoundError, match="No finalised checkpoint"):
    ckpt.restore_metadata()
  assert not missing.exists()  # Reading never creates the directory.
  ckpt.close()

  (tmp_path / "empty").mkdir()
  with checkpointing.Checkpointer(tmp_path / "empty") as ckpt:
    with pytest.raises(FileNotFoundError, match="No finalised checkpoint") as excinfo:
      ckpt.restore(_abstract())
    assert "does not exist" not in str(excinfo.value)


def test_invalid_arguments_raise_named_value_errors(tmp_path):
  with pytest.raises(ValueError, match="`max_to_keep` must be None or an integer >= 1, got 0"):
    checkpointing.Checkpointer(tmp_path, max_to_keep=0)
  with pytest.raises(ValueError, match="`save_interval_steps` must be an integer >= 1, got 0"):
    checkpointing.Checkpointer(tmp_path, save_interval_steps=0)
  (tmp_path / "file").write_text("not a directory")
  with pytest.raises(ValueError, match="`directory` must be a directory"):
    checkpointing.Checkpointer(tmp_path / "file")
  with checkpointing.Checkpointer(tmp_path / "c") as ckpt:
    with pytest.raises(ValueError, match="`step` must be a non-negative integer, got -1"):
      ckpt.save(-1, _trained_state())
    with pytest.raises(ValueError, match="`step` must be a non-negative integer, got True"):
      ckpt.save(True, _trained_state())
    with pytest.raises(ValueError, match="`step` must be a non-negative integer, got 1.5"):
      ckpt.save(1.5, _trained_state())
    with pytest.raises(ValueError, match="`state` leaf 'name' must be an array or a number"):
      ckpt.save(1, {"name": "pnet", "w": jnp.ones(2)})
    with pytest.raises(ValueError, match="`state` must be a pytree with at least one array leaf"):
      ckpt.save(1, {})
    assert ckpt.save(np.int64(3), {"w": jnp.ones(2), "n": 4})  # NumPy step, Python number leaf.
    restored = ckpt.restore({"w": jax.ShapeDtypeStruct((2,), jnp.float32), "n": 0})
    assert int(restored["n"]) == 4 and isinstance(restored["n"], jax.Array)
    assert ckpt.all_steps() == [3]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize(
  "damage",
  ["data_deleted", "data_truncated", "array_metadata_truncated", "metadata_deleted", "empty"],
)
def test_a_damaged_step_raises_damaged_checkpoint_error(tmp_path, damage):
  directory = tmp_path / "ckpt"
  with checkpointing.Checkpointer(directory) as ckpt:
    ckpt.save(1, _trained_state(seed=1), metadata={"note": "one"})
    ckpt.save(2, _trained_state(seed=2), metadata={"note": "two"})
  step = directory / "2"
  data = sorted((step / "state" / "d").iterdir())[0]
  if damage == "data_deleted":
    data.unlink()
  elif damage == "data_truncated":
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
  elif damage == "array_metadata_truncated":
    meta = step / "state" / "_METADATA"
    meta.write_text(meta.read_text()[:100])
  elif damage == "metadata_deleted":
    (step / "metadata" / "metadata").unlink()
  else:
    shutil.rmtree(step)
    step.mkdir()
  with checkpointing.Checkpointer(directory) as ckpt:
    assert ckpt.all_steps() == [1, 2]  # Still listed: finalised, but unreadable.
    calls = [lambda: ckpt.verify(2), lambda: ckpt.verify()]
    if damage == "metadata_deleted":
      calls.append(lambda: ckpt.restore_metadata(2))
      _assert_bit_equal(ckpt.restore(_abstract(), 2), _trained_state(seed=2))
    else:
      calls.append(lambda: ckpt.restore(_abstract(), 2))
    for call in calls:
      with pytest.raises(checkpointing.DamagedCheckpointError, match="step 2 in .* is damaged"):
        call()
    # The older step is intact.
    ckpt.verify(1)
    _assert_bit_equal(ckpt.restore(_abstract(), 1), _trained_state(seed=1))
    assert ckpt.restore_metadata(1) == {"note": "one"}
    # A target that does not fit an intact step is a mismatch, not damage.
    with pytest.raises(ValueError, match="does not match") as err:
      ckpt.restore(_abstract(hidden=5), 1)
    assert not isinstance(err.value, checkpointing.DamagedCheckpointError)
