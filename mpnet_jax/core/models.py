"""Flax networks of MPNet and of the learned collision terms.

* `ENet`: MPNet's contractive auto-encoder of an obstacle point cloud
  (encoder 2800->512->256->128->28 in 2D, 6000->786->512->256->60 in 3D, with a
  mirrored decoder). PReLU between layers, linear code and linear reconstruction.
* `PNet`: MPNet's planner, `[encoding, current, goal] -> next waypoint`, with
  PReLU after every hidden layer and dropout after the first ten.
* `positional_encoding` / `PositionalEncoding`: NeRF-style sine/cosine features.
* `RNet`: a per-point residual added to the collision term (exactly 0 at init).
* `CNet`: a learned per-point collision cost in (0, 1) that replaces
  `sigmoid(-min_m ||p - o_m||)`.

Every module works on any leading batch shape and under `jax.vmap`, and its
parameters are a plain pytree, so downstream code can write
`apply_fn = lambda params, x: pnet.apply({'params': params}, x)`.

PReLU is `flax.linen.PReLU` with a learned scalar slope initialised to 0.25,
as in PyTorch's `nn.PReLU()` that MPNet uses.
"""

import numbers
from collections.abc import Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mpnet_jax.core import _checks, rollout

# MPNet's sizes (Qureshi et al., 2019).
ENET_2D_HIDDEN = (512, 256, 128)
ENET_2D_LATENT = 28
ENET_3D_HIDDEN = (786, 512, 256)
ENET_3D_LATENT = 60
PNET_HIDDEN = (1280, 1024, 896, 768, 512, 384, 256, 256, 128, 64, 32)

_PRELU_INIT = 0.25  # PyTorch's nn.PReLU() default.


def _prelu(name: str) -> nn.PReLU:
  return nn.PReLU(negative_slope_init=_PRELU_INIT, name=name)


def _check_sizes(owner: str, field: str, sizes: Sequence[int]) -> None:
  if not all(isinstance(s, numbers.Integral) and s > 0 for s in sizes):
    raise ValueError(f"{owner}.{field} must be positive ints, got {tuple(sizes)!r}.")


class _PReLUMLP(nn.Module):
  """Dense layers with PReLU after each hidden one and a linear output.

  Parameters are `dense_0 .. dense_{H}` (the last one is the output layer) and
  `prelu_0 .. prelu_{H-1}`, where `H = len(hidden)`.

  Attributes:
    hidden: widths of the hidden layers.
    out_features: width of the output layer; `None` means it is given at call
      time, or read back from the existing parameters.
  """

  hidden: Sequence[int]
  out_features: int | None = None

  @nn.compact
  def __call__(self, x: jax.Array, out_features: int | None = None) -> jax.Array:
    out = out_features or self.out_features
    last = f"dense_{len(self.hidden)}"
    if out is None:
      params = self.variables.get("params", {})
      if last not in params:
        raise ValueError(
          "The output size of the layer is unknown: it is set neither by a field nor "
          "by an argument, and there are no parameters yet to read it from."
        )
      out = params[last]["kernel"].shape[-1]
    for i, width in enumerate(self.hidden):
      x = nn.Dense(width, name=f"dense_{i}")(x)
      x = _prelu(f"prelu_{i}")(x)
    return nn.Dense(out, name=last)(x)


