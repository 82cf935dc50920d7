"""Meta-learning variants: a method, a collision term and study options, and their stage names.

A `MetaVariant` is the typed form of `config.meta` (method, collision, MSL and
the study options); its `stage_name` is the checkpoint folder and log name.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import ml_collections
import numpy as np

from mpnet_jax.core import meta

META_METHODS = ("maml", "fomaml", "reptile", "metasgd")
META_COLLISIONS = ("analytic", "rnet", "cnet")
_METHOD_LABELS = {"maml": "MAML", "fomaml": "FOMAML", "reptile": "Reptile", "metasgd": "Meta-SGD"}

# The study options a variant may set, by the key its spec and stage name use, with the
# `config.meta` field each sets and the seed's value (a variant that leaves an option out
# runs at the seed's value; an option at that value is left out of the name).
VARIANT_OPTIONS = {
  "rho": ("rho", 1.0),
  "t": ("temperature", 0.0),
  "step": ("reptile_step_size", 1e-4),
  "opt": ("outer_optimizer", "sgd"),
}
_OPTION_LABELS = {"t": "soft-min T={:g}", "step": "step={:g}", "opt": "{}", "rho": "rho={:g}"}
_OUTER_OPTIMIZERS = ("sgd", "adam", "adagrad")


def _option_applies(key: str, method: str, collision: str) -> bool:
  """Whether option `key` changes anything for this method and collision term."""
  if key == "rho":
    return collision == "analytic"  # RNet and CNet fix their analytic weight.
  if key == "step":
    return method == "reptile"
  if key == "opt":
    # Reptile's outer optimiser only moves a learned collision term.
    return method != "reptile" or collision != "analytic"
  return True


def _format_option(key: str, value: Any) -> str:
  return value if isinstance(value, str) else f"{float(value):g}"


def _parse_option(key: str, text: str, where: str) -> Any:
  field, _ = VARIANT_OPTIONS[key]
  if key == "opt":
    if text not in _OUTER_OPTIMIZERS:
      raise ValueError(f"{where}: opt={text!r}; expected one of {_OUTER_OPTIMIZERS}.")
    return text
  try:
    value = float(text)
  except ValueError:
    raise ValueError(f"{where}: {key}={text!r} ({field}) is not a number.") from None
  if not np.isfinite(value) or value < 0:
    raise ValueError(f"{where}: {key}={text!r} ({field}) must be finite and >= 0.")
  return value


class MetaVariant(NamedTuple):
  """One meta-learning variant: method, collision term, multi-step loss and study options.

  `options` are `(key, value)` pairs of `VARIANT_OPTIONS` (sorted by key, only
  those that differ from the seed's value and apply to the method): `rho`
  (analytic collision weight), `t` (soft-min temperature of the collision
  term, 0 is the hard min), `step` (Reptile's outer step) and `opt` (the outer
  optimiser). Its stage name (`meta_<method>[_<collision>][_msl][_<key><value>...]`,
  e.g. `meta_fomaml_rho0.5`, `meta_maml_t0.1`, `meta_reptile_step1`) names its
  checkpoints and log, so runs that differ in an option do not overwrite each
  other; its label names its table rows (rho is the tables' column, not part
  of the label).
  """

  method: str = "fomaml"  # One of META_METHODS.
  collision: str = "analytic"  # One of META_COLLISIONS.
  msl: bool = False
  options: tuple[tuple[str, Any], ...] = ()

  @classmethod
  def make(cls, method: str, collision: str = "analytic", msl: bool = False, **options):
    """A variant with its options canonicalised (seed values and inapplicable ones dropped)."""
    kept = []
    for key in sorted(options):
      if key not in VARIANT_OPTIONS:
        raise ValueError(f"Unknown meta variant option {key!r}; expected {tuple(VARIANT_OPTIONS)}.")
      value = options[key]
      if value != VARIANT_OPTIONS[key][1] and _option_applies(key, method, collision):
        kept.append((key, value if isinstance(value, str) else float(value)))
    return cls(method, collision, msl, tuple(kept))

  def option(self, key: str) -> Any:
    """The value of option `key` (the seed's when not set)."""
    return dict(self.options).get(key, VARIANT_OPTIONS[key][1])

  def check(self) -> MetaVariant:
    """Returns self, or raises a ValueError naming the bad `config.meta` field."""
    if self.method not in META_METHODS:
      raise ValueError(f"config.meta.method is {self.method!r}; expected one of {META_METHODS}.")
    if self.collision not in META_COLLISIONS:
      raise ValueError(
        f"config.meta.collision is {self.collision!r}; expected one of {META_COLLISIONS}."
      )
    if not isinstance(self.msl, bool):
      raise ValueError(f"config.meta.msl must be a bool, got {self.msl!r}.")
    if self.msl and self.method == "reptile":
      raise ValueError("config.meta.msl=True needs a gradient method; Reptile has no outer loss.")
    for key, value in self.options:
      _parse_option(key, _format_option(key, value), f"config.meta.{VARIANT_OPTIONS[key][0]}")
    return self

  @property
  def stage_name(self) -> str:
    """Checkpoint and log name, e.g. 'meta_fomaml', 'meta_fomaml_rnet', 'meta_maml_t0.1'."""
    name = f"meta_{self.method}"
    if self.collision != "analytic":
      name += f"_{self.collision}"
    name += "_msl" if self.msl else ""
    return name + "".join(f"_{k}{_format_option(k, v)}" for k, v in self.options)

  @classmethod
  def from_stage_name(cls, name: str) -> MetaVariant | None:
    """The variant whose `stage_name` is `name`, or None when `name` names none."""
    if not name.startswith("meta_"):
      return None
    method, *parts = name[len("meta_") :].split("_")
    collision, msl, options = "analytic", False, {}
    if parts and parts[0] in META_COLLISIONS[1:]:
      collision = parts.pop(0)
    if parts and parts[0] == "msl":
      msl = parts.pop(0) == "msl"
    for part in parts:
      key = next(
        (k for k in sorted(VARIANT_OPTIONS, key=len, reverse=True) if part.startswith(k)), None
      )
      if key is None or key in options:
        return None
      try:
        options[key] = _parse_option(key, part[len(key) :], name)
      except ValueError:
        return None
    if method not in META_METHODS:
      return None
    try:
      variant = cls.make(method, collision, msl, **options).check()
    except ValueError:
      return None
    return variant if variant.stage_name == name else None

  @classmethod
  def parse(cls, spec: str) -> MetaVariant:
    """`'fomaml'`, `'fomaml:rnet'`, `'maml:msl'`, `'fomaml:rho=0.5'`, `'maml:t=0.1'` -> variant."""
    method, *parts = spec.split(":")
    collision, msl, options = "analytic", False, {}
    where = f"config.pipeline.meta_variants has {spec!r}"
    for part in parts:
      if part in META_COLLISIONS:
        collision = part
      elif part == "msl":
        msl = True
      elif "=" in part and part.split("=", 1)[0] in VARIANT_OPTIONS:
        key, text = part.split("=", 1)
        options[key] = _parse_option(key, text, where)
      else:
        method = None  # Reported below.
        break
    if method not in META_METHODS:
      raise ValueError(
        f"{where}; expected 'method[:collision][:msl][:key=value...]' with method in "
        f"{META_METHODS}, collision in {META_COLLISIONS} and keys in {tuple(VARIANT_OPTIONS)}."
      )
    return cls.make(method, collision, msl, **options).check()

  @classmethod
  def of(cls, config: ml_collections.ConfigDict) -> MetaVariant:
    """The variant that `config.meta` names (checked)."""
    m = config.meta
    options = {key: m.get(field, seed) for key, (field, seed) in VARIANT_OPTIONS.items()}
    return cls.make(m.method, m.collision, m.msl, **options).check()

  @property
  def label(self) -> str:
    """Row label, e.g. 'FOMAML', 'FOMAML + RNet', 'MAML + MSL', 'MAML (soft-min T=0.1)'."""
    label = _METHOD_LABELS[self.method]
    if self.collision != "analytic":
      label += " + " + self.collision.upper().replace("NET", "Net")
    label += " + MSL" if self.msl else ""
    shown = [_OPTION_LABELS[k].format(v) for k, v in self.options if k != "rho"]
    return label + (f" ({', '.join(shown)})" if shown else "")

  @property
  def full_label(self) -> str:
    """`label` with the rho it trains at when that is an option, e.g. 'FOMAML (rho=0.5)'."""
    if "rho" not in dict(self.options):
      return self.label
    rho = f"rho={self.option('rho'):g}"
    return self.label[:-1] + f", {rho})" if self.label.endswith(")") else f"{self.label} ({rho})"

  @property
  def rho(self) -> float | None:
    """The analytic collision weight the variant trains and adapts with (None: RNet/CNet)."""
    return self.option("rho") if self.collision == "analytic" else None

  def configure(self, config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """A copy of `config` whose `meta` names this variant (unset options at the seed's values)."""
    cfg = ml_collections.ConfigDict(config.to_dict())
    cfg.meta.method, cfg.meta.collision, cfg.meta.msl = self.method, self.collision, self.msl
    for key, (field, _) in VARIANT_OPTIONS.items():
      if _option_applies(key, self.method, self.collision):
        cfg.meta[field] = self.option(key)
    return cfg


def check_meta_config(config: ml_collections.ConfigDict) -> MetaVariant:
  """Raises a ValueError naming the first bad `config.meta` field; returns the variant."""
  variant = MetaVariant.of(config)
  m = config.meta
  for field in ("inner_steps", "steps_per_epoch", "tasks_per_step", "paths_per_task"):
    value = m[field]
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
      raise ValueError(f"config.meta.{field} must be an int >= 1, got {value!r}.")
  for field in ("epochs", "val_steps", "task_batch_size"):
    if isinstance(m[field], bool) or not isinstance(m[field], int) or m[field] < 0:
      raise ValueError(f"config.meta.{field} must be an int >= 0, got {m[field]!r}.")
  if m.get("remat_policy", "nothing") not in meta.REMAT_POLICIES:
    raise ValueError(
      f"config.meta.remat_policy must be one of {tuple(meta.REMAT_POLICIES)}, "
      f"got {m.remat_policy!r}."
    )
  if m.metasgd_order not in (1, 2):
    raise ValueError(f"config.meta.metasgd_order must be 1 or 2, got {m.metasgd_order!r}.")
  if m.msl and not m.msl_epochs > 0:
    raise ValueError(f"config.meta.msl_epochs must be > 0, got {m.msl_epochs!r}.")
  if m.get("paths_per_env", 0) < 0:
    raise ValueError(f"config.meta.paths_per_env must be >= 0, got {m.paths_per_env!r}.")
  for field in ("beta", "reptile_step_size"):
    if not (isinstance(m[field], (int, float)) and np.isfinite(m[field]) and m[field] > 0):
      raise ValueError(f"config.meta.{field} must be a finite number > 0, got {m[field]!r}.")
  return variant
