"""End-to-end test of the launcher: the whole study (`--mode=all`, what `make demo` runs) and
single modes.

One `python -m experiments.main --mode=all` run on the tiny config, further
shrunk (one meta variant, FOMAML, for two meta-steps), builds the module's
workdir: generate -> pretrain_enet -> pretrain_pnet -> adapt_eval ->
meta_train -> evaluate -> benchmark_planners, in one process as the demo
runs them. The tests check the outputs outside checks read; single modes
(`plan`, and `pretrain_pnet` killed mid-training and resumed from its last
checkpoint) run on that workdir.
"""

import json
import os
import re
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from mpnet_jax.experiment import layout
from tests.notebook_runner import run_notebook

# One worker builds this module's trained workdir once (`make test` runs `--dist loadgroup`).
pytestmark = pytest.mark.xdist_group("pipeline")

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SMALL = [
  "--config.data.num_workers=1",
  "--config.enet.epochs=10",
  "--config.pnet.epochs=15",
  "--config.rollout.num_steps=6",
  "--config.adapt.rhos=(1.0,)",
  "--config.adapt.steps=(1,3)",
  "--config.eval.num_points_collision=100",
]


def _launch(workdir, mode, *extra, wait=True, check=True):
  cmd = [
    sys.executable,
    "-m",
    "experiments.main",
    "--config=experiments/configs/simple2d.py:tiny",
    f"--workdir={workdir}",
    f"--mode={mode}",
    *SMALL,
    *extra,
  ]
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  if not wait:
    # Its log goes to a file: a pipe nobody reads fills up (64 KiB) and blocks the run.
    with open(os.path.join(workdir, "launch.log"), "w") as log:
      return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=log)
  proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
  if check:
    assert proc.returncode == 0, proc.stderr[-3000:]
  return proc


def _dense_hits(path, centers, sizes, n=2000):
  """Brute force: n samples per segment, inside any closed box."""
  t = np.linspace(0.0, 1.0, n)[:, None]
  for a, b in zip(path[:-1], path[1:], strict=True):
    pts = a + t * (b - a)
    if np.all(np.abs(pts[:, None] - centers[None]) <= sizes[None] / 2, axis=-1).any():
      return True
  return False


# The study of the module's workdir: one meta variant (FOMAML, the cheapest method) for two
# meta-steps, and a short planner benchmark.
STUDY = [
  "--config.pipeline.meta_variants=('fomaml',)",
  "--config.meta.epochs=1",
  "--config.meta.steps_per_epoch=2",
  "--config.meta.paths_per_task=4",
  "--config.planner.queries_per_env=2",
  "--config.planner.classical_time=0.3",
]
STAGES = (
  "generate",
  "pretrain_enet",
  "pretrain_pnet",
  "adapt_eval",
  "meta_train (meta_fomaml)",
  "evaluate",
  "benchmark_planners",
)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
  """`(workdir, the --mode=all process)`: the whole study, run once."""
  wd = tmp_path_factory.mktemp("pipeline")
  return wd, _launch(wd, "all", *STUDY)


@pytest.fixture(scope="module")
def workdir(study):
  return study[0]


def test_mode_all_runs_every_stage_once_in_order(study):
  _, proc = study
  lines = [line for line in proc.stdout.splitlines() if line.startswith("[all] ")]
  # Each stage starts, then logs its wall time, in the study's order; no CNet variant
  # was asked for, so CNet is not pre-trained.
  expected = [f"[all] {s} ..." for s in STAGES]
  assert [line for line in lines if line.endswith(" ...")] == expected, lines
  done = [line for line in lines if " done in " in line]
  assert [line.split(":")[0] for line in done] == [f"[all] {s}" for s in STAGES], lines
  assert all(re.fullmatch(r"\[all\] .+: done in \d+\.\d s", line) for line in done), done
  # Progress went to a pipe: plain lines, e.g. each training stage's last one.
  for stage, epochs in (("enet", 10), ("pnet", 15), ("meta_fomaml", 1)):
    assert re.search(rf"^{stage}: {epochs}/{epochs} epoch \(100%\) ", proc.stderr, re.M), stage
  # The planner benchmark's too, per split, and no carriage-return redraws at all: every
  # stage reports progress through `mpnet_jax.runtime.progress`.
  for split in ("seen", "unseen"):
    assert re.search(rf"^planners {split}: (\d+)/\1 query \(100%\) ", proc.stderr, re.M), split
  assert "\r" not in proc.stderr, [seg for seg in proc.stderr.split("\n") if "\r" in seg][:3]


