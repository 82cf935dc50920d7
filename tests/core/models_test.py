"""Tests for mpnet_jax.core.models, against NumPy re-implementations and hand values."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax.core import models
from tests.jax_checks import assert_transforms_agree

KEY = jax.random.key(0)


def _np(tree):
  return jax.tree.map(np.asarray, tree)


def _random_variables(net, *args, seed=1, scale=0.3, **kwargs):
  """Random variables of `net`'s structure, without compiling its init."""
  shapes = jax.eval_shape(lambda: net.init(KEY, *args, **kwargs))
  rng = np.random.default_rng(seed)
  return jax.tree.map(lambda s: jnp.asarray(scale * rng.standard_normal(s.shape), s.dtype), shapes)


def _np_prelu(x, slope):
  return np.where(x >= 0, x, slope * x)


def _np_prelu_mlp(p, x, num_hidden, zero_after=None):
  """NumPy `_PReLUMLP`/PNet forward; `zero_after` zeroes activations after layer i < it."""
  for i in range(num_hidden):
    x = _np_prelu(
      x @ p[f"dense_{i}"]["kernel"] + p[f"dense_{i}"]["bias"], p[f"prelu_{i}"]["negative_slope"]
    )
    if zero_after is not None and i < zero_after:
      x = np.zeros_like(x)
  last = p["output"] if "output" in p else p[f"dense_{num_hidden}"]
  return x @ last["kernel"] + last["bias"]


def _np_pe(x, num_frequencies, scale):
  """Brute-force loop implementation of the documented layout."""
  x = np.asarray(x, np.float64)
  out = np.zeros(x.shape[:-1] + (x.shape[-1] * 2 * num_frequencies,))
  for idx in np.ndindex(x.shape[:-1]):
    for d in range(x.shape[-1]):
      for k in range(num_frequencies):
        a = (2.0**k) * np.pi * scale * x[idx + (d,)]
        out[idx + (d * 2 * num_frequencies + 2 * k,)] = np.sin(a)
        out[idx + (d * 2 * num_frequencies + 2 * k + 1,)] = np.cos(a)
  return out


def _kernel_shapes(params, prefix="dense_"):
  n = len([k for k in params if k.startswith(prefix)])
  return [tuple(params[f"{prefix}{i}"]["kernel"].shape) for i in range(n)]


# ----------------------------------------------------------------------------- ENet


@pytest.mark.parametrize(
  "factory, n, layers",
  [
    (models.enet_2d, 2800, [2800, 512, 256, 128, 28]),
    (models.enet_3d, 6000, [6000, 786, 512, 256, 60]),
  ],
)
def test_enet_paper_sizes(factory, n, layers):
  enet = factory()
  shapes = jax.eval_shape(enet.init, KEY, jnp.zeros((2, n)))["params"]
  enc = list(zip(layers[:-1], layers[1:], strict=True))
  dec = [(b, a) for a, b in reversed(enc)]
  assert _kernel_shapes(shapes["encoder"]) == enc
  assert _kernel_shapes(shapes["decoder"]) == dec
  for part in ("encoder", "decoder"):
    slopes = [k for k in shapes[part] if k.startswith("prelu_")]
    assert len(slopes) == len(layers) - 2  # No activation on the code / reconstruction.
  code, recon = jax.eval_shape(
    lambda: enet.apply(enet.init(KEY, jnp.zeros((2, n))), jnp.zeros((2, n)))
  )
  assert code.shape == (2, layers[-1])
  assert recon.shape == (2, n)


def test_enet_last_encoder_kernel_2d_default():
  enet = models.ENet()
  variables = jax.eval_shape(enet.init, KEY, jnp.zeros((1, 2800)))
  assert models.enet_last_encoder_kernel(variables["params"]).shape == (128, 28)
  assert models.enet_last_encoder_kernel(variables).shape == (128, 28)


