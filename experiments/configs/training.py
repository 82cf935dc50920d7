"""Training, adaptation and evaluation sub-configs shared by every environment.

`add_training_configs(config, variant)` adds `enet`, `pnet`, `rollout`,
`adapt` and `eval` to a config whose `dim` is set. The `paper` values are the
seed's: ENet 400 epochs, PNet 500 epochs, adaptation alpha = 1e-4, clipnorm
25, rho in {0.5, 1, 2}, A in {1, 5, 10}. `small` and `tiny` shrink models and
epochs so the pipeline runs on 2 CPU cores in minutes (small) or seconds (tiny).
"""

import ml_collections

# MPNet's network sizes (Qureshi et al., 2019).
_ENET = {2: ((512, 256, 128), 28), 3: ((786, 512, 256), 60)}
_PNET_HIDDEN = (1280, 1024, 896, 768, 512, 384, 256, 256, 128, 64, 32)


def add_training_configs(config: ml_collections.ConfigDict, variant: str) -> ml_collections.ConfigDict:
  """Adds the pre-training, rollout, adaptation and evaluation fields."""
  hidden, latent = _ENET[config.dim]

  config.enet = ml_collections.ConfigDict()
  config.enet.hidden = hidden
  config.enet.latent = latent
  config.enet.epochs = 400
  config.enet.batch_size = 100
  config.enet.optimizer = "adagrad"  # As MPNet.
  config.enet.learning_rate = 1e-2
  config.enet.penalty = 1e-3  # Contractive penalty on the encoder's last weights.
  config.enet.checkpoint_every = 10

  config.pnet = ml_collections.ConfigDict()
  config.pnet.hidden = _PNET_HIDDEN
  config.pnet.dropout_rate = 0.5
  config.pnet.num_dropout_layers = 10
  config.pnet.epochs = 500
  config.pnet.batch_size = 100
  config.pnet.optimizer = "adagrad"  # As MPNet; 'adam' also works.
  config.pnet.learning_rate = 1e-2
  config.pnet.checkpoint_every = 10

  config.rollout = ml_collections.ConfigDict()
  config.rollout.num_steps = 50
  config.rollout.goal_tolerance = 1.0
  config.rollout.num_points = 256  # Equidistant points of L_adapt / L_meta.
  config.rollout.order = 2  # Thin-plate spline.

  config.adapt = ml_collections.ConfigDict()
  config.adapt.alpha = 1e-4
  config.adapt.clipnorm = 25.0
  config.adapt.rhos = (0.5, 1.0, 2.0)
  config.adapt.steps = (1, 5, 10)
  config.adapt.temperature = 0.0  # > 0 switches the collision term to a soft-min.

  config.eval = ml_collections.ConfigDict()
  config.eval.num_points_l2 = 256
  config.eval.num_points_collision = 1000
  config.eval.gammas = (0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.09, 0.1)

  if variant == "small":
    config.enet.epochs = 60
    config.pnet.hidden = (256, 256, 128, 64)
    config.pnet.num_dropout_layers = 3
    config.pnet.dropout_rate = 0.1
    config.pnet.epochs = 60
    config.pnet.optimizer = "adam"
    config.pnet.learning_rate = 1e-3
    config.rollout.num_steps = 30
    config.rollout.num_points = 128
  elif variant == "tiny":
    config.enet.hidden = (64, 32)
    config.enet.epochs = 60
    config.enet.batch_size = 25
    config.enet.checkpoint_every = 5
    config.pnet.hidden = (64, 64, 32)
    config.pnet.num_dropout_layers = 2
    config.pnet.dropout_rate = 0.1
    config.pnet.epochs = 30
    config.pnet.batch_size = 32
    config.pnet.optimizer = "adam"
    config.pnet.learning_rate = 2e-3
    config.pnet.checkpoint_every = 5
    config.rollout.num_steps = 12
    config.rollout.num_points = 48
    config.eval.num_points_l2 = 48
    config.eval.num_points_collision = 200
  return config
