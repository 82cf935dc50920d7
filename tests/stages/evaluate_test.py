"""Unit tests of stages.evaluate's host-side helpers (the loops run in the pipeline tests)."""

import chex
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from mpnet_jax.experiment import builders, tasks, variants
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


@pytest.mark.parametrize(
  "spec, shares",
  [
    ("fomaml", True),
    ("maml:msl", True),
    ("reptile:step=1", True),
    ("fomaml:rho=0.5", True),
    ("fomaml:opt=adam", True),
    ("maml:t=0.1", False),  # Its own soft-min L_adapt.
    ("metasgd", False),  # Learned inner rates.
    ("fomaml:rnet", False),  # Learned collision terms.
    ("reptile:cnet", False),
  ],
)
def test_analytic_models_adapt_as_adapted_pnet(spec, shares):
  from experiments.configs import simple2d
  from tests.experiment.builders_test import _tiny_problem_setup

  cfg, params, task = _tiny_problem_setup()
  variant = variants.MetaVariant.parse(spec)
  assert evaluate.adapts_as_pnet(cfg, variant) == shares
  soft = simple2d.get_config("tiny")
  soft.adapt.temperature = 0.1  # Adapted PNet with the soft min: only `maml:t=0.1` shares it.
  assert evaluate.adapts_as_pnet(soft, variant) == (spec == "maml:t=0.1")
  if not shares:
    return
  # The same computation: the variant's own test-time adaptation and Adapted PNet's at the
  # variant's rho trace to the same program ...
  rho = variant.rho if variant.rho is not None else cfg.meta.rho
  own = builders.make_meta_problem(variant.configure(cfg), variant, remat=False)
  adapt = lambda problem: (
    lambda p: builders.adapt_to_task(problem, builders.MetaParams(pnet=p), task, steps=2)
  )
  program = lambda problem: str(jax.make_jaxpr(adapt(problem))(params))
  assert program(own) == program(builders.pnet_problem(cfg, float(rho)))
  if spec == "fomaml:rho=0.5":
    # ... and give the same numbers with rho traced, as `pnet_evaluator` runs it.
    shared = jax.jit(
      lambda p, r: builders.adapt_to_task(
        builders.pnet_problem(cfg, r), builders.MetaParams(pnet=p), task, steps=2
      )
    )(params, jnp.float32(rho))
    # To float32 rounding of the summed steps (a bias of 7.4e-6 differed by 3.3e-11 on an
    # AMD EPYC core): two compiled programs.
    chex.assert_trees_all_close(shared, jax.jit(adapt(own))(params), rtol=1e-6, atol=1e-9)