def test_pretraining_outputs(workdir):
  with np.load(workdir / "dataset" / "encodings.npz") as z:
    assert z["encodings"].shape == (6, 28)
    np.testing.assert_array_equal(z["env_ids"], np.arange(6))
  log = layout.read_log(str(workdir), "pnet")
  assert [r["epoch"] for r in log] == list(range(16))
  assert log[-1]["val_loss"] < 0.5 * log[0]["val_loss"]
  for stage in ("enet", "pnet"):
    assert (workdir / "plots" / f"{stage}_curve.png").exists()
    assert any(p.name.isdigit() for p in (workdir / "checkpoints" / stage).iterdir())


def test_adapt_eval_records(workdir):
  records = json.loads((workdir / "results" / "adapt_eval.json").read_text())
  keys = {
    "method",
    "rho",
    "adapt_steps",
    "split",
    "path_length",
    "l2",
    "collision_rate_gamma0",
    "exact_collision_rate",
    "reached_rate",
  }
  assert len(records) == 2 * 3  # splits x (PNet, A=1, A=3) at one rho.
  for r in records:
    assert keys <= set(r)
    assert r["split"] in ("seen", "unseen")
    for k in ("path_length", "l2"):
      assert np.isfinite(r[k]) and r[k] > 0
    for k in ("collision_rate_gamma0", "exact_collision_rate", "reached_rate"):
      assert 0.0 <= r[k] <= 1.0
  adapted = [r for r in records if r["adapt_steps"] == 3]
  assert all(r["adapt_loss_after"] < r["adapt_loss_before"] for r in adapted)
  md = (workdir / "results" / "adapt_eval.md").read_text()
  assert "| PNet |" in md and "Adapted PNet w/ 3 adapt steps" in md
  assert (workdir / "results" / "adapt_eval.csv").read_text().startswith("method,")


def test_killed_pnet_run_resumes(workdir, tmp_path):
  from experiments.configs import simple2d

  wd, reference = tmp_path / "resume", tmp_path / "reference"
  for folder in (wd, reference):
    folder.mkdir()
    os.symlink(workdir / "dataset", folder / "dataset")
  extra = ("--config.pnet.epochs=400", "--config.pnet.checkpoint_every=1")
  proc = _launch(wd, "pretrain_pnet", *extra, wait=False)
  ckpt = wd / "checkpoints" / "pnet"
  wait_s = 480
  deadline = time.time() + wait_s
  while time.time() < deadline:
    done = [int(p.name) for p in ckpt.iterdir() if p.name.isdigit()] if ckpt.exists() else []
    if done and max(done) >= 3:
      break
    if proc.poll() is not None:
      pytest.fail(f"pretrain_pnet exited ({proc.returncode}):\n{(wd / 'launch.log').read_text()}")
    time.sleep(0.2)
  proc.send_signal(signal.SIGKILL)
  proc.wait()
  assert ckpt.exists(), f"no checkpoint in {wait_s} s:\n{(wd / 'launch.log').read_text()[-3000:]}"
  killed_at = max(int(p.name) for p in ckpt.iterdir() if p.name.isdigit())
  assert 3 <= killed_at < 400
  final = killed_at + 3
  again = (f"--config.pnet.epochs={final}", "--config.pnet.checkpoint_every=1")
  # Resuming with another learning rate is refused, naming the field, before any training.
  refused = _launch(wd, "pretrain_pnet", *again, "--config.pnet.learning_rate=0.01", check=False)
  assert refused.returncode == 1
  assert "1 field(s) differ (saved -> now):\n  pnet.learning_rate: 0.002 -> 0.01" in refused.stderr
  assert layout.latest_step(str(wd), "pnet") == killed_at
  _launch(wd, "pretrain_pnet", *again)
  # It resumed from the killed run's last checkpoint (not from scratch) ...
  saved = layout.checkpointer(str(wd), "pnet").restore_metadata(final)
  assert saved["start_epoch"] == killed_at and saved["epoch"] == final
  # ... to the parameters of an undisturbed run of `final` epochs.
  _launch(reference, "pretrain_pnet", *again)
  config = simple2d.get_config("tiny")
  resumed = layout.restore_pnet(config, str(wd))
  undisturbed = layout.restore_pnet(config, str(reference))
  for a, b in zip(
    jax.tree_util.tree_leaves(resumed), jax.tree_util.tree_leaves(undisturbed), strict=True
  ):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  # Lines the killed run logged past its last checkpoint were dropped and redone.
  log = layout.read_log(str(wd), "pnet")
  assert [r["epoch"] for r in log] == list(range(final + 1))
  ref_log = layout.read_log(str(reference), "pnet")
  assert [r["val_loss"] for r in log] == [r["val_loss"] for r in ref_log]
  # With --allow_config_change, training goes on with the new learning rate.
  more = (f"--config.pnet.epochs={final + 1}", "--config.pnet.learning_rate=0.01")
  _launch(wd, "pretrain_pnet", *more, "--allow_config_change")
  saved = layout.checkpointer(str(wd), "pnet").restore_metadata(final + 1)
  assert saved["start_epoch"] == final and saved["config"]["pnet"]["learning_rate"] == 0.01


