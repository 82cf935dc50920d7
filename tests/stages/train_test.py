"""Tests for mpnet_jax.stages.train: the generic `fit` loop, resume, and the stages' input errors.

End-to-end meta-training runs (which also go through `fit`) are in
`meta_training_test.py`; the config-to-objects pieces are in `problems_test.py`.
"""

import json
import os
import re
import shutil

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mpnet_jax.core import models
from mpnet_jax.experiment import builders, layout
from mpnet_jax.stages import train


def _regression_setup(seed=0):
  pnet = models.PNet(out_dim=2, hidden=(16,), num_dropout_layers=1, dropout_rate=0.1)
  tx = optax.adam(5e-2)
  params = pnet.init(jax.random.PRNGKey(seed), jnp.zeros((1, 5)))["params"]
  state = builders.TrainState(
    params,
    tx.init(params),
    jnp.zeros((), jnp.int32),
    jnp.zeros((), jnp.int32),
    jax.random.PRNGKey(1),
  )
  rng = np.random.default_rng(seed)
  x = rng.normal(size=(64, 5)).astype(np.float32)
  y = (x[:, :2] * 2.0 - x[:, 2:4]).astype(np.float32)
  step, eval_loss = train.make_pnet_step(pnet, tx)
  val = (jnp.asarray(x[:16]), jnp.asarray(y[:16]))
  return state, step, (x, y), jax.jit(lambda p: eval_loss(p, val))


def _recorded(batches, calls, on_call=None):
  """`batches`, recording each epoch it is asked for (the epochs a `fit` call trains)."""

  def recorded(epoch):
    calls.append(epoch)
    if on_call is not None:
      on_call(epoch)
    return batches(epoch)

  return recorded


def _snapshot(folder):
  """`{relative path: (size, mtime_ns, bytes)}` of every file under `folder`."""
  files = sorted(p for p in folder.rglob("*") if p.is_file())
  assert files, folder
  return {
    str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns, p.read_bytes())
    for p in files
  }


def test_fit_learns_and_resume_equals_uninterrupted(tmp_path):
  state, step, data, eval_fn = _regression_setup()
  batches = train.shuffled_batches(data, 16, 3)
  kw = dict(stage="toy", progress=False)
  calls = {"full": [], "first": [], "resumed": []}
  full = train.fit(
    step,
    _recorded(batches, calls["full"]),
    eval_fn,
    workdir=str(tmp_path / "a"),
    state=state,
    num_epochs=6,
    **kw,
  )
  # Interrupted: 3 epochs, then a new process-like call continues to 6.
  train.fit(
    step,
    _recorded(batches, calls["first"]),
    eval_fn,
    workdir=str(tmp_path / "b"),
    state=state,
    num_epochs=3,
    **kw,
  )
  ckpt_dir = tmp_path / "b" / "checkpoints" / "toy"
  finished, first_log = _snapshot(ckpt_dir / "3"), layout.read_log(str(tmp_path / "b"), "toy")
  intact = []  # Step 3 while epoch 5 is asked for (saving step 5 later drops it: two are kept).
  check = lambda epoch: intact.append(_snapshot(ckpt_dir / "3") == finished) if epoch == 4 else None
  resumed = train.fit(
    step,
    _recorded(batches, calls["resumed"], check),
    eval_fn,
    workdir=str(tmp_path / "b"),
    state=state,
    num_epochs=6,
    **kw,
  )
  # It resumed at epoch 3 (a restart from scratch would train epochs 0-5 again) ...
  assert calls == {"full": [0, 1, 2, 3, 4, 5], "first": [0, 1, 2], "resumed": [3, 4, 5]}
  saved = layout.checkpointer(str(tmp_path / "b"), "toy").restore_metadata(6)
  assert saved["start_epoch"] == 3 and saved["epoch"] == 6
  assert intact == [True]  # ... without rewriting the finished step 3 ...
  # ... or the log lines of the epochs it had (their timings included).
  log = layout.read_log(str(tmp_path / "b"), "toy")
  assert log[:4] == first_log
  assert int(resumed.step) == int(full.step) == 6 * 4
  for a, b in zip(
    jax.tree_util.tree_leaves(full.params), jax.tree_util.tree_leaves(resumed.params), strict=True
  ):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert [r["epoch"] for r in log] == list(range(7))
  assert log[-1]["val_loss"] < 0.5 * log[0]["val_loss"]
  assert os.path.exists(tmp_path / "b" / "plots" / "toy_curve.png")


