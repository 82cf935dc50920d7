"""Tests for experiments/torch_reference.py: the PyTorch meta-step is the JAX benchmark's.

The equality tests run JAX's `jax_step.build_meta_step` (the library's
`meta_value_and_grad`) and `torch_reference.torch_meta_step` on the same
parameters and tasks in float64, and require the meta-loss to agree to a
relative 1e-10 and every gradient element to 1e-8 of the gradient's largest
element (observed: 1e-15 and 2e-14, as close as JAX is to itself under other
compiler options). Two paths per task are given goals that the rollout
reaches, at the first and at a later step, so that the goal-reached masking,
the goal padding and the merge rule near the goal are exercised as well as the
unreached paths.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from experiments import jax_step  # noqa: E402
from experiments import torch_reference as tr  # noqa: E402
from experiments import workload as workload_lib  # noqa: E402

WORKLOAD = workload_lib.Workload(
  num_tasks=2,
  num_paths=4,
  rollout_steps=6,
  inner_steps=2,
  num_points=32,
  cloud_size=64,
  hidden=(32, 16),
)
LOSS_RTOL = 1e-10
GRAD_TOL = 1e-8  # Of the largest gradient element.
# XLA:CPU options that cut the JAX step's compile time about fivefold (to 2-4 s of
# CPU); they change the code generated for the same HLO, not what it computes.
FAST_COMPILE = {
  "xla_cpu_use_fusion_emitters": False,
  "xla_backend_optimization_level": 0,
  "xla_llvm_disable_expensive_passes": True,
}


def _reached_steps(params, task, goals, options):
  """`[P]` the step at which each rollout first reaches its goal (0: not before the last)."""
  _, mask = tr.rollout_batch(
    params,
    task["encoding"],
    task["starts"],
    goals,
    num_steps=options["rollout_steps"],
    goal_tolerance=options["goal_tolerance"],
  )
  real = mask[:, 1:-1].sum(-1)  # Predictions plus the first goal point.
  return torch.where(real <= options["rollout_steps"] - 1, real - 1, 0)


def _with_reached_goals(params, tasks, options):
  """`tasks` with path 0's goal reached at step 1 and path 1's at step 2 or later.

  The goals are chosen from a grid around the origin, where the fresh PNet's
  rollouts settle; the experts are the straight segments to the new goals.
  """
  t_params = tr.params_from_jax(params, torch.float64)
  t_tasks = tr.tasks_from_jax(tasks, torch.float64)
  side = torch.linspace(-4.0, 4.0, 41, dtype=torch.float64)
  grid = torch.stack(torch.meshgrid(side, side, indexing="ij"), dim=-1).reshape(-1, 2)
  goals = np.array(tasks.goals)
  for k in range(WORKLOAD.num_tasks):
    task = {f: x[k] for f, x in t_tasks.items()}
    for path, later in ((0, False), (1, True)):
      starts = task["starts"][path].expand(len(grid), -1)
      steps = _reached_steps(t_params, dict(task, starts=starts), grid, options)
      ok = steps >= 2 if later else steps == 1
      assert ok.any(), (k, path)
      goals[k, path] = grid[torch.argmax(torch.where(ok, steps, -1))].numpy()
  frac = np.linspace(0.0, 1.0, WORKLOAD.num_points)[:, None]
  starts = np.asarray(tasks.starts)
  expert = starts[:, :, None] + frac * (goals - starts)[:, :, None]
  return tasks._replace(goals=jnp.asarray(goals), expert=jnp.asarray(expert, goals.dtype))


@pytest.mark.parametrize("method", ["fomaml", "maml"])
def test_torch_meta_step_equals_jax_in_float64(method, x64):
  step, (params, tasks), order = jax_step.build_meta_step(method, WORKLOAD)
  options = tr.step_options(method, WORKLOAD)
  assert options["order"] == order
  to64 = lambda tree: jax.tree.map(
    lambda x: jnp.asarray(x, jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree
  )
  params, tasks = to64(params), to64(tasks)
  tasks = _with_reached_goals(params, tasks, options)
  t_params = tr.params_from_jax(params, torch.float64)
  t_tasks = tr.tasks_from_jax(tasks, torch.float64)
  for k in range(WORKLOAD.num_tasks):
    task = {f: x[k] for f, x in t_tasks.items()}
    steps = _reached_steps(t_params, task, task["goals"], options)
    assert steps[0] == 1 and steps[1] >= 2 and (steps[2:] == 0).all(), steps

  loss, grads = (
    jax.jit(step).lower(params, tasks).compile(compiler_options=FAST_COMPILE)(params, tasks)
  )
  t_loss, t_grads = tr.torch_meta_step(t_params, t_tasks, **options)

  assert t_loss.dtype == torch.float64
  assert float(t_loss) == pytest.approx(float(loss), rel=LOSS_RTOL)
  expected = jax.tree.map(np.asarray, grads.pnet)
  got = tr.params_to_flax(t_grads)
  assert jax.tree.structure(got) == jax.tree.structure(expected)
  scale = max(float(np.max(np.abs(g))) for g in jax.tree.leaves(expected))
  for path, e in jax.tree_util.tree_flatten_with_path(expected)[0]:
    g = got[path[0].key][path[1].key]
    np.testing.assert_allclose(g, e, rtol=0, atol=GRAD_TOL * scale, err_msg=str(path))


def test_measure_torch_isolated_record():
  workload = workload_lib.Workload(
    num_tasks=2,
    num_paths=3,
    rollout_steps=3,
    inner_steps=2,
    num_points=8,
    cloud_size=14,
    hidden=(8,),
  )
  record = tr.measure_torch_isolated("maml", workload, repeats=2, warmup=0, num_threads=1)
  assert record["method"] == "maml" and record["order"] == 2
  assert len(record["seconds_all"]) == 2 and record["seconds"] > 0
  assert record["peak_rss_gb"] >= record["input_rss_gb"] > 0
  assert record["num_threads"] == 1 and record["torch_version"] == torch.__version__
  assert record["dtype"] == "float32" and record["gflops"] > 0
  # The child got the benchmark's inputs: its loss is this process's on them.
  params, tasks, options = tr.jax_inputs("maml", workload)
  loss, grads = tr.torch_meta_step(
    [torch.from_numpy(p) for p in params],
    {f: torch.from_numpy(x) for f, x in tasks.items()},
    **options,
  )
  assert record["meta_loss"] == pytest.approx(float(loss), rel=1e-5)
  grad_norm = math.sqrt(sum(float(torch.sum(g**2)) for g in grads))
  assert record["grad_norm"] == pytest.approx(grad_norm, rel=1e-4)
  with pytest.raises(ValueError, match="method"):
    tr.step_options("metasgd", workload)


def test_isolated_child_never_imports_jax(monkeypatch, capfd):
  # The real isolated run, its child program extended by a check of its own modules.
  check = (
    "; loaded = sorted(m for m in sys.modules if m.partition('.')[0] in "
    "('jax', 'jaxlib', 'flax', 'optax', 'mpnet_jax')); "
    "assert 'jax' not in sys.modules and not loaded, loaded; "
    "print('child without JAX:', len(sys.modules), 'modules')"
  )
  monkeypatch.setattr(tr, "_CHILD_CODE", tr._CHILD_CODE + check)
  workload = workload_lib.Workload(
    num_tasks=1,
    num_paths=2,
    rollout_steps=2,
    inner_steps=1,
    num_points=8,
    cloud_size=7,
    hidden=(4,),
  )
  record = tr.measure_torch_isolated("fomaml", workload, repeats=1, warmup=0, num_threads=1)
  assert record["method"] == "fomaml" and math.isfinite(record["meta_loss"])
  assert "child without JAX:" in capfd.readouterr().out