class ENet(nn.Module):
  """MPNet's encoder of an obstacle point cloud, with its mirrored decoder.

  The encoder is `N -> hidden[0] -> ... -> hidden[-1] -> latent` and the decoder
  `latent -> hidden[-1] -> ... -> hidden[0] -> N`, with PReLU after every layer
  except the code layer and the reconstruction layer. `N` (the flattened cloud
  size, `M * D`) is inferred from the input the first time the module is called.

  Parameter paths (in the `'params'` collection):

  * `['encoder']['dense_{i}']['kernel' | 'bias']` for `i = 0 .. len(hidden)`;
    `['encoder'][f'dense_{len(hidden)}']['kernel']`, of shape
    `[hidden[-1], latent]`, is the layer on which MPNet's contractive penalty is
    taken (see `enet_last_encoder_kernel`; it is PyTorch's weight transposed).
  * `['decoder']['dense_{i}']`, the mirrored layers, with the reconstruction
    layer `dense_{len(hidden)}` of shape `[hidden[0], N]`.
  * `['encoder' | 'decoder']['prelu_{i}']['negative_slope']`, scalar slopes.

  Clouds are flattened point-major (row-major `[M, D] -> [M * D]`, i.e.
  `x0, y0, x1, y1, ...`), as MPNet's data loader does.

  Attributes:
    hidden: encoder hidden widths; the decoder uses them reversed. MPNet's are
      `(512, 256, 128)` in 2D and `(786, 512, 256)` in 3D.
    latent: size of the code; 28 in 2D and 60 in 3D.
    cloud_rank: number of trailing axes making up one cloud. With 1 (default),
      inputs are flattened clouds `[..., M * D]`; with 2, inputs are clouds
      `[..., M, D]` and are flattened here. Anything before is batch.
    input_dim: optional `M * D`. Needed only to call `decode` before any
      parameters exist; when set, inputs of another size raise a ValueError.
  """

  hidden: Sequence[int] = ENET_2D_HIDDEN
  latent: int = ENET_2D_LATENT
  cloud_rank: int = 1
  input_dim: int | None = None

  def setup(self):
    _check_sizes("ENet", "hidden", self.hidden)
    _check_sizes("ENet", "latent", (self.latent,))
    if self.cloud_rank not in (1, 2):
      raise ValueError(f"ENet.cloud_rank must be 1 or 2, got {self.cloud_rank!r}.")
    self.encoder = _PReLUMLP(tuple(self.hidden), self.latent)
    self.decoder = _PReLUMLP(tuple(self.hidden)[::-1], self.input_dim)

  def _flatten(self, cloud: jax.typing.ArrayLike) -> jax.Array:
    cloud = jnp.asarray(cloud)
    if cloud.ndim < self.cloud_rank:
      raise ValueError(
        f"ENet input must have rank >= cloud_rank={self.cloud_rank}, got shape {cloud.shape}."
      )
    flat = cloud.reshape(cloud.shape[: cloud.ndim - self.cloud_rank] + (-1,))
    if self.input_dim is not None and flat.shape[-1] != self.input_dim:
      raise ValueError(
        f"ENet input has {flat.shape[-1]} values per cloud (shape {cloud.shape}), "
        f"expected input_dim={self.input_dim}."
      )
    return flat

  def encode(self, cloud: jax.typing.ArrayLike) -> jax.Array:
    """Encodes clouds.

    Args:
      cloud: `[..., M * D]` (or `[..., M, D]` when `cloud_rank=2`).

    Returns:
      The codes, `[..., latent]`.
    """
    return self.encoder(self._flatten(cloud))

  def decode(self, code: jax.typing.ArrayLike, out_dim: int | None = None) -> jax.Array:
    """Decodes codes into flattened clouds.

    Args:
      code: `[..., latent]`.
      out_dim: the flattened cloud size `N`. Only needed when no parameters
        exist yet and `input_dim` is unset; otherwise it is read from them.

    Returns:
      Flattened reconstructions, `[..., N]` (reshape them to `[..., M, D]`
      yourself if needed; `__call__` does).
    """
    code = jnp.asarray(code)
    if code.ndim < 1 or code.shape[-1] != self.latent:
      raise ValueError(f"ENet.decode: code has shape {code.shape}, expected [..., {self.latent}].")
    return self.decoder(code, out_dim)

  def __call__(self, cloud: jax.typing.ArrayLike) -> tuple[jax.Array, jax.Array]:
    """Encodes and reconstructs clouds.

    Args:
      cloud: `[..., M * D]` (or `[..., M, D]` when `cloud_rank=2`).

    Returns:
      `(code [..., latent], reconstruction)`, the reconstruction having the
      shape of `cloud`.
    """
    cloud = jnp.asarray(cloud)
    flat = self._flatten(cloud)
    code = self.encoder(flat)
    recon = self.decoder(code, flat.shape[-1])
    return code, recon.reshape(cloud.shape)