def test_fit_writes_plain_progress_lines_to_a_log(tmp_path, capsys):
  # The test's stderr is not a terminal (as a log): plain lines, no carriage returns.
  state, step, data, eval_fn = _regression_setup()
  batches = train.shuffled_batches(data, 16, 3)
  wd = str(tmp_path)
  train.fit(step, batches, eval_fn, stage="toy", workdir=wd, state=state, num_epochs=2)
  err = capsys.readouterr().err
  assert "\r" not in err
  lines = [line for line in err.splitlines() if line.startswith("toy: ")]
  last = layout.read_log(wd, "toy")[-1]
  losses = f"train_loss={last['train_loss']:.4g}, val_loss={last['val_loss']:.4g}"
  assert re.fullmatch(rf"toy: 2/2 epoch \(100%\) \d+\.\d s {re.escape(losses)}", lines[-1])
  # Before it, at most the timed line of the first epoch (when it took over 10 s).
  assert all(re.match(r"toy: 1/2 epoch \(50%\) ", line) for line in lines[:-1]), err
  assert len(lines) <= 2, err


def test_fit_skips_and_counts_non_finite_steps_and_stops_when_all_are(tmp_path):
  state, step, (x, y), eval_fn = _regression_setup()
  bad_x = x.copy()
  bad_x[:16] = np.nan  # The first of the four batches of 16 is poisoned.
  batches = lambda epoch: jax.tree_util.tree_map(
    lambda a: jnp.asarray(a).reshape(4, 16, *a.shape[1:]), (bad_x, y)
  )
  out = train.fit(
    step,
    batches,
    eval_fn,
    stage="nan",
    workdir=str(tmp_path / "a"),
    state=state,
    num_epochs=2,
    progress=False,
  )
  log = layout.read_log(str(tmp_path / "a"), "nan")
  assert [r.get("skipped_steps") for r in log[1:]] == [1, 1]
  assert np.isfinite(log[-1]["train_loss"]) and log[-1]["val_loss"] < log[0]["val_loss"]
  assert all(bool(jnp.all(jnp.isfinite(p))) for p in jax.tree_util.tree_leaves(out.params))
  # Every step non-finite: a clear error, and nothing saved for the epoch.
  all_bad = lambda epoch: jax.tree_util.tree_map(
    lambda a: jnp.full((4, 16, *a.shape[1:]), jnp.nan), (x, y)
  )
  with pytest.raises(FloatingPointError, match="every one of the 4 steps of epoch 1"):
    train.fit(
      step,
      all_bad,
      eval_fn,
      stage="nan",
      workdir=str(tmp_path / "b"),
      state=state,
      num_epochs=2,
      progress=False,
    )
  assert layout.latest_step(str(tmp_path / "b"), "nan") is None


def test_fit_ignores_half_written_checkpoint_and_stale_log(tmp_path):
  state, step, data, eval_fn = _regression_setup()
  batches = train.shuffled_batches(data, 16, 3)
  kw = dict(stage="toy", progress=False, workdir=str(tmp_path))
  train.fit(step, batches, eval_fn, state=state, num_epochs=2, **kw)
  ckpt_dir = tmp_path / "checkpoints" / "toy"
  logged = layout.read_log(str(tmp_path), "toy")
  # A run killed while writing epoch 3: a temporary folder and a logged line.
  (ckpt_dir / "3.orbax-checkpoint-tmp").mkdir()
  (ckpt_dir / "3.orbax-checkpoint-tmp" / "junk").write_text("partial")
  with open(tmp_path / "logs" / "toy.jsonl", "a") as f:
    f.write(json.dumps({"epoch": 3, "train_loss": 123.0}) + "\n")
  finished = _snapshot(ckpt_dir / "2")
  calls = []
  out = train.fit(step, _recorded(batches, calls), eval_fn, state=state, num_epochs=3, **kw)
  assert int(out.epoch) == 3
  # It resumed from step 2 (not from scratch, and not from the half-written step 3):
  # it trained epoch 3 only, and left step 2 as it was.
  assert calls == [2]
  saved = layout.checkpointer(str(tmp_path), "toy").restore_metadata(3)
  assert saved["start_epoch"] == 2 and saved["epoch"] == 3
  assert _snapshot(ckpt_dir / "2") == finished
  assert layout.latest_step(str(tmp_path), "toy") == 3
  log = layout.read_log(str(tmp_path), "toy")
  assert [r["epoch"] for r in log] == [0, 1, 2, 3]
  assert log[:3] == logged  # The lines of the finished epochs are kept as written.
  assert all(r.get("train_loss") != 123.0 for r in log)
  assert log[3]["step"] == 3 * 4 and np.isfinite(log[3]["train_loss"])


