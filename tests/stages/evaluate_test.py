"""Unit tests of stages.evaluate's host-side helpers (the loops run in the pipeline tests)."""

import ml_collections
import numpy as np
import pytest

from mpnet_jax.experiment import tasks
from mpnet_jax.stages import evaluate


def _split(env_ids, eps):
  return tasks.SplitProblems(
    task=None,
    expert=None,
    expert_mask=None,
    path_mask=np.ones((len(env_ids), 1), bool),
    epsilon=np.asarray(eps, np.float32),
    box_centers=None,
    box_sizes=None,
    env_ids=np.asarray(env_ids),
  )


def _config(epsilon):
  return ml_collections.ConfigDict({"eval": {"epsilon": epsilon}})


def test_collision_epsilon_per_env_per_dataset_or_fixed():
  seen, unseen = _split([0, 1, 2], [0.1, 0.2, 0.3]), _split([7, 8], [0.4, 1.0])
  env = evaluate.collision_epsilon(_config("env"), [seen, unseen])
  np.testing.assert_array_equal(env[0].epsilon, seen.epsilon)
  # 'dataset': one value, the mean over every environment, in both splits.
  ds = evaluate.collision_epsilon(_config("dataset"), [seen, unseen])
  for s, n in zip(ds, (3, 2), strict=True):
    np.testing.assert_allclose(s.epsilon, np.full(n, 0.4), rtol=1e-6)
  # An environment in two splits (a seen one's val and test rows) counts once.
  twice = evaluate.collision_epsilon(_config("dataset"), [seen, _split([2], [0.3])])
  np.testing.assert_allclose(twice[1].epsilon, [0.2], rtol=1e-6)
  fixed = evaluate.collision_epsilon(_config(0.02), [seen])
  np.testing.assert_allclose(fixed[0].epsilon, np.full(3, 0.02))
  for bad in ("cloud", -1.0, 0, True):
    with pytest.raises(ValueError, match="config.eval.epsilon"):
      evaluate.collision_epsilon(_config(bad), [seen])
