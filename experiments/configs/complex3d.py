"""Complex3D (MPNet's 3D box worlds) experiment config.

`get_config()` holds the paper's numbers; variants are overrides on it
(`--config=experiments/configs/complex3d.py:<variant>`):

- `default` / `paper`: MPNet's counts (100 seen environments with
  4000/100/500 train/val/test paths, 10 unseen with 100/500, 30000 ENet
  clouds) and MPNet's expert, OMPL's RRT*.
- `small`: 20 seen x (200/20/20), 5 unseen x (20/20), 1000 ENet clouds, the
  PRM* roadmap expert. Minutes on 2 cores.
- `tiny`: 4 seen x (20/5/5), 2 unseen x (5/5), 50 ENet clouds, a small
  roadmap. Seconds; for tests and smoke runs.
"""

import ml_collections

from experiments.configs import simple2d, training


def paper() -> ml_collections.ConfigDict:
  """The paper's config (MPNet's counts and expert)."""
  config = ml_collections.ConfigDict()
  config.seed = 0
  config.dim = 3
  config.env = "complex3d"
  config.data = simple2d.get_data_config()
  config.data.roadmap.num_nodes = 2000
  return training.add_training_configs(config)


def small(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  config.data.update(simple2d.SMALL_COUNTS)
  config.data.expert = "roadmap"
  return training.small(config)


def tiny(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  config.data.update(simple2d.TINY_COUNTS)
  config.data.expert = "roadmap"
  config.data.roadmap.num_nodes = 500
  return training.tiny(config)


VARIANTS = {"default": lambda c: c, "paper": lambda c: c, "small": small, "tiny": tiny}


def get_config(variant: str = "default") -> ml_collections.ConfigDict:
  """The paper's config with the overrides of `variant` ('default', 'paper', 'small', 'tiny')."""
  return training.select_variant("complex3d", paper, VARIANTS, variant)