def test_enet_last_encoder_kernel_is_code_layer():
  enet = models.ENet(hidden=(6, 5), latent=3)
  params = _random_variables(enet, jnp.zeros((1, 8)))["params"]
  kernel = models.enet_last_encoder_kernel(params)
  np.testing.assert_array_equal(kernel, params["encoder"]["dense_2"]["kernel"])
  chex.assert_shape(kernel, (5, 3))
  # The code is linear in exactly that kernel: code = h @ kernel + bias.
  x = jnp.ones((1, 8))
  encode = jax.jit(lambda p: enet.apply({"params": p}, x, method=enet.encode))
  shifted = jax.tree.map(lambda v: v, params)
  shifted["encoder"]["dense_2"] = {
    "kernel": kernel + 1.0,
    "bias": params["encoder"]["dense_2"]["bias"],
  }
  p = _np(params)["encoder"]
  h = _np_prelu(
    _np_prelu(
      np.asarray(x) @ p["dense_0"]["kernel"] + p["dense_0"]["bias"], p["prelu_0"]["negative_slope"]
    )
    @ p["dense_1"]["kernel"]
    + p["dense_1"]["bias"],
    p["prelu_1"]["negative_slope"],
  )
  np.testing.assert_allclose(
    encode(shifted) - encode(params),
    np.repeat(h.sum(-1, keepdims=True), 3, -1),
    rtol=1e-4,
    atol=1e-5,
  )
  with pytest.raises(ValueError, match="encoder"):
    models.enet_last_encoder_kernel({"pnet": {}})


def test_enet_init_values():
  enet = models.ENet(hidden=(7, 5), latent=3)
  params = jax.jit(enet.init)(KEY, jnp.zeros((1, 12)))["params"]
  for part in ("encoder", "decoder"):
    for i in range(2):  # PyTorch-like PReLU init.
      np.testing.assert_allclose(params[part][f"prelu_{i}"]["negative_slope"], 0.25)


