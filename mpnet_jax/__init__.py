"""mpnet_jax: meta-learning MPNet path-planning networks in JAX.

`import mpnet_jax` re-exports the pure API only (lazily) and has no side
effects: it changes no environment variable and imports neither the loops nor
Orbax, tqdm or matplotlib. Import the loops from their modules (`from mpnet_jax import
train`). Programs that run the library's loops on XLA:CPU call
`mpnet_jax.apply_cpu_workarounds()` first (see `mpnet_jax/_xla_flags.py`).

Layers, each importing only those below it:

  pure math    splines, rollout, losses, nearest, metrics, models, meta,
               adaptation, planner, classical, seeds, sharding
  data         data/ (environments, geometry, experts, MPNet files, datasets)
  problems     config -> models, optimisers, specs, task arrays, states
  workdir      folder layout, stage names, logs, checkpoints, encodings
               (checkpointing: Orbax behind one class)
  loops        figures, reporting, train, meta_training, evaluation, planning
  pipeline     every stage in order (`--mode=all`)

`mpnet_jax.rollout` is the module; call `mpnet_jax.rollout.rollout(...)`.
"""

import importlib
from typing import Any

# The pure API, re-exported lazily (PEP 562): `import mpnet_jax` itself imports
# nothing, so it neither loads JAX (which sets TF_CPP_MIN_LOG_LEVEL and
# TPU_SKIP_MDS_QUERY in `os.environ` on import) nor anything else until a name is used.
_MODULES = (
  "data",
  "losses",
  "meta",
  "metrics",
  "models",
  "nearest",
  "rollout",
  "sharding",
  "splines",
)
_NAMES = {
  "apply_cpu_workarounds": "_xla_flags",
  **dict.fromkeys(
    (
      "collision_term",
      "enet_loss",
      "grid_collision_term",
      "grid_nearest_distance",
      "nearest_distance",
      "path_length",
      "pnet_mse",
      "supervised_l2",
      "unsupervised_loss",
    ),
    "losses",
  ),
  **dict.fromkeys(
    ("InnerSplit", "meta_sgd", "meta_value_and_grad", "msl_weights", "reptile_update"), "meta"
  ),
  **dict.fromkeys(
    (
      "collision_percentage",
      "collision_rate",
      "path_in_collision",
      "point_cloud_epsilon",
      "points_in_boxes",
      "segments_in_collision",
    ),
    "metrics",
  ),
  **dict.fromkeys(
    ("CNet", "ENet", "PNet", "PositionalEncoding", "RNet", "positional_encoding"), "models"
  ),
  **dict.fromkeys(
    ("CloudGrid", "build_grid", "build_grids", "grid_collision_term", "grid_nearest_distance"),
    "nearest",
  ),
  "Rollout": "rollout",
  "interpolate_spline": "splines",
  "resample_path": "splines",
}


def __getattr__(name: str) -> Any:
  if name in _MODULES:
    return importlib.import_module(f"mpnet_jax.{name}")
  if name in _NAMES:
    return getattr(importlib.import_module(f"mpnet_jax.{_NAMES[name]}"), name)
  raise AttributeError(f"module 'mpnet_jax' has no attribute {name!r}")


def __dir__() -> list[str]:
  return sorted(set(globals()) | set(__all__))


__version__ = "0.1.0"

__all__ = [
  "CNet",
  "CloudGrid",
  "ENet",
  "InnerSplit",
  "PNet",
  "PositionalEncoding",
  "RNet",
  "Rollout",
  "apply_cpu_workarounds",
  "build_grid",
  "build_grids",
  "collision_percentage",
  "collision_rate",
  "collision_term",
  "data",
  "enet_loss",
  "grid_collision_term",
  "grid_nearest_distance",
  "interpolate_spline",
  "losses",
  "meta",
  "meta_sgd",
  "meta_value_and_grad",
  "metrics",
  "models",
  "msl_weights",
  "nearest",
  "nearest_distance",
  "path_in_collision",
  "path_length",
  "pnet_mse",
  "point_cloud_epsilon",
  "points_in_boxes",
  "positional_encoding",
  "reptile_update",
  "resample_path",
  "rollout",
  "segments_in_collision",
  "sharding",
  "splines",
  "supervised_l2",
  "unsupervised_loss",
]
