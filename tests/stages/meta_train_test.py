"""End-to-end tests of meta-training (`meta_training.meta_train`, `train.pretrain_cnet`).

(Finite-difference checks of the meta-gradient with RNet / CNet and the
smaller pieces are in `problems_test.py`.)

* End-to-end runs on the tiny config, further shrunk: every method and every
  collision variant lowers the validation `L_meta` of the starting PNet.
* Resume after a run that was stopped (and left a stale log line).
* The non-finite guard: a NaN batch is skipped and counted, in the pure step
  and in the training loop.
* The launcher on two forced devices against one, in float64.
* `evaluate` taking PNet's rows from `adapt_eval`'s results only when they are
  this config's and PNet's.

A module fixture builds one tiny workdir (dataset, ENet, PNet). The session's
JAX persistent compilation cache (conftest.py) lets runs that compile the same
computation (resume, the guard's loop run) compile it once.
"""

import json
import os
import pathlib
import shutil
import subprocess
import sys
import textwrap

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from experiments.configs import simple2d
from mpnet_jax import data
from mpnet_jax.core import adaptation, meta
from mpnet_jax.experiment import builders, layout, tasks, variants
from mpnet_jax.runtime import seeds
from mpnet_jax.stages import evaluate, meta_train, train
from tests.shared_data import MPNET_SIMPLE2D

# One worker builds this module's trained workdir once (`make test` runs `--dist loadgroup`).
pytestmark = pytest.mark.xdist_group("meta_train")

# Shrunk meta-training: 3 epochs x 8 meta-steps of 4 environments x 10 paths.
META = dict(epochs=3, steps_per_epoch=8, tasks_per_step=4, paths_per_task=10)
S = META["steps_per_epoch"]


def _config(**meta_fields):
  cfg = simple2d.get_config("tiny")
  cfg.data.num_workers = 1
  # MPNet's layouts: the thresholds below were set on MPNet's environments.
  cfg.data.mpnet_layouts = MPNET_SIMPLE2D
  cfg.meta.update(dict(META, **meta_fields))
  return cfg


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
  # Every compilation of this module is cached, not only those over the default second.
  previous = jax.config.jax_persistent_cache_min_compile_time_secs
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  wd = str(tmp_path_factory.mktemp("meta"))
  cfg = _config()
  data.generate_dataset(cfg, os.path.join(wd, "dataset"), progress=False)
  train.pretrain_enet(cfg, wd)
  train.pretrain_pnet(cfg, wd)
  yield wd
  jax.config.update("jax_persistent_cache_min_compile_time_secs", previous)


def _linked_workdir(src: str, dst: str, *, copy_dataset: bool = False) -> str:
  """A workdir sharing `src`'s dataset and pre-trained checkpoints."""
  os.makedirs(os.path.join(dst, "checkpoints"))
  if copy_dataset:
    shutil.copytree(os.path.join(src, "dataset"), os.path.join(dst, "dataset"))
  else:
    os.symlink(os.path.join(src, "dataset"), os.path.join(dst, "dataset"))
  for stage in ("enet", "pnet", "cnet"):
    path = os.path.join(src, "checkpoints", stage)
    if os.path.exists(path):
      os.symlink(path, os.path.join(dst, "checkpoints", stage))
  return dst


@pytest.fixture(scope="module")
def run(workdir):
  """`run(key, **meta_fields)`: meta-trains once per key in the shared workdir."""
  runs = {}

  def run_once(key, **meta_fields):
    if key not in runs:
      cfg = _config(**meta_fields)
      state = meta_train.meta_train(cfg, workdir, progress=False)
      stage = variants.MetaVariant.of(cfg).stage_name
      runs[key] = (cfg, state, layout.read_log(workdir, stage))
    return runs[key]

  return run_once


# ---------------------------------------------------------------------------
# CNet pre-training.
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cnet_workdir(workdir):
  cfg = _config()
  cfg.cnet.epochs = 20
  train.pretrain_cnet(cfg, workdir)
  return workdir


