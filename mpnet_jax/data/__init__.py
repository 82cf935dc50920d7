"""The data layer (NumPy): environments, expert planners, dataset generation and on-disk formats.

Everything here is deterministic from a seed. The exact collision checks come
from `mpnet_jax.core.metrics`; plotting lives in `mpnet_jax.viz.plotting` (import
it explicitly, it pulls in matplotlib).
"""

from mpnet_jax.data.datasets import Dataset, Split, load_dataset, pad_path, save_dataset
from mpnet_jax.data.environments import (
  COMPLEX3D_BOX_SIZES,
  Environment,
  complex3d_environment,
  make_environment,
  num_environments,
  simple2d_environment,
)
from mpnet_jax.data.experts import (
  EXPERTS,
  RoadmapExpert,
  RRTStarExpert,
  VisibilityExpert,
  make_expert,
  shortcut_paths,
)
from mpnet_jax.data.generation import (
  GenerateResult,
  enet_env_ids,
  generate_dataset,
  generate_environment,
)
from mpnet_jax.data.geometry import path_cost, paths_collide
from mpnet_jax.data.mpnet_format import (
  read_mpnet_cloud,
  read_mpnet_folder,
  read_mpnet_path,
  write_mpnet_cloud,
  write_mpnet_folder,
  write_mpnet_path,
)

__all__ = (
  "COMPLEX3D_BOX_SIZES",
  "EXPERTS",
  "Dataset",
  "Environment",
  "GenerateResult",
  "RRTStarExpert",
  "RoadmapExpert",
  "Split",
  "VisibilityExpert",
  "complex3d_environment",
  "enet_env_ids",
  "generate_dataset",
  "generate_environment",
  "load_dataset",
  "make_environment",
  "make_expert",
  "num_environments",
  "pad_path",
  "path_cost",
  "paths_collide",
  "read_mpnet_cloud",
  "read_mpnet_folder",
  "read_mpnet_path",
  "save_dataset",
  "shortcut_paths",
  "simple2d_environment",
  "write_mpnet_cloud",
  "write_mpnet_folder",
  "write_mpnet_path",
)
