"""Checks a program runs before any work starts: config values in range, a writable workdir.

`check_config(config)` rejects out-of-range values (negative epochs or
learning rates, negative rho, counts of 0, ...) with one ValueError naming
every bad field, the value seen and the range expected; `config.meta` is
checked by `variants.check_meta_config`. Fields a config does not have are
skipped, so partial configs (tests, notebooks) pass. A non-empty
`data.mpnet_layouts` must be a folder holding valid MPNet layout files, for a
world that takes them. `check_workdir(workdir)`
creates the workdir and checks that it and its existing sub-folders can be
written, so a read-only or wrong `--workdir` fails at once instead of after
minutes of compute. `experiments/main.py` calls both before its mode.
"""

from __future__ import annotations

import math
import numbers
import os
import tempfile
from typing import Any

import ml_collections

from mpnet_jax.experiment import variants

# (dotted field, kind, lower bound, whether the bound itself is allowed).
# Kinds: 'int' (an int, not a bool), 'num' (a finite int or float, or inf
# where noted by 'num_inf'), 'ints' / 'nums' (a sequence of those, every item
# checked), 'rate' (a number in [0, 1)).
_RULES: tuple[tuple[str, str, float, bool], ...] = (
  ("seed", "int", 0, True),
  ("dim", "int", 1, True),
  ("workspace_dim", "int", 1, True),
  ("watchdog_seconds", "num", 0, True),
  ("num_devices", "int", 0, True),
  *(
    rule
    for section in ("enet", "pnet", "cnet")
    for rule in (
      (f"{section}.epochs", "int", 0, True),
      (f"{section}.batch_size", "int", 1, True),
      (f"{section}.checkpoint_every", "int", 1, True),
      (f"{section}.learning_rate", "num", 0, False),
      (f"{section}.hidden", "ints", 1, True),
    )
  ),
  ("enet.latent", "int", 1, True),
  ("enet.penalty", "num", 0, True),
  ("pnet.dropout_rate", "rate", 0, True),
  ("pnet.num_dropout_layers", "int", 0, True),
  ("cnet.num_envs", "int", 1, True),
  ("cnet.lines_per_env", "int", 1, True),
  ("cnet.points_per_line", "int", 1, True),
  ("cnet.val_envs", "int", 0, True),
  ("cnet.num_frequencies", "int", 0, True),
  ("rnet.hidden", "ints", 1, True),
  ("rnet.num_frequencies", "int", 0, True),
  ("data.num_workers", "int", 0, True),
  ("data.num_seen_envs", "int", 1, True),
  ("data.num_unseen_envs", "int", 0, True),
  ("data.num_train_paths", "int", 1, True),
  ("data.num_val_paths", "int", 1, True),
  ("data.num_test_paths", "int", 1, True),
  ("data.num_unseen_val_paths", "int", 0, True),
  ("data.num_unseen_test_paths", "int", 0, True),
  ("data.num_enet_clouds", "int", 0, True),
  ("data.max_waypoints", "int", 2, True),
  ("data.clearance", "num", 0, True),
  ("rollout.num_steps", "int", 1, True),
  ("rollout.num_points", "int", 2, True),
  ("rollout.order", "int", 1, True),
  ("rollout.goal_tolerance", "num_inf", 0, True),
  ("rollout.merge_fraction", "num", 0, True),
  ("adapt.alpha", "num", 0, False),
  ("adapt.clipnorm", "num", 0, True),
  ("adapt.temperature", "num", 0, True),
  ("adapt.rhos", "nums", 0, True),
  ("adapt.steps", "ints", 0, True),
  ("meta.rho", "num", 0, True),
  ("meta.clipnorm", "num", 0, True),
  ("meta.temperature", "num", 0, True),
  ("eval.num_points_collision", "int", 1, True),
  ("eval.num_points_l2", "int", 2, True),
  ("eval.gammas", "nums", 0, True),
  ("planner.max_steps", "int", 1, True),
  ("planner.num_replans", "int", 0, True),
  ("planner.replan_steps", "int", 1, True),
  ("planner.replan_segments", "int", 1, True),
  ("planner.max_waypoints", "int", 0, True),
  ("planner.queries_per_env", "int", 0, True),
  ("planner.classical_time", "num", 0, False),
  ("planner.fallback_time", "num", 0, False),
  ("planner.cost_target", "num", 0, False),
  ("planner.cloud_radius", "num", 0, True),
)
_UPPER = {"rollout.merge_fraction": 1.0}
_MISSING = object()


def _get(config: Any, dotted: str) -> Any:
  value = config
  for part in dotted.split("."):
    try:
      value = value[part]
    except (KeyError, TypeError, AttributeError):
      return _MISSING
  return value


def _is_int(x: Any) -> bool:
  return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def _is_num(x: Any, allow_inf: bool = False) -> bool:
  if isinstance(x, bool) or not isinstance(x, numbers.Real):
    return False
  return not math.isnan(x) and (allow_inf or math.isfinite(x))


