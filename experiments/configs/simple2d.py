"""Simple2D (MPNet's 2D box worlds) experiment config.

`get_config()` holds the paper's numbers; variants are overrides on it
(`--config=experiments/configs/simple2d.py:<variant>`):

- `default` / `paper`: MPNet's counts (100 seen environments with
  4000/100/500 train/val/test paths, 10 unseen with 100/500, 30000 ENet
  clouds) and MPNet's expert, OMPL's RRT*.
- `small`: 20 seen x (200/20/20), 5 unseen x (20/20), 1000 ENet clouds, the
  exact visibility-graph expert. Minutes on 2 cores.
- `tiny`: 4 seen x (20/5/5), 2 unseen x (5/5), 50 ENet clouds, the visibility
  expert. Seconds; for tests and smoke runs.
"""

import ml_collections

from experiments.configs import training


def get_data_config() -> ml_collections.ConfigDict:
  """The `data` sub-config with MPNet's (paper) values."""
  data = ml_collections.ConfigDict()
  # Seed of the worlds' layouts: the 20 candidate centres and the permutation of
  # their combinations, in 2D (unless `mpnet_layouts` is set) and in 3D.
  data.env_seed = 0
  # Simple2D only. '': layouts from the project's generator (seeded by `env_seed`).
  # A folder holding MPNet's obs.dat and obs_perm2.dat (from MPNet's repository,
  # github.com/ahq1993/MPNet): exactly MPNet's environments. Part of the dataset's
  # fingerprint, with a digest of the files.
  data.mpnet_layouts = ""
  data.num_seen_envs = 100
  data.num_unseen_envs = 10
  data.num_train_paths = 4000
  data.num_val_paths = 100
  data.num_test_paths = 500
  data.num_unseen_val_paths = 100
  data.num_unseen_test_paths = 500
  data.num_enet_clouds = 30000
  # 'visibility' (2D, exact shortest), 'roadmap' (PRM*) or 'rrt_star' (OMPL).
  data.expert = "rrt_star"
  # Margin every expert path keeps from the boxes (0: touching-free only).
  data.clearance = 0.0
  # Pad width W of the paths; longer expert paths are resampled.
  data.max_waypoints = 32
  # Generation processes; 0 means one per CPU core.
  data.num_workers = 0
  # 'i/n': this machine makes environments k (in id order, seen then unseen) with
  # k % n == i, and ENet chunks c with c % n == i ('' or '0/1': all). Every file
  # is atomic and independent, so n machines sharing the directory (or whose
  # directories are merged) make the whole dataset; a final unsharded run checks it.
  data.shard = ""
  # Options of each expert (only the chosen one is used).
  data.visibility = ml_collections.ConfigDict({"margin": 1e-3})
  data.roadmap = ml_collections.ConfigDict(
    {"num_nodes": 1000, "k": 0, "connect_k": 0, "margin": 1e-3, "shortcut_passes": 2}
  )
  data.rrt_star = ml_collections.ConfigDict(
    {
      "max_iterations": 3000,  # Deterministic budget per path.
      "time_limit": 0.0,  # Seconds per path; 0 disables (not deterministic).
      "planner_range": 0.0,  # 0 keeps OMPL's default.
      "goal_bias": 0.05,
      "simplify": True,
      "margin": 3e-2,
    }
  )
  return data


# Environment and path counts of the small variants (the paper's are in `get_data_config`).
SMALL_COUNTS = dict(
  num_seen_envs=20,
  num_unseen_envs=5,
  num_train_paths=200,
  num_val_paths=20,
  num_test_paths=20,
  num_unseen_val_paths=20,
  num_unseen_test_paths=20,
  num_enet_clouds=1000,
)
TINY_COUNTS = dict(
  SMALL_COUNTS,
  num_seen_envs=4,
  num_unseen_envs=2,
  num_train_paths=20,
  num_val_paths=5,
  num_test_paths=5,
  num_unseen_val_paths=5,
  num_unseen_test_paths=5,
  num_enet_clouds=50,
)


def paper() -> ml_collections.ConfigDict:
  """The paper's config (MPNet's counts and expert)."""
  config = ml_collections.ConfigDict()
  config.seed = 0
  config.dim = 2
  config.env = "simple2d"
  config.data = get_data_config()
  return training.add_training_configs(config)


def small(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  config.data.update(SMALL_COUNTS)
  config.data.expert = "visibility"
  return training.small(config)


def tiny(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  config.data.update(TINY_COUNTS)
  config.data.expert = "visibility"
  return training.tiny(config)


VARIANTS = {"default": lambda c: c, "paper": lambda c: c, "small": small, "tiny": tiny}


def get_config(variant: str = "default") -> ml_collections.ConfigDict:
  """The paper's config with the overrides of `variant` ('default', 'paper', 'small', 'tiny')."""
  return training.select_variant("simple2d", paper, VARIANTS, variant)
