"""Pre-training on the Panda through the point worlds' code: ENet on `[M, 3]` clouds, PNet in
the 7-joint space, the joint limits' encoding scale, the stages the Panda does not have yet, and
`run_all` on a tiny Panda config."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import panda, simple2d
from mpnet_jax import data
from mpnet_jax.core import losses, models
from mpnet_jax.experiment import builders, layout, tasks
from mpnet_jax.stages import (
  benchmark_mbm,
  benchmark_planners,
  evaluate,
  meta_train,
  pipeline,
  train,
)
from tests.shared_data import PANDA_MBM

pytestmark = [
  pytest.mark.skipif(
    not os.path.isfile(os.path.join(PANDA_MBM, "problems.tar.bz2")),
    reason=f"MotionBenchMaker's problems are not in {PANDA_MBM}",
  ),
  # One worker builds the trained workdir once (a module fixture is per worker).
  pytest.mark.xdist_group("panda_pretrain"),
]

CLOUD_SIZE = 128
ENET_EPOCHS, PNET_EPOCHS = 2, 8


def _config():
  """`panda.py:tiny`, smaller: 2 seen + 1 unseen table_pick scenes, a few paths, few epochs."""
  config = panda.get_config("tiny")
  d = config.data
  d.mbm_dir = PANDA_MBM
  d.num_seen_envs, d.num_unseen_envs = 2, 1
  d.num_train_paths, d.num_val_paths, d.num_test_paths = 3, 1, 1
  d.num_unseen_val_paths, d.num_unseen_test_paths = 1, 1
  d.expert_time = 2.0
  d.cloud_size = CLOUD_SIZE
  d.num_workers = 1
  config.enet.epochs = ENET_EPOCHS
  config.pnet.epochs = PNET_EPOCHS
  config.planner.update(classical=("rrt_connect",), classical_time=0.5, mbm_per_family=1)
  return config


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
  config = _config()
  workdir = str(tmp_path_factory.mktemp("panda_pretrain"))
  data.generate_dataset(config, layout.dataset_dir(workdir), progress=False)
  train.pretrain_enet(config, workdir)
  train.pretrain_pnet(config, workdir)
  return config, workdir


def test_config_dimensions():
  config = panda.get_config("tiny")
  assert (config.dim, config.workspace_dim) == (7, 3)
  assert config.enet.latent == models.ENET_3D_LATENT
  assert panda.get_config("small").enet.hidden == models.ENET_3D_HIDDEN
  # The Panda's own planner fields survive the shared training sub-configs.
  assert config.planner.classical == ("rrt_connect", "bit_star")
  assert (config.planner.classical_time, config.planner.mbm_per_family) == (2.0, 2)
  assert "max_steps" in config.planner and "workspace_dim" not in simple2d.get_config("tiny")


def test_enet_and_pnet_widths_and_checkpoints(trained):
  config, workdir = trained
  ds = layout.workdir_dataset(config, workdir)
  assert (ds.dof, ds.workspace_dim) == (7, 3) and ds.clouds.shape[1:] == (CLOUD_SIZE, 3)
  assert layout.finished(workdir, "enet", ENET_EPOCHS)
  assert layout.finished(workdir, "pnet", PNET_EPOCHS)
  enet = layout.restore_params(
    workdir, "enet", jax.eval_shape(lambda: builders.enet_template(config, CLOUD_SIZE))
  )
  assert enet["encoder"]["dense_0"]["kernel"].shape[0] == CLOUD_SIZE * 3
  assert enet["decoder"][f"dense_{len(config.enet.hidden)}"]["kernel"].shape[1] == CLOUD_SIZE * 3
  pnet = layout.restore_pnet(config, workdir)
  assert pnet["dense_0"]["kernel"].shape[0] == config.enet.latent + 14
  # `panda.py`'s PNet is a mixture of K modes: K means of the 7 joints and K logits.
  k = config.pnet.mixture_components
  assert k == 16 and pnet["output"]["kernel"].shape[1] == k * (7 + 1)
  with np.load(layout.encodings_path(workdir)) as z:
    assert z["encodings"].shape == (3, config.enet.latent)
    assert np.isfinite(z["encodings"]).all()
  for stage, epochs in (("enet", ENET_EPOCHS), ("pnet", PNET_EPOCHS)):
    rows = layout.read_log(workdir, stage)
    assert [r["epoch"] for r in rows] == list(range(epochs + 1))
    assert all(np.isfinite(r["train_loss"]) for r in rows[1:])
    assert os.path.isfile(os.path.join(workdir, "plots", f"{stage}_curve.png"))


def test_pnet_learns_the_training_paths(trained):
  config, workdir = trained
  ds = layout.workdir_dataset(config, workdir)
  split = ds.split("train", "seen")
  inputs, targets = tasks.pnet_samples(
    layout.load_encodings(workdir, split.env_ids), split.paths, split.path_lengths
  )
  apply_fn = builders.pnet_apply_fn(config)
  start = builders.pnet_template(config).params
  final = layout.restore_pnet(config, workdir)
  out = apply_fn(final, jnp.asarray(inputs))
  assert out.shape == (len(inputs), 7) and bool(jnp.isfinite(out).all())
  mse = lambda p: float(losses.pnet_mse(apply_fn(p, jnp.asarray(inputs)), jnp.asarray(targets)))
  assert mse(final) < mse(start)


def test_encoding_scale_is_the_panda_limits():
  config = _config()
  robot = builders.world_robot(config)
  assert builders.world_robot(config) is robot  # Read once per folder.
  expected = benchmark_mbm.panda_robot(config)
  np.testing.assert_array_equal(robot.lower, expected.lower)
  np.testing.assert_array_equal(robot.upper, expected.upper)
  scale = builders._encoding_scale(config)
  assert len(scale) == 7
  assert scale == models.limits_scale(expected.lower, expected.upper)
  assert builders._encoding_scale(simple2d.get_config("tiny")) == (1 / 20, 1 / 20)
  bad = _config()
  bad.data.mbm_dir = os.path.dirname(PANDA_MBM)
  with pytest.raises(ValueError, match="mbm_dir"):
    builders.world_robot(bad)


@pytest.mark.parametrize(
  "stage, run",
  [
    ("plan", benchmark_planners.plan_query),
    ("pretrain_cnet", train.pretrain_cnet),
  ],
)
def test_stages_the_panda_lacks_refuse_clearly(stage, run, tmp_path):
  with pytest.raises(ValueError, match=f"`{stage}` is not yet available for the Panda"):
    run(_config(), str(tmp_path))


def test_dataset_workspace_must_match(trained):
  config, workdir = trained
  config = config.copy_and_resolve_references()
  config.workspace_dim = 7
  with pytest.raises(ValueError, match="clouds of the dataset .* have 3 coordinates"):
    layout.workdir_dataset(config, workdir)


def _study_config(config):
  """The trained config with one rho, one A and one short FOMAML run (a quick study)."""
  config = config.copy_and_resolve_references()
  config.adapt.rhos = (1.0,)
  config.adapt.steps = (2,)
  config.adapt.limit_weight = 1.0
  config.meta.update(epochs=1, steps_per_epoch=2, inner_steps=1, val_steps=1, tasks_per_step=2)
  config.meta.rho = 1.0
  config.planner.models = ("pnet",)
  return config


def test_adapt_eval_meta_train_and_evaluate_on_the_panda(trained):
  from mpnet_jax import worlds
  from mpnet_jax.core import adaptation

  config, workdir = trained
  config = _study_config(config)
  records = evaluate.adapt_eval(config, workdir, progress=False)
  assert {(r["method"], r["split"]) for r in records} == {
    (m, g) for m in ("PNet", "Adapted PNet") for g in ("seen", "unseen")
  }
  # The exact collision rate is the float64 re-check of the rollouts' waypoints in the
  # environments' own (unpadded) worlds, through the arm's spheres.
  ds = layout.workdir_dataset(config, workdir)
  robot = builders.world_robot(config)
  params = layout.restore_pnet(config, workdir)
  spec = builders.rollout_spec(config)
  for group in ("seen", "unseen"):
    split = ds.split("test", group)
    problems = tasks.split_problems(
      split, layout.load_encodings(workdir, split.env_ids), worlds=layout.split_worlds(ds, split)
    )
    hits = []
    for e in range(problems.num_envs):
      out = adaptation.rollout_batch(
        builders.pnet_apply_fn(config), params, problems.env_task(e), spec
      )
      world = ds.worlds[split.rows[e]]
      for p in range(int(problems.path_mask[e].sum())):
        q = np.asarray(out.points[p], np.float64)[np.asarray(out.mask[p])]
        hits.append(
          worlds.segments_collide_f64(
            robot, world, q[:-1], q[1:], resolution=config.data.resolution
          ).any()
        )
    row = next(r for r in records if r["method"] == "PNet" and r["split"] == group)
    assert row["exact_collision_rate"] == pytest.approx(np.mean(hits))
    assert row["num_paths"] == len(hits) and np.isfinite(row["l2"])
  adapted = next(r for r in records if r["method"] == "Adapted PNet" and r["split"] == "seen")
  assert adapted["adapt_loss_after"] < adapted["adapt_loss_before"]

  state = meta_train.meta_train(config, workdir, progress=False)
  assert int(state.step) == 2
  rows = layout.read_log(workdir, "meta_fomaml")
  assert [r["epoch"] for r in rows] == [0, 1]
  assert all(np.isfinite(r["val_seen_loss"]) for r in rows)

  result = evaluate.evaluate(config, workdir, progress=False)
  methods = {r["method"] for r in result["records"]}
  assert {"PNet", "Adapted PNet", "FOMAML"} <= methods and any(
    m.startswith("Expert") for m in methods
  )
  expert = [r for r in result["records"] if r["method"].startswith("Expert")]
  assert all(r["exact_collision_rate"] == 0.0 for r in expert)  # The experts are collision-free.
  names = {os.path.basename(f) for f in result["figures"]}
  assert {"example_arm_seen.png", "example_joints_unseen.png"} <= names


def test_run_all_on_the_panda_skips_what_is_done_and_what_it_lacks(trained, monkeypatch):
  config, workdir = trained
  config = _study_config(config)
  config.pipeline.meta_variants = ("fomaml", "fomaml:cnet")
  lines = []
  result = pipeline.run_all(config, workdir, log=lines.append)
  assert {r["method"] for r in result["records"]} >= {"PNet", "Adapted PNet", "FOMAML"}
  for stage in (
    "generate",
    "pretrain_enet",
    "pretrain_pnet",
    "adapt_eval",
    "meta_train (meta_fomaml)",
  ):
    assert f"[all] {stage}: outputs exist, skipped" in lines, lines
  reason = "not yet available for the Panda (config.robot = 'panda'), skipped"
  assert f"[all] pretrain_cnet: {reason}" in lines
  assert any(
    line.startswith("[all] meta_train (meta_fomaml_cnet") and reason in line for line in lines
  )
  assert "[all] benchmark_planners ..." in lines
  with open(layout.results_path(workdir, "planners.json")) as f:
    records = {(r["planner"], r["model"], r["family"]): r for r in json.load(f)}
  nr, hr = records["MPNet NR", "PNet", "all"], records["MPNet HR", "PNet", "all"]
  assert records["MPNet NR (batched)", "PNet", "all"]["num_valid"] == nr["num_valid"] == 1
  assert nr["num_solved"] <= hr["num_solved"] <= hr["num_valid"]
  assert ("rrt_connect", "simplified", "all") in records
  again = []
  pipeline.run_all(config, workdir, log=again.append)
  assert "[all] benchmark_planners ..." not in again and "[all] evaluate ..." not in again
  _mpnet_rows_resume(config, workdir, monkeypatch)


def _mpnet_rows_resume(config, workdir, monkeypatch):
  """MPNet's rows on MotionBenchMaker are read back, and a killed run plans only what it lacks."""
  from mpnet_jax import planners

  robot, problems = benchmark_mbm.panda_robot(config), benchmark_mbm.test_problems(config)
  path = layout.results_path(workdir, "mbm_mpnet_rows.jsonl")
  with open(path) as f:
    lines = f.read().splitlines()
  first = [json.loads(line) for line in lines]
  assert [r["planner"] for r in first] == ["MPNet NR (batched)", "MPNet NR", "MPNet HR"]
  hr = first[2]
  assert hr["ok"]  # The fallback solves table_pick 1; its motion is drawn, from its waypoints.
  np.testing.assert_allclose(hr["path"][0], problems[0].start, atol=1e-5)
  assert benchmark_mbm._recheck(
    robot, problems[0].world, np.asarray(hr["path"]), problems[0].start, problems[0].goal, 0.05
  )
  assert os.path.isfile(os.path.join(workdir, "figures", "mbm_motion_table_pick.png"))

  def refuse(*args, **kwargs):
    raise AssertionError("planned a problem whose rows are on file")

  with monkeypatch.context() as m:
    m.setattr(planners, "plan_hybrid", refuse)
    m.setattr(planners, "robot_planner", lambda *args, **kwargs: refuse)
    rows, curves = benchmark_mbm.mpnet_baselines(config, workdir, problems, robot, progress=False)
  assert {r["key"] for r in rows} == {r["key"] for r in first} and len(rows) == 3
  assert set(curves) == {f"{name}, PNet" for name in benchmark_mbm.MPNET_ROWS}
  # Killed while writing the NR row: the batch is kept, NR and HR are planned again, alike.
  with open(path, "w") as f:
    f.write(lines[0] + "\n" + lines[1][: len(lines[1]) // 2])
  again, _ = benchmark_mbm.mpnet_baselines(config, workdir, problems, robot, progress=False)
  with open(path) as f:
    assert len(f.read().splitlines()) == 4  # The cut line is ended, and skipped.
  timing = ("time_s", "adapt_s", "compile_s", "settings")
  same = lambda r: {k: v for k, v in r.items() if k not in timing}
  assert sorted(map(same, again), key=str) == sorted(map(same, first), key=str)
  # Rows of another planner config are not read back; OMPL's settings do not matter.
  settings = benchmark_mbm.mpnet_settings(config, workdir, "pnet")
  other = config.copy_and_resolve_references()
  other.planner.classical_time += 1.0
  assert benchmark_mbm.mpnet_settings(other, workdir, "pnet") == settings
  other.planner.max_steps += 1
  assert benchmark_mbm.mpnet_settings(other, workdir, "pnet")["config"] != settings["config"]
