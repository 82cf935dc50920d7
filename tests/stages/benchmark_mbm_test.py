"""Tests for mpnet_jax.stages.benchmark_mbm: OMPL's baselines on MotionBenchMaker's problems,
their records, resumption from the rows file, and `benchmark_planners` on a Panda config."""

import json
import math
import os

import jax
import numpy as np
import pytest

from experiments.configs import panda
from mpnet_jax import worlds
from mpnet_jax.data import mbm
from mpnet_jax.planners import classical
from mpnet_jax.stages import benchmark_mbm, benchmark_planners
from mpnet_jax.viz import reporting
from tests.shared_data import PANDA_MBM

pytestmark = pytest.mark.skipif(
  not os.path.isfile(os.path.join(PANDA_MBM, "problems.tar.bz2")),
  reason=f"MotionBenchMaker's problems are not in {PANDA_MBM}",
)

PLANNERS = ("rrt_connect", "bit_star")
BUDGET, RESOLUTION, SEED = 2.0, 0.05, 0
# table_pick 41's goal collides (MotionBenchMaker ships a few such problems).
INDICES = (1, 2, 41)


def _config():
  config = panda.get_config("tiny")
  config.data.mbm_dir = PANDA_MBM
  return config


@pytest.fixture(scope="module")
def robot():
  return benchmark_mbm.panda_robot(_config())


@pytest.fixture(scope="module")
def problems():
  table = mbm.load_problems(PANDA_MBM, families=("table_pick",))
  return [p for p in table if p.index in INDICES]


def _baselines(problems, robot, rows_path, budget=BUDGET):
  return benchmark_mbm.classical_baselines(
    problems,
    robot,
    planners=PLANNERS,
    budget=budget,
    resolution=RESOLUTION,
    seed=SEED,
    rows_path=str(rows_path),
    progress=False,
  )


@pytest.fixture(scope="module")
def first_run(problems, robot, tmp_path_factory):
  rows_path = tmp_path_factory.mktemp("mbm") / "rows.jsonl"
  records, curves = _baselines(problems, robot, rows_path)
  return rows_path, records, curves


def _settings(budget=BUDGET):
  return {"budget": budget, "resolution": RESOLUTION, "seed": SEED}


def _dump(records):
  return json.dumps(records, sort_keys=True)


def test_records_per_planner_and_family(first_run, problems, robot):
  rows_path, records, curves = first_run
  assert [(p.family, p.index) for p in problems] == [("table_pick", i) for i in INDICES]
  ends = worlds.states_collide_f64(
    robot, problems[2].world, np.stack([problems[2].start, problems[2].goal])
  )
  np.testing.assert_array_equal(ends, [False, True])
  assert [(r["planner"], r["family"]) for r in records] == [
    (p, f) for p in PLANNERS for f in ("table_pick", "all")
  ]
  rows = benchmark_mbm.read_rows(str(rows_path), _settings())
  assert len(rows) == len(PLANNERS) * len(INDICES)
  for record in records:
    mine = [r for r in rows.values() if r["planner"] == record["planner"]]
    assert record["split"] == benchmark_mbm.SPLIT
    assert record["num_queries"] == 3 and record["num_valid"] == 2
    assert record["invalid"] == ["table_pick 41: goal invalid"]
    solved = [r for r in mine if r["valid"] and r["ok"]]
    assert record["num_solved"] == len(solved)
    assert record["success_rate"] == len(solved) / 2
    assert record["budget_s"] == BUDGET and record["resolution"] == RESOLUTION
    assert record["model"] == (
      "simplified" if record["planner"] == "rrt_connect" else "first solution"
    )
    if solved:
      assert record["time_median_s"] == pytest.approx(np.median([r["time_s"] for r in solved]))
      assert record["cost_mean"] == pytest.approx(np.mean([r["cost"] for r in solved]))
    valid = [r for r in mine if r["valid"]]
    assert record["state_checks_mean"] == pytest.approx(np.mean([r["state_checks"] for r in valid]))
  # These two problems are easy: both planners solve them within the budget.
  assert all(r["success_rate"] == 1.0 for r in records)
  for key, row in rows.items():
    assert key == f"{row['planner']}/{row['family']}/{row['index']}"
    if row["index"] == 41:
      assert not row["valid"] and not row["ok"] and row["reason"] == "goal invalid"
      assert row["state_checks"] == 0 and row["time_s"] == 0.0
    else:
      assert row["valid"] and row["ok"] and row["reason"] == "" and row["waypoints"] >= 2
      assert 0 < row["time_s"] <= BUDGET + 1.0 and row["state_checks"] > 0
      assert (row["simplify_s"] > 0) == (row["planner"] == "rrt_connect")
  for planner in PLANNERS:
    times, ok = curves[planner]
    assert times.shape == ok.shape == (2,) and ok.all()


