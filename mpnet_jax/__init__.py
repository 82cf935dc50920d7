"""mpnet_jax: meta-learning MPNet path-planning networks in JAX.

`import mpnet_jax` re-exports the pure API only (lazily) and has no side
effects: it changes no environment variable and imports neither the loops nor
Orbax, tqdm or matplotlib. Import the loops from their modules
(`from mpnet_jax.stages import train`). Programs that run the library's loops
on XLA:CPU call `mpnet_jax.apply_cpu_workarounds()` first (see
`mpnet_jax/runtime/_xla_flags.py`).

The subpackages are the layers; each imports only those above it:

  runtime     seeds, sharding, watchdog, checkpointing, XLA workarounds
  robots      `Robot` and its free functions (`body_spheres`, `point_robot`)
  worlds      `World`, its primitives and the one geometry module
  core        splines, rollout, losses, metrics, nearest, models, meta, adaptation
  planners    the neural planner, the host-side hybrid, OMPL's planners
  data        worlds registry, experts, generation, on-disk formats
  experiment  config -> objects, task arrays, variants, workdir layout, preflight
  viz         figures, plots, tables
  stages      train, meta_train, evaluate, benchmark_planners, pipeline

The pure modules keep their short names as lazy aliases:
`from mpnet_jax import splines` is `mpnet_jax.core.splines`, and
`mpnet_jax.planner` is the `mpnet_jax.planners` package.
"""

import importlib
from typing import Any

# The pure API, re-exported lazily (PEP 562): `import mpnet_jax` itself imports
# nothing, so it neither loads JAX (which sets TF_CPP_MIN_LOG_LEVEL and
# TPU_SKIP_MDS_QUERY in `os.environ` on import) nor anything else until a name is used.
_MODULES = {
  "adaptation": "mpnet_jax.core.adaptation",
  "data": "mpnet_jax.data",
  "losses": "mpnet_jax.core.losses",
  "meta": "mpnet_jax.core.meta",
  "metrics": "mpnet_jax.core.metrics",
  "models": "mpnet_jax.core.models",
  "nearest": "mpnet_jax.core.nearest",
  "planner": "mpnet_jax.planners",
  "planners": "mpnet_jax.planners",
  "robots": "mpnet_jax.robots",
  "rollout": "mpnet_jax.core.rollout",
  "sharding": "mpnet_jax.runtime.sharding",
  "splines": "mpnet_jax.core.splines",
  "worlds": "mpnet_jax.worlds",
}
_NAMES = {
  "apply_cpu_workarounds": "runtime._xla_flags",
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
    return importlib.import_module(_MODULES[name])
  if name in _NAMES:
    module = _NAMES[name]
    return getattr(importlib.import_module(_MODULES.get(module, f"mpnet_jax.{module}")), name)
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
  "planner",
  "planners",
  "nearest_distance",
  "path_in_collision",
  "path_length",
  "pnet_mse",
  "point_cloud_epsilon",
  "points_in_boxes",
  "positional_encoding",
  "reptile_update",
  "resample_path",
  "robots",
  "rollout",
  "segments_in_collision",
  "sharding",
  "splines",
  "supervised_l2",
  "unsupervised_loss",
  "worlds",
]