def test_pretrain_cnet_learns_the_analytic_cost(cnet_workdir):
  cfg = _config()
  log = layout.read_log(cnet_workdir, "cnet")
  assert [r["epoch"] for r in log] == list(range(21))
  ds = layout.workdir_dataset(cfg, cnet_workdir)
  kw = dict(lines_per_env=cfg.cnet.lines_per_env, points_per_line=cfg.cnet.points_per_line)
  # A constant predictor's MSE is the variance of the targets.
  ids = tasks.cnet_env_ids(cfg, ds)
  envs = [data.spec_environment(ds.config, int(i)) for i in ids]
  clouds = np.stack([data.generation.environment_cloud(ds.config, int(i)) for i in ids])
  *_, train_targets = tasks.cnet_samples(envs, clouds, seed=cfg.seed, **kw)
  assert log[-1]["train_loss"] < 0.6 * float(np.var(train_targets))
  # Validation is on the unseen environments, which CNet never saw.
  rows = np.flatnonzero(np.isin(ds.env_ids, ds.unseen_envs))
  envs = [data.spec_environment(ds.config, int(ds.env_ids[r])) for r in rows]
  seed = seeds.sample_seed(cfg.seed, "cnet_val")
  assert seed == cfg.seed + 1  # The value used before the seed streams had names.
  *_, val_targets = tasks.cnet_samples(envs, ds.clouds[rows], seed=seed, **kw)
  assert log[-1]["val_loss"] < 0.1 * log[0]["val_loss"]
  assert log[-1]["val_loss"] < float(np.var(val_targets))
  assert os.path.exists(os.path.join(cnet_workdir, "plots", "cnet_curve.png"))


# ---------------------------------------------------------------------------
# End-to-end meta-training.
# ---------------------------------------------------------------------------

CASES = {
  "fomaml": dict(method="fomaml"),
  "maml_msl": dict(method="maml", msl=True),
  # Reptile at step 1 (our option; the seed's step is beta = 1e-4, a 1e4 times smaller move).
  "reptile_rnet": dict(method="reptile", collision="rnet", reptile_step_size=1.0),
  "metasgd_cnet": dict(method="metasgd", collision="cnet"),
}


def test_the_cases_are_the_tiny_demos_variants():
  # Every variant `make demo` trains (`--mode=all` on tiny) is trained end to end here.
  demo = {variants.MetaVariant.parse(v) for v in simple2d.get_config("tiny").pipeline.meta_variants}
  assert {variants.MetaVariant.of(_config(**c)) for c in CASES.values()} == demo


def _max_abs_diff(a, b) -> float:
  """The largest absolute difference between two pytrees' leaves (NumPy: no compilation)."""
  diffs = jax.tree_util.tree_map(lambda x, y: np.max(np.abs(np.asarray(x) - np.asarray(y))), a, b)
  return float(max(jax.tree_util.tree_leaves(diffs)))


def _fields(params: builders.MetaParams) -> set[str]:
  return {k for k, v in params._asdict().items() if v is not None}


@pytest.mark.parametrize("key", sorted(CASES))
def test_meta_train_lowers_validation_loss(workdir, run, request, key):
  if CASES[key].get("collision") == "cnet":
    request.getfixturevalue("cnet_workdir")
  cfg, state, log = run(key, **CASES[key])
  stage = variants.MetaVariant.of(cfg).stage_name
  assert [r["epoch"] for r in log] == [0, 1, 2, 3]
  assert [r["step"] for r in log] == [0, S, 2 * S, 3 * S]
  assert log[-1]["skipped"] == 0 and int(state.skipped) == 0
  for r in log:
    assert np.isfinite(r["val_seen_loss"]) and np.isfinite(r["val_unseen_loss"])
  # The starting PNet (adapted with the same protocol) is beaten on the
  # training environments' validation paths.
  assert log[-1]["val_seen_loss"] < 0.95 * log[0]["val_seen_loss"], [
    r["val_seen_loss"] for r in log
  ]
  # Checkpoint, restore and test-time adaptation.
  restored = layout.restore_meta_params(cfg, workdir)
  chex.assert_trees_all_equal(restored, state.params)
  start = meta_train.init_meta_state(cfg, workdir).params
  # `loss` holds the learned collision term (RNet's or CNet's).
  extras = {"metasgd_cnet": {"pnet", "alpha", "loss"}, "reptile_rnet": {"pnet", "loss"}}
  assert set(_fields(restored)) == extras.get(key, {"pnet"})
  for name in _fields(restored):  # Every meta-parameter was learned.
    assert _max_abs_diff(getattr(restored, name), getattr(start, name)) > 0, name
  if cfg.meta.collision == "rnet":  # Zero-initialised output layer, now non-zero.
    assert np.max(np.abs(np.asarray(restored.loss["output"]["kernel"]))) > 0
  problem = builders.make_meta_problem(cfg)
  ds = layout.workdir_dataset(cfg, workdir)
  split = layout.workdir_split(workdir, ds, "val", "unseen", as_numpy=True)
  task = jax.tree_util.tree_map(lambda a: jnp.asarray(a[0]), split.task)
  adapted, before, after = jax.jit(lambda p: builders.adapt_to_task(problem, p, task, steps=2))(
    restored
  )
  chex.assert_trees_all_equal_shapes(adapted, restored.pnet)
  # Against two steps of the method's inner optimiser written out, on its own L_adapt.
  theta, tx, loss_params = problem.split(restored)
  extra = () if loss_params is None else (loss_params,)
  value_and_grad = jax.jit(jax.value_and_grad(lambda p: problem.adapt_loss(p, task, *extra)))

  @jax.jit  # One compilation, not one per operation and leaf shape.
  def apply(grads, opt, p):
    updates, opt = tx.update(grads, opt, p)
    return optax.apply_updates(p, updates), opt

  p, opt, losses = theta, tx.init(theta), []
  for _ in range(2):
    value, grads = value_and_grad(p)
    p, opt = apply(grads, opt, p)
    losses.append(float(value))
  losses.append(float(value_and_grad(p)[0]))
  np.testing.assert_allclose([float(before), float(after)], [losses[0], losses[-1]], rtol=1e-4)
  chex.assert_trees_all_close(adapted, p, rtol=1e-4, atol=1e-6)
  assert float(after) < float(before), (key, losses)  # Adaptation lowers L_adapt.
  for plot in (f"{stage}_curve.png", "meta_val_curves.png"):
    assert os.path.exists(os.path.join(workdir, "plots", plot))


