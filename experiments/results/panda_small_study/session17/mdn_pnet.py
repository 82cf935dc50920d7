"""A mixture-density PNet on the Panda (ablation): K next-waypoint modes instead of one mean.

    MPNET_MBM_DIR=../shared/panda_mbm JAX_PLATFORMS=cpu \
    XLA_FLAGS=--xla_force_host_platform_device_count=2 PYTHONPATH=. \
      python experiments/results/panda_small_study/session17/mdn_pnet.py \
      --workdir=panda_small_workdir --components=8 --sigma=0.3 --out=rows.jsonl

The same MLP as `panda.py:small`'s PNet with `K * (7 + 1)` outputs: K means
and K logits. It is trained on the workdir's expert transitions by the
mixture's negative log-likelihood, each component an isotropic Gaussian of
fixed `--sigma` (rad). Planning (the pooled `robot_planner`, all 700
problems) takes the most likely mode without a key and, with the planner's
dropout key, samples a mode by its weight, so each replanning round can
try another mode.
"""

import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from absl import app, flags
from ml_collections import config_flags

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file("config", "experiments/configs/panda.py:small")
flags.DEFINE_string("workdir", None, "A trained panda.py workdir (dataset, ENet).")
flags.DEFINE_integer("components", 8, "Mixture components K.")
flags.DEFINE_float("sigma", 0.3, "Each component's standard deviation (rad).")
flags.DEFINE_integer("epochs", 60, "Training epochs.")
flags.DEFINE_bool("sample", True, "With a key, sample the mode (else: the most likely).")
flags.DEFINE_string("out", "", "A JSON-lines file to append the row to.")


def main(argv):
  del argv
  from mpnet_jax import apply_cpu_workarounds, planners
  from mpnet_jax.core import models
  from mpnet_jax.experiment import layout, tasks
  from mpnet_jax.stages import benchmark_mbm, benchmark_planners, train

  apply_cpu_workarounds()
  config = FLAGS.config
  k, d = FLAGS.components, int(config.dim)
  ds = layout.workdir_dataset(config, FLAGS.workdir)

  def samples(split):
    codes = train.load_encodings(config, FLAGS.workdir, split.env_ids)
    return tasks.pnet_samples(codes, split.paths, split.path_lengths)

  x_train, y_train = samples(ds.split("train", "seen"))
  x_val, y_val = (jnp.asarray(a) for a in samples(ds.split("val", "seen")))
  p = config.pnet
  net = models.PNet(
    out_dim=k * (d + 1),
    hidden=tuple(p.hidden),
    dropout_rate=p.dropout_rate,
    num_dropout_layers=p.num_dropout_layers,
  )

  def modes(out):
    return out[..., : k * d].reshape(out.shape[:-1] + (k, d)), out[..., k * d :]

  def nll(params, x, y, key=None):
    kw = {} if key is None else dict(deterministic=False, rngs={"dropout": key})
    mu, logits = modes(net.apply({"params": params}, x, **kw))
    sq = jnp.sum(jnp.square(mu - y[:, None]), -1) / (2 * FLAGS.sigma**2)
    return -jnp.mean(jax.nn.logsumexp(jax.nn.log_softmax(logits) - sq, -1))

  def best_mse(params, x, y):
    mu, logits = modes(net.apply({"params": params}, x))
    top = jnp.take_along_axis(mu, jnp.argmax(logits, -1)[:, None, None], 1)[:, 0]
    return jnp.mean(jnp.sum(jnp.square(top - y), -1)) / d

  key = jax.random.PRNGKey(config.seed)
  params = net.init(key, x_val[:1])["params"]
  tx = optax.adam(p.learning_rate)
  opt = tx.init(params)

  @jax.jit
  def step(params, opt, x, y, key):
    loss, g = jax.value_and_grad(nll)(params, x, y, key)
    updates, opt = tx.update(g, opt, params)
    return optax.apply_updates(params, updates), opt, loss

  rng = np.random.default_rng(config.seed)
  n, b = len(x_train), int(p.batch_size)
  for _ in range(FLAGS.epochs):
    order = rng.permutation(n)
    for i in range(0, n - b + 1, b):
      key, sub = jax.random.split(key)
      idx = order[i : i + b]
      params, opt, loss = step(params, opt, x_train[idx], y_train[idx], sub)
  val_nll, val_mse = float(nll(params, x_val, y_val)), float(best_mse(params, x_val, y_val))
  print(f"train nll {float(loss):.3f}, val nll {val_nll:.3f}, val top-mode MSE {val_mse:.4f}")

  def apply_fn(params, x, key=None):
    if key is None:
      mu, logits = modes(net.apply({"params": params}, x))
      pick = jnp.argmax(logits, -1)
    else:
      drop, choose = jax.random.split(key)
      out = net.apply({"params": params}, x, deterministic=False, rngs={"dropout": drop})
      mu, logits = modes(out)
      pick = jax.random.categorical(choose, logits) if FLAGS.sample else jnp.argmax(logits, -1)
    return jnp.take_along_axis(mu, pick[..., None, None], -2)[..., 0, :]

  problems = benchmark_mbm.test_problems(config)
  inputs = benchmark_mbm.planner_inputs(config, FLAGS.workdir, problems)
  program = planners.robot_planner(
    apply_fn,
    benchmark_mbm.panda_robot(config),
    resolution=float(config.planner.resolution),
    lanes=32,
    num_devices=2,
    **benchmark_planners.plan_options(config),
  )
  t0 = time.perf_counter()
  plans = jax.device_get(program(*inputs.args(params, list(range(len(problems))))))
  seconds = time.perf_counter() - t0
  family = np.array([pr.family for pr in problems])
  success = np.asarray(plans.success)
  training = np.array([f not in set(config.data.held_out_families) for f in family])
  row = {f: float(success[family == f].mean()) for f in sorted(set(family))}
  row.update(
    training=float(success[training].mean()),
    held_out=float(success[~training].mean()),
    all=float(success.mean()),
    seconds=seconds,
    mean_calls=float(np.mean(plans.num_calls)),
    mean_motion_checks=float(np.mean(plans.num_motion_checks)),
    components=k,
    sigma=FLAGS.sigma,
    epochs=FLAGS.epochs,
    sample=FLAGS.sample,
    num_replans=int(config.planner.num_replans),
    val_nll=val_nll,
    val_top_mode_mse=val_mse,
  )
  print(json.dumps(row))
  if FLAGS.out:
    with open(FLAGS.out, "a") as f:
      f.write(json.dumps(dict(row, workdir=FLAGS.workdir)) + "\n")


if __name__ == "__main__":
  app.run(main)
