"""Training, adaptation, evaluation and planning sub-configs shared by every environment.

`add_training_configs(config)` adds `enet`, `pnet`, `rollout`, `adapt`,
`eval`, `meta`, `rnet`, `cnet`, `planner`, `plan` and `pipeline` with the
paper's values to a config whose `dim` (the configuration's, PNet's output) is
set; ENet's widths follow the workspace dimension `config.workspace_dim` (the
clouds' points: 3 for the Panda), which a point world's config leaves unset
(its workspace is its configuration space, `dim`): ENet 400 epochs, PNet 500
epochs, adaptation alpha = 1e-4, clipnorm 25, rho in {0.5, 1, 2}, A in
{1, 5, 10}; meta-learning (section 4.3.1) beta = 1e-4, global-norm clipping 25,
A = 5, with the inner loop of adaptation (`adapt.alpha`, `adapt.clipnorm`,
`adapt.temperature`); CNet pre-trained on 5000 environments. MPNet's network
widths come from `mpnet_jax.core.models`.

`small(config)` and `tiny(config)` shrink models and epochs so the pipeline
runs on 2 CPU cores in minutes (small) or seconds (tiny); `small` keeps the
study's twelve meta variants, `tiny` (the demo) trains four that show each
method, collision term and MSL once (`TINY_META_VARIANTS`).
"""

import ml_collections

from mpnet_jax.core import models

# MPNet's ENet widths and code size per workspace dimension (Qureshi et al., 2019).
_ENET = {
  2: (models.ENET_2D_HIDDEN, models.ENET_2D_LATENT),
  3: (models.ENET_3D_HIDDEN, models.ENET_3D_LATENT),
}


def select_variant(env: str, paper, variants, variant: str) -> ml_collections.ConfigDict:
  """`variants[variant](paper())`, the one `get_config` of every environment's config file."""
  variant = variant or "default"
  if variant not in variants:
    raise ValueError(
      f"Unknown {env} config variant {variant!r}; expected one of {tuple(variants)}."
    )
  return variants[variant](paper())