def _snapshot(folder):
  """`{relative path: (size, mtime_ns, bytes)}` of every file under `folder`."""
  files = sorted(p for p in pathlib.Path(folder).rglob("*") if p.is_file())
  assert files, folder
  return {
    str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns, p.read_bytes())
    for p in files
  }


def test_meta_train_resumes_from_last_checkpoint(workdir, run, tmp_path, monkeypatch):
  _, full, _ = run("fomaml", **CASES["fomaml"])
  wd = _linked_workdir(workdir, str(tmp_path / "resume"))
  first = meta_train.meta_train(_config(epochs=2), wd, progress=False)
  assert int(first.epoch) == 2 and int(first.step) == 2 * S
  ckpt_dir = os.path.join(wd, "checkpoints", "meta_fomaml")
  step2, first_log = _snapshot(os.path.join(ckpt_dir, "2")), layout.read_log(wd, "meta_fomaml")
  # A run killed after logging epoch 3 but before its checkpoint left this line.
  with open(os.path.join(wd, "logs", "meta_fomaml.jsonl"), "a") as f:
    f.write(f'{{"epoch": 3, "step": {3 * S}, "val_seen_loss": -1.0}}\n')
  # Count the meta-batches each run samples (one per meta-step it trains).
  sample, sampled = tasks.sample_meta_batch, []

  def counted(*args, **kwargs):
    sampled.append(1)
    return sample(*args, **kwargs)

  monkeypatch.setattr(tasks, "sample_meta_batch", counted)
  resumed = meta_train.meta_train(_config(epochs=3), wd, progress=False)
  # It resumed at epoch 2: one epoch of S meta-steps (not 3 S from scratch) ...
  assert len(sampled) == S
  saved = layout.checkpointer(wd, "meta_fomaml").restore_metadata(3)
  assert saved["start_epoch"] == 2 and saved["epoch"] == 3
  # ... leaving the finished step 2 and the finished epochs' log lines as they were.
  assert _snapshot(os.path.join(ckpt_dir, "2")) == step2
  log = layout.read_log(wd, "meta_fomaml")
  assert log[:3] == first_log
  assert [r["epoch"] for r in log] == [0, 1, 2, 3]
  assert all(r["val_seen_loss"] > 0 for r in log)
  # Batches depend only on (seed, step): resumed == uninterrupted.
  assert int(resumed.step) == int(full.step) == 3 * S
  chex.assert_trees_all_equal(resumed.params, full.params)
  # Nothing left to do at the same number of epochs: no step, no checkpoint written.
  step3 = _snapshot(os.path.join(ckpt_dir, "3"))
  again = meta_train.meta_train(_config(epochs=3), wd, progress=False)
  assert len(sampled) == S
  assert _snapshot(os.path.join(ckpt_dir, "3")) == step3
  assert _snapshot(os.path.join(ckpt_dir, "2")) == step2
  chex.assert_trees_all_equal(again.params, full.params)
  assert layout.read_log(wd, "meta_fomaml") == log


