"""Tests of `mpnet_jax.runtime.sharding`: meshes, batch placement, and equality with one device.

The multi-device checks run in a subprocess with
`XLA_FLAGS=--xla_force_host_platform_device_count=2` (the flag must be set
before JAX starts), in float64: there the sharded meta-steps (MAML and
Reptile) and a data-parallel PNet step give one device's numbers to 1e-10. In
float32 they differ by rounding: the tiny rollouts are so sensitive that a
1e-7 relative change of PNet's weights moves the meta-loss by ~3e-4, and two
devices sum in another order (see the README's sharding section). The
launcher's two-device `--mode=meta_train` is compared with one device, in
float64 and on the same meta-batches, in `stages/meta_train_test.py`.
"""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax.runtime import sharding

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_make_mesh_rejects_more_devices_than_there_are():
  with pytest.raises(ValueError, match="xla_force_host_platform_device_count"):
    sharding.make_mesh(len(jax.devices()) + 1)
  assert sharding.make_mesh().size == len(jax.devices())


def test_check_divisible_names_the_field():
  mesh = sharding.make_mesh(1)
  sharding.check_divisible(3, mesh, "x")

  class Two:
    size = 2

  with pytest.raises(ValueError, match="config.meta.tasks_per_step is 3.*multiple of 2"):
    sharding.check_divisible(3, Two(), "config.meta.tasks_per_step")


def test_one_device_is_the_plain_path():
  mesh = sharding.make_mesh(1)
  fn = lambda p, t: jnp.mean(t) * p
  assert sharding.task_parallel(fn, mesh) is fn
  batch = {"x": np.arange(6.0).reshape(3, 2), "scalar": np.float32(1.0)}
  placed = sharding.shard_batch(batch, mesh)
  np.testing.assert_array_equal(placed["x"], batch["x"])
  assert placed["scalar"].shape == ()


_TWO_DEVICES = textwrap.dedent(
  """
  import jax
  jax.config.update("jax_enable_x64", True)
  import jax.numpy as jnp
  import numpy as np
  import optax
  from experiments import jax_step
  from experiments import workload as workload_lib
  from experiments.configs import simple2d
  from mpnet_jax.experiment import builders
  from mpnet_jax.runtime import sharding
  from mpnet_jax.stages import meta_train, train

  assert len(jax.devices()) == 2, jax.devices()
  mesh = sharding.make_mesh()
  # Floating leaves to float64 (the grid's candidate indices stay integers).
  f64 = lambda t: jax.tree_util.tree_map(
    lambda x: jnp.asarray(x, jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x, t
  )
  w = workload_lib.Workload(num_tasks=4, num_paths=3, rollout_steps=4, inner_steps=2,
                            num_points=16, cloud_size=32, hidden=(16, 8))
  # MAML covers the gradient methods' path (task_parallel around meta_value_and_grad),
  # Reptile its own (the vmapped adaptation, per-task outputs concatenated).
  for method in ("maml", "reptile"):
    config = workload_lib.benchmark_config(method, w)
    config.meta.reptile_step_size = 0.5
    problem = builders.make_meta_problem(config)
    params, tasks = jax_step.build_meta_step("fomaml", w)[1]
    state = builders.meta_state(config, builders.init_meta_params(config, f64(params.pnet)))
    tasks = f64(tasks)
    results = []
    for m in (None, mesh):
      step = jax.jit(meta_train.meta_step_from_config(config, problem, m))
      s = state if m is None else sharding.replicate(state, m)
      t = tasks if m is None else sharding.shard_batch(tasks, m)
      losses = []
      for _ in range(2):
        s, metrics = step(s, t)
        losses.append(float(metrics["loss"]))
      results.append((losses, jax.device_get(s.params.pnet)))
    (l1, p1), (l2, p2) = results
    np.testing.assert_allclose(l2, l1, rtol=1e-10)
    for a, b in zip(jax.tree_util.tree_leaves(p1), jax.tree_util.tree_leaves(p2)):
      np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-12)
    assert l1[0] != l1[1]  # The first step moved the parameters.
    print(method, "ok", l1)

  # Data-parallel pre-training: PNet's step on a batch split over the devices.
  config.pnet.num_dropout_layers = 2  # Dropout on: its masks must not depend on the split.
  pnet = builders.build_pnet(config)
  tx = optax.adagrad(1e-2)
  step, _ = train.make_pnet_step(pnet, tx)
  rng = np.random.default_rng(0)
  batch = (rng.normal(size=(8, 28 + 4)), rng.normal(size=(8, 2)))
  state = builders.pnet_template(config)
  state = state._replace(params=f64(params.pnet), opt_state=f64(tx.init(f64(params.pnet))))
  one, _ = jax.jit(step)(state, f64(batch))
  two, _ = jax.jit(step)(sharding.replicate(state, mesh), sharding.shard_batch(f64(batch), mesh))
  assert len(jax.tree_util.tree_leaves(two.params)[0].sharding.device_set) == 2
  for a, b in zip(jax.tree_util.tree_leaves(one.params), jax.tree_util.tree_leaves(two.params)):
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-10, atol=1e-12)
  print("pnet ok")
  """
)


def test_two_devices_give_one_devices_meta_steps_in_f64():
  # The session's XLA flags (conftest.py) and two forced host devices.
  flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
  env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
  env["PYTHONPATH"] = os.pathsep.join(p for p in (ROOT, env.get("PYTHONPATH")) if p)
  proc = subprocess.run(
    [sys.executable, "-c", _TWO_DEVICES],
    cwd=ROOT,
    env=env,
    capture_output=True,
    text=True,
    timeout=600,
  )
  assert proc.returncode == 0, proc.stderr[-4000:]
  for name in ("maml", "reptile", "pnet"):
    assert f"{name} ok" in proc.stdout