def _problem(field: str, kind: str, lo: float, inclusive: bool, value: Any) -> str | None:
  """A line describing why `value` breaks the rule, or None."""
  op = ">=" if inclusive else ">"
  in_range = (lambda x: x >= lo) if inclusive else (lambda x: x > lo)
  if kind == "rate":
    if _is_num(value) and 0 <= value < 1:
      return None
    return f"config.{field} must be a number in [0, 1), got {value!r}"
  if kind in ("ints", "nums"):
    item_ok = _is_int if kind == "ints" else _is_num
    what = "ints" if kind == "ints" else "finite numbers"
    if isinstance(value, str) or not hasattr(value, "__iter__"):
      return f"config.{field} must be a sequence of {what} {op} {lo:g}, got {value!r}"
    bad = [x for x in value if not (item_ok(x) and in_range(x))]
    if bad:
      return f"config.{field} must hold {what} {op} {lo:g}, got {tuple(value)!r}"
    return None
  if kind == "int":
    ok, what = _is_int(value), "an int"
  else:
    ok, what = _is_num(value, kind == "num_inf"), "a finite number"
    what = "a number (not NaN)" if kind == "num_inf" else what
  hi = _UPPER.get(field)
  if ok and in_range(value) and (hi is None or value <= hi):
    return None
  bound = f"{op} {lo:g}" if hi is None else f"in [{lo:g}, {hi:g}]"
  return f"config.{field} must be {what} {bound}, got {value!r}"


def _layouts_problem(config: Any) -> str | None:
  """A line describing why `config.data.mpnet_layouts` cannot be used, or None."""
  value = _get(config, "data.mpnet_layouts")
  if value is _MISSING or value is None or value == "":
    return None
  field = "config.data.mpnet_layouts"
  if not isinstance(value, (str, os.PathLike)):
    return f"{field} must be a folder path or '' (the project's layouts), got {value!r}"
  folder = os.path.abspath(os.path.expanduser(os.fspath(value)))
  if not os.path.isdir(folder):
    return (
      f"{field} is {os.fspath(value)!r}, which is not an existing folder; expected a folder "
      "holding MPNet's obs.dat and obs_perm2.dat, or '' for the project's layouts"
    )
  from mpnet_jax.data import environments  # Only a set field needs the data layer.

  env = _get(config, "env")
  if env is not _MISSING:
    try:
      options = environments.world_family(env).options
    except ValueError:
      options = None  # An unknown world is the data layer's error to report.
    if options is not None and "layouts" not in options:
      return f"{field} is set, but world {env!r} takes no layouts; set it to '' for this world"
  try:
    environments.read_mpnet_layouts(folder)
  except ValueError as e:
    return f"{field}: {e}"
  return None


def check_config(config: ml_collections.ConfigDict) -> None:
  """Rejects out-of-range config values before any work starts.

  Checks every field of `_RULES` that `config` has (epochs >= 0, learning
  rates > 0, batch sizes and path counts >= 1, rho >= 0, ...) and a set
  `data.mpnet_layouts` (an existing folder with valid MPNet layout files, for
  a world that takes them), then `config.meta` with
  `variants.check_meta_config` when the config has one.

  Raises:
    ValueError: listing each bad field (`config.<field> must be ..., got
      ...`), or `check_meta_config`'s error.
  """
  lines = []
  for field, kind, lo, inclusive in _RULES:
    value = _get(config, field)
    if value is _MISSING:
      continue
    line = _problem(field, kind, lo, inclusive, value)
    if line:
      lines.append(line)
  line = _layouts_problem(config)
  if line:
    lines.append(line)
  if lines:
    raise ValueError(
      f"{len(lines)} config value(s) out of range:\n  " + "\n  ".join(lines) + "\nFix them in "
      "the config file or on the command line (e.g. --config.pnet.epochs=100)."
    )
  if _get(config, "meta") is not _MISSING:
    variants.check_meta_config(config)


# The workdir's sub-folders that the stages write into (see `mpnet_jax.experiment.layout`).
_SUBFOLDERS = ("dataset", "checkpoints", "logs", "plots", "results", "figures", "plans")


def check_workdir(workdir: str) -> None:
  """Creates `workdir` if needed and checks that it, and its existing sub-folders, are writable.

  A file is created and deleted in each, so the check also catches
  read-only file systems and permission rules that `os.access` does not see.

  Raises:
    ValueError: naming the folder and the reason, when it cannot be created
      or written.
  """
  if not workdir:
    raise ValueError("--workdir is empty; expected a folder for the dataset, checkpoints, ...")
  workdir = os.path.abspath(os.path.expanduser(os.fspath(workdir)))
  if os.path.exists(workdir) and not os.path.isdir(workdir):
    raise ValueError(f"--workdir {workdir!r} is a file; expected a folder.")
  try:
    os.makedirs(workdir, exist_ok=True)
  except OSError as e:
    raise ValueError(
      f"--workdir {workdir!r} cannot be created ({e.strerror or e}); choose a folder you can "
      "write to."
    ) from e
  folders = [workdir] + [
    os.path.join(workdir, name)
    for name in _SUBFOLDERS
    if os.path.isdir(os.path.join(workdir, name))
  ]
  for folder in folders:
    try:
      fd, path = tempfile.mkstemp(prefix=".write_check_", dir=folder)
      os.close(fd)
      os.remove(path)
    except OSError as e:
      raise ValueError(
        f"--workdir {workdir!r} is not writable: cannot write into {folder!r} "
        f"({e.strerror or e}); choose a folder you can write to, or fix its permissions."
      ) from e
