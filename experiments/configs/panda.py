"""The Franka Panda in joint space on MotionBenchMaker's problems.

The robot files and the 700 problems (7 families x 100) are read from
`config.data.mbm_dir` (`panda_spherized.urdf`, `panda.srdf`,
`problems.tar.bz2`; `make mbm-data` fetches them into `~/.cache/mpnet_jax/panda_mbm`,
see `../shared/panda_mbm/README.md`). The environment variable `MPNET_MBM_DIR`
overrides the default folder.

`--mode=generate` makes expert data: new scenes of each family
(`mpnet_jax.data.mbm_scenes`), start and goal pairs drawn like the family's
requests, and OMPL's simplified RRT-Connect paths. `--mode=pretrain_enet` and
`--mode=pretrain_pnet` pre-train MPNet on it through the point worlds' code,
with the training sub-configs of `experiments.configs.training`: ENet encodes
the `[M, 3]` cloud (`workspace_dim` = 3, MPNet's 3D widths), PNet maps
`[encoding, q, q_goal]` to the next of the 7 joints (`dim` = 7), as a mixture
of 16 modes (`pnet.mixture_components`; 0 gives the seed's MSE PNet). The Panda
has no ENet cloud set yet, so ENet trains on the seen scenes' clouds
(`enet.train_clouds = 'seen'`). `--mode=adapt_eval`, `meta_train` and
`evaluate` run the seed's study in joint space: `L_adapt` sums the collision
term over the arm's 59 spheres and adds `adapt.limit_weight` times the path's
excursion past the joint limits; the exact collision rate re-checks the
waypoints through the spheres against each scene's primitives at
`data.resolution`. `--mode=benchmark_planners` runs OMPL's planners on
MotionBenchMaker's problems, which are the test set and are never trained
on, and MPNet NR and HR with each of `planner.models` on the same problems
(each scene's cloud sampled as the training scenes' are); its records add a
`family` field. `plan` and `pretrain_cnet` (so the CNet variants) are not yet
available for the Panda.

Variants (`--config=experiments/configs/panda.py:<variant>`):

- `default` / `small`: the study size: 70 seen scenes of the five training
  families (14 each) x (20 train, 2 val, 2 test) paths, and 2 unseen scenes
  of each of the 7 families x (2, 2), so `cage` and `bookshelf_thin`
  (`data.held_out_families`) have only unseen scenes: 1,736 expert paths,
  generated in 10 min 23 s with 2 workers (another job on one of the 2
  cores for most of it);
  every problem of the benchmark; the training sizes of `training.small`.
- `tiny`: 2 seen and 1 unseen `table_pick` scenes with a few paths; the
  first 2 `table_pick` problems; the toy models of `training.tiny`. About a
  minute; for tests and smoke runs.
"""

import os

import ml_collections

from experiments.configs import training
from mpnet_jax.data import mbm


def default_mbm_dir() -> str:
  """`$MPNET_MBM_DIR`, else the cache folder `make mbm-data` fills."""
  return os.environ.get("MPNET_MBM_DIR") or os.path.expanduser("~/.cache/mpnet_jax/panda_mbm")


