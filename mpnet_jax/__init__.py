"""mpnet_jax: meta-learning MPNet path-planning networks in JAX.

Modules (flat, noun-named):
  splines      polyharmonic splines, equidistant path resampling
  rollout      PNet rollouts as a fixed-length `lax.scan`
  losses       unsupervised path loss, supervised L2, PNet / ENet losses
  metrics      collision measures and exact box checks
  models       ENet, PNet, RNet, CNet (flax)
  meta         MAML / FOMAML / Reptile / Meta-SGD core
  checkpointing  Orbax behind one small class
  adaptation   test-time refinement of PNet ("Adapted PNet")
  data         environments, expert planners, datasets (NumPy)
  train        pre-training loops (ENet, PNet, CNet) with Orbax resume
  meta_training  meta-training loop (environments as tasks) with Orbax resume
  evaluation   adapt-and-evaluate loops, result tables
  figures      the study's plots (matplotlib)
  pipeline     every stage in order (`--mode=all`)

`mpnet_jax.rollout` is the module; call `mpnet_jax.rollout.rollout(...)`.

Importing the package sets one XLA:CPU flag in `XLA_FLAGS` (unless it is
already there) that avoids a deadlock of XLA:CPU's scheduler; see
`mpnet_jax/_xla_flags.py`. Import `mpnet_jax` before running any JAX
computation for it to take effect.
"""

from mpnet_jax._xla_flags import apply_cpu_workarounds

apply_cpu_workarounds()

from mpnet_jax import (
  adaptation,
  checkpointing,
  data,
  evaluation,
  figures,
  losses,
  meta,
  meta_training,
  metrics,
  models,
  pipeline,
  rollout,
  splines,
  train,
)
from mpnet_jax.checkpointing import Checkpointer
from mpnet_jax.losses import (
  collision_term,
  enet_loss,
  nearest_distance,
  path_length,
  pnet_mse,
  supervised_l2,
  unsupervised_loss,
)
from mpnet_jax.meta import InnerSplit, meta_sgd, meta_value_and_grad, msl_weights, reptile_update
from mpnet_jax.metrics import (
  collision_percentage,
  collision_rate,
  path_in_collision,
  point_cloud_epsilon,
  points_in_boxes,
  segments_in_collision,
)
from mpnet_jax.models import CNet, ENet, PNet, PositionalEncoding, RNet, positional_encoding
from mpnet_jax.rollout import Rollout
from mpnet_jax.splines import interpolate_spline, resample_path

__version__ = "0.1.0"

__all__ = [
  "adaptation",
  "data",
  "evaluation",
  "figures",
  "meta_training",
  "pipeline",
  "train",
  "CNet",
  "Checkpointer",
  "InnerSplit",
  "ENet",
  "PNet",
  "PositionalEncoding",
  "RNet",
  "Rollout",
  "checkpointing",
  "collision_percentage",
  "collision_rate",
  "collision_term",
  "enet_loss",
  "interpolate_spline",
  "losses",
  "meta",
  "meta_sgd",
  "meta_value_and_grad",
  "metrics",
  "models",
  "msl_weights",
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
  "splines",
  "supervised_l2",
  "unsupervised_loss",
]
