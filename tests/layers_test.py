"""The package's one-way layers: each module imports only modules of its own layer or below.

The layers (README, "What is inside"): pure math < data < problems < workdir (and
checkpointing, preflight, watchdog) <
loops (figures < reporting < train < meta_training < evaluation < planning) <
pipeline. The check reads every module's imports, including those inside
functions, with `ast`.
"""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "mpnet_jax"

PURE = (
  "_checks",
  "_numerics",
  "_xla_flags",
  "seeds",
  "splines",
  "rollout",
  "losses",
  "metrics",
  "models",
  "meta",
  "adaptation",
  "classical",
  "planner",
  "nearest",
  "sharding",
)
RANKS = {
  **dict.fromkeys(PURE, 0),
  "data": 1,
  "problems": 2,
  "checkpointing": 3,
  "workdir": 3,
  "preflight": 3,
  "watchdog": 3,
  "figures": 4,
  "reporting": 5,
  "train": 6,
  "meta_training": 7,
  "evaluation": 8,
  "planning": 9,
  "pipeline": 10,
}


def _module_name(path: pathlib.Path) -> str:
  parts = path.relative_to(ROOT).with_suffix("").parts
  return "data" if parts[0] == "data" else parts[0]


def _imports(path: pathlib.Path) -> set[str]:
  """The top-level `mpnet_jax` modules that `path` imports (`data.x` counts as `data`)."""
  out = set()
  for node in ast.walk(ast.parse(path.read_text())):
    if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("mpnet_jax"):
      parts = node.module.split(".")
      if len(parts) > 1:
        out.add(parts[1])
      else:
        out.update(a.name for a in node.names)
    elif isinstance(node, ast.Import):
      out.update(a.name.split(".")[1] for a in node.names if a.name.startswith("mpnet_jax."))
  return out


MODULES = sorted(p for p in ROOT.rglob("*.py") if p.name != "__init__.py" or p.parent != ROOT)


def test_every_module_has_a_layer():
  names = {_module_name(p) for p in MODULES}
  assert names == set(RANKS), names ^ set(RANKS)


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_module_imports_only_its_layer_or_below(path):
  name = _module_name(path)
  above = {m for m in _imports(path) - {name} if RANKS[m] > RANKS[name]}
  assert not above, f"{name} imports {sorted(above)} from a higher layer"
  # Each module opens with a docstring whose first line says its one job.
  docstring = ast.get_docstring(ast.parse(path.read_text()))
  assert docstring and docstring.split("\n")[0].rstrip().endswith((".", ":")), path


def test_package_init_imports_nothing_at_import_time():
  tree = ast.parse((ROOT / "__init__.py").read_text())
  statements = [node for node in tree.body if isinstance(node, ast.Import | ast.ImportFrom)]
  imported = {a.name for node in statements for a in node.names}
  assert imported <= {"importlib", "Any"}, imported