def test_enet_matches_numpy_jit_vmap():
  enet = models.ENet(hidden=(7, 5), latent=3)
  x = np.asarray(jax.random.normal(KEY, (4, 12)), np.float32)
  variables = _random_variables(enet, x)
  p = _np(variables["params"])
  code, recon = enet.apply(variables, x)  # Not jitted.
  chex.assert_shape([code, recon], [(4, 3), (4, 12)])
  ref_code = _np_prelu_mlp(p["encoder"], x, 2)
  ref_recon = _np_prelu_mlp(p["decoder"], ref_code, 2)
  np.testing.assert_allclose(code, ref_code, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(recon, ref_recon, rtol=1e-5, atol=1e-5)
  assert_transforms_agree(enet.apply, (variables, x))
  _, (vcode, vrecon) = assert_transforms_agree(enet.apply, (variables, x), vmap_axes=(None, 0))
  np.testing.assert_allclose(vcode, code, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(vrecon, recon, rtol=1e-5, atol=1e-6)
  encode = jax.jit(lambda v, c: enet.apply(v, c, method=enet.encode))
  np.testing.assert_allclose(encode(variables, x), ref_code, rtol=1e-5, atol=1e-5)
  # decode reads its output size from the parameters.
  decode = jax.jit(lambda v, c: enet.apply(v, c, method=enet.decode))
  np.testing.assert_allclose(decode(variables, ref_code), ref_recon, rtol=1e-5, atol=1e-5)
  # Any leading batch shape.
  c3, r3 = jax.jit(enet.apply)(variables, x.reshape(2, 2, 12))
  chex.assert_shape([c3, r3], [(2, 2, 3), (2, 2, 12)])
  np.testing.assert_allclose(r3.reshape(4, 12), recon, rtol=1e-5, atol=1e-6)


def test_enet_cloud_rank_2_flattens_point_major():
  cloud = np.asarray(jax.random.normal(KEY, (3, 6, 2)), np.float32)  # [B, M, D]
  flat_net = models.ENet(hidden=(5,), latent=2)
  cloud_net = models.ENet(hidden=(5,), latent=2, cloud_rank=2)
  variables = _random_variables(flat_net, cloud.reshape(3, 12))
  # Same parameter tree as the flat net.
  assert jax.tree.structure(jax.eval_shape(cloud_net.init, KEY, cloud)) == jax.tree.structure(
    variables
  )
  code, recon = jax.jit(cloud_net.apply)(variables, cloud)
  chex.assert_shape(recon, cloud.shape)  # Reconstruction has the input's shape.
  # Point-major flattening: x0, y0, x1, y1, ...
  flat = np.stack([cloud[:, :, 0], cloud[:, :, 1]], axis=-1).reshape(3, 12)
  ref_code, ref_recon = jax.jit(flat_net.apply)(variables, flat)
  np.testing.assert_allclose(code, ref_code, rtol=1e-6)
  np.testing.assert_allclose(recon, np.asarray(ref_recon).reshape(cloud.shape), rtol=1e-6)


def test_enet_errors():
  enet = models.ENet(hidden=(4,), latent=2)
  init = lambda net, x, **kw: jax.eval_shape(lambda: net.init(KEY, x, **kw))
  with pytest.raises(ValueError, match="output size"):
    init(enet, jnp.zeros((1, 2)), method=enet.decode)
  fixed = models.ENet(hidden=(4,), latent=2, input_dim=8)
  p = init(fixed, jnp.zeros((1, 2)), method=fixed.decode)  # Size from input_dim.
  chex.assert_shape(p["params"]["decoder"]["dense_1"]["kernel"], (4, 8))
  with pytest.raises(ValueError, match="input_dim=8"):
    init(fixed, jnp.zeros((1, 9)))
  with pytest.raises(ValueError, match="cloud_rank"):
    init(models.ENet(cloud_rank=3), jnp.zeros((1, 2, 2, 2)))
  with pytest.raises(ValueError, match=r"\[\.\.\., 2\]"):
    jax.eval_shape(
      lambda: enet.apply(enet.init(KEY, jnp.zeros((1, 6))), jnp.zeros((1, 3)), method=enet.decode)
    )


# ----------------------------------------------------------------------------- PNet


def test_pnet_paper_widths():
  pnet = models.pnet_default(2)
  assert pnet.dropout_rate == 0.5 and pnet.num_dropout_layers == 10
  shapes = jax.eval_shape(pnet.init, KEY, jnp.zeros((1, 28 + 4)))["params"]
  widths = [1280, 1024, 896, 768, 512, 384, 256, 256, 128, 64, 32]
  assert _kernel_shapes(shapes) == list(zip([32] + widths[:-1], widths, strict=True))
  assert shapes["output"]["kernel"].shape == (32, 2)
  assert len([k for k in shapes if k.startswith("prelu_")]) == 11
  shapes3 = jax.eval_shape(models.pnet_default(3).init, KEY, jnp.zeros((60 + 6,)))["params"]
  assert shapes3["dense_0"]["kernel"].shape == (66, 1280)
  assert shapes3["output"]["kernel"].shape == (32, 3)


def _tiny_pnet(**kw):
  pnet = models.PNet(out_dim=2, hidden=(16, 12, 8), num_dropout_layers=2, **kw)
  x = jax.random.normal(KEY, (5, 7))
  return pnet, _random_variables(pnet, x)["params"], x


def test_pnet_matches_numpy_any_batch_vmap_jit():
  pnet, params, x = _tiny_pnet()
  apply_fn = lambda p, v: pnet.apply({"params": p}, v)
  out = apply_fn(params, x)  # Not jitted.
  chex.assert_shape(out, (5, 2))
  np.testing.assert_allclose(
    out, _np_prelu_mlp(_np(params), np.asarray(x), 3), rtol=1e-5, atol=1e-5
  )
  japply = jax.jit(apply_fn)
  assert_transforms_agree(apply_fn, (params, x))
  x3 = x.reshape(5, 1, 7) * jnp.ones((1, 3, 1))
  out3 = japply(params, x3)
  chex.assert_shape(out3, (5, 3, 2))
  np.testing.assert_allclose(out3, np.repeat(np.asarray(out)[:, None], 3, 1), rtol=1e-5, atol=1e-6)
  chex.assert_shape(japply(params, x[0]), (2,))
  _, vmapped = assert_transforms_agree(apply_fn, (params, x), vmap_axes=(None, 0))
  np.testing.assert_allclose(vmapped, out, rtol=1e-5, atol=1e-6)
  # Dropout path: jit == non-jit with the same key.
  drop = lambda p, v, k: pnet.apply({"params": p}, v, deterministic=False, rngs={"dropout": k})
  assert_transforms_agree(drop, (params, x, jax.random.key(3)))


def test_pnet_dropout_determinism():
  pnet, params, x = _tiny_pnet()

  def run(seed, deterministic, rate):
    net = pnet.clone(dropout_rate=rate)
    return net.apply(
      {"params": params}, x, deterministic=deterministic, rngs={"dropout": jax.random.key(seed)}
    )

  run = jax.jit(run, static_argnums=(1, 2))
  det = pnet.apply({"params": params}, x)  # No rng needed.
  np.testing.assert_array_equal(run(1, True, 0.5), run(2, True, 0.5))
  np.testing.assert_allclose(run(1, True, 0.5), det, rtol=1e-6)
  np.testing.assert_array_equal(run(1, False, 0.5), run(1, False, 0.5))
  assert not np.allclose(run(1, False, 0.5), run(2, False, 0.5))
  assert not np.allclose(run(1, False, 0.5), det)
  np.testing.assert_allclose(run(1, False, 0.0), det, rtol=1e-6)


@pytest.mark.parametrize("k", [0, 1, 3])
def test_pnet_rate_one_zeroes_after_last_dropout_layer(k):
  # With rate 1, the output equals a forward pass whose activations are zero
  # after hidden layer k - 1 (and is then independent of the input).
  pnet = models.PNet(out_dim=2, hidden=(16, 12, 8), num_dropout_layers=k, dropout_rate=1.0)
  x = jax.random.normal(KEY, (5, 7))
  params = _random_variables(pnet, x)["params"]
  out = jax.jit(lambda p: pnet.apply({"params": p}, x, deterministic=False, rngs={"dropout": KEY}))(
    params
  )
  ref = _np_prelu_mlp(_np(params), np.asarray(x), 3, zero_after=k)
  np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)
  # Different hypotheses about k give different outputs, so the check is sharp.
  for other in {0, 1, 2, 3} - {k}:
    assert not np.allclose(ref, _np_prelu_mlp(_np(params), np.asarray(x), 3, zero_after=other))


def _capture(pnet, variables, x, key):
  return pnet.apply(
    variables,
    x,
    deterministic=False,
    rngs={"dropout": key},
    capture_intermediates=True,
    mutable=["intermediates"],
  )[1]["intermediates"]


def _dropout_indices(inter):
  return sorted(int(name.split("_")[1]) for name in inter if name.startswith("dropout_"))


def test_pnet_default_applies_ten_dropout_layers():
  # Paper-size net: which dropout layers are applied, from shapes alone.
  pnet = models.pnet_default(2)
  x = jnp.zeros((4, 32))
  inter = jax.eval_shape(lambda: _capture(pnet, pnet.init(KEY, x), x, KEY))
  assert _dropout_indices(inter) == list(range(10))  # Not after the 32-wide last layer.
  for i in range(10):
    chex.assert_shape(inter[f"dropout_{i}"]["__call__"][0], (4, models.PNET_HIDDEN[i]))
  # Same structure at small width: check the values each dropout layer produces.
  small = models.PNet(out_dim=2, hidden=(48,) * 11)
  x = jax.random.normal(KEY, (4, 32))
  variables = _random_variables(small, x)
  inter = jax.jit(lambda v, x, k: _capture(small, v, x, k))(variables, x, jax.random.key(5))
  assert _dropout_indices(inter) == list(range(10))
  for i in range(10):
    before = np.asarray(inter[f"prelu_{i}"]["__call__"][0])
    after = np.asarray(inter[f"dropout_{i}"]["__call__"][0])
    kept = after != 0
    # Inverted dropout: kept units are scaled by 1 / (1 - 0.5), about half are dropped.
    np.testing.assert_allclose(after[kept], 2.0 * before[kept], rtol=1e-5)
    assert 0.3 < 1.0 - kept[before != 0].mean() < 0.7


def test_pnet_errors():
  x = jnp.zeros((1, 4))
  init = lambda net: jax.eval_shape(net.init, KEY, x)
  with pytest.raises(ValueError, match="num_dropout_layers"):
    init(models.PNet(out_dim=2, hidden=(4, 4), num_dropout_layers=3))
  with pytest.raises(ValueError, match="dropout_rate"):
    init(models.PNet(out_dim=2, hidden=(4,), num_dropout_layers=1, dropout_rate=1.5))
  with pytest.raises(ValueError, match="hidden"):
    init(models.PNet(out_dim=2, hidden=(4, 0), num_dropout_layers=0))


# ----------------------------------------------------------------- positional encoding


def test_positional_encoding_hand_values():
  r = np.sqrt(0.5)
  out = models.positional_encoding(jnp.array([10.0, -5.0]))  # -> y = [0.5, -0.25]
  expected = np.array([
    # y = 0.5: angles pi/2, pi, 2pi, 4pi, 8pi; (sin, cos) pairs.
    1, 0, 0, -1, 0, 1, 0, 1, 0, 1,
    # y = -0.25: angles -pi/4, -pi/2, -pi, -2pi, -4pi.
    -r, r, -1, 0, 0, -1, 0, 1, 0, 1,
  ])  # fmt: skip
  chex.assert_shape(out, (20,))
  np.testing.assert_allclose(out, expected, atol=2e-6)


def test_positional_encoding_brute_force_and_module():
  x = np.asarray(jax.random.uniform(KEY, (2, 3, 3), minval=-20.0, maxval=20.0))
  out = models.positional_encoding(x, num_frequencies=3, scale=0.1)
  chex.assert_shape(out, (2, 3, 18))
  np.testing.assert_allclose(out, _np_pe(x, 3, 0.1), atol=2e-5)
  default = models.positional_encoding(x)
  chex.assert_shape(default, (2, 3, 30))
  np.testing.assert_allclose(default, _np_pe(x, 5, 1.0 / 20.0), atol=2e-5)
  module = models.PositionalEncoding(num_frequencies=3, scale=0.1)
  np.testing.assert_array_equal(module.apply({}, x), out)
  np.testing.assert_array_equal(
    jax.jit(models.positional_encoding, static_argnums=1)(x, 3, 0.1), out
  )
  # Integer coordinates are encoded as floats.
  np.testing.assert_allclose(
    models.positional_encoding(np.array([10, -5])),
    models.positional_encoding(np.array([10.0, -5.0])),
  )
  with pytest.raises(ValueError, match="x must be"):
    models.positional_encoding(jnp.float32(1.0))


# ------------------------------------------------------------------------- RNet, CNet


def _np_point_net(p, enc, point, goal, nf, scale, num_hidden):
  lead = np.broadcast_shapes(enc.shape[:-1], point.shape[:-1], goal.shape[:-1])
  feats = [enc, _np_pe(point, nf, scale), _np_pe(goal, nf, scale)]
  x = np.concatenate([np.broadcast_to(f, lead + f.shape[-1:]) for f in feats], axis=-1)
  for i in range(num_hidden):
    x = np.maximum(x @ p[f"dense_{i}"]["kernel"] + p[f"dense_{i}"]["bias"], 0.0)
  return (x @ p["output"]["kernel"] + p["output"]["bias"])[..., 0]


def _point_inputs():
  k1, k2, k3 = jax.random.split(KEY, 3)
  enc = np.asarray(jax.random.normal(k1, (4,)))  # [E], shared by all points.
  point = np.asarray(jax.random.uniform(k2, (3, 6, 2), minval=-20.0, maxval=20.0))  # [B, N, D]
  goal = np.asarray(jax.random.uniform(k3, (3, 1, 2), minval=-20.0, maxval=20.0))  # [B, 1, D]
  return enc, point, goal


def test_rnet_zero_at_init_and_trainable():
  rnet = models.RNet(hidden=(8, 8))
  enc, point, goal = _point_inputs()
  variables = jax.jit(rnet.init)(KEY, enc, point, goal)
  assert variables["params"]["dense_0"]["kernel"].shape == (4 + 2 * 2 * 10, 8)
  out, grads = jax.jit(
    lambda v: (
      rnet.apply(v, enc, point, goal),
      jax.grad(lambda w: rnet.apply(w, enc, point, goal).sum())(v),
    )
  )(variables)
  chex.assert_shape(out, (3, 6))
  np.testing.assert_array_equal(out, np.zeros((3, 6)))
  assert np.abs(grads["params"]["output"]["kernel"]).sum() > 0  # Trainable from zero.


def test_rnet_cnet_match_numpy_broadcast_vmap_jit():
  enc, point, goal = _point_inputs()
  sigmoid = lambda z: 1.0 / (1.0 + np.exp(-z))
  for net, post in (
    (models.RNet(hidden=(8, 6)), lambda z: z),
    (models.CNet(hidden=(8, 6)), sigmoid),
  ):
    variables = _random_variables(net, enc, point, goal)
    out = net.apply(variables, enc, point, goal)  # Not jitted.
    chex.assert_shape(out, (3, 6))
    ref = post(_np_point_net(_np(variables["params"]), enc, point, goal, 5, 1.0 / 20.0, 2))
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)
    assert np.std(np.asarray(out)) > 1e-3  # Depends on the point.
    japply = jax.jit(net.apply)
    assert_transforms_agree(net.apply, (variables, enc, point, goal))
    # Explicitly broadcast inputs give the same values.
    full = japply(
      variables, np.broadcast_to(enc, (3, 6, 4)), point, np.broadcast_to(goal, point.shape)
    )
    np.testing.assert_allclose(full, out, rtol=1e-5, atol=1e-6)
    fn = lambda p, g, net=net, v=variables: net.apply(v, enc, p, g)
    _, vmapped = assert_transforms_agree(fn, (point, goal), vmap_axes=0)
    np.testing.assert_allclose(vmapped, out, rtol=1e-5, atol=1e-6)