def enet_2d(**kwargs: Any) -> ENet:
  """MPNet's 2D ENet, 2800 -> 512 -> 256 -> 128 -> 28 (and back).

  Args:
    **kwargs: further `ENet` fields, e.g. `cloud_rank=2`.

  Returns:
    An `ENet`.
  """
  return ENet(hidden=ENET_2D_HIDDEN, latent=ENET_2D_LATENT, **kwargs)


def enet_3d(**kwargs: Any) -> ENet:
  """MPNet's 3D ENet, 6000 -> 786 -> 512 -> 256 -> 60 (and back).

  Args:
    **kwargs: further `ENet` fields, e.g. `cloud_rank=2`.

  Returns:
    An `ENet`.
  """
  return ENet(hidden=ENET_3D_HIDDEN, latent=ENET_3D_LATENT, **kwargs)


def enet_last_encoder_kernel(params: Mapping[str, Any]) -> jax.Array:
  """The kernel of ENet's code layer, on which MPNet's contractive penalty is taken.

  Args:
    params: ENet's `'params'` collection (a `{'params': ...}` variables dict is
      also accepted).

  Returns:
    `params['encoder'][f'dense_{len(hidden)}']['kernel']`, `[hidden[-1], latent]`
    (`(128, 28)` for MPNet's 2D ENet). It is PyTorch's `weight` transposed.
  """
  if "encoder" not in params and "params" in params:
    params = params["params"]
  if "encoder" not in params:
    raise ValueError(
      f'params must be ENet parameters with an "encoder" entry, got keys {sorted(params)}.'
    )
  encoder = params["encoder"]
  layers = [int(k.split("_")[1]) for k in encoder if k.startswith("dense_")]
  return encoder[f"dense_{max(layers)}"]["kernel"]


class PNet(nn.Module):
  """MPNet's planning network: `[encoding, current, goal] -> next waypoint`.

  Every hidden layer is `Dense -> PReLU`, followed by dropout for the first
  `num_dropout_layers` of them; the output layer is a linear `Dense(out_dim)`.
  Parameters are `dense_{i}` and `prelu_{i}` for the hidden layers and `output`
  for the last one. Dropout draws from the `'dropout'` rng collection; MPNet
  keeps it on while planning, for stochastic replanning.

  Usage with the rollout contract:
  `apply_fn = lambda params, x: pnet.apply({'params': params}, x)`.

  Attributes:
    out_dim: the workspace dimension `D`.
    hidden: hidden widths; MPNet's are
      `(1280, 1024, 896, 768, 512, 384, 256, 256, 128, 64, 32)`.
    dropout_rate: dropout probability (MPNet: 0.5).
    num_dropout_layers: how many of the first hidden layers are followed by
      dropout (MPNet: 10, every one except the last).
  """

  out_dim: int
  hidden: Sequence[int] = PNET_HIDDEN
  dropout_rate: float = 0.5
  num_dropout_layers: int = 10

  @nn.compact
  def __call__(self, x: jax.typing.ArrayLike, *, deterministic: bool = True) -> jax.Array:
    """Predicts the next waypoint.

    Args:
      x: `[..., E + 2 * D]`, `concat(encoding, current, goal)`.
      deterministic: if False, apply dropout (needs a `'dropout'` rng).

    Returns:
      `[..., D]`, the next waypoint.
    """
    _check_sizes("PNet", "hidden", self.hidden)
    _check_sizes("PNet", "out_dim", (self.out_dim,))
    if not 0.0 <= self.dropout_rate <= 1.0:
      raise ValueError(f"PNet.dropout_rate must be in [0, 1], got {self.dropout_rate!r}.")
    if not 0 <= self.num_dropout_layers <= len(self.hidden):
      raise ValueError(
        f"PNet.num_dropout_layers must be in [0, {len(self.hidden)}] (len(hidden)), "
        f"got {self.num_dropout_layers!r}."
      )
    x = jnp.asarray(x)
    if x.ndim < 1:
      raise ValueError(f"PNet input must have rank >= 1, got shape {x.shape}.")
    for i, width in enumerate(self.hidden):
      x = nn.Dense(width, name=f"dense_{i}")(x)
      x = _prelu(f"prelu_{i}")(x)
      if i < self.num_dropout_layers:
        x = nn.Dropout(self.dropout_rate, name=f"dropout_{i}")(x, deterministic=deterministic)
    return nn.Dense(self.out_dim, name="output")(x)