def test_restore_into_other_shape_names_the_leaf(tmp_path):
  state, step, data, eval_fn = _regression_setup()
  train.fit(
    step,
    train.shuffled_batches(data, 16, 0),
    None,
    stage="pnet",
    workdir=str(tmp_path),
    state=state,
    num_epochs=1,
    progress=False,
  )
  other = models.PNet(out_dim=2, hidden=(9,), num_dropout_layers=1)
  params = other.init(jax.random.PRNGKey(0), jnp.zeros((1, 5)))["params"]
  tx = optax.adam(1e-2)
  target = builders.TrainState(
    params,
    tx.init(params),
    jnp.zeros((), jnp.int32),
    jnp.zeros((), jnp.int32),
    jax.random.PRNGKey(1),
  )
  with pytest.raises(ValueError, match="dense_0"):
    layout.restore_params(str(tmp_path), "pnet", target)
  with pytest.raises(FileNotFoundError, match="pretrain_enet"):
    layout.restore_params(str(tmp_path), "enet", target)


def test_stage_errors_name_missing_inputs(tmp_path):
  from experiments.configs import simple2d

  cfg = simple2d.get_config("tiny")
  with pytest.raises(FileNotFoundError, match="generate"):
    train.pretrain_pnet(cfg, str(tmp_path))
  with pytest.raises(FileNotFoundError, match="pretrain_enet"):
    layout.load_encodings(str(tmp_path), np.array([0]))


