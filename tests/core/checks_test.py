"""Boundary validation of the pure API (`mpnet_jax.core._checks` and its callers).

Every bad value must end in a ValueError that names the argument, at the
boundary (concrete inputs); inside traced code the checks are skipped.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mpnet_jax.core import losses, meta, metrics, models, splines

NAN2 = jnp.array([[0.0, 0.0], [jnp.nan, 1.0]])
PTS = jnp.array([[0.0, 0.0], [1.0, 1.0]])
CLOUD = jnp.array([[3.0, 3.0], [4.0, 4.0]])


@pytest.mark.parametrize(
  "call, match",
  [
    (lambda: losses.path_length(NAN2), "`points` must be finite"),
    (lambda: losses.path_length(PTS, mask=jnp.ones(3, bool)), "`mask` has shape"),
    (lambda: losses.supervised_l2(NAN2, PTS), "`pred` must be finite"),
    (lambda: losses.supervised_l2(PTS, NAN2), "`target` must be finite"),
    (lambda: losses.pnet_mse(NAN2, PTS), "`pred` must be finite"),
    (lambda: losses.pnet_mse(PTS, jnp.zeros((3, 2))), "`target` has shape"),
    (lambda: losses.pnet_mse(PTS, PTS, jnp.ones(3)), "`weights` has shape"),
    (lambda: losses.pnet_mse(PTS, PTS, jnp.array([1.0, jnp.nan])), "`weights` must be finite"),
    (lambda: losses.enet_loss(PTS, jnp.zeros((2, 3)), jnp.zeros((2, 2))), "`target` has shape"),
    (lambda: losses.enet_loss(PTS, PTS, jnp.zeros((2, 2)), penalty=-1.0), "`penalty`"),
    (lambda: losses.nearest_distance(PTS, CLOUD, temperature=0.0), "`temperature` must be > 0"),
    (lambda: losses.collision_term(PTS, CLOUD, temperature=-0.1), "`temperature` must be > 0"),
    (
      lambda: losses.unsupervised_loss(PTS, None, CLOUD, rho=-1.0, num_points=4),
      "`rho` must be >= 0",
    ),
    (
      lambda: losses.unsupervised_loss(PTS, None, CLOUD, rho=float("nan"), num_points=4),
      "`rho` must be >= 0",
    ),
    (lambda: metrics.collision_percentage(PTS, CLOUD, -1.0), "`epsilon` must be >= 0"),
    (lambda: metrics.collision_percentage(PTS, CLOUD, jnp.nan), "`epsilon` must be >= 0"),
    (lambda: metrics.collision_rate(jnp.array([0.1, jnp.nan]), 0.0), "`percentages`"),
    (lambda: metrics.collision_rate(jnp.array([0.1]), -0.1), "`gamma` must be >= 0"),
    (lambda: models.positional_encoding(NAN2), "`x` must be finite"),
    (lambda: models.positional_encoding(PTS, num_frequencies=2.5), "num_frequencies"),
    (lambda: splines.resample_path(PTS, 1), "`num_points` must be an integer >= 2"),
    (lambda: splines.resample_path(PTS, True), "`num_points` must be an integer >= 2"),
  ],
)
def test_bad_values_raise_value_errors_naming_the_argument(call, match):
  with pytest.raises(ValueError, match=match):
    call()


def test_negative_epsilon_is_no_longer_read_as_its_absolute_value():
  # Before: collision_percentage(eps=-1) squared the threshold and behaved as eps=1.
  near = jnp.array([[3.5, 3.5]])
  assert float(metrics.collision_percentage(near, CLOUD, 1.0)) == 1.0
  with pytest.raises(ValueError):
    metrics.collision_percentage(near, CLOUD, -1.0)


def test_numpy_integers_are_valid_counts():
  out = splines.resample_path(PTS, np.int64(5))
  assert out.shape == (5, 2)
  np.testing.assert_allclose(np.asarray(out)[[0, -1]], np.asarray(PTS), atol=1e-6)
  feats = models.positional_encoding(PTS, num_frequencies=np.int32(2))
  assert feats.shape == (2, 8)


def test_meta_tasks_with_nan_are_refused_with_the_leaf_named():
  def loss(p, task):
    return jnp.sum((p["w"] - task["x"]) ** 2)

  tasks = {"x": jnp.array([[1.0], [jnp.nan]])}
  with pytest.raises(ValueError, match=r"tasks\['x'\]` must be finite"):
    meta.meta_value_and_grad(
      loss, loss, {"w": jnp.zeros(1)}, tasks, inner_tx=optax.sgd(0.1), num_steps=1
    )


def test_checks_are_skipped_inside_traced_code():
  # The same NaN goes through a jitted loss: validation is a host-boundary job.
  assert np.isnan(float(jax.jit(losses.supervised_l2)(NAN2, PTS)))