def pnet_layers(params: Mapping[str, Any]) -> rollout.MLP:
  """PNet's parameters (`dense_0 .. dense_{H-1}`, `prelu_*`, `output`) as a `rollout.MLP`.

  With dropout off, `rollout.mlp_apply(pnet_layers(params), x)` is
  `PNet(...).apply({'params': params}, x)`; `rollout.rollout_mlp` rolls it out
  with its batched backward pass.

  Raises:
    ValueError: if `params` is not a PNet's parameter tree.
  """
  hidden = 0
  while f"dense_{hidden}" in params:
    hidden += 1
  expected = {f"dense_{i}" for i in range(hidden)} | {f"prelu_{i}" for i in range(hidden)}
  expected.add("output")
  if hidden == 0 or set(params) != expected:
    raise ValueError(
      f"Expected a PNet's parameters (dense_0 .. dense_{{H-1}}, prelu_0 .. prelu_{{H-1}}, "
      f"output), got the keys {sorted(params)}."
    )
  dense = [params[f"dense_{i}"] for i in range(hidden)] + [params["output"]]
  return rollout.MLP(
    kernels=tuple(d["kernel"] for d in dense),
    biases=tuple(d["bias"] for d in dense),
    slopes=tuple(jnp.reshape(params[f"prelu_{i}"]["negative_slope"], ()) for i in range(hidden)),
  )


def mixture_modes(out: jax.typing.ArrayLike, dim: int, components: int):
  """`(means [..., K, D], logits [..., K])` of a mixture-density PNet's `[..., K * (D + 1)]` out.

  Raises:
    ValueError: if the last axis is not `components * (dim + 1)` wide.
  """
  out = jnp.asarray(out)
  k, d = int(components), int(dim)
  if k < 1 or d < 1 or out.shape[-1] != k * (d + 1):
    raise ValueError(
      f"A mixture PNet of {components} components in {dim} dimensions has "
      f"{k * (d + 1)} outputs, got an output of shape {out.shape}."
    )
  return out[..., : k * d].reshape(out.shape[:-1] + (k, d)), out[..., k * d :]


def mixture_pick(out: jax.typing.ArrayLike, dim: int, components: int, key=None) -> jax.Array:
  """`[..., D]`: one mode's mean of a mixture-density PNet's output.

  Without `key`, the most likely mode (deterministic, as rollouts and adaptation use
  it); with `key`, a mode drawn by its weight, independently for each row (the
  planner's stochastic replanning: each round may try another mode).
  """
  means, logits = mixture_modes(out, dim, components)
  pick = jnp.argmax(logits, -1) if key is None else jax.random.categorical(key, logits, -1)
  return jnp.take_along_axis(means, pick[..., None, None], -2)[..., 0, :]


def pnet_default(out_dim: int, **kwargs: Any) -> PNet:
  """MPNet's PNet for a `out_dim`-dimensional workspace.

  Args:
    out_dim: the workspace dimension `D`.
    **kwargs: further `PNet` fields.

  Returns:
    A `PNet` with MPNet's widths, dropout 0.5 after the first 10 hidden layers.
  """
  return PNet(out_dim=out_dim, **kwargs)