def _damage_step(folder, how):
  """Damages a finalised Orbax step folder: a data file deleted or truncated, or no files."""
  data_files = sorted((folder / "state" / "d").iterdir())
  assert data_files
  if how == "file_deleted":
    data_files[0].unlink()
  elif how == "file_truncated":
    with open(data_files[0], "r+b") as f:
      f.truncate(data_files[0].stat().st_size // 2)
  else:
    shutil.rmtree(folder)
    folder.mkdir()


def _assert_equal_trees(a, b):
  leaves_a, leaves_b = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
  assert len(leaves_a) == len(leaves_b)
  for x, y in zip(leaves_a, leaves_b, strict=True):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture(scope="module")
def toy_runs(tmp_path_factory):
  """An undisturbed 5-epoch toy run, and a 3-epoch one (steps 2 and 3 kept) to damage."""
  state, step, data, eval_fn = _regression_setup()
  batches = train.shuffled_batches(data, 16, 3)
  kw = dict(stage="toy", progress=False)
  root = tmp_path_factory.mktemp("toy_runs")
  full = train.fit(
    step, batches, eval_fn, workdir=str(root / "full"), state=state, num_epochs=5, **kw
  )
  train.fit(step, batches, eval_fn, workdir=str(root / "three"), state=state, num_epochs=3, **kw)
  epoch2 = layout.checkpointer(str(root / "three"), "toy").restore(state, 2)
  return (state, step, batches, eval_fn), full, epoch2, root / "three"


# A failed TensorStore read leaves a callback that fires after Orbax's event loop closed.
_ORBAX_LOOP_NOISE = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")


@_ORBAX_LOOP_NOISE
@pytest.mark.parametrize("how", ["file_deleted", "file_truncated", "empty_folder"])
def test_a_damaged_latest_step_falls_back_to_the_older_one(toy_runs, tmp_path, how):
  (state, step, batches, eval_fn), full, epoch2, three = toy_runs
  wd = tmp_path / "wd"
  shutil.copytree(three, wd)
  ckpt_dir = wd / "checkpoints" / "toy"
  assert sorted(p.name for p in ckpt_dir.iterdir()) == ["2", "3"]
  _damage_step(ckpt_dir / "3", how)
  # Also left by a run killed later: a half-written step 4 and a torn log line.
  (ckpt_dir / "4.orbax-checkpoint-tmp").mkdir()
  with open(wd / "logs" / "toy.jsonl", "a") as f:
    f.write('{"epoch": 4, "step": 16, "train_lo')
  # The damaged step does not count as finished, and consumers fall back to step 2.
  assert layout.latest_step(str(wd), "toy") == 2
  assert not layout.finished(str(wd), "toy", 3)
  _assert_equal_trees(layout.restore(str(wd), "toy", state), epoch2)
  assert (ckpt_dir / "3").is_dir()  # Reading leaves the folder as it is.
  # Resuming restores step 2 and sets step 3 aside.
  ckpt, resumed, start_epoch = layout.resume(str(wd), "toy", state)
  ckpt.close()
  assert start_epoch == 2 and int(resumed.step) == 2 * 4
  _assert_equal_trees(resumed, epoch2)
  assert sorted(p.name for p in ckpt_dir.iterdir()) == ["2", "3.damaged", "4.orbax-checkpoint-tmp"]
  # Training goes on from step 2 to the undisturbed run's final state and metrics.
  out = train.fit(
    step, batches, eval_fn, stage="toy", workdir=str(wd), state=state, num_epochs=5, progress=False
  )
  _assert_equal_trees(out, full)
  log = layout.read_log(str(wd), "toy")
  assert [r["epoch"] for r in log] == list(range(6))
  reference = layout.read_log(str(three.parent / "full"), "toy")
  strip = lambda rows: [{k: v for k, v in r.items() if k != "seconds"} for r in rows]
  assert strip(log) == strip(reference)
  assert layout.latest_step(str(wd), "toy") == 5


@_ORBAX_LOOP_NOISE
def test_no_intact_step_is_a_clear_error_naming_the_folder(toy_runs, tmp_path):
  from mpnet_jax.runtime import checkpointing

  (state, *_), _, _, three = toy_runs
  wd = tmp_path / "wd"
  shutil.copytree(three, wd)
  ckpt_dir = wd / "checkpoints" / "toy"
  _damage_step(ckpt_dir / "3", "empty_folder")
  _damage_step(ckpt_dir / "2", "file_truncated")
  match = rf"(?s)No intact checkpoint of stage 'toy' in '{ckpt_dir}'.*\[2, 3\].*Delete"
  for call in (
    lambda: layout.resume(str(wd), "toy", state),
    lambda: layout.restore(str(wd), "toy", state),
    lambda: layout.latest_step(str(wd), "toy"),
  ):
    with pytest.raises(checkpointing.DamagedCheckpointError, match=match):
      call()
  assert sorted(p.name for p in ckpt_dir.iterdir()) == ["2", "3"]  # Nothing set aside.


def test_resume_refuses_a_changed_config_unless_allowed(tmp_path):
  state, step, data, eval_fn = _regression_setup()
  batches = train.shuffled_batches(data, 16, 3)
  config = {"seed": 0, "pnet": {"learning_rate": 0.05, "epochs": 2, "hidden": (16,)}}
  config["eval"] = {"num_points_l2": 48}
  run = lambda cfg, epochs, **kw: train.fit(
    step,
    batches,
    eval_fn,
    stage="toy",
    workdir=str(tmp_path),
    state=state,
    num_epochs=epochs,
    metadata={"config": cfg, "stage": "toy"},
    progress=False,
    **kw,
  )
  run(config, 2)
  changed = {
    "seed": 1,
    "pnet": {"learning_rate": 0.01, "epochs": 4, "hidden": [16]},  # A list equals a tuple.
    "eval": {"num_points_l2": 96},
    "extra": True,
  }
  with pytest.raises(ValueError) as err:
    run(changed, 4)
  message = str(err.value)
  assert "Stage 'toy' resumes from epoch 2" in message and "3 field(s) differ" in message
  for line in ("extra: '<absent>' -> True", "pnet.learning_rate: 0.05 -> 0.01", "seed: 0 -> 1"):
    assert f"\n  {line}" in message, line
  assert "epochs" not in message and "hidden" not in message and "eval" not in message
  assert "--allow_config_change" in message
  assert layout.latest_step(str(tmp_path), "toy") == 2  # Nothing was trained.
  # Allowed explicitly, or by the launcher's context: training goes on with the new config.
  out = run(changed, 3, allow_config_change=True)
  assert int(out.epoch) == 3
  saved = layout.checkpointer(str(tmp_path), "toy").restore_metadata(3)
  assert saved["config"]["seed"] == 1 and saved["start_epoch"] == 2
  changed["seed"] = 2
  with pytest.raises(ValueError, match="seed: 1 -> 2"):
    run(changed, 4)
  with train.config_changes_allowed():
    assert int(run(changed, 4).epoch) == 4
  # A finished stage is compared too: refused, naming the fields, unless allowed (it is
  # then kept as trained).
  with pytest.raises(ValueError, match=r"(?s)Stage 'toy' is finished .*\n  seed: 2 -> 0"):
    run(config, 4)
  assert int(run(config, 4, allow_config_change=True).epoch) == 4
  # Fields that never change a stage's results may differ without the flag.
  changed["eval"]["num_points_l2"] = 7
  changed["pnet"]["checkpoint_every"] = 3
  assert int(run(changed, 5).epoch) == 5


def test_a_mixture_pnet_keeps_both_modes_that_mse_averages():
  # The same input goes to (+1, 0) or (-1, 0) at random, as a detour may go either way
  # around an obstacle. The seed's MSE PNet learns their mean (0, 0), a point of neither
  # path; a 2-mode mixture PNet (`pnet.mixture_components`) learns both, and the
  # planner's keyed calls return each about half the time.
  from experiments.configs import simple2d

  def trained(components):
    config = simple2d.get_config("tiny")
    config.pnet.update(
      hidden=(32, 32), num_dropout_layers=0, optimizer="adam", learning_rate=1e-2,
      mixture_components=components, mixture_sigma=0.1,
    )  # fmt: skip
    rng = np.random.default_rng(0)
    width = config.enet.latent + 2 * config.dim
    x = jnp.asarray(np.tile(rng.normal(size=(1, width)), (256, 1)), jnp.float32)
    y = jnp.asarray(np.stack([rng.choice([-1.0, 1.0], 256), np.zeros(256)], -1), jnp.float32)
    pnet = builders.build_pnet(config)
    tx = builders.make_optimizer(config.pnet)
    state = builders.init_state(pnet, (x[:1],), tx, jax.random.PRNGKey(0))
    step, _ = train.make_pnet_step(pnet, tx, mixture=builders.pnet_mixture(config))
    step = jax.jit(step)
    for _ in range(300):
      state, _ = step(state, (x, y))
    return builders.pnet_apply_fn(config), state.params, x

  apply_fn, params, x = trained(0)
  np.testing.assert_allclose(apply_fn(params, x[:1])[0], [0.0, 0.0], atol=0.1)
  apply_fn, params, x = trained(2)
  keys = jax.random.split(jax.random.PRNGKey(1), 400)
  drawn = np.asarray(jax.vmap(lambda k: apply_fn(params, x[:1], k)[0])(keys))
  np.testing.assert_allclose(np.abs(drawn[:, 0]), 1.0, atol=0.1)  # Always on a mode.
  assert 0.35 < np.mean(drawn[:, 0] > 0) < 0.65  # Both modes, about half each.
  chex.assert_shape(apply_fn(params, x), x.shape[:1] + (2,))  # Deterministic: [B, D].
  # Rollouts roll a mixture PNet out through `apply_fn` (its likeliest mode), not through
  # the plain MLP's `rollout_mlp`.
  config = simple2d.get_config("tiny")
  assert builders.rollout_spec(config).layers is not None
  config.pnet.mixture_components = 2
  assert builders.rollout_spec(config).layers is None
  with pytest.raises(ValueError, match="mixture_components"):
    config.pnet.mixture_components = -1
    builders.build_pnet(config)