def test_solved_paths_are_free_under_a_dense_check(problems, robot):
  for planner in PLANNERS:
    p = problems[1]
    r = classical.plan_classical(
      planner,
      p.start,
      p.goal,
      robot=robot,
      world=p.world,
      resolution=RESOLUTION,
      time_limit=BUDGET,
      seed=SEED + 1,
      simplify=planner == "rrt_connect",
    )
    assert isinstance(r, classical.ClassicalResult)
    assert r.reason == "" and r.path is not None and r.state_checks > 0 and r.motion_checks > 0
    assert (r.simplify_s > 0) == (planner == "rrt_connect")
    path = r.path
    np.testing.assert_array_equal(path[0], p.start)
    np.testing.assert_array_equal(path[-1], p.goal)
    assert r.cost == pytest.approx(np.linalg.norm(np.diff(path, axis=0), axis=-1).sum())
    # In float64, states a tenth of the planner's resolution apart (max-norm) on every segment.
    dense = []
    for a, b in zip(path[:-1], path[1:], strict=True):
      steps = int(np.ceil(np.abs(b - a).max() / (RESOLUTION / 10)))
      dense.append(a + np.linspace(0.0, 1.0, steps + 1)[:, None] * (b - a))
    dense = np.concatenate(dense)
    assert len(dense) > 10 * len(path)
    assert not worlds.states_collide_f64(robot, p.world, dense).any()
  # The invalid problem is refused before OMPL runs.
  bad = problems[2]
  r = classical.plan_classical(
    "rrt_connect",
    bad.start,
    bad.goal,
    robot=robot,
    world=bad.world,
    resolution=RESOLUTION,
    time_limit=BUDGET,
  )
  assert r.path is None and r.reason == "goal invalid" and r.state_checks == 0


def _fake_solve(calls):
  """A `_solve_one` that records its queries and answers at once (solved in 0.1 s, but 41)."""

  def solve(args):
    planner, problem, _, budget, resolution, seed = args
    calls.append((planner, problem.index))
    valid = problem.index != 41
    return {
      "key": f"{planner}/{problem.family}/{problem.index}",
      "planner": planner,
      "family": problem.family,
      "index": int(problem.index),
      "valid": valid,
      "ok": valid,
      "reason": "" if valid else "goal invalid",
      "time_s": 0.1,
      "simplify_s": 0.0,
      "cost": 1.0,
      "waypoints": 2,
      "state_checks": 1,
      "motion_checks": 1,
    }

  return solve