def limits_scale(lower: Any, upper: Any) -> tuple[float, ...]:
  """The per-coordinate `scale` that maps the limits `[lower, upper]` into `[-1, 1]`.

  `1 / max(|lower|, |upper|)` per coordinate: the workspace `[-20, 20]` gives
  `1 / 20`, the seed's scale.
  """
  reach = np.maximum(np.abs(np.asarray(lower, np.float64)), np.abs(np.asarray(upper, np.float64)))
  if reach.ndim != 1 or not np.all(np.isfinite(reach)) or np.any(reach == 0):
    raise ValueError(f"limits must be finite and not both 0; got {lower!r}, {upper!r}.")
  return tuple(float(1.0 / r) for r in reach)


def positional_encoding(
  x: jax.typing.ArrayLike, num_frequencies: int = 5, scale: float | Sequence[float] = 1.0 / 20.0
) -> jax.Array:
  """NeRF-style sine/cosine features of coordinates.

  Each coordinate is first mapped to `y = scale * x` (the default maps the
  workspace `[-20, 20]` to `[-1, 1]`), then encoded as
  `sin(2^k pi y), cos(2^k pi y)` for `k = 0 .. num_frequencies - 1`. The raw
  coordinate is NOT included. The layout is coordinate-major:
  `out[..., d * 2L + 2k] = sin(2^k pi y_d)` and
  `out[..., d * 2L + 2k + 1] = cos(2^k pi y_d)`, with `L = num_frequencies`.

  Args:
    x: `[..., D]` coordinates.
    num_frequencies: `L`, the number of frequencies.
    scale: factor applied to `x` before encoding: one for every coordinate,
      or one per coordinate (`[D]`, e.g. `limits_scale(robot.lower,
      robot.upper)`).

  Returns:
    `[..., D * 2L]` features (`D * 10` by default).
  """
  x = jnp.asarray(x)
  if not jnp.issubdtype(x.dtype, jnp.floating):
    x = x.astype(jnp.float32)
  if x.ndim < 1:
    raise ValueError(f"positional_encoding: x must be [..., D], got shape {x.shape}.")
  if not _checks.is_int(num_frequencies) or num_frequencies < 1:
    raise ValueError(f"num_frequencies must be an integer >= 1, got {num_frequencies!r}.")
  _checks.check_finite("x", x)
  freqs = jnp.pi * 2.0 ** jnp.arange(num_frequencies, dtype=x.dtype)  # [L]
  angles = (jnp.asarray(scale, x.dtype) * x)[..., None] * freqs  # [..., D, L]
  feats = jnp.stack([jnp.sin(angles), jnp.cos(angles)], axis=-1)  # [..., D, L, 2]
  return feats.reshape(x.shape[:-1] + (x.shape[-1] * 2 * num_frequencies,))


class PositionalEncoding(nn.Module):
  """Module wrapper of `positional_encoding` (no parameters).

  Attributes:
    num_frequencies: number of frequencies `L`.
    scale: factor applied to coordinates before encoding.
  """

  num_frequencies: int = 5
  scale: float | tuple[float, ...] = 1.0 / 20.0

  def __call__(self, x: jax.typing.ArrayLike) -> jax.Array:
    """Encodes `[..., D]` coordinates into `[..., D * 2L]` features."""
    return positional_encoding(x, self.num_frequencies, self.scale)


