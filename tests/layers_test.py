"""The package's one-way layers: each subpackage imports only itself and the subpackages above it.

The ranks follow `../shared/DESIGN.md` ("Layers") and the README's layer
table: runtime < robots, worlds < core < planners < data < experiment < viz <
stages. The check reads every module's imports, including those inside
functions, with `ast`.
"""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "mpnet_jax"

RANKS = {
  "runtime": 0,
  "robots": 1,
  "worlds": 2,
  "core": 3,
  "planners": 4,
  "data": 5,
  "experiment": 6,
  "viz": 7,
  "stages": 8,
}


def _layer(path: pathlib.Path) -> str:
  return path.relative_to(ROOT).parts[0]


def _imports(path: pathlib.Path) -> set[str]:
  """The subpackages of `mpnet_jax` that `path` imports."""
  out = set()
  for node in ast.walk(ast.parse(path.read_text())):
    if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("mpnet_jax"):
      parts = node.module.split(".")
      out.update([parts[1]] if len(parts) > 1 else [a.name for a in node.names])
    elif isinstance(node, ast.Import):
      out.update(a.name.split(".")[1] for a in node.names if a.name.startswith("mpnet_jax."))
  return out


MODULES = sorted(p for p in ROOT.rglob("*.py") if p.parent != ROOT)


def test_the_package_is_its_layers():
  assert {p.name for p in ROOT.iterdir() if p.suffix == ".py"} == {"__init__.py"}
  folders = {p.name for p in ROOT.iterdir() if p.is_dir() and p.name != "__pycache__"}
  assert folders == set(RANKS), folders ^ set(RANKS)


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_module_imports_only_its_layer_or_above(path):
  layer = _layer(path)
  imported = _imports(path) - {layer}
  assert imported <= set(RANKS), f"{path} imports {sorted(imported - set(RANKS))}"
  below = {m for m in imported if RANKS[m] > RANKS[layer]}
  assert not below, f"{layer} ({path.name}) imports {sorted(below)} from a lower layer"
  # Each module opens with a docstring whose first line says its one job.
  docstring = ast.get_docstring(ast.parse(path.read_text()))
  assert docstring and docstring.split("\n")[0].rstrip().endswith((".", ":")), path


def test_package_init_imports_nothing_at_import_time():
  tree = ast.parse((ROOT / "__init__.py").read_text())
  statements = [node for node in tree.body if isinstance(node, ast.Import | ast.ImportFrom)]
  imported = {a.name for node in statements for a in node.names}
  assert imported <= {"importlib", "Any"}, imported


def test_no_import_cycle_between_modules():
  """No module imports, at its top level, a module that imports it back (directly or not)."""
  paths = {
    ".".join(p.relative_to(ROOT.parent).with_suffix("").parts).removesuffix(".__init__"): p
    for p in ROOT.rglob("*.py")
  }
  graph = {}
  for name, path in paths.items():
    deps = set()
    for node in ast.parse(path.read_text()).body:
      if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("mpnet_jax"):
        # `from pkg import module` depends on the module, not on `pkg/__init__`.
        names = [f"{node.module}.{a.name}" for a in node.names]
        modules = [n for n in names if n in paths]
        deps.update(modules or [node.module])
      elif isinstance(node, ast.Import):
        deps.update(a.name for a in node.names if a.name.startswith("mpnet_jax"))
    graph[name] = deps
  graph = {k: {d for d in v if d in graph and d != k} for k, v in graph.items()}

  def reaches(src, dst):
    seen, todo = set(), list(graph[src])
    while todo:
      d = todo.pop()
      if d == dst:
        return True
      if d not in seen:
        seen.add(d)
        todo.extend(graph[d])
    return False

  cycles = sorted(k for k in graph if reaches(k, k))
  assert not cycles, cycles
