"""Tests for mpnet_jax.core.meta: closed forms, finite differences and golden values."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.flatten_util import ravel_pytree

from mpnet_jax.core import meta

# Every test runs in float64 (conftest's fixture restores the setting after).
pytestmark = pytest.mark.usefixtures("x64")


# ---------------------------------------------------------------------------
# Quadratic tasks with closed forms.
#   adapt_loss(theta) = 0.5 theta^T A theta - b^T theta, grad = A theta - b
#   meta_loss(theta)  = 0.5 ||theta - c||^2
# One SGD step: theta' = (I - alpha A) theta + alpha b.
# ---------------------------------------------------------------------------

DIM = 3


def _quadratic_tasks(num_tasks=2, seed=0):
  rng = np.random.default_rng(seed)
  a, b, c = [], [], []
  for _ in range(num_tasks):
    m = rng.normal(size=(DIM, DIM))
    a.append(m @ m.T + 0.5 * np.eye(DIM))  # SPD, different per task.
    b.append(rng.normal(size=DIM))
    c.append(rng.normal(size=DIM))
  return {"a": np.stack(a), "b": np.stack(b), "c": np.stack(c)}


def _quad_adapt(theta, task):
  return 0.5 * theta @ task["a"] @ theta - task["b"] @ theta


def _quad_meta(theta, task):
  return 0.5 * jnp.sum((theta - task["c"]) ** 2)


def _quad_reference(theta0, tasks, lr, num_steps, weights, order):
  """NumPy closed form: loss and gradient, averaged over tasks."""
  num_tasks = tasks["a"].shape[0]
  if weights is None:
    weights = np.eye(num_steps)[-1]
  total_loss, total_grad = 0.0, np.zeros(DIM)
  for t in range(num_tasks):
    a, b, c = tasks["a"][t], tasks["b"][t], tasks["c"][t]
    m = np.eye(DIM) - lr * a
    theta, jac = np.array(theta0), np.eye(DIM)
    for i in range(num_steps):
      theta = m @ theta + lr * b
      jac = m @ jac  # d theta_i / d theta_0 = (I - lr A)^i.
      r = theta - c
      total_loss += weights[i] * 0.5 * r @ r
      total_grad += weights[i] * ((jac.T @ r) if order == 2 else r)
  return total_loss / num_tasks, total_grad / num_tasks


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("num_steps", [1, 3])
def test_quadratic_matches_closed_form(order, num_steps):
  tasks = _quadratic_tasks()
  theta0 = np.array([0.3, -0.2, 0.5])
  lr = 0.1
  loss, grad = meta.meta_value_and_grad(
    _quad_adapt,
    _quad_meta,
    jnp.asarray(theta0),
    tasks,
    inner_tx=optax.sgd(lr),
    num_steps=num_steps,
    order=order,
  )
  ref_loss, ref_grad = _quad_reference(theta0, tasks, lr, num_steps, None, order)
  chex.assert_shape(loss, ())
  chex.assert_shape(grad, (DIM,))
  np.testing.assert_allclose(loss, ref_loss, rtol=1e-12)
  np.testing.assert_allclose(grad, ref_grad, rtol=1e-10, atol=1e-12)


def test_zero_steps_is_plain_multitask_gradient():
  tasks = _quadratic_tasks(num_tasks=2)
  theta0 = np.array([0.3, -0.2, 0.5])
  loss, grad = meta.meta_value_and_grad(
    _quad_adapt, _quad_meta, theta0, tasks, inner_tx=optax.sgd(0.1), num_steps=0
  )
  residual = theta0 - tasks["c"]  # [T, D]
  np.testing.assert_allclose(loss, np.mean(0.5 * np.sum(residual**2, axis=1)), rtol=1e-12)
  np.testing.assert_allclose(grad, residual.mean(axis=0), rtol=1e-12)


def test_quadratic_one_step_explicit_formula():
  """Spelled-out one-step formulas: (I - aA)^T (theta' - c) and theta' - c."""
  tasks = _quadratic_tasks(num_tasks=2, seed=3)
  theta0 = np.array([1.0, 0.0, -1.0])
  lr = 0.05
  second, first = np.zeros(DIM), np.zeros(DIM)
  for t in range(2):
    a, b, c = tasks["a"][t], tasks["b"][t], tasks["c"][t]
    adapted = theta0 - lr * (a @ theta0 - b)
    second += (np.eye(DIM) - lr * a).T @ (adapted - c) / 2
    first += (adapted - c) / 2
  for order, expected in ((2, second), (1, first)):
    _, grad = meta.meta_value_and_grad(
      _quad_adapt, _quad_meta, theta0, tasks, inner_tx=optax.sgd(lr), num_steps=1, order=order
    )
    np.testing.assert_allclose(grad, expected, rtol=1e-10)
  assert not np.allclose(second, first)  # The two orders differ on this problem.


@pytest.mark.parametrize("order", [1, 2])
def test_quadratic_msl_weighted_sum(order):
  tasks = _quadratic_tasks(num_tasks=3, seed=1)
  theta0 = np.array([0.1, 0.4, -0.3])
  weights = np.array([0.2, 0.3, 0.5])
  loss, grad = meta.meta_value_and_grad(
    _quad_adapt,
    _quad_meta,
    theta0,
    tasks,
    inner_tx=optax.sgd(0.1),
    num_steps=3,
    order=order,
    msl_weights=jnp.asarray(weights),
  )
  ref_loss, ref_grad = _quad_reference(theta0, tasks, 0.1, 3, weights, order)
  np.testing.assert_allclose(loss, ref_loss, rtol=1e-12)
  np.testing.assert_allclose(grad, ref_grad, rtol=1e-10, atol=1e-12)
  # The last-step-only weighting reproduces msl_weights=None.
  loss_last, grad_last = meta.meta_value_and_grad(
    _quad_adapt,
    _quad_meta,
    theta0,
    tasks,
    inner_tx=optax.sgd(0.1),
    num_steps=3,
    order=order,
    msl_weights=jnp.array([0.0, 0.0, 1.0]),
  )
  loss_none, grad_none = meta.meta_value_and_grad(
    _quad_adapt, _quad_meta, theta0, tasks, inner_tx=optax.sgd(0.1), num_steps=3, order=order
  )
  np.testing.assert_allclose(loss_last, loss_none, rtol=1e-12)
  np.testing.assert_allclose(grad_last, grad_none, rtol=1e-12)


def test_quadratic_meta_sgd_closed_form():
  """theta' = theta - alpha * (A theta - b) with vector alpha.

  dL/dalpha = -(theta' - c) * (A theta - b) and
  dL/dtheta = (I - diag(alpha) A)^T (theta' - c).
  """
  tasks = _quadratic_tasks(num_tasks=2, seed=2)
  theta0 = np.array([0.2, -0.1, 0.7])
  alpha = np.array([0.05, 0.1, 0.15])
  g_theta, g_alpha = np.zeros(DIM), np.zeros(DIM)
  for t in range(2):
    a, b, c = tasks["a"][t], tasks["b"][t], tasks["c"][t]
    g = a @ theta0 - b
    r = theta0 - alpha * g - c
    g_theta += (np.eye(DIM) - np.diag(alpha) @ a).T @ r / 2
    g_alpha += -r * g / 2
  _, (grad_theta, grad_alpha) = meta.meta_value_and_grad(
    _quad_adapt,
    _quad_meta,
    (jnp.asarray(theta0), jnp.asarray(alpha)),
    tasks,
    inner_tx=lambda p: (p[0], meta.meta_sgd(p[1])),
    num_steps=1,
  )
  np.testing.assert_allclose(grad_theta, g_theta, rtol=1e-10)
  np.testing.assert_allclose(grad_alpha, g_alpha, rtol=1e-10)


def test_adapt_matches_closed_form_iterates():
  task = jax.tree_util.tree_map(lambda x: x[0], _quadratic_tasks())
  theta0 = np.array([0.3, 0.3, -0.4])
  lr, num_steps = 0.1, 4
  adapted, losses = meta.inner_adapt(
    _quad_adapt, jnp.asarray(theta0), task, inner_tx=optax.sgd(lr), num_steps=num_steps
  )
  a, b = task["a"], task["b"]
  theta, ref_losses = theta0, []
  for _ in range(num_steps):
    ref_losses.append(0.5 * theta @ a @ theta - b @ theta)
    theta = theta - lr * (a @ theta - b)
  chex.assert_shape(losses, (num_steps,))
  np.testing.assert_allclose(losses, ref_losses, rtol=1e-12)
  np.testing.assert_allclose(adapted, theta, rtol=1e-12)


# ---------------------------------------------------------------------------
# A tiny tanh MLP, checked against finite differences of a plain-Python
# reference of the whole meta-loss (an inner loop written without lax.scan).
# ---------------------------------------------------------------------------


def _mlp_init(seed=0):
  rng = np.random.default_rng(seed)
  return {
    "w1": jnp.asarray(rng.normal(size=(2, 3)) * 0.8),
    "b1": jnp.asarray(rng.normal(size=(3,)) * 0.1),
    "w2": jnp.asarray(rng.normal(size=(3, 1)) * 0.8),
    "b2": jnp.asarray(rng.normal(size=(1,)) * 0.1),
  }


def _mlp_apply(params, x):
  h = jnp.tanh(x @ params["w1"] + params["b1"])
  return h @ params["w2"] + params["b2"]


def _mlp_tasks(num_tasks=2, seed=1):
  rng = np.random.default_rng(seed)
  xs = rng.uniform(-1, 1, size=(num_tasks, 4, 2))
  xq = rng.uniform(-1, 1, size=(num_tasks, 5, 2))
  phase = rng.uniform(0, np.pi, size=(num_tasks, 1, 1))
  f = lambda x: np.sin(x[..., :1] * 2 + phase) * x[..., 1:]
  return {"xs": xs, "ys": f(xs), "xq": xq, "yq": f(xq)}


def _mlp_adapt(params, task):
  return jnp.mean((_mlp_apply(params, task["xs"]) - task["ys"]) ** 2)


def _mlp_meta(params, task):
  return jnp.mean((_mlp_apply(params, task["xq"]) - task["yq"]) ** 2)


def _reference_adapted(params, task, tx, num_steps):
  state = tx.init(params)
  for _ in range(num_steps):
    g = jax.grad(_mlp_adapt)(params, task)
    updates, state = tx.update(g, state, params)
    params = optax.apply_updates(params, updates)
  return params


def _reference_meta_loss(params, tasks, tx, num_steps):
  num_tasks = tasks["xs"].shape[0]
  total = 0.0
  for t in range(num_tasks):
    task = jax.tree_util.tree_map(lambda x, t=t: x[t], tasks)
    total += _mlp_meta(_reference_adapted(params, task, tx, num_steps), task)
  return total / num_tasks


def _finite_difference_grad(fn, params, eps=1e-6):
  """Central differences of a scalar fn over every entry of a pytree."""
  flat, unravel = ravel_pytree(params)
  fn_flat = jax.jit(lambda v: fn(unravel(v)))
  grad = np.zeros(flat.shape)
  for i in range(flat.size):
    step = np.zeros(flat.shape)
    step[i] = eps
    grad[i] = (fn_flat(flat + step) - fn_flat(flat - step)) / (2 * eps)
  return unravel(jnp.asarray(grad))


_INNER_TXS = {
  "sgd": lambda: optax.sgd(0.3),
  "clipped_sgd": lambda: optax.chain(optax.clip_by_global_norm(0.05), optax.sgd(0.3)),
  "adam": lambda: optax.adam(0.05),
}


@pytest.mark.parametrize("tx_name", sorted(_INNER_TXS))
def test_mlp_second_order_matches_finite_differences(tx_name):
  tx = _INNER_TXS[tx_name]()
  params, tasks, num_steps = _mlp_init(), _mlp_tasks(), 2
  loss, grads = meta.meta_value_and_grad(
    _mlp_adapt, _mlp_meta, params, tasks, inner_tx=tx, num_steps=num_steps, order=2
  )
  reference = jax.jit(
    functools.partial(_reference_meta_loss, tasks=tasks, tx=tx, num_steps=num_steps)
  )
  np.testing.assert_allclose(loss, reference(params), rtol=1e-10)
  fd = _finite_difference_grad(reference, params)
  chex.assert_trees_all_close(grads, fd, rtol=1e-5, atol=1e-8)
  chex.assert_trees_all_equal_shapes(grads, params)


def test_mlp_first_order_is_grad_at_adapted_params():
  tx = optax.sgd(0.3)
  params, tasks, num_steps = _mlp_init(), _mlp_tasks(num_tasks=3), 3
  _, grads = meta.meta_value_and_grad(
    _mlp_adapt, _mlp_meta, params, tasks, inner_tx=tx, num_steps=num_steps, order=1
  )
  reference_adapted = jax.jit(functools.partial(_reference_adapted, tx=tx, num_steps=num_steps))
  expected = []
  for t in range(3):
    task = jax.tree_util.tree_map(lambda x, t=t: x[t], tasks)
    adapted = reference_adapted(params, task)
    expected.append(jax.grad(_mlp_meta)(adapted, task))
  expected = jax.tree_util.tree_map(lambda *g: sum(g) / 3, *expected)
  chex.assert_trees_all_close(grads, expected, rtol=1e-10, atol=1e-14)
  # And it is not the second-order gradient.
  _, second = meta.meta_value_and_grad(
    _mlp_adapt, _mlp_meta, params, tasks, inner_tx=tx, num_steps=num_steps, order=2
  )
  assert not np.allclose(second["w1"], grads["w1"], rtol=1e-3)


@pytest.mark.parametrize("clip", [False, True])
def test_mlp_meta_sgd_matches_finite_differences(clip):
  theta, tasks, num_steps = _mlp_init(), _mlp_tasks(), 2
  alpha = jax.tree_util.tree_map(
    lambda p: jnp.asarray(np.random.default_rng(p.size).uniform(0.1, 0.4, size=p.shape)), theta
  )

  def make_tx(a):
    tx = meta.meta_sgd(a)
    return optax.chain(optax.clip_by_global_norm(0.05), tx) if clip else tx

  meta_params = (theta, alpha)
  loss, grads = meta.meta_value_and_grad(
    _mlp_adapt,
    _mlp_meta,
    meta_params,
    tasks,
    inner_tx=lambda p: (p[0], make_tx(p[1])),
    num_steps=num_steps,
  )
  reference = jax.jit(lambda p: _reference_meta_loss(p[0], tasks, make_tx(p[1]), num_steps))
  np.testing.assert_allclose(loss, reference(meta_params), rtol=1e-10)
  fd = _finite_difference_grad(reference, meta_params)
  chex.assert_trees_all_close(grads, fd, rtol=1e-5, atol=1e-8)
  assert np.abs(np.asarray(grads[1]["w1"])).max() > 1e-4  # alpha gets a real gradient.


# ---------------------------------------------------------------------------
# Loss parameters (RNet / CNet style): meta-learned, used by adapt_loss only.
#   adapt_loss(theta, phi) = 0.5 theta^T A theta - (b + C phi)^T theta
# One SGD step: theta' = (I - alpha A) theta + alpha (b + C phi), so
#   order 2: d theta_N / d phi = sum_k (I - alpha A)^(N-1-k) alpha C,
#   order 1: d theta_N / d phi = N alpha C (each inner gradient at its frozen
#            iterate still depends on phi), d theta_N / d theta = I.
# ---------------------------------------------------------------------------

PHI_DIM = 2


def _quad_phi_tasks(num_tasks=2, seed=3):
  tasks = _quadratic_tasks(num_tasks, seed)
  tasks["cmat"] = np.random.default_rng(seed + 1).normal(size=(num_tasks, DIM, PHI_DIM))
  return tasks


def _quad_phi_adapt(theta, task, phi):
  return 0.5 * theta @ task["a"] @ theta - (task["b"] + task["cmat"] @ phi) @ theta


def _quad_phi_reference(theta0, phi, tasks, lr, num_steps, order):
  num_tasks = tasks["a"].shape[0]
  loss, g_theta, g_phi = 0.0, np.zeros(DIM), np.zeros(PHI_DIM)
  for t in range(num_tasks):
    a, b, c, cm = (tasks[k][t] for k in ("a", "b", "c", "cmat"))
    m = np.eye(DIM) - lr * a
    theta, jac_theta, jac_phi = np.array(theta0), np.eye(DIM), np.zeros((DIM, PHI_DIM))
    for _ in range(num_steps):
      theta = m @ theta + lr * (b + cm @ phi)
      jac_theta = m @ jac_theta if order == 2 else jac_theta
      jac_phi = (m @ jac_phi if order == 2 else jac_phi) + lr * cm
    r = theta - c
    loss += 0.5 * r @ r
    g_theta += jac_theta.T @ r
    g_phi += jac_phi.T @ r
  return loss / num_tasks, g_theta / num_tasks, g_phi / num_tasks


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("num_steps", [1, 3])
def test_quadratic_loss_params_closed_form(order, num_steps):
  tasks, lr = _quad_phi_tasks(), 0.1
  theta0, phi0 = jnp.array([0.3, -0.2, 0.5]), jnp.array([0.7, -0.4])
  loss, grads = meta.meta_value_and_grad(
    _quad_phi_adapt,
    _quad_meta,
    {"theta": theta0, "phi": phi0},
    tasks,
    inner_tx=lambda p: (p["theta"], optax.sgd(lr), p["phi"]),
    num_steps=num_steps,
    order=order,
  )
  ref_loss, ref_theta, ref_phi = _quad_phi_reference(
    np.asarray(theta0), np.asarray(phi0), tasks, lr, num_steps, order
  )
  np.testing.assert_allclose(loss, ref_loss, rtol=1e-12)
  np.testing.assert_allclose(grads["theta"], ref_theta, rtol=1e-10)
  np.testing.assert_allclose(grads["phi"], ref_phi, rtol=1e-10)
  assert np.abs(ref_phi).max() > 1e-3  # phi gets a real gradient, also at order 1.


def _mlp_phi_init(seed=2):
  rng = np.random.default_rng(seed)
  return {"w": jnp.asarray(rng.normal(size=(3,)) * 0.7), "b": jnp.asarray(0.1)}


def _mlp_phi_adapt(params, task, phi):
  """Fit on the support set plus a learned penalty softplus(phi . [x, f(x)])."""
  pred = _mlp_apply(params, task["xs"])
  feats = jnp.concatenate([task["xs"], pred], axis=-1)
  penalty = jnp.mean(jax.nn.softplus(feats @ phi["w"] + phi["b"]))
  return jnp.mean((pred - task["ys"]) ** 2) + penalty


def _reference_phi_meta_loss(theta, phi, tasks, tx, num_steps, frozen=None):
  """Python inner loop; with `frozen` iterates, each inner gradient is taken there."""
  total = 0.0
  for t in range(tasks["xs"].shape[0]):
    task = jax.tree_util.tree_map(lambda x, t=t: x[t], tasks)
    p, state = theta, tx.init(theta)
    for k in range(num_steps):
      at = p if frozen is None else frozen[t][k]
      g = jax.grad(_mlp_phi_adapt)(at, task, phi)
      updates, state = tx.update(g, state, p)
      p = optax.apply_updates(p, updates)
    total += _mlp_meta(p, task)
  return total / tasks["xs"].shape[0]


def _reference_iterates(theta, phi, tasks, tx, num_steps):
  out = []
  for t in range(tasks["xs"].shape[0]):
    task = jax.tree_util.tree_map(lambda x, t=t: x[t], tasks)
    p, state, its = theta, tx.init(theta), []
    for _ in range(num_steps):
      its.append(p)
      updates, state = tx.update(jax.grad(_mlp_phi_adapt)(p, task, phi), state, p)
      p = optax.apply_updates(p, updates)
    out.append(its)
  return out


def _reference_adapted_phi(theta, phi, task, tx, num_steps):
  state = tx.init(theta)
  for _ in range(num_steps):
    updates, state = tx.update(jax.grad(_mlp_phi_adapt)(theta, task, phi), state, theta)
    theta = optax.apply_updates(theta, updates)
  return theta


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("tx_name", ["sgd", "clipped_sgd"])
def test_mlp_loss_params_match_finite_differences(order, tx_name):
  tx = _INNER_TXS[tx_name]()
  theta, phi, tasks, num_steps = _mlp_init(), _mlp_phi_init(), _mlp_tasks(), 3
  params = {"theta": theta, "phi": phi}
  loss, grads = meta.meta_value_and_grad(
    _mlp_phi_adapt,
    _mlp_meta,
    params,
    tasks,
    inner_tx=lambda p: meta.InnerSplit(p["theta"], tx, p["phi"]),
    num_steps=num_steps,
    order=order,
  )
  # Order 1 is the exact gradient of the loss whose inner gradients are taken
  # at the iterates of the base point, held fixed.
  frozen = None if order == 2 else _reference_iterates(theta, phi, tasks, tx, num_steps)
  reference = jax.jit(
    lambda p: _reference_phi_meta_loss(p["theta"], p["phi"], tasks, tx, num_steps, frozen)
  )
  np.testing.assert_allclose(loss, reference(params), rtol=1e-10)
  fd = _finite_difference_grad(reference, params)
  chex.assert_trees_all_close(grads, fd, rtol=1e-5, atol=1e-8)
  assert np.abs(np.asarray(grads["phi"]["w"])).max() > 1e-4
  if order == 1:  # theta's part is FOMAML's: the gradient at the adapted params.
    expected = []
    for t in range(2):
      task = jax.tree_util.tree_map(lambda x, t=t: x[t], tasks)
      adapted = _reference_adapted_phi(theta, phi, task, tx, num_steps)
      expected.append(jax.grad(_mlp_meta)(adapted, task))
    expected = jax.tree_util.tree_map(lambda *g: sum(g) / 2, *expected)
    chex.assert_trees_all_close(grads["theta"], expected, rtol=1e-10, atol=1e-14)


def test_meta_sgd_with_loss_params_matches_finite_differences():
  theta, phi, tasks, num_steps = _mlp_init(), _mlp_phi_init(), _mlp_tasks(), 2
  alpha = jax.tree_util.tree_map(lambda p: jnp.full(p.shape, 0.2), theta)
  params = {"theta": theta, "alpha": alpha, "phi": phi}
  make_tx = lambda a: optax.chain(optax.clip_by_global_norm(0.05), meta.meta_sgd(a))
  loss, grads = meta.meta_value_and_grad(
    _mlp_phi_adapt,
    _mlp_meta,
    params,
    tasks,
    inner_tx=lambda p: (p["theta"], make_tx(p["alpha"]), p["phi"]),
    num_steps=num_steps,
  )
  reference = jax.jit(
    lambda p: _reference_phi_meta_loss(p["theta"], p["phi"], tasks, make_tx(p["alpha"]), num_steps)
  )
  np.testing.assert_allclose(loss, reference(params), rtol=1e-10)
  chex.assert_trees_all_close(
    grads, _finite_difference_grad(reference, params), rtol=1e-5, atol=1e-8
  )


def test_return_adapted_matches_vmapped_adapt():
  theta, phi, tasks = _mlp_init(), _mlp_phi_init(), _mlp_tasks(num_tasks=3)
  tx = optax.sgd(0.3)
  loss, grads, adapted = meta.meta_value_and_grad(
    _mlp_phi_adapt,
    _mlp_meta,
    phi,
    tasks,
    inner_tx=lambda p: (theta, tx, p),
    num_steps=2,
    order=1,
    return_adapted=True,
  )
  expected = jax.vmap(
    lambda t: meta.inner_adapt(_mlp_phi_adapt, theta, t, inner_tx=tx, num_steps=2, loss_params=phi)[
      0
    ]
  )(tasks)
  chex.assert_trees_all_close(adapted, expected, rtol=1e-12)
  chex.assert_trees_all_equal_shapes(grads, phi)
  plain = meta.meta_value_and_grad(
    _mlp_phi_adapt, _mlp_meta, phi, tasks, inner_tx=lambda p: (theta, tx, p), num_steps=2, order=1
  )
  chex.assert_trees_all_close((loss, grads), plain, rtol=1e-12)


def test_adapt_with_loss_params_and_bad_split():
  theta, phi, tasks = _mlp_init(), _mlp_phi_init(), _mlp_tasks()
  task = jax.tree_util.tree_map(lambda x: x[0], tasks)
  tx = optax.sgd(0.3)
  adapted, losses = meta.inner_adapt(
    _mlp_phi_adapt, theta, task, inner_tx=tx, num_steps=3, loss_params=phi
  )
  chex.assert_trees_all_close(adapted, _reference_adapted_phi(theta, phi, task, tx, 3), rtol=1e-12)
  np.testing.assert_allclose(losses[0], _mlp_phi_adapt(theta, task, phi), rtol=1e-12)
  with pytest.raises(ValueError, match="length 4"):
    meta.meta_value_and_grad(
      _mlp_phi_adapt, _mlp_meta, theta, tasks, num_steps=1, inner_tx=lambda p: (p, tx, phi, phi)
    )


# ---------------------------------------------------------------------------
# Equivalences: map vs vmap, checkpoint on/off, jit vs no jit.
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("order", [1, 2])
def test_batching_checkpoint_and_jit_agree(order):
  params, tasks = _mlp_init(seed=4), _mlp_tasks(num_tasks=3, seed=5)
  kwargs = dict(
    inner_tx=optax.sgd(0.2), num_steps=3, order=order, msl_weights=jnp.array([0.1, 0.3, 0.6])
  )
  run = functools.partial(meta.meta_value_and_grad, _mlp_adapt, _mlp_meta, **kwargs)
  base = run(params, tasks)
  variants = {
    "vmap": run(params, tasks, task_batching="vmap"),
    "jit": jax.jit(run)(params, tasks),
  }
  if order == 2:  # The costlier variants once.
    variants["no_checkpoint"] = run(params, tasks, checkpoint=False)
    variants["batch_size_2"] = run(params, tasks, task_batch_size=2)
    for policy in ("dots", "dots_no_batch"):
      variants[policy] = run(params, tasks, remat_policy=policy)
  for name, value in variants.items():
    try:
      chex.assert_trees_all_close(value, base, rtol=1e-12, atol=1e-15)
    except AssertionError as e:
      raise AssertionError(f"variant {name} disagrees") from e


def test_unknown_remat_policy_is_refused():
  with pytest.raises(ValueError, match="remat_policy must be one of"):
    meta.meta_value_and_grad(
      _mlp_adapt,
      _mlp_meta,
      _mlp_init(),
      _mlp_tasks(),
      inner_tx=optax.sgd(0.1),
      num_steps=1,
      remat_policy="everything",
    )


def test_adapt_checkpoint_and_jit_agree():
  params, tasks = _mlp_init(), _mlp_tasks()
  task = jax.tree_util.tree_map(lambda x: x[0], tasks)
  tx = optax.adam(0.05)
  run = functools.partial(meta.inner_adapt, _mlp_adapt, inner_tx=tx, num_steps=3)
  adapted, losses = run(params, task)
  reference = jax.jit(functools.partial(_reference_adapted, tx=tx, num_steps=3))
  chex.assert_trees_all_close(adapted, reference(params, task), rtol=1e-12)
  chex.assert_trees_all_close(run(params, task, checkpoint=False), (adapted, losses), rtol=1e-12)
  chex.assert_trees_all_close(jax.jit(run)(params, task), (adapted, losses), rtol=1e-12)
  assert losses[-1] < losses[0]


# ---------------------------------------------------------------------------
# meta_sgd.
# ---------------------------------------------------------------------------


def test_meta_sgd_update_is_minus_alpha_g():
  grads = {"w": jnp.array([[1.0, -2.0], [0.5, 3.0]]), "b": jnp.array([4.0, -1.0])}
  alpha = {"w": jnp.array([[0.1, 0.2], [0.3, 0.4]]), "b": jnp.array([0.5, 0.25])}
  tx = meta.meta_sgd(alpha)
  state = tx.init(grads)
  assert isinstance(state, optax.EmptyState)
  updates, new_state = tx.update(grads, state)
  assert isinstance(new_state, optax.EmptyState)
  np.testing.assert_allclose(updates["w"], [[-0.1, 0.4], [-0.15, -1.2]])
  np.testing.assert_allclose(updates["b"], [-2.0, 0.25])
  # A scalar alpha broadcasts to every leaf; a scalar leaf to its tensor.
  updates, _ = meta.meta_sgd(0.5).update(grads, optax.EmptyState())
  np.testing.assert_allclose(updates["b"], [-2.0, 0.5])
  updates, _ = meta.meta_sgd({"w": 2.0, "b": jnp.array([1.0, 0.0])}).update(
    grads, optax.EmptyState()
  )
  np.testing.assert_allclose(updates["w"], [[-2.0, 4.0], [-1.0, -6.0]])
  np.testing.assert_allclose(updates["b"], [-4.0, 0.0])


def test_meta_sgd_grad_wrt_alpha_closed_form():
  g = {"w": jnp.array([1.0, -2.0, 0.5]), "b": jnp.array([3.0])}
  v = {"w": jnp.array([0.3, 0.1, -2.0]), "b": jnp.array([-1.5])}
  alpha = {"w": jnp.array([0.1, 0.2, 0.3]), "b": jnp.array([0.4])}

  def objective(a):
    updates, _ = meta.meta_sgd(a).update(g, optax.EmptyState())
    pairs = zip(jax.tree.leaves(updates), jax.tree.leaves(v), strict=True)
    return sum(jnp.sum(u * w) for u, w in pairs)

  grad = jax.grad(objective)(alpha)
  np.testing.assert_allclose(grad["w"], -np.asarray(g["w"]) * np.asarray(v["w"]))
  np.testing.assert_allclose(grad["b"], -np.asarray(g["b"]) * np.asarray(v["b"]))
  # Scalar alpha: d/da sum(-a g v) = -sum(g v).
  scalar_grad = jax.grad(lambda a: objective(jax.tree.map(lambda _: a, alpha)))(0.2)
  expected = -(np.dot(g["w"], v["w"]) + np.dot(g["b"], v["b"]))
  np.testing.assert_allclose(scalar_grad, expected)


def test_meta_sgd_rejects_bad_alpha():
  grads = {"w": jnp.ones((2, 2))}
  with pytest.raises(ValueError, match="broadcast"):
    meta.meta_sgd({"w": jnp.ones((3,))}).update(grads, optax.EmptyState())
  with pytest.raises(ValueError, match="structure"):
    meta.meta_sgd({"v": jnp.ones((2, 2)), "w": jnp.ones((2, 2))}).update(grads, optax.EmptyState())


# ---------------------------------------------------------------------------
# msl_weights.
# ---------------------------------------------------------------------------


def _maml_plus_plus_reference(n, epoch, msl_epochs):
  """Transcription of MAML++'s get_per_step_loss_importance_vector."""
  loss_weights = np.ones(n) * (1.0 / n)
  decay_rate = 1.0 / n / msl_epochs
  min_value = 0.03 / n
  for i in range(n - 1):
    loss_weights[i] = np.maximum(loss_weights[i] - epoch * decay_rate, min_value)
  loss_weights[-1] = np.minimum(
    loss_weights[-1] + epoch * (n - 1) * decay_rate, 1.0 - (n - 1) * min_value
  )
  return loss_weights


def test_msl_weights_golden_values():
  np.testing.assert_allclose(meta.msl_weights(5, 0, 15), [0.2] * 5, rtol=1e-12)
  w10 = meta.msl_weights(5, 10, 15)
  np.testing.assert_allclose(w10, [1 / 15] * 4 + [11 / 15], rtol=1e-12)
  np.testing.assert_allclose(w10, [0.0667] * 4 + [0.7333], atol=5e-5)
  np.testing.assert_allclose(meta.msl_weights(5, 40, 15), [0.006] * 4 + [0.976], rtol=1e-12)
  np.testing.assert_allclose(meta.msl_weights(1, 7, 15), [1.0])


@pytest.mark.parametrize("n", [1, 2, 5, 8])
def test_msl_weights_match_reference_and_sum_to_one(n):
  for msl_epochs in (1, 10, 15):
    for epoch in (0, 1, 3, 9, 14, 15, 30):
      w = meta.msl_weights(n, epoch, msl_epochs)
      chex.assert_shape(w, (n,))
      np.testing.assert_allclose(w, _maml_plus_plus_reference(n, epoch, msl_epochs), atol=1e-12)
      np.testing.assert_allclose(np.sum(w), 1.0, rtol=1e-12)
      assert np.all(np.asarray(w) >= 0.03 / n - 1e-15)


def test_msl_weights_jit_traced_epoch():
  jitted = jax.jit(lambda e: meta.msl_weights(5, e, 15))
  for epoch in (0, 4, 10, 20):
    np.testing.assert_allclose(jitted(epoch), meta.msl_weights(5, epoch, 15), rtol=1e-12)


@pytest.mark.parametrize(
  "args, match",
  [
    ((0, 0, 15), "num_steps"),
    ((5, 0, 0), "msl_epochs"),
    ((5, -1, 15), "epoch"),
    ((2.0, 0, 15), "num_steps"),
  ],
)
def test_msl_weights_rejects_bad_args(args, match):
  with pytest.raises(ValueError, match=match):
    meta.msl_weights(*args)


# ---------------------------------------------------------------------------
# Reptile and the finiteness guard.
# ---------------------------------------------------------------------------


def test_reptile_update_formula():
  params = {"w": jnp.array([[1.0, 2.0]]), "b": jnp.array(0.5)}
  adapted = {
    "w": jnp.array([[[2.0, 2.0]], [[0.0, 4.0]], [[1.0, 3.0]]]),
    "b": jnp.array([1.0, 2.0, 0.0]),
  }
  new = meta.reptile_update(params, adapted, 0.5)
  # mean w = [[1, 3]], mean b = 1.
  np.testing.assert_allclose(new["w"], [[1.0, 2.5]])
  np.testing.assert_allclose(new["b"], 0.75)
  np.testing.assert_allclose(meta.reptile_update(params, adapted, 1.0)["w"], [[1.0, 3.0]])


def test_reptile_with_vmapped_adapt():
  tasks = _quadratic_tasks(num_tasks=3, seed=7)
  theta0 = jnp.array([0.5, -0.5, 0.0])
  adapt = functools.partial(meta.inner_adapt, _quad_adapt, inner_tx=optax.sgd(0.1), num_steps=2)
  adapted, _ = jax.vmap(adapt, in_axes=(None, 0))(theta0, tasks)
  chex.assert_shape(adapted, (3, DIM))
  expected = np.zeros(DIM)
  for t in range(3):
    theta = np.asarray(theta0)
    for _ in range(2):
      theta = theta - 0.1 * (tasks["a"][t] @ theta - tasks["b"][t])
    expected += theta / 3
  expected = np.asarray(theta0) + 0.25 * (expected - np.asarray(theta0))
  np.testing.assert_allclose(meta.reptile_update(theta0, adapted, 0.25), expected, rtol=1e-12)


def test_reptile_rejects_bad_adapted_params():
  with pytest.raises(ValueError, match="T, "):
    meta.reptile_update({"w": jnp.ones((2,))}, {"w": jnp.ones((2,))}, 0.1)
  with pytest.raises(ValueError, match="structure"):
    meta.reptile_update({"w": jnp.ones((2,))}, {"v": jnp.ones((3, 2))}, 0.1)


def test_is_finite_tree():
  good = {"a": jnp.ones((2, 3)), "b": (jnp.zeros(()), jnp.arange(3))}
  assert bool(meta.is_finite_tree(good))
  assert bool(meta.is_finite_tree({}))
  for bad in (jnp.nan, jnp.inf, -jnp.inf):
    tree = {"a": jnp.ones((2, 3)).at[1, 2].set(bad), "b": jnp.zeros(())}
    assert not bool(meta.is_finite_tree(tree))
    assert not bool(jax.jit(meta.is_finite_tree)(tree))
  assert bool(jax.jit(meta.is_finite_tree)(good))


# ---------------------------------------------------------------------------
# Argument validation.
# ---------------------------------------------------------------------------


def _quad_call(tasks=None, **overrides):
  kwargs = {"inner_tx": optax.sgd(0.1), "num_steps": 2, **overrides}
  tasks = _quadratic_tasks() if tasks is None else tasks
  return meta.meta_value_and_grad(_quad_adapt, _quad_meta, jnp.zeros(DIM), tasks, **kwargs)


@pytest.mark.parametrize(
  "overrides, match",
  [
    (dict(order=3), "order"),
    (dict(order=0), "order"),
    (dict(task_batching="pmap"), "task_batching"),
    (dict(num_steps=-1), "num_steps"),
    (dict(num_steps=2.0), "num_steps"),
    (dict(msl_weights=jnp.ones(3)), "msl_weights"),
    (dict(inner_tx="sgd"), "inner_tx"),
    (dict(inner_tx=lambda p: (p, "sgd")), "inner_tx"),
    (dict(task_batching="vmap", task_batch_size=2), "task_batch_size"),
    (dict(tasks={"a": np.ones((2, 3, 3)), "b": np.ones((3, 3))}), "task axis"),
    (dict(tasks={"a": np.ones((2, 3, 3)), "b": np.ones(())}), "task axis"),
  ],
)
def test_meta_value_and_grad_rejects_bad_args(overrides, match):
  with pytest.raises(ValueError, match=match):
    _quad_call(**overrides)


# ---------------------------------------------------------------------------
# Memory: XLA's own accounting of the compiled meta-gradient.
# ---------------------------------------------------------------------------


def _compile(num_tasks, num_steps, metasgd=False, **kwargs):
  """The jitted meta-gradient of a small MLP regression, compiled.

  With `metasgd`, the parameters are `{'theta': mlp, 'alpha': rates}` and
  `kwargs` must pass the matching `inner_tx`.
  """
  width, points = 128, 256
  rng = np.random.default_rng(0)
  params = {
    "w1": jnp.asarray(rng.normal(size=(4, width)) * 0.1),
    "w2": jnp.asarray(rng.normal(size=(width, width)) * 0.05),
    "w3": jnp.asarray(rng.normal(size=(width, 1)) * 0.1),
  }
  apply = lambda p, x: jnp.tanh(jnp.tanh(x @ p["w1"]) @ p["w2"]) @ p["w3"]
  loss = lambda p, t: jnp.mean((apply(p, t["x"]) - t["y"]) ** 2)
  tasks = {"x": jnp.ones((num_tasks, points, 4)), "y": jnp.ones((num_tasks, points, 1))}
  if metasgd:
    params = {
      "theta": params,
      "alpha": jax.tree_util.tree_map(lambda w: 0.1 * jnp.ones_like(w), params),
    }
  kwargs.setdefault("inner_tx", optax.sgd(0.1))
  run = functools.partial(meta.meta_value_and_grad, loss, loss, num_steps=num_steps, **kwargs)
  return jax.jit(run).lower(params, tasks).compile()


def _temp_bytes(num_tasks, num_steps, **kwargs):
  analysis = _compile(num_tasks, num_steps, **kwargs).memory_analysis()
  if analysis is None:
    pytest.skip("memory_analysis is not available on this backend")
  return analysis.temp_size_in_bytes


def test_memory_is_bounded_in_tasks_and_steps():
  base = _temp_bytes(2, 4)
  # lax.map of per-task value_and_grad: temporaries do not scale with T ...
  many_tasks = _temp_bytes(8, 4)
  assert many_tasks < 1.5 * base
  # ... whereas vmap holds every task's intermediates at once.
  assert _temp_bytes(8, 4, task_batching="vmap") > 3 * many_tasks
  # jax.checkpoint on the scanned step keeps only the carried params per step.
  assert _temp_bytes(2, 4, checkpoint=False) > 2 * base


def test_first_order_skips_rematerialisation():
  # First-order Meta-SGD: the backward pass needs each step's (constant)
  # gradient to differentiate `-alpha * g` in alpha. Rematerialising the step
  # would recompute that whole inner gradient; with checkpoint on, the compiled
  # meta-gradient must cost what it costs with checkpoint off.
  metasgd = lambda p: (p["theta"], meta.meta_sgd(p["alpha"]))
  flops = lambda **kw: _compile(2, 4, inner_tx=metasgd, metasgd=True, **kw).cost_analysis()["flops"]
  assert flops(order=1, checkpoint=True) == pytest.approx(flops(order=1, checkpoint=False))
  # Second order keeps the rematerialisation, so there it costs more.
  assert flops(order=2, checkpoint=True) > 1.05 * flops(order=2, checkpoint=False)