# Run by `python -c` with the forced two devices: the launcher (`experiments.main` with the
# arguments given) in float64, on from the start, with the pre-trained PNet and the
# dataset's arrays cast to it (there is no dtype option). It records the SHA-256 of every
# meta-batch handed to the training loop's step (the host's global batch, before it is
# split over the devices) and prints the list as its last line. Like the launcher, it
# applies the XLA:CPU workaround first.
_LAUNCHER_F64 = textwrap.dedent(
  """
  import hashlib, json, runpy, sys
  import mpnet_jax
  mpnet_jax.apply_cpu_workarounds()
  import jax
  jax.config.update("jax_enable_x64", True)
  import numpy as np
  from mpnet_jax.experiment import layout
  from mpnet_jax.stages import evaluate, meta_train, train

  digests, fit = [], train.fit

  def recording_fit(step_fn, batches, *args, **kwargs):
    def recorded(epoch):
      for batch in batches(epoch):
        h = hashlib.sha256()
        for leaf in jax.tree_util.tree_leaves(batch):
          h.update(np.ascontiguousarray(leaf).tobytes())
        digests.append(h.hexdigest())
        yield batch
    return fit(step_fn, recorded, *args, **kwargs)

  to64 = lambda tree: jax.tree_util.tree_map(
    lambda x: np.asarray(x, np.float64) if np.issubdtype(np.asarray(x).dtype, np.floating) else x,
    tree,
  )
  init, split, run = meta_train.init_meta_state, layout.workdir_split, meta_train.meta_train

  def run64(*args, **kwargs):
    state = run(*args, **kwargs)
    assert all(x.dtype == np.float64 for x in jax.tree_util.tree_leaves(state.params))
    return state

  train.fit = recording_fit
  meta_train.init_meta_state = lambda *a, **k: to64(init(*a, **k))
  layout.workdir_split = lambda *a, **k: to64(split(*a, **k))
  meta_train.meta_train = run64
  sys.argv = ["experiments.main", *sys.argv[1:]]
  try:
    runpy.run_module("experiments.main", run_name="__main__", alter_sys=True)
  except SystemExit as e:
    if e.code:
      raise
  print(json.dumps(digests))
  """
)