class _PointNet(nn.Module):
  """ReLU MLP over `[encoding, PE(point), PE(goal)]` to one scalar per point."""

  hidden: Sequence[int] = (256,) * 5
  num_frequencies: int = 5
  scale: float | tuple[float, ...] = 1.0 / 20.0
  zero_output: bool = False

  def _features(
    self, encoding: jax.typing.ArrayLike, point: jax.typing.ArrayLike, goal: jax.typing.ArrayLike
  ) -> jax.Array:
    name = type(self).__name__
    _check_sizes(name, "hidden", self.hidden)
    encoding, point, goal = jnp.asarray(encoding), jnp.asarray(point), jnp.asarray(goal)
    for arg, a in (("encoding", encoding), ("point", point), ("goal", goal)):
      if a.ndim < 1:
        raise ValueError(f"{name}: {arg} must have rank >= 1, got shape {a.shape}.")
    if point.shape[-1] != goal.shape[-1]:
      raise ValueError(
        f"{name}: point {point.shape} and goal {goal.shape} must share the last "
        "(coordinate) dimension."
      )
    try:
      lead = jnp.broadcast_shapes(encoding.shape[:-1], point.shape[:-1], goal.shape[:-1])
    except ValueError as e:
      raise ValueError(
        f"{name}: leading shapes of encoding {encoding.shape}, point {point.shape} and "
        f"goal {goal.shape} do not broadcast."
      ) from e
    parts = (
      encoding,
      positional_encoding(point, self.num_frequencies, self.scale),
      positional_encoding(goal, self.num_frequencies, self.scale),
    )
    return jnp.concatenate([jnp.broadcast_to(p, lead + p.shape[-1:]) for p in parts], axis=-1)

  def _mlp(self, x: jax.Array) -> jax.Array:
    for i, width in enumerate(self.hidden):
      x = nn.relu(nn.Dense(width, name=f"dense_{i}")(x))
    init = nn.initializers.zeros if self.zero_output else nn.initializers.lecun_normal()
    return nn.Dense(1, kernel_init=init, name="output")(x)[..., 0]


class RNet(_PointNet):
  """Learned per-point residual on the collision term.

  Input features are `concat(encoding, PE(point), PE(goal))`, then
  `len(hidden)` ReLU layers and a linear scalar output. The output layer's
  kernel and bias are initialised to zeros, so an untrained RNet outputs
  exactly 0 and leaves the collision term unchanged.

  Attributes:
    hidden: hidden widths (default five layers of 256).
    num_frequencies: positional-encoding frequencies.
    scale: positional-encoding input scale (1/20 maps [-20, 20] to [-1, 1]).
    zero_output: zero-initialise the output layer (default True).
  """

  zero_output: bool = True

  @nn.compact
  def __call__(
    self, encoding: jax.typing.ArrayLike, point: jax.typing.ArrayLike, goal: jax.typing.ArrayLike
  ) -> jax.Array:
    """Per-point residuals.

    Args:
      encoding: `[..., E]` scene encoding.
      point: `[..., D]` path points.
      goal: `[..., D]` goal.
      The leading shapes are broadcast together (e.g. `[E]`, `[N, D]`, `[D]`).

    Returns:
      `[...]` unconstrained residuals, the broadcast leading shape.
    """
    return self._mlp(self._features(encoding, point, goal))


class CNet(_PointNet):
  """Learned per-point collision cost, replacing `sigmoid(-min_m ||p - o_m||)`.

  Input features are `concat(encoding, PE(point), PE(goal))`, then
  `len(hidden)` ReLU layers, a scalar `Dense` and a sigmoid, so the output is
  in (0, 1) like the analytic cost it is pre-trained to match (in float32 it
  may round to exactly 0 or 1 for very large logits).

  Attributes:
    hidden: hidden widths (default five layers of 256).
    num_frequencies: positional-encoding frequencies.
    scale: positional-encoding input scale (1/20 maps [-20, 20] to [-1, 1]).
    zero_output: zero-initialise the output layer (default False; with True an
      untrained CNet outputs 0.5 everywhere).
  """

  @nn.compact
  def __call__(
    self, encoding: jax.typing.ArrayLike, point: jax.typing.ArrayLike, goal: jax.typing.ArrayLike
  ) -> jax.Array:
    """Per-point collision costs.

    Args:
      encoding: `[..., E]` scene encoding.
      point: `[..., D]` path points.
      goal: `[..., D]` goal.
      The leading shapes are broadcast together (e.g. `[E]`, `[N, D]`, `[D]`).

    Returns:
      `[...]` costs in (0, 1), the broadcast leading shape.
    """
    return nn.sigmoid(self._mlp(self._features(encoding, point, goal)))