def test_cnet_in_unit_interval():
  cnet = models.CNet(hidden=(8, 8))
  enc, point, goal = _point_inputs()
  out = np.asarray(
    jax.jit(lambda: cnet.apply(cnet.init(KEY, enc, point, goal), enc, point, goal))()
  )
  chex.assert_shape(out, (3, 6))
  assert np.all(out > 0.0) and np.all(out < 1.0)
  assert np.ptp(out) > 1e-4
  zero = models.CNet(hidden=(8,), zero_output=True)
  out0 = jax.jit(lambda: zero.apply(zero.init(KEY, enc, point, goal), enc, point, goal))()
  np.testing.assert_array_equal(out0, np.full((3, 6), 0.5))


def test_point_net_errors():
  rnet = models.RNet(hidden=(4,))
  init = lambda *a: jax.eval_shape(rnet.init, KEY, *a)
  with pytest.raises(ValueError, match="last"):
    init(jnp.zeros(3), jnp.zeros((5, 2)), jnp.zeros(3))
  with pytest.raises(ValueError, match="broadcast"):
    init(jnp.zeros((4, 3)), jnp.zeros((5, 2)), jnp.zeros(2))
  with pytest.raises(ValueError, match="encoding"):
    init(jnp.float32(0.0), jnp.zeros((5, 2)), jnp.zeros(2))


def test_mixture_pick_takes_the_likeliest_mode_or_draws_by_weight():
  # Without a key the most likely mode's mean; with a key each row draws its own mode
  # with the softmax weights (10,000 rows: frequencies within 0.02).
  k, d, rows = 3, 2, 10_000
  means = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]], np.float32)
  logits = np.log(np.array([0.2, 0.5, 0.3], np.float32))
  out = np.tile(np.concatenate([means.ravel(), logits]), (rows, 1))
  m, lg = models.mixture_modes(out, d, k)
  chex.assert_shape((m, lg), ((rows, k, d), (rows, k)))
  best = models.mixture_pick(out[:4], d, k)
  chex.assert_shape(best, (4, d))
  np.testing.assert_array_equal(best, np.ones((4, d)))
  drawn = np.asarray(models.mixture_pick(out, d, k, jax.random.PRNGKey(0)))[:, 0]
  freq = np.array([np.mean(drawn == v) for v in (0.0, 1.0, 2.0)])
  np.testing.assert_allclose(freq, [0.2, 0.5, 0.3], atol=0.02)
  with pytest.raises(ValueError, match="9 outputs"):
    models.mixture_modes(out[:, :-1], d, k)