def _panda() -> ml_collections.ConfigDict:
  """The study-size Panda fields, without the training sub-configs."""
  config = ml_collections.ConfigDict()
  config.seed = 0
  config.robot = "panda"
  config.env = "panda_mbm"
  config.dim = 7  # Joint space: PNet's output, the paths' configurations.
  config.workspace_dim = 3  # The clouds' points: ENet's input is cloud_size * 3 wide.
  config.watchdog_seconds = 3600.0

  config.data = ml_collections.ConfigDict()
  config.data.mbm_dir = default_mbm_dir()
  config.data.mbm_families = mbm.FAMILIES
  # Families no seen (training) scene is drawn from: their scenes are all unseen, and the
  # study reports them apart (`held_out` split; `mbm_scenes.env_family`). () holds none out.
  config.data.held_out_families = ()
  # Obstacle padding of every collision check (m); 0 as MotionBenchMaker and VAMP.
  config.data.margin = 0.0
  config.data.env_seed = 0
  # Scenes per family: `num_seen_envs` and `num_unseen_envs` count scenes over all
  # families (environment i is of family i % len(mbm_families)).
  config.data.num_seen_envs = 70
  config.data.num_unseen_envs = 14
  config.data.num_train_paths = 20
  config.data.num_val_paths = 2
  config.data.num_test_paths = 2
  config.data.num_unseen_val_paths = 2
  config.data.num_unseen_test_paths = 2
  config.data.num_enet_clouds = 0
  # Spread of the new scenes about the family's mean, in units of the spread of
  # MotionBenchMaker's 100 scenes (1: the same spread).
  config.data.scene_spread = 1.0
  # Start and goal: a random problem's of the family, plus Gaussian joint noise (rad).
  config.data.query_noise = 0.1
  config.data.cloud_size = 2000
  # A camera position [x, y, z] (m) that sees the scene; () keeps every exposed surface.
  config.data.camera = ()
  config.data.expert = "rrt_connect"  # OMPL's RRT-Connect, simplified.
  config.data.expert_time = 5.0  # Seconds per expert query.
  config.data.resolution = 0.05  # Joint-space step (rad, max-norm) of every motion check.
  config.data.max_waypoints = 32
  config.data.num_workers = 0  # 0: one per CPU core.
  config.data.shard = ""

  config.planner = ml_collections.ConfigDict()
  config.planner.classical = ("rrt_connect", "bit_star", "informed_rrt_star")
  config.planner.classical_time = 10.0  # OMPL's budget per problem (seconds).
  config.planner.resolution = 0.05  # The motion validator's joint-space step (rad).
  config.planner.mbm_per_family = 0  # Problems per family; 0: all 100.
  # Lanes of each device's pool in the batched rows: the arm's pooled checks make a step
  # with many lanes cost their own work, so many lanes pay (README: the lanes table).
  config.planner.lanes = 32
  # The families whose problems are benchmarked; (): `data.mbm_families`.
  config.planner.mbm_families = ()
  config.planner.num_workers = 2
  return config


def _with_training(config: ml_collections.ConfigDict, shrink) -> ml_collections.ConfigDict:
  """`config` with the training sub-configs (`training.add_training_configs`, then `shrink`).

  The Panda's own planner fields (OMPL's baselines on MotionBenchMaker) are kept
  over the shared ones; the Panda has no ENet cloud set (`data.num_enet_clouds`
  = 0), so ENet trains on the seen scenes' clouds.
  """
  panda_planner = config.planner.to_dict()
  config = shrink(training.add_training_configs(config))
  for field, value in panda_planner.items():
    config.planner[field] = value
  config.enet.train_clouds = "seen"
  # The joint-limit term of L_adapt (rad of excursion past a limit, summed over the
  # resampled path's states); the point worlds have none. A departure from the seed.
  config.adapt.limit_weight = 1.0
  # The length (m) over which a sphere's collision cost sigmoid(-clearance / length) falls;
  # 1, the seed's sigmoid(-d), is nearly flat across the arm's reach.
  config.adapt.collision_length = 1.0
  # A mixture-density PNet of 16 modes (the seed: one MSE regression, 0). The next corner
  # of a detour around an obstacle is multimodal, and one regression averages the modes;
  # drawing a mode per replanning call raised NR on MotionBenchMaker from 37-44% to
  # 46-55% of the training families' problems over three seeds, with fewer motion checks
  # (README: "What limits NR on the arm").
  config.pnet.mixture_components = 16
  return config


# The study's held-out families (issue 21's example): trained on the other five.
SMALL_HELD_OUT = ("bookshelf_thin", "cage")


def small() -> ml_collections.ConfigDict:
  """The study-size Panda config, `cage` and `bookshelf_thin` held out of training."""
  config = _with_training(_panda(), training.small)
  config.data.held_out_families = SMALL_HELD_OUT
  return config


def tiny() -> ml_collections.ConfigDict:
  config = _panda()
  config.data.mbm_families = ("table_pick",)
  config.data.num_seen_envs = 2
  config.data.num_unseen_envs = 1
  config.data.num_train_paths = 3
  config.data.num_val_paths = 1
  config.data.num_test_paths = 1
  config.data.num_unseen_val_paths = 1
  config.data.num_unseen_test_paths = 1
  config.data.cloud_size = 256
  config.data.num_workers = 1
  config.planner.classical = ("rrt_connect", "bit_star")
  config.planner.classical_time = 2.0
  config.planner.mbm_per_family = 2
  config.planner.num_workers = 1
  return _with_training(config, training.tiny)


VARIANTS = {"default": small, "small": small, "tiny": tiny}


def get_config(variant: str = "default") -> ml_collections.ConfigDict:
  """The Panda config of `variant` ('default', 'small', 'tiny')."""
  variant = variant or "default"
  if variant not in VARIANTS:
    raise ValueError(
      f"Unknown panda config variant {variant!r}; expected one of {tuple(VARIANTS)}."
    )
  return VARIANTS[variant]()
