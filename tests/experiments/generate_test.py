"""Smoke test of `python -m experiments.main --mode=generate` and of the configs."""

import os
import subprocess
import sys

import numpy as np
import pytest

from experiments.configs import complex3d, panda, simple2d
from mpnet_jax import data
from mpnet_jax.core import metrics
from mpnet_jax.experiment import variants

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_launcher_generate_tiny(tmp_path):
  cmd = [
    sys.executable,
    "-m",
    "experiments.main",
    "--config=experiments/configs/simple2d.py:tiny",
    f"--workdir={tmp_path}",
    "--mode=generate",
    "--config.data.num_seen_envs=2",
    "--config.data.num_unseen_envs=1",
    "--config.data.num_train_paths=4",
    "--config.data.num_enet_clouds=3",
    "--config.data.num_workers=1",
  ]
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
  assert proc.returncode == 0, proc.stderr[-3000:]
  ds = data.load_dataset(tmp_path / "dataset")
  np.testing.assert_array_equal(ds.seen_envs, [0, 1])
  np.testing.assert_array_equal(ds.unseen_envs, [2])
  np.testing.assert_array_equal(ds.split_counts, [[4, 5, 5], [4, 5, 5], [0, 5, 5]])
  assert ds.enet_clouds.shape == (3, 1400, 2)
  assert ds.config["data"]["num_train_paths"] == 4 and ds.config["seed"] == 0
  for row in range(3):
    for j in range(int(ds.split_counts[row].sum())):
      n = int(ds.path_lengths[row, j])
      assert not bool(
        np.asarray(
          metrics.path_in_collision(ds.paths[row, j, :n], ds.box_centers[row], ds.box_sizes[row])
        )
      )


def test_launcher_rejects_unknown_mode(tmp_path):
  cmd = [
    sys.executable,
    "-m",
    "experiments.main",
    "--config=experiments/configs/simple2d.py:tiny",
    f"--workdir={tmp_path}",
    "--mode=nonsense",
  ]
  proc = subprocess.run(
    cmd,
    cwd=ROOT,
    env=dict(os.environ, JAX_PLATFORMS="cpu"),
    capture_output=True,
    text=True,
    timeout=120,
  )
  assert proc.returncode == 1, proc.stderr[-3000:]
  # absl's flag parser refuses it before main runs (no traceback), listing the modes.
  assert "Flags parsing error: flag --mode=nonsense: value should be one of <generate|" in (
    proc.stderr
  )
  assert "Traceback" not in proc.stderr and not os.path.exists(tmp_path / "dataset")


@pytest.mark.parametrize("module", [simple2d, complex3d])
def test_config_variants(module):
  paper = module.get_config("paper")
  assert module.get_config().to_dict() == paper.to_dict()
  d = paper.data
  assert (d.num_seen_envs, d.num_unseen_envs) == (100, 10)
  assert (d.num_train_paths, d.num_val_paths, d.num_test_paths) == (4000, 100, 500)
  assert (d.num_unseen_val_paths, d.num_unseen_test_paths) == (100, 500)
  assert d.num_enet_clouds == 30000 and d.expert == "rrt_star"
  tiny, small = module.get_config("tiny"), module.get_config("small")
  assert tiny.data.num_seen_envs < small.data.num_seen_envs < paper.data.num_seen_envs
  assert {"seed", "dim", "env", "data", "enet", "pnet", "rollout", "adapt", "eval"} <= set(tiny)
  # The seed's numbers in the paper variant.
  assert (paper.enet.epochs, paper.pnet.epochs) == (400, 500)
  assert (paper.adapt.alpha, paper.adapt.clipnorm) == (1e-4, 25.0)
  assert tuple(paper.adapt.rhos) == (0.5, 1.0, 2.0) and tuple(paper.adapt.steps) == (1, 5, 10)
  assert paper.enet.latent == (28 if paper.dim == 2 else 60)
  assert tiny.dim == (2 if module is simple2d else 3) and tiny.env == module.__name__.split(".")[-1]
  with pytest.raises(ValueError, match="variant"):
    module.get_config("huge")


@pytest.mark.parametrize("module", [simple2d, complex3d, panda])
def test_tiny_demo_shows_each_capability_once_and_small_runs_the_study(module):
  tiny = [variants.MetaVariant.parse(v) for v in module.get_config("tiny").pipeline.meta_variants]
  # Each method once (MAML second order), every collision term, the multi-step loss.
  assert sorted(v.method for v in tiny) == sorted(variants.META_METHODS)
  assert {v.collision for v in tiny} == set(variants.META_COLLISIONS)
  assert [v.method for v in tiny if v.msl] == ["maml"]
  maml = next(v for v in tiny if v.method == "maml").configure(module.get_config("tiny"))
  assert (maml.meta.method, maml.meta.msl) == ("maml", True)  # Second order, through MSL.
  # The study's full list (every option: rho, t, step, opt) belongs to small and the default.
  study = module.get_config("small").pipeline.meta_variants
  assert tuple(study) == tuple(module.get_config("default").pipeline.meta_variants)
  assert len(study) == 12 and len(tiny) == 4
  options = {key for v in map(variants.MetaVariant.parse, study) for key, _ in v.options}
  assert options == set(variants.VARIANT_OPTIONS)