def test_launcher_meta_train_on_two_devices_matches_one(workdir, tmp_path):
  # One meta-step through the launcher on two (forced host) devices, against the same
  # run on one of them (`--config.num_devices=1` in the same XLA setup: a process with
  # a single CPU device splits its matmuls over other threads), both in float64 and
  # handed the same meta-batches (digests). The two agree to 1e-9 (measured: 2e-14):
  # what is computed is the same. Both devices given the first device's tasks (a bug
  # tried) change the float64 losses after the step by up to 8e-3. In float32 the two
  # runs differ by rounding, which this objective amplifies (README, "Scale").
  root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  meta = dict(META, epochs=1, steps_per_epoch=1)
  overrides = dict(
    {f"meta.{k}": v for k, v in meta.items()},
    **{"data.mpnet_layouts": MPNET_SIMPLE2D, "data.num_workers": 1},
  )
  # The session's XLA flags (conftest.py) and two forced host devices.
  flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
  env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
  rows, digests = {}, {}
  for num_devices in (1, 2):
    wd = _linked_workdir(workdir, str(tmp_path / str(num_devices)))
    proc = subprocess.run(
      [
        sys.executable,
        "-c",
        _LAUNCHER_F64,
        "--mode=meta_train",
        "--config=experiments/configs/simple2d.py:tiny",
        f"--workdir={wd}",
        f"--config.num_devices={0 if num_devices == 2 else 1}",  # 0: every device.
        *[f"--config.{k}={v}" for k, v in overrides.items()],
      ],
      cwd=root,
      env=env,
      capture_output=True,
      text=True,
      timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    digests[num_devices] = json.loads(proc.stdout.strip().splitlines()[-1])
    rows[num_devices] = layout.read_log(wd, "meta_fomaml")
    assert [r["num_devices"] for r in rows[num_devices]] == [num_devices] * 2
  # The same one meta-batch in both runs.
  assert len(digests[1]) == 1 and digests[2] == digests[1]
  keys = [k for k in rows[1][0] if k.startswith("val_")]
  assert len(keys) == 4
  for one, two in zip(rows[1], rows[2], strict=True):
    np.testing.assert_allclose(
      [two[k] for k in (*keys, "train_loss") if k in two],
      [one[k] for k in (*keys, "train_loss") if k in one],
      rtol=1e-9,
    )
  assert rows[1][1]["val_seen_loss"] != rows[1][0]["val_seen_loss"]  # The step moved PNet.


# ---------------------------------------------------------------------------
# Non-finite guard.
# ---------------------------------------------------------------------------


def _meta_batch(cfg, workdir):
  """Meta-step 0's batch of `workdir`, made as `meta_train` makes it (cloud grids included)."""
  m, spec = cfg.meta, builders.rollout_spec(cfg)
  ds = layout.workdir_dataset(cfg, workdir)
  split = layout.workdir_split(
    workdir, ds, "train", "seen", as_numpy=True, grid=cfg.rollout.cloud_grid
  )
  batch, mask = tasks.sample_meta_batch(
    split, np.random.default_rng(0), m.tasks_per_step, m.paths_per_task, m.paths_per_env
  )
  batch = jax.tree_util.tree_map(jnp.asarray, batch)
  return batch._replace(
    expert=adaptation.resample_experts(
      batch.expert, mask, spec.num_points, spec.order, spec.merge_fraction
    )
  )


@pytest.mark.parametrize("key", ["fomaml", "reptile_rnet"])
def test_meta_step_skips_a_non_finite_batch(workdir, key):
  # The end-to-end runs' step on a batch made as `meta_train` makes them (the cloud grids
  # included): the same program, so the session's compilation cache holds it.
  cfg = _config(**CASES[key])
  step = jax.jit(meta_train.meta_step_from_config(cfg, builders.make_meta_problem(cfg)))
  batch_tasks = _meta_batch(cfg, workdir)
  # Committed to the device, as `fit` hands it over (`layout.resume`).
  state = jax.device_put(meta_train.init_meta_state(cfg, workdir), jax.local_devices()[0])
  # A corrupted start point: NaN rollouts, adapted parameters and gradients.
  bad = batch_tasks._replace(starts=batch_tasks.starts.at[1, 3, 0].set(jnp.nan))
  after_bad, metrics = step(state, bad)
  assert not bool(metrics["finite"])
  assert int(after_bad.skipped) == 1 and int(after_bad.step) == 1
  chex.assert_trees_all_equal(after_bad.params, state.params)
  chex.assert_trees_all_equal(after_bad.opt_state, state.opt_state)
  after_good, metrics = step(after_bad, batch_tasks)
  assert bool(metrics["finite"]) and int(after_good.skipped) == 1 and int(after_good.step) == 2
  assert _max_abs_diff(after_good.params, state.params) > 0


def test_meta_train_skips_and_counts_non_finite_steps(workdir, tmp_path, monkeypatch):
  wd = _linked_workdir(workdir, str(tmp_path / "nan"))
  # Poison every third meta-batch (a NaN expert waypoint; the dataset itself is
  # validated on load): each of those steps has a NaN meta-gradient.
  sample, calls = tasks.sample_meta_batch, []

  def poisoned(*args, **kwargs):
    batch, mask = sample(*args, **kwargs)
    calls.append(len(calls))
    if len(calls) % 3 == 1:
      expert = np.array(batch.expert)
      expert[0, 0, 1] = np.nan
      batch = batch._replace(expert=expert)
    return batch, mask

  monkeypatch.setattr(tasks, "sample_meta_batch", poisoned)
  state = meta_train.meta_train(_config(epochs=1), wd, progress=False)
  log = layout.read_log(wd, "meta_fomaml")
  assert len(calls) == S
  assert log[-1]["skipped"] == log[-1]["skipped_epoch"] == int(state.skipped) == (S + 2) // 3
  assert np.isfinite(log[-1]["train_loss"]) and np.isfinite(log[-1]["val_seen_loss"])
  assert bool(meta.is_finite_tree(state.params))
  assert log[-1]["val_seen_loss"] != log[0]["val_seen_loss"]  # The finite steps were taken.


def test_reptile_adapts_one_task_at_a_time(workdir):
  # Reptile adapts each task inside `lax.map`, as the gradient methods do: a `vmap` over
  # the meta-batch held every task's rollouts at once (on the Panda 10.6 GB and 91 s a
  # meta-step, against 1.1 GB and 2.7 s). Its program then needs no more scratch memory
  # than FOMAML's, which also differentiates L_meta.
  cfg = _config(**CASES["fomaml"])
  batch = _meta_batch(cfg, workdir)
  temp = {}
  for method in ("fomaml", "reptile"):
    cfg.meta.method = method
    state = meta_train.init_meta_state(cfg, workdir)
    step = jax.jit(meta_train.meta_step_from_config(cfg, builders.make_meta_problem(cfg)))
    compiled = step.lower(state, batch).compile()
    temp[method] = compiled.memory_analysis().temp_size_in_bytes
  assert cfg.meta.tasks_per_step == 4
  assert temp["reptile"] <= temp["fomaml"], temp


# ---------------------------------------------------------------------------
# `evaluate` reusing adapt_eval's PNet rows (here for the module's trained workdir).
# ---------------------------------------------------------------------------


def test_evaluate_takes_pnet_rows_from_adapt_eval_only_when_it_ran_on_this_config(
  workdir, tmp_path, monkeypatch
):
  wd = _linked_workdir(workdir, str(tmp_path / "eval"))  # PNet, no meta-learned model
  cfg = _config()
  cfg.adapt.update(rhos=(1.0,), steps=(2,))
  cfg.eval.num_points_collision = 100
  evaluate.adapt_eval(cfg, wd, progress=False)
  # The figures' inputs (each split's paths by method), as `evaluate` hands them over.
  drawn, draw = [], evaluate.reporting.write_evaluation_figures

  def recording(config, workdir, records, examples, *args):
    drawn.append({g: paths for g, (_, _, paths) in examples.items()})
    return draw(config, workdir, records, examples, *args)

  monkeypatch.setattr(evaluate.reporting, "write_evaluation_figures", recording)
  reused = evaluate.evaluate(cfg, wd, progress=False)
  assert reused["pnet_records_from"] == "adapt_eval.json"
  # The same rows and figure paths as computing them.
  path = layout.results_path(wd, "adapt_eval.json")
  stamps = {p: os.path.getmtime(p) for p in (path, layout.results_path(wd, "adapt_eval_meta.json"))}
  os.rename(path, path + ".away")
  computed = evaluate.evaluate(cfg, wd, progress=False)
  assert computed["pnet_records_from"] == "computed"
  roundtrip = lambda records: json.loads(json.dumps(records))
  assert roundtrip(reused["records"]) == roundtrip(computed["records"])
  assert drawn[0].keys() == drawn[1].keys() == {"seen", "unseen"}
  for group in drawn[0]:
    assert drawn[0][group].keys() == drawn[1][group].keys(), group
    assert any(k.startswith("Adapted PNet") for k in drawn[0][group])
    for name, paths in drawn[0][group].items():
      np.testing.assert_array_equal(paths, drawn[1][group][name], err_msg=f"{group} {name}")
  os.rename(path + ".away", path)
  for p, stamp in stamps.items():
    os.utime(p, (stamp, stamp))
  assert evaluate.adapt_eval_records(cfg, wd) is not None
  # Not reused: another config that changes PNet's rows, other rho x A, or a PNet
  # checkpoint newer than the file. A meta-learning field changes none of them.
  other = _config()
  other.adapt.update(rhos=(1.0,), steps=(2,), alpha=2 * cfg.adapt.alpha)
  other.eval.num_points_collision = 100
  assert evaluate.adapt_eval_records(other, wd) is None
  other.adapt.update(alpha=cfg.adapt.alpha, steps=(2, 3))
  assert evaluate.adapt_eval_records(other, wd) is None
  other.adapt.steps = (2,)
  other.meta.inner_steps = 3
  assert evaluate.adapt_eval_records(other, wd) is not None
  # Between the dataset's time and PNet's: only the PNet check refuses it.
  pnet_mtime = os.path.getmtime(layout.checkpoint_dir(wd, "pnet"))
  data_mtime = os.path.getmtime(os.path.join(layout.dataset_dir(wd), "dataset.json"))
  assert data_mtime < pnet_mtime
  between = (data_mtime + pnet_mtime) / 2
  os.utime(path, (between, between))
  assert evaluate.adapt_eval_records(cfg, wd) is None
  # Records newer than their config (a run killed between the two writes): refused.
  later = max(stamps.values()) + 10.0
  os.utime(path, (later, later))
  assert evaluate.adapt_eval_records(cfg, wd) is None
