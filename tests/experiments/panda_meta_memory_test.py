"""The Panda meta-step program (`experiments.panda_meta_memory`) on the tiny config."""

import os

import jax
import numpy as np
import pytest

from experiments import panda_meta_memory
from mpnet_jax.experiment import builders
from tests.shared_data import PANDA_MBM

pytestmark = pytest.mark.skipif(
  not os.path.isfile(os.path.join(PANDA_MBM, "problems.tar.bz2")),
  reason=f"MotionBenchMaker's problems are not in {PANDA_MBM}",
)


def test_the_meta_step_is_training_s_on_motionbenchmaker_scenes():
  step, params, batch, config = panda_meta_memory.build("maml", "tiny", PANDA_MBM)
  m, r = config.meta, config.rollout
  robot = builders.world_robot(config)
  assert batch.starts.shape == (m.tasks_per_step, m.paths_per_task, 7)
  assert batch.expert.shape == (m.tasks_per_step, m.paths_per_task, r.num_points, 7)
  assert batch.cloud.shape == (m.tasks_per_step, config.data.cloud_size, 3)
  assert batch.grid is not None  # The training path: the nearest-point grid.
  lo, hi = np.asarray(robot.lower), np.asarray(robot.upper)
  assert np.all((np.asarray(batch.starts) >= lo) & (np.asarray(batch.starts) <= hi))
  # The step is the one meta-training differentiates: MAML, order 2, through FK.
  assert builders.make_meta_problem(config).order == 2
  loss, grads = jax.jit(step)(params, batch)
  assert np.isfinite(float(loss)) and float(loss) > 0
  norms = [float(np.linalg.norm(g)) for g in jax.tree_util.tree_leaves(grads.pnet)]
  assert all(np.isfinite(norms)) and max(norms) > 0