def test_adapt_eval_without_pretraining_is_a_clear_error(tmp_path):
  cmd = [
    sys.executable,
    "-m",
    "experiments.main",
    "--config=experiments/configs/simple2d.py:tiny",
    f"--workdir={tmp_path}",
    "--mode=adapt_eval",
  ]
  proc = subprocess.run(
    cmd,
    cwd=ROOT,
    env=dict(os.environ, JAX_PLATFORMS="cpu"),
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert proc.returncode != 0
  assert "run --mode=generate first" in proc.stderr


def test_meta_train_in_the_study(workdir):
  # Two FOMAML steps: the launcher wires config.meta to the stage.
  from experiments.configs import simple2d

  log = layout.read_log(str(workdir), "meta_fomaml")
  assert [r["epoch"] for r in log] == [0, 1] and log[-1]["step"] == 2
  for key in ("val_seen_loss", "val_unseen_loss", "train_loss"):
    assert np.isfinite(log[-1][key]), key
  assert (workdir / "checkpoints" / "meta_fomaml" / "1").is_dir()
  # The flags reached the stage: its checkpoint holds the config it ran, from epoch 0.
  saved = layout.checkpointer(str(workdir), "meta_fomaml").restore_metadata(1)
  assert saved["start_epoch"] == 0 and saved["epoch"] == 1
  meta = saved["config"]["meta"]
  assert (meta["method"], meta["epochs"], meta["steps_per_epoch"]) == ("fomaml", 1, 2)
  # The two outer steps moved PNet's pre-trained weights and lowered the validation loss.
  config = simple2d.get_config("tiny")
  learned = layout.restore_meta_params(config, str(workdir)).pnet
  moved = jax.tree_util.tree_map(
    lambda a, b: float(np.max(np.abs(np.asarray(a) - np.asarray(b)))),
    learned,
    layout.restore_pnet(config, str(workdir)),
  )
  assert max(jax.tree_util.tree_leaves(moved)) > 0
  for key in ("val_seen_loss", "val_unseen_loss"):  # About 3% and 2% lower.
    assert log[1][key] < log[0][key], (key, log)
  assert (workdir / "plots" / "meta_val_curves.png").exists()


def test_evaluate_every_model_writes_tables_and_figures(workdir):
  result = json.loads((workdir / "results" / "results.json").read_text())
  assert result["config"]["env"] == "simple2d"
  # adapt_eval ran on the same config and PNet just before: its rows are reused.
  assert result["pnet_records_from"] == "adapt_eval.json"
  by_method = {}
  for r in result["records"]:
    by_method.setdefault(r["method"], []).append(r)
  assert {"Expert (visibility)", "PNet", "Adapted PNet", "FOMAML"} <= set(by_method)
  for r in by_method["Expert (visibility)"]:
    # The expert against itself, and its waypoints are exactly collision-free.
    assert r["l2"] == 0.0 and r["exact_collision_rate"] == 0.0 and r["reached_rate"] == 1.0
  fomaml = by_method["FOMAML"]
  assert {r["split"] for r in fomaml} == {"seen", "unseen"}
  assert all(r["adapt_steps"] == 5 and r["rho"] == 1.0 for r in fomaml)
  md = (workdir / "results" / "results.md").read_text()
  assert "| FOMAML w/ 5 adapt steps |" in md
  assert "### Summary at rho = 1" in md and "| FOMAML w/ 5 adapt steps | unseen |" in md
  for name in (
    "collision_vs_gamma_seen",
    "learning_curves_unseen",
    "example_paths_seen",
    "heatmap_analytic",
  ):
    for ext in ("png", "pdf"):
      assert (workdir / "figures" / f"{name}.{ext}").stat().st_size > 1000, name


def test_reproduce_notebook_shows_the_study(workdir, monkeypatch):
  # The notebook on this study's workdir (`MPNET_WORKDIR`): without it, it runs
  # `pipeline.run_all` on the tiny config itself, what `--mode=all` above ran.
  monkeypatch.setenv("MPNET_WORKDIR", str(workdir))
  monkeypatch.setenv("JAX_PLATFORMS", "cpu")
  monkeypatch.setenv("MPLBACKEND", "Agg")
  text = run_notebook(os.path.join(ROOT, "notebooks", "reproduce.ipynb"))
  records = json.loads((workdir / "results" / "results.json").read_text())["records"]
  assert f"{len(records)} records; config: simple2d" in text, text[:2000]
  assert "example_paths_seen.png" in text and "collision_vs_gamma_unseen.png" in text
  for split in ("seen", "unseen"):
    assert (workdir / "figures" / f"notebook_gamma_{split}.png").stat().st_size > 1000


PLANNERS = {"mpnet_nr", "mpnet_hr", "rrt_connect", "rrt_star", "informed_rrt_star", "bit_star"}


def test_plan_mode_writes_the_path_as_dat_npy_and_figure(workdir):
  from mpnet_jax import data
  from mpnet_jax.planners import classical

  _launch(workdir, "plan", "--config.plan.env_id=4", "--config.plan.query=1")
  stem = workdir / "plans" / "env4_pnet_hybrid"
  summary = json.loads(stem.with_suffix(".json").read_text())
  assert summary["split"] == "unseen" and summary["hybrid"] is True
  path = np.load(stem.with_suffix(".npy"))
  np.testing.assert_array_equal(data.read_mpnet_path(stem.with_suffix(".dat"), 2), path)
  np.testing.assert_allclose(path[0], summary["start"])
  np.testing.assert_allclose(path[-1], summary["goal"])
  ds = data.load_dataset(workdir / "dataset", load_enet=False)
  row = list(ds.env_ids).index(4)
  hits = classical.segments_hit(path[:-1], path[1:], ds.box_centers[row], ds.box_sizes[row])
  assert summary["success"] == (not hits.any())
  assert summary["success"]  # Hybrid planning with free ends always succeeds here.
  for ext in (".png", ".pdf"):
    assert stem.with_suffix(ext).stat().st_size > 1000


def test_plan_mode_rejects_a_start_outside_the_workspace(workdir):
  start, goal = "--config.plan.start=(30.0,0.0)", "--config.plan.goal=(0.0,0.0)"
  proc = _launch(workdir, "plan", start, goal, check=False)
  assert proc.returncode != 0
  assert "config.plan.start" in proc.stderr and "outside the workspace" in proc.stderr


def test_benchmark_planners_records(workdir):
  records = json.loads((workdir / "results" / "planners.json").read_text())
  # The expert costs recomputed from the dataset (the first 2 test paths of each
  # environment), each expert path re-checked against its boxes in float64 NumPy.
  from mpnet_jax import data

  ds = data.load_dataset(workdir / "dataset", load_enet=False)
  expert_mean = {}
  for split_name in ("seen", "unseen"):
    split = ds.split("test", split_name)
    costs = []
    for e in range(split.paths.shape[0]):
      for p in np.flatnonzero(split.mask[e])[:2]:
        path = split.paths[e, p, : split.path_lengths[e, p]].astype(np.float64)
        assert not _dense_hits(path, split.box_centers[e], split.box_sizes[e])
        costs.append(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
    expert_mean[split_name] = float(np.mean(costs))
  keys = {
    "planner",
    "model",
    "split",
    "num_queries",
    "success_rate",
    "time_mean_s",
    "time_median_s",
    "time_p95_s",
    "cost_ratio",
  }
  for r in records:
    assert keys <= set(r), r
    assert r["planner"] in PLANNERS
    assert 0.0 <= r["success_rate"] <= 1.0
    # The recorded numbers agree with each other and with the dataset.
    solved = r["success_rate"] * r["num_queries"]
    assert abs(solved - round(solved)) < 1e-9, r
    np.testing.assert_allclose(r["expert_cost_mean"], expert_mean[r["split"]], rtol=1e-9)
    stats = [r[k] for k in ("time_mean_s", "time_median_s", "time_p95_s", "cost_ratio")]
    if r["success_rate"] > 0:
      assert np.all(np.isfinite(stats)) and np.isfinite(r["cost_mean"]), r
      assert 0 < r["time_median_s"] <= r["time_p95_s"] and r["time_mean_s"] > 0, r
      # No valid path is shorter than the shortest (the visibility expert, up to its margin).
      assert r["cost_ratio"] >= 0.99, r
      if r["success_rate"] == 1.0:
        assert r["cost_mean"] >= 0.99 * r["expert_cost_mean"], r
    else:
      assert np.all(np.isnan(stats)) and np.isnan(r["cost_mean"]), r
  assert {r["planner"] for r in records} == PLANNERS
  assert {r["split"] for r in records} == {"seen", "unseen"}
  first = [r for r in records if r["target"] == "first"]
  by = {(r["planner"], r["model"], r["split"]): r for r in first}
  models = {m for p, m, _ in by if p == "mpnet_nr"}
  assert {"PNet", "Adapted PNet (A=5)", "FOMAML (A=5)", "PNet, cloud checker"} <= models
  for (p, _, s), r in by.items():
    assert r["num_queries"] == (8 if s == "seen" else 4)
    if p == "mpnet_hr":
      # Hybrid planning succeeds on every query (free start and goal).
      assert r["success_rate"] == 1.0
      # Visibility-graph experts are shortest paths (up to their 1e-3 margin).
      assert r["cost_ratio"] >= 0.99
  targets = [r for r in records if r["target"] != "first"]
  assert {r["planner"] for r in targets} == {"rrt_star", "informed_rrt_star", "bit_star"}
  for r in targets:
    assert r["model"] in ("1.05x expert cost", "1.05x MPNet HR cost")
    # MPNet HR solved every query, so every query has both targets.
    assert r["num_queries"] == r["num_with_target"] == (8 if r["split"] == "seen" else 4)
    if r["model"] == "1.05x expert cost" and r["success_rate"] > 0:
      assert r["cost_ratio"] <= 1.05 + 1e-9  # Each success met the threshold.
      if r["success_rate"] == 1.0:
        assert r["cost_mean"] <= 1.05 * r["expert_cost_mean"] + 1e-9, r
  # The threshold checks above ran: some optimal planner met the expert's target.
  met = [r for r in targets if r["model"] == "1.05x expert cost" and r["success_rate"] > 0]
  assert met, [(r["planner"], r["split"], r["success_rate"]) for r in targets]
  assert any(r["success_rate"] > 0 for r in first if r["planner"] == "mpnet_nr")
  nr = by["mpnet_nr", "PNet", "seen"]
  assert nr["throughput_qps"] > 0 and nr["compile_batch_s"] > 0
  # Each MPNet row reports its program's compilation (seconds long), also where an earlier
  # row compiled the same program (FOMAML's is Adapted PNet's; the unseen single-query
  # planners are the seen ones'), not the millisecond JAX takes to return it again.
  for r in records:
    if r["planner"] in ("mpnet_nr", "mpnet_hr"):
      assert r["compile_batch_s"] > 0.1 and r.get("compile_single_s", 1.0) > 0.1, r
      # Each query's start and goal, its first march's segment and a flag at least.
      assert r["state_checks_mean"] >= 2 and r["motion_checks_mean"] >= 2, r
  for (p, m, s), r in by.items():
    if p == "mpnet_hr":  # HR adds its own checks to NR's, and NR one per network call.
      neural = by["mpnet_nr", m, s]
      assert neural["motion_checks_mean"] >= neural["mean_network_calls"] + 2, neural
      assert r["state_checks_mean"] > neural["state_checks_mean"], r
      assert r["motion_checks_mean"] > neural["motion_checks_mean"], r
  md = (workdir / "results" / "planners.md").read_text()
  assert "| mpnet_hr | PNet | seen | 8 |" in md
  assert (workdir / "results" / "planners.csv").read_text().startswith("planner,")
  for split in ("seen", "unseen"):
    png = workdir / "figures" / f"planners_success_vs_time_{split}.png"
    assert png.stat().st_size > 1000
