"""PNet trained on a Panda workdir's expert paths, with its samples transformed (ablation).

    MPNET_MBM_DIR=../shared/panda_mbm JAX_PLATFORMS=cpu PYTHONPATH=. \
      python experiments/results/panda_small_study/session17/train_variant.py \
      --src=panda_small_workdir --dst=NEW [--reverse] [--interp=4] [--dense=0.5] \
      [--keep_paths=10] [--config.pnet.hidden=...]

`--dst` links `--src`'s dataset and ENet and trains a PNet of its own through
`train.pretrain_pnet`, whose `(encoding, q_m, goal) -> q_{m+1}` samples
(`tasks.pnet_samples`) are replaced by a transformed set:
- `--keep_paths=K`: only each scene's first K training paths;
- `--dense=S`: each path resampled with steps of at most S rad (L2), so each
  target is the next dense state instead of the next corner;
- `--reverse`: each path also backwards (the planner marches from both ends);
- `--interp=K`: K states along each segment as extra inputs, with the segment's end
  as target;
- `--min_waypoints=K`: only the training paths of at least K waypoints (3: no
  straight lines, which the planner's direct connection checks solve anyway).
"""

import os

import numpy as np
from absl import app, flags
from ml_collections import config_flags

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file("config", "experiments/configs/panda.py:small")
flags.DEFINE_string("src", None, "A panda.py workdir with a dataset and ENet.")
flags.DEFINE_string("dst", None, "The new workdir.")
flags.DEFINE_bool("reverse", False, "Also train on every path backwards.")
flags.DEFINE_integer("interp", 0, "States along each segment added as inputs.")
flags.DEFINE_integer("keep_paths", 0, "Training paths kept per scene (0: all).")
flags.DEFINE_float("dense", 0.0, "Resample each path with steps of at most this (rad).")
flags.DEFINE_integer("min_waypoints", 0, "Drop training paths with fewer waypoints.")


def densify(paths, lengths, step):
  """`(paths, lengths)` with every segment cut into pieces of at most `step`."""
  e, p, _, d = paths.shape
  out = []
  for i in range(e):
    for j in range(p):
      n, pts = int(lengths[i, j]), []
      q = paths[i, j, :n]
      for k in range(n - 1):
        seg = q[k + 1] - q[k]
        m = max(1, int(np.ceil(np.linalg.norm(seg) / step)))
        pts += [q[k] + t / m * seg for t in range(m)]
      if n:
        pts.append(q[n - 1])
      out.append(np.array(pts) if pts else np.zeros((0, d)))
  width = max(len(x) for x in out)
  new_paths = np.zeros((e, p, width, d), np.float32)
  new_lengths = np.zeros((e, p), np.int32)
  for idx, x in enumerate(out):
    i, j = divmod(idx, p)
    new_paths[i, j, : len(x)], new_lengths[i, j] = x, len(x)
    if len(x):
      new_paths[i, j, len(x) :] = x[-1]
  return new_paths, new_lengths


def transformed(samples):
  """`tasks.pnet_samples` with the flags' transforms."""

  def fn(encodings, paths, path_lengths):
    if FLAGS.keep_paths and paths.shape[1] > 5:  # The training split, not validation's.
      paths, path_lengths = paths[:, : FLAGS.keep_paths], path_lengths[:, : FLAGS.keep_paths]
    if FLAGS.min_waypoints and paths.shape[1] > 5:
      path_lengths = np.where(path_lengths >= FLAGS.min_waypoints, path_lengths, 0)
    if FLAGS.dense:
      paths, path_lengths = densify(paths, path_lengths, FLAGS.dense)
    w = paths.shape[2]
    if FLAGS.reverse:
      idx = np.clip(path_lengths[:, :, None] - 1 - np.arange(w)[None, None], 0, w - 1)
      backwards = np.take_along_axis(paths, idx[..., None], axis=2)
      paths = np.concatenate([paths, backwards], 1)
      path_lengths = np.concatenate([path_lengths, path_lengths], 1)
    x, y = samples(encodings, paths, path_lengths)
    inputs, targets = [x], [y]
    if FLAGS.interp:
      latent, d = encodings.shape[1], paths.shape[-1]
      current, goal = x[:, latent : latent + d], x[:, latent + d :]
      for t in np.arange(1, FLAGS.interp + 1) / (FLAGS.interp + 1):
        inputs.append(np.concatenate([x[:, :latent], current + t * (y - current), goal], -1))
        targets.append(y)
    x, y = np.concatenate(inputs), np.concatenate(targets)
    print("samples", x.shape, flush=True)
    return x, y

  return fn


def main(argv):
  del argv
  from mpnet_jax import apply_cpu_workarounds

  apply_cpu_workarounds()
  from mpnet_jax.experiment import tasks
  from mpnet_jax.stages import train

  os.makedirs(os.path.join(FLAGS.dst, "checkpoints"), exist_ok=True)
  for rel in ("dataset", "checkpoints/enet"):
    link = os.path.join(FLAGS.dst, rel)
    if not os.path.exists(link):
      os.symlink(os.path.abspath(os.path.join(FLAGS.src, rel)), link)
  tasks.pnet_samples = transformed(tasks.pnet_samples)
  train.pretrain_pnet(FLAGS.config, FLAGS.dst)


if __name__ == "__main__":
  app.run(main)
