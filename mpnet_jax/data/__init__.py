"""The data layer (NumPy): a registry of worlds, experts, dataset generation and on-disk formats.

Everything here is deterministic from a seed. The exact collision checks come
from `mpnet_jax.core.metrics`; plotting lives in `mpnet_jax.viz.plotting` (import
it explicitly, it pulls in matplotlib).
"""

from mpnet_jax.data.datasets import Dataset, Split, load_dataset, pad_path, save_dataset
from mpnet_jax.data.environments import (
  COMPLEX3D_BOX_SIZES,
  Environment,
  MpnetLayouts,
  WorldFamily,
  complex3d_environment,
  get_world,
  make_environment,
  num_environments,
  read_mpnet_layouts,
  register_world,
  simple2d_environment,
  world_names,
  world_robot,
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
  spec_environment,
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
  "MpnetLayouts",
  "RRTStarExpert",
  "RoadmapExpert",
  "Split",
  "VisibilityExpert",
  "WorldFamily",
  "complex3d_environment",
  "enet_env_ids",
  "generate_dataset",
  "generate_environment",
  "get_world",
  "load_dataset",
  "make_environment",
  "make_expert",
  "num_environments",
  "pad_path",
  "path_cost",
  "paths_collide",
  "read_mpnet_cloud",
  "read_mpnet_folder",
  "read_mpnet_layouts",
  "read_mpnet_path",
  "register_world",
  "save_dataset",
  "shortcut_paths",
  "simple2d_environment",
  "spec_environment",
  "write_mpnet_cloud",
  "write_mpnet_folder",
  "write_mpnet_path",
  "world_names",
  "world_robot",
)