def add_training_configs(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """Adds the pre-training, rollout, adaptation, evaluation and planning fields (paper values)."""
  workspace = config.get("workspace_dim", config.dim)
  if workspace not in _ENET:
    raise ValueError(
      f"The workspace dimension (config.workspace_dim, else config.dim) is {workspace!r}; "
      f"MPNet's ENet widths exist for {tuple(_ENET)}."
    )
  hidden, latent = _ENET[workspace]

  # A stage with no finished step (or evaluated environment, or planned query) for this
  # many seconds is taken to hang and stops the process with exit code 75 and every
  # thread's stack (`mpnet_jax.runtime.watchdog`); rerunning resumes it. 0: no watchdog.
  config.watchdog_seconds = 3600.0

  # Devices the training stages split their batches over (`mpnet_jax.runtime.sharding`):
  # 0 takes every device (every host's, after jax.distributed.initialize()).
  # Batch sizes and meta.tasks_per_step must divide by it.
  config.num_devices = 0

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
  config.pnet.hidden = models.PNET_HIDDEN
  config.pnet.dropout_rate = 0.5
  config.pnet.num_dropout_layers = 10
  config.pnet.epochs = 500
  config.pnet.batch_size = 100
  config.pnet.optimizer = "adagrad"  # As MPNet; 'adam' also works.
  config.pnet.learning_rate = 1e-2
  config.pnet.checkpoint_every = 10
  # A mixture-density head: K next-waypoint modes (means and logits) trained by their
  # negative log-likelihood at a fixed standard deviation; the planner draws a mode by its
  # weight in each stochastic call, rollouts take the most likely. 0: the seed's single
  # MSE regression. A departure from the seed when > 0 (README: "A mixture PNet").
  config.pnet.mixture_components = 0
  config.pnet.mixture_sigma = 0.3  # Each mode's standard deviation, in the paths' units.

  config.rollout = ml_collections.ConfigDict()
  config.rollout.num_steps = 50
  config.rollout.goal_tolerance = 1.0
  config.rollout.num_points = 256  # Equidistant points of the losses L_adapt / L_meta.
  config.rollout.order = 2  # Thin-plate spline.
  # Interior waypoints closer than this fraction of the resampled spacing L / N to the
  # previous kept one are merged before the spline fit (`splines.resample_path`): stalled
  # rollouts otherwise make the fit ill-conditioned (README). 0: fit every waypoint (the seed).
  config.rollout.merge_fraction = 0.25
  # Meta-training's hard-min collision term searches a per-environment grid of
  # nearest-point candidates (`mpnet_jax.core.nearest`): the same value and gradient
  # as the brute-force search over the whole cloud, for a fraction of the time.
  config.rollout.cloud_grid = True
  # The rollouts' backward pass takes each PNet layer's weight gradient as one matmul
  # over all steps and paths (`rollout.rollout_mlp`), not step by step as autodiff of
  # the scan does: the same values and gradients, faster (README, meta-step benchmark).
  config.rollout.batched_weight_grads = True

  # Test-time adaptation; its inner loop (alpha, clipnorm, temperature) is also
  # meta-learning's (Meta-SGD starts its per-parameter rates at alpha).
  config.adapt = ml_collections.ConfigDict()
  config.adapt.alpha = 1e-4  # Inner SGD step.
  config.adapt.clipnorm = 25.0  # Global-norm clip of the inner gradients (0: off).
  config.adapt.rhos = (0.5, 1.0, 2.0)
  config.adapt.steps = (1, 5, 10)
  config.adapt.temperature = 0.0  # > 0 switches the collision term to a soft-min.

  # Metrics; `num_points_l2` is the resolution of the measured L2 and length,
  # which need not be the losses' (`rollout.num_points`; `small` uses 128 and 256).
  config.eval = ml_collections.ConfigDict()
  config.eval.num_points_l2 = 256
  config.eval.num_points_collision = 1000
  # Collision radius of the gamma rates: 'dataset' (one value per dataset, the mean of the
  # clouds' half nearest-neighbour spacings, as the seed quotes one), 'env' (each cloud's
  # own) or a number.
  config.eval.epsilon = "dataset"
  config.eval.gammas = (0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.09, 0.1)

  # Meta-learning (`--mode=meta_train`); environments are tasks.
  config.meta = ml_collections.ConfigDict()
  config.meta.method = "fomaml"  # 'maml' | 'fomaml' | 'reptile' | 'metasgd'.
  config.meta.collision = "analytic"  # 'analytic' | 'rnet' | 'cnet'.
  config.meta.msl = False  # MAML++ multi-step loss (gradient methods only).
  config.meta.msl_epochs = 15  # Epochs of MSL annealing (MAML++'s default).
  config.meta.inner_steps = 5  # A.
  # The fields below with a variant key ('rho', 't', 'step', 'opt') are study options of
  # `config.pipeline.meta_variants` (e.g. 'fomaml:rho=0.5'); they name the stage when they
  # differ from the seed's values given here (variants.VARIANT_OPTIONS).
  config.meta.rho = 1.0  # 'rho': analytic collision weight (RNet and CNet drop it).
  config.meta.temperature = 0.0  # 't': > 0 switches the inner collision term to a soft-min.
  config.meta.outer_optimizer = "sgd"  # 'opt': chain(clip_by_global_norm, sgd(beta)), the seed's.
  config.meta.beta = 1e-4  # Outer learning rate (the seed's section 4.3.1).
  config.meta.clipnorm = 25.0  # Global-norm clip of the meta-gradient (0: off).
  # 'step': Reptile's theta += step * mean(theta' - theta); the seed's is beta.
  config.meta.reptile_step_size = 1e-4
  config.meta.metasgd_order = 2  # 2: Meta-SGD through the inner Hessian; 1: first order.
  config.meta.epochs = 20
  config.meta.steps_per_epoch = 50  # Meta-steps per epoch.
  config.meta.tasks_per_step = 4  # Environments per meta-step.
  config.meta.paths_per_task = 100  # Training paths per environment and meta-step.
  # Meta-training's pool of training paths per environment (the first ones; the seed's
  # section 4.3 samples 800 of the 4000). 0: all.
  config.meta.paths_per_env = 800
  config.meta.val_steps = 5  # Adaptation steps before validation L_meta (Figure 4.2).
  config.meta.remat = True  # jax.checkpoint the scanned rollout (see meta.py for the inner steps).
  config.meta.task_batch_size = 0  # Tasks vmapped per lax.map step; 0: one at a time.
  # What the rematerialised inner step keeps for the backward pass (second order,
  # MSL, learned terms): 'nothing', 'dots' or 'dots_no_batch' (meta.REMAT_POLICIES).
  config.meta.remat_policy = "nothing"
  config.meta.checkpoint_every = 1

  # RNet: a learned residual of the collision term, randomly initialised.
  config.rnet = ml_collections.ConfigDict()
  config.rnet.hidden = (256,) * 5
  config.rnet.num_frequencies = 5

  # CNet: a learned collision term, pre-trained offline (`--mode=pretrain_cnet`)
  # to regress sigmoid(-min_m ||x - o_m||) on points of random start/goal lines.
  config.cnet = ml_collections.ConfigDict()
  config.cnet.hidden = (256,) * 5
  config.cnet.num_frequencies = 5
  config.cnet.num_envs = 5000  # Environments (the first ids that are not unseen).
  config.cnet.lines_per_env = 20  # Random free start/goal pairs per environment.
  config.cnet.points_per_line = 16  # Equidistant points per line.
  config.cnet.val_envs = 0  # Validation environments from the dataset (0: all unseen).
  config.cnet.epochs = 50
  config.cnet.batch_size = 256
  config.cnet.optimizer = "adam"
  config.cnet.learning_rate = 1e-3
  config.cnet.checkpoint_every = 5

  # MPNet's online planner (`--mode=plan`, `--mode=benchmark_planners`; the seed's section 2.3).
  config.planner = ml_collections.ConfigDict()
  config.planner.max_steps = 80  # Network calls of the first bidirectional march (MPNet).
  config.planner.num_replans = 10  # Replanning rounds (MPNet).
  config.planner.replan_steps = 50  # Network calls of each replanning march (MPNet).
  # Colliding segments replanned per round (a static batch; MPNet replans all of them, the
  # rest wait for the next round here). 2 gave the same success as 8 on simple2d small and
  # 3.4x the batched throughput (README).
  config.planner.replan_segments = 2
  config.planner.max_waypoints = 0  # Path buffer W; 0: max_steps + 2.
  # Lanes of the batched planner: a pool of queries, each lane loads the next query when
  # its own is done (`mpnet_jax.planners.lanes`); 0: `planners.default_lanes()` (1 on
  # CPU, where it measured fastest). Not in the seed (it plans one query at a time).
  config.planner.lanes = 0
  # `--mode=benchmark_planners`: PNet NR's batched throughput also at these lane counts
  # (`results/planner_lanes.*`); () for none.
  config.planner.lanes_sweep = ()
  config.planner.fallback = "rrt_connect"  # HR's classical planner for unconnected segments.
  config.planner.fallback_time = 1.0  # Seconds per fallback segment.
  # 'pnet', 'adapted', 'best_meta' (lowest final seen validation L_meta) or meta stage names.
  config.planner.models = ("pnet", "adapted", "best_meta")
  config.planner.queries_per_env = 0  # Test queries per environment; 0: all.
  config.planner.classical = ("rrt_connect", "rrt_star", "informed_rrt_star", "bit_star")
  config.planner.classical_time = 5.0  # OMPL's budget per query (seconds).
  config.planner.cost_target = 1.05  # AO planners: time to within this factor of MPNet HR's cost.
  config.planner.cloud_radius = 0.0  # Cloud checker radius; 0: the cloud's mean NN spacing.

  # `--mode=plan`: one query, written as .dat/.npy and plotted under <workdir>/plans/.
  config.plan = ml_collections.ConfigDict()
  config.plan.env_id = 0  # Dataset environment id (seen or unseen).
  config.plan.query = 0  # Test path whose start and goal are planned (when start/goal are empty).
  config.plan.start = ()  # Or an explicit start, e.g. '(-15.0,-15.0)'.
  config.plan.goal = ()
  config.plan.model = "pnet"  # 'pnet', 'adapted', 'best_meta' or a meta stage name.
  config.plan.hybrid = True  # OMPL fallback for segments neural replanning cannot connect.
  config.plan.name = ""  # Output stem; '' derives one from the env and model.

  # `--mode=all`: the meta-learning variants to train and evaluate,
  # 'method[:collision][:msl][:key=value...]' with keys rho, t, step, opt (see `config.meta`).
  # The study: MAML with the seed's hard-min collision term and with a soft min; FOMAML at
  # each rho of the seed's tables 4.5-4.10 and with MSL; the outer optimiser Adam (our
  # choice before) beside the seed's SGD; Reptile at the seed's step (beta) and at step 1.
  config.pipeline = ml_collections.ConfigDict()
  config.pipeline.meta_variants = (
    "maml",
    "maml:t=0.1",
    "fomaml",
    "fomaml:rho=0.5",
    "fomaml:rho=2",
    "fomaml:msl",
    "fomaml:opt=adam",
    "reptile",
    "reptile:step=1",
    "metasgd",
    "fomaml:rnet",
    "fomaml:cnet",
  )
  return config


# The meta variants of `tiny`'s `--mode=all` (the demo).
TINY_META_VARIANTS = ("maml:msl", "fomaml", "reptile:rnet:step=1", "metasgd:cnet")


def small(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """Overrides for `small`: smaller PNet and rollouts, fewer epochs (minutes on 2 cores)."""
  config.enet.epochs = 60
  config.pnet.update(
    hidden=(256, 256, 128, 64),
    num_dropout_layers=3,
    dropout_rate=0.1,
    epochs=60,
    optimizer="adam",
    learning_rate=1e-3,
  )
  config.rollout.update(num_steps=30, num_points=128)
  config.planner.lanes_sweep = (1, 4, 16, 64, 256)
  config.meta.update(epochs=10, steps_per_epoch=20, paths_per_task=20, metasgd_order=1)
  config.rnet.hidden = (128,) * 3
  config.cnet.update(hidden=(128,) * 3, num_envs=1000, epochs=20)
  config.planner.update(queries_per_env=10, classical_time=2.0)
  return config


def tiny(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """Overrides for `tiny`: toy models and counts (seconds; for tests and smoke runs)."""
  config.enet.update(hidden=(64, 32), epochs=60, batch_size=25, checkpoint_every=5)
  config.pnet.update(
    hidden=(64, 64, 32),
    num_dropout_layers=2,
    dropout_rate=0.1,
    epochs=30,
    batch_size=32,
    optimizer="adam",
    learning_rate=2e-3,
    checkpoint_every=5,
  )
  config.rollout.update(num_steps=12, num_points=48)
  config.eval.update(num_points_l2=48, num_points_collision=200)
  config.meta.update(
    epochs=3, steps_per_epoch=4, tasks_per_step=2, paths_per_task=8, metasgd_order=1
  )
  config.rnet.hidden = (32, 32)
  config.cnet.update(
    hidden=(32, 32),
    num_envs=50,
    lines_per_env=8,
    points_per_line=12,
    epochs=5,
    batch_size=64,
    checkpoint_every=1,
  )
  config.planner.update(queries_per_env=2, classical_time=0.5, fallback_time=0.5)
  # `make demo` shows each capability once: every method (MAML second order), every
  # collision term and MSL, in the four combinations tests/stages/meta_train_test.py
  # trains end to end. The study's list (the options rho, t, step and opt) is small's.
  config.pipeline.meta_variants = TINY_META_VARIANTS
  return config