def test_resume_reuses_finished_rows(first_run, problems, robot, tmp_path, monkeypatch):
  rows_path, records, curves = first_run
  path = tmp_path / "rows.jsonl"
  path.write_bytes(rows_path.read_bytes())
  lines = path.read_text().splitlines(keepends=True)
  assert len(lines) == 6

  def refuse(args):
    raise AssertionError(f"OMPL ran again for {args[0]} on {args[1].index}")

  monkeypatch.setattr(benchmark_mbm, "_solve_one", refuse)
  again, again_curves = _baselines(problems, robot, path)
  assert _dump(again) == _dump(records)
  for planner in PLANNERS:
    np.testing.assert_array_equal(again_curves[planner][0], curves[planner][0])
  assert path.read_text().splitlines(keepends=True) == lines  # Nothing appended.

  # A last line cut off by a kill is ignored, and that query alone is redone.
  path.write_text("".join(lines[:-1]) + lines[-1][: len(lines[-1]) // 2])
  last = json.loads(lines[-1])
  calls = []
  monkeypatch.setattr(benchmark_mbm, "_solve_one", _fake_solve(calls))
  redone, _ = _baselines(problems, robot, path)
  assert calls == [(last["planner"], last["index"])]
  assert len(benchmark_mbm.read_rows(str(path), _settings())) == 6
  assert [r["num_solved"] for r in redone] == [r["num_solved"] for r in records]

  # Rows made with another budget are not reused: every query runs again.
  calls.clear()
  other, _ = _baselines(problems, robot, path, budget=1.0)
  assert sorted(calls) == sorted((p, i) for p in PLANNERS for i in INDICES)
  assert all(r["budget_s"] == 1.0 for r in other)
  assert len(benchmark_mbm.read_rows(str(path), _settings(1.0))) == 6
  assert len(benchmark_mbm.read_rows(str(path), _settings())) == 6
  # Other seeds or resolutions are other settings too.
  assert benchmark_mbm.read_rows(str(path), dict(_settings(), seed=1)) == {}
  assert benchmark_mbm.read_rows(str(path), dict(_settings(), resolution=0.1)) == {}


def test_bad_arguments(problems, robot, tmp_path):
  with pytest.raises(ValueError, match="prm"):
    benchmark_mbm.classical_baselines(
      problems,
      robot,
      planners=("prm",),
      budget=1.0,
      resolution=0.05,
      seed=0,
      rows_path=str(tmp_path / "r.jsonl"),
      progress=False,
    )
  with pytest.raises(ValueError, match="budget"):
    benchmark_mbm.classical_baselines(
      problems,
      robot,
      planners=PLANNERS,
      budget=0.0,
      resolution=0.05,
      seed=0,
      rows_path=str(tmp_path / "r.jsonl"),
      progress=False,
    )


def test_benchmark_planners_on_the_tiny_panda_config(tmp_path):
  config = _config()
  workdir = str(tmp_path / "work")
  records = benchmark_planners.benchmark_planners(config, workdir, progress=False)
  results = os.path.join(workdir, "results")
  with open(os.path.join(results, "planners.json")) as f:
    stored = json.load(f)
  assert len(stored) == len(records) == 4  # 2 planners x (table_pick, all)
  assert all("family" in r for r in stored)
  assert [(r["planner"], r["family"]) for r in stored] == [
    (p, f) for p in ("rrt_connect", "bit_star") for f in ("table_pick", "all")
  ]
  assert all(r["num_queries"] == 2 and r["split"] == "mbm" for r in stored)
  assert all(r["budget_s"] == config.planner.classical_time for r in stored)
  assert all(not math.isnan(r["success_rate"]) for r in stored)
  table = open(os.path.join(results, "planners.md")).read()
  assert "rrt_connect" in table and "bit_star" in table
  assert os.path.isfile(os.path.join(results, "planners.csv"))
  assert os.path.isfile(os.path.join(results, "mbm_classical_rows.jsonl"))
  for ext in ("png", "pdf"):
    figure = os.path.join(workdir, "figures", f"planners_success_vs_time_mbm.{ext}")
    assert os.path.getsize(figure) > 0


def test_every_finished_query_kicks_the_watchdog(problems, robot, tmp_path, monkeypatch):
  # A long benchmark is watched (`config.watchdog_seconds`); without kicks it was
  # stopped after an hour of honest progress.
  kicks = []
  monkeypatch.setattr(benchmark_mbm.watchdog, "kick", lambda what="": kicks.append(what))
  fake = lambda args: {
    "key": benchmark_mbm._query_key(args[0], args[1].family, args[1].index),
    "planner": args[0],
    "family": args[1].family,
    "index": int(args[1].index),
    "valid": True,
    "ok": True,
    "reason": "",
    "time_s": 0.1,
    "simplify_s": 0.0,
    "cost": 1.0,
    "waypoints": 2,
    "state_checks": 1,
    "motion_checks": 1,
  }
  monkeypatch.setattr(benchmark_mbm, "_solve_one", fake)
  _baselines(problems, robot, tmp_path / "rows.jsonl")
  assert len(kicks) == len(PLANNERS) * len(problems)
  assert kicks[-1] == f"{len(kicks)} of {len(kicks)} MotionBenchMaker queries"


_LONG_BENCHMARK = """
import sys
from mpnet_jax.data import mbm
from mpnet_jax.stages import benchmark_mbm

if __name__ == "__main__":
  folder, rows = sys.argv[1], sys.argv[2]
  problems = mbm.load_problems(folder, families=("cage",))  # hard: long queries
  from mpnet_jax.robots.panda import panda
  robot = panda(urdf=folder + "/panda_spherized.urdf", srdf=folder + "/panda.srdf")
  benchmark_mbm.classical_baselines(
    problems, robot, planners=("rrt_connect",), budget=30.0, resolution=0.05, seed=0,
    rows_path=rows, num_workers=2, progress=False,
  )
"""


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads processes from /proc")
def test_no_worker_outlives_a_killed_benchmark(tmp_path):
  # The first 700-problem run was stopped by its watchdog (`os._exit`) and left its two
  # OMPL workers running for an hour; workers now exit with their parent.
  import signal
  import subprocess
  import sys
  import time

  from tests.data.datasets_test import _alive, _children

  script = tmp_path / "bench.py"
  script.write_text(_LONG_BENCHMARK)
  env = dict(os.environ, PYTHONPATH=os.getcwd(), JAX_PLATFORMS="cpu")
  proc = subprocess.Popen(
    [sys.executable, str(script), PANDA_MBM, str(tmp_path / "rows.jsonl")],
    env=env,
    stderr=subprocess.PIPE,
    text=True,
  )
  try:
    deadline = time.time() + 120
    while time.time() < deadline:
      workers = [c for c in _children(proc.pid) if "spawn_main" in _cmdline(c)]
      if len(workers) >= 2:
        break
      assert proc.poll() is None, proc.stderr.read()
      time.sleep(0.2)
    else:
      pytest.fail("the pool did not start")
    time.sleep(2.0)  # The workers are planning.
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    deadline = time.time() + 20
    while time.time() < deadline and any(map(_alive, workers)):
      time.sleep(0.1)
    assert not [pid for pid in workers if _alive(pid)]
  finally:
    if proc.poll() is None:
      proc.kill()
      proc.wait()


def _cmdline(pid):
  try:
    with open(f"/proc/{pid}/cmdline", "rb") as f:
      return f.read().replace(b"\0", b" ").decode()
  except OSError:
    return ""


def test_mpnet_rows_name_invalid_ends_and_recheck_every_claimed_path(problems, robot):
  by_index = {p.index: p for p in problems}
  good, bad = by_index[1], by_index[41]
  assert benchmark_mbm._ends_reason(robot, good.world, good.start, good.goal) == ""
  assert benchmark_mbm._ends_reason(robot, bad.world, bad.start, bad.goal) == "goal invalid"
  assert benchmark_mbm._ends_reason(robot, bad.world, bad.goal, bad.start) == "start invalid"
  assert (
    benchmark_mbm._ends_reason(robot, bad.world, bad.goal, bad.goal) == "start and goal invalid"
  )
  over = good.start.copy()
  over[0] = robot.upper[0] + 0.1  # Outside the limits counts as invalid.
  assert benchmark_mbm._ends_reason(robot, good.world, over, good.goal) == "start invalid"
  # The float64 re-check: OMPL's solved path passes; its ends must be exactly the
  # query's, every state and segment free.
  found = classical.plan_classical(
    "rrt_connect",
    good.start,
    good.goal,
    robot=robot,
    world=good.world,
    resolution=RESOLUTION,
    time_limit=BUDGET,
    seed=SEED,
    simplify=True,
  )
  assert found.path is not None
  path = np.asarray(found.path, np.float64)
  recheck = lambda p: benchmark_mbm._recheck(
    robot, good.world, p, good.start, good.goal, RESOLUTION
  )
  assert recheck(path)
  # Ends rounded to float32 are the query's; ends elsewhere are not.
  assert recheck(path.astype(np.float32))
  shifted = path.copy()
  shifted[-1] += 1e-3
  assert not recheck(shifted)
  nan = path.copy()
  nan[len(path) // 2] = np.nan
  assert not recheck(nan)
  # Through a state in collision (the first of a seeded draw within the limits that is).
  rng = np.random.default_rng(0)
  draws = rng.uniform(robot.lower, robot.upper, (64, 7))
  hit = draws[worlds.states_collide_f64(robot, good.world, draws)][0]
  assert not recheck(np.stack([good.start, hit, good.goal]))


def test_held_out_families_are_summarised_apart():
  # Hand-made rows of two families, one held out: per family, over the training families,
  # over the held-out ones and over all; no held-out records without held-out families.
  def row(family, index, ok, time_s, cost):
    return dict(
      planner="rrt_connect", family=family, index=index, valid=True, ok=ok, time_s=time_s,
      simplify_s=0.0, cost=cost, state_checks=10, motion_checks=2, reason="",
    )  # fmt: skip

  rows = [
    row("box", 0, True, 0.1, 4.0),
    row("box", 1, True, 0.3, 6.0),
    row("cage", 0, False, 1.0, None),
    row("cage", 1, True, 0.5, 8.0),
    row("table_pick", 0, True, 0.2, 2.0),
  ]
  records = benchmark_mbm.summarise(rows, budget=1.0, resolution=0.05, held_out=("cage",))
  by = {r["family"]: r for r in records}
  training, held = benchmark_mbm.TRAINING_FAMILIES, benchmark_mbm.HELD_OUT_FAMILIES
  assert list(by) == ["box", "cage", "table_pick", "all", training, held]
  assert (by[training]["num_queries"], by[training]["success_rate"]) == (3, 1.0)
  assert by[training]["cost_mean"] == pytest.approx(4.0)
  assert (by[held]["num_queries"], by[held]["success_rate"]) == (2, 0.5)
  assert by[held]["time_median_s"] == pytest.approx(0.5) and by[held]["cost_mean"] == 8.0
  assert (by["all"]["num_queries"], by["all"]["num_solved"]) == (5, 4)
  plain = benchmark_mbm.summarise(rows, budget=1.0, resolution=0.05)
  assert [r["family"] for r in plain] == ["box", "cage", "table_pick", "all"]
  # Only held-out families planned (e.g. a test set of them): no empty training record.
  only = benchmark_mbm.summarise(rows[2:4], budget=1.0, resolution=0.05, held_out=("cage",))
  assert [r["family"] for r in only] == ["cage", "all", held]


def test_the_benchmarked_families_can_be_a_subset():
  config = panda.get_config("tiny")
  config.data.mbm_dir = PANDA_MBM
  config.data.mbm_families = ("table_pick", "box")
  config.planner.mbm_per_family = 2
  assert [(p.family, p.index) for p in benchmark_mbm.test_problems(config)] == [
    ("box", 1), ("box", 2), ("table_pick", 1), ("table_pick", 2)
  ]  # fmt: skip
  config.planner.mbm_families = ("box",)  # E.g. only a held-out family's problems.
  assert [(p.family, p.index) for p in benchmark_mbm.test_problems(config)] == [
    ("box", 1), ("box", 2)
  ]  # fmt: skip
  config.planner.mbm_families = ("kitchen",)
  with pytest.raises(ValueError, match="config.planner.mbm_families"):
    benchmark_mbm.test_problems(config)


def test_mpnet_rows_count_their_collision_checks(problems, robot, monkeypatch, tmp_path):
  # MPNet NR, batched and HR on the three problems with an untrained PNet (the workdir's
  # ENet and PNet stand-ins: zero encodings, the freshly initialised PNet), small budgets.
  from mpnet_jax.experiment import builders
  from mpnet_jax.stages import train

  config = _config()
  config.planner.update(
    models=("pnet",), max_steps=8, num_replans=1, replan_steps=4, fallback_time=0.5
  )
  latent, size = config.enet.latent, config.data.cloud_size
  monkeypatch.setattr(
    benchmark_mbm, "problem_clouds", lambda config, ps: np.zeros((len(ps), size, 3), np.float32)
  )
  monkeypatch.setattr(
    train, "encode_clouds", lambda config, workdir, c: np.zeros((len(c), latent), np.float32)
  )
  pnet = builders.pnet_template(config).params
  model = benchmark_planners.PlanningModel("pnet", "PNet", None, pnet)
  monkeypatch.setattr(benchmark_planners, "load_models", lambda config, workdir, keys: [model])
  rows, _ = benchmark_mbm.mpnet_baselines(
    config, str(tmp_path), problems, robot, progress=False, rows_path=str(tmp_path / "rows.jsonl")
  )
  by = {(r["planner"], r["index"]): r for r in rows}
  assert len(by) == 3 * len(INDICES)
  for index in INDICES:
    nr, batched, hr = (by[name, index] for name in ("MPNet NR", "MPNet NR (batched)", "MPNet HR"))
    for r in (nr, batched, hr):
      assert isinstance(r["state_checks"], int) and isinstance(r["motion_checks"], int)
      # The start and goal; the start-goal segment, one per network call and a flag or more.
      assert r["state_checks"] >= 2 and r["motion_checks"] >= 2, r
    assert nr["valid"] == (index != 41)
    # One lane both: the batch's plan of the problem is its plan alone.
    assert (batched["state_checks"], batched["motion_checks"]) == (
      nr["state_checks"],
      nr["motion_checks"],
    )
    # HR adds its float64 checks (at least the two ends and a segment) to NR's.
    assert hr["state_checks"] >= nr["state_checks"] + 2
    assert hr["motion_checks"] > nr["motion_checks"]
  # The summary's means are over the valid problems, and the table shows them.
  records = benchmark_mbm.summarise(rows, budget=BUDGET, resolution=RESOLUTION)
  for record in records:
    mine = [r for r in rows if r["planner"] == record["planner"] and r["valid"]]
    assert record["num_valid"] == 2
    assert record["state_checks_mean"] == pytest.approx(np.mean([r["state_checks"] for r in mine]))
    assert record["motion_checks_mean"] == pytest.approx(
      np.mean([r["motion_checks"] for r in mine])
    )
  table = reporting.family_table(records)
  nr_all = next(r for r in records if r["planner"] == "MPNet NR" and r["family"] == "all")
  line = next(x for x in table.splitlines() if x.startswith("| MPNet NR | PNet | all |"))
  assert line.rstrip(" |").endswith(f"{nr_all['motion_checks_mean']:.4g}")


def test_planner_inputs_follow_each_problem_not_its_place(problems, monkeypatch):
  # A problem's cloud, encoding, key, ends and world are the same whichever problems are
  # selected with it and wherever it stands; `args` picks the rows asked for.
  from mpnet_jax.stages import train

  monkeypatch.setattr(train, "encode_clouds", lambda config, workdir, clouds: clouds.mean(1))
  config = _config()
  full = benchmark_mbm.planner_inputs(config, "unused", problems)
  alone = benchmark_mbm.planner_inputs(config, "unused", problems[::-1][:1])  # The last one.
  n = len(problems)
  assert full.clouds.shape == (n, config.data.cloud_size, 3)
  assert full.encodings.shape == (n, 3) and full.keys.shape[0] == n
  np.testing.assert_array_equal(full.clouds[-1], alone.clouds[0])
  np.testing.assert_array_equal(full.encodings[-1], alone.encodings[0])
  np.testing.assert_array_equal(full.keys[-1], alone.keys[0])
  assert len({tuple(np.asarray(k).ravel()) for k in full.keys}) == n
  params, enc, starts, goals, world, keys = full.args("params", [n - 1, 0])
  assert params == "params"
  np.testing.assert_array_equal(enc, full.encodings[[n - 1, 0]])
  np.testing.assert_array_equal(starts[0], np.float32(problems[-1].start))
  np.testing.assert_array_equal(goals[1], np.float32(problems[0].goal))
  last = jax.tree_util.tree_map(lambda a: a[n - 1], full.worlds)
  leaves = jax.tree_util.tree_leaves
  for got, want in zip(leaves(world), leaves(last), strict=True):
    np.testing.assert_array_equal(np.asarray(got)[0], np.asarray(want))
  np.testing.assert_array_equal(keys, full.keys[np.asarray([n - 1, 0])])
