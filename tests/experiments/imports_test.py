"""Static checks of `experiments/*.py`: no import cycle, no `sys.modules` patching, docstrings.

Every module is parsed with `ast` (nothing is imported). An edge `a -> b` is
any import of `experiments.b` anywhere in `a`: at the top, inside a function
or under `TYPE_CHECKING`, since a function-level import closes a cycle as
surely as a top-level one.
"""

import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PACKAGE = "experiments"
DIRECTORY = os.path.join(ROOT, PACKAGE)
MODULES = sorted(name[:-3] for name in os.listdir(DIRECTORY) if name.endswith(".py"))
# What the PyTorch reference's child process loads must not pull in JAX.
JAX_FREE = ("torch_reference", "timers")
JAX_PACKAGES = ("jax", "jaxlib", "flax", "optax", "mpnet_jax", "absl", "ml_collections")


def _tree(module: str) -> ast.Module:
  with open(os.path.join(DIRECTORY, module + ".py")) as f:
    return ast.parse(f.read(), filename=f"{PACKAGE}/{module}.py")


def _imported(node: ast.AST) -> list[str]:
  """Absolute dotted names that an import statement loads (a `from` import's names too)."""
  if isinstance(node, ast.Import):
    return [alias.name for alias in node.names]
  if isinstance(node, ast.ImportFrom):
    base = node.module or ""
    if node.level:
      base = ".".join([PACKAGE, *([base] if base else [])])
    return [base, *(f"{base}.{alias.name}" for alias in node.names)]
  return []


def _local(names: list[str]) -> set[str]:
  """The `experiments` modules among dotted names."""
  out = set()
  for name in names:
    parts = name.split(".")
    if len(parts) >= 2 and parts[0] == PACKAGE and parts[1] in MODULES:
      out.add(parts[1])
  return out


def _graph() -> dict[str, set[str]]:
  graph = {}
  for module in MODULES:
    names = [n for node in ast.walk(_tree(module)) for n in _imported(node)]
    graph[module] = _local(names) - {module}
  return graph


def _is_type_checking(node: ast.If) -> bool:
  test = node.test
  return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
    isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
  )


def _import_time_names(body: list[ast.stmt]) -> list[str]:
  """What a module imports when it is imported: its top level, not functions or TYPE_CHECKING."""
  names = []
  for node in body:
    names += _imported(node)
    if isinstance(node, ast.If) and not _is_type_checking(node):
      names += _import_time_names(node.body + node.orelse)
    elif isinstance(node, ast.Try):
      names += _import_time_names(node.body + node.orelse + node.finalbody)
      for handler in node.handlers:
        names += _import_time_names(handler.body)
  return names


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
  """One cycle of `graph` as a path `[a, ..., a]`, or None."""
  state: dict[str, str] = {}
  stack: list[str] = []

  def visit(node: str) -> list[str] | None:
    state[node] = "open"
    stack.append(node)
    for nxt in sorted(graph[node]):
      if state.get(nxt) == "open":
        return stack[stack.index(nxt) :] + [nxt]
      if nxt not in state and (found := visit(nxt)):
        return found
    stack.pop()
    state[node] = "done"
    return None

  for node in sorted(graph):
    if node not in state and (found := visit(node)):
      return found
  return None


def test_the_benchmark_modules_are_found():
  assert {"benchmark", "jax_step", "timers", "torch_reference", "workload"} <= set(MODULES)


def test_cycle_finder_finds_a_cycle():
  assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
  assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle():
  graph = _graph()
  assert _cycle(graph) is None, " -> ".join(_cycle(graph))
  # The split of the benchmark: the program on top, the pieces below it.
  assert graph["timers"] == set()
  assert graph["workload"] == set()
  assert graph["jax_step"] == {"timers", "workload"}
  assert "benchmark" not in set().union(*graph.values())


@pytest.mark.parametrize("module", MODULES)
def test_no_sys_modules_manipulation(module):
  for node in ast.walk(_tree(module)):
    if isinstance(node, ast.Attribute) and node.attr == "modules":
      assert not (isinstance(node.value, ast.Name) and node.value.id == "sys"), (
        f"{module}.py:{node.lineno} uses sys.modules."
      )
    if isinstance(node, ast.ImportFrom) and node.module == "sys":
      assert "modules" not in [a.name for a in node.names], f"{module}.py:{node.lineno}"


@pytest.mark.parametrize("module", MODULES)
def test_module_docstring_first_line_ends_with_a_period(module):
  docstring = ast.get_docstring(_tree(module), clean=False)
  assert docstring, f"{module}.py has no module docstring."
  assert docstring.splitlines()[0].endswith("."), docstring.splitlines()[0]


def test_the_torch_child_imports_no_jax():
  # The import-time closure of the modules that the child process loads.
  seen, todo, external = set(), list(JAX_FREE), set()
  while todo:
    module = todo.pop()
    if module in seen:
      continue
    seen.add(module)
    names = _import_time_names(_tree(module).body)
    external |= {n.split(".")[0] for n in names if n and not n.startswith(PACKAGE)}
    todo += sorted(_local(names))
  assert seen == set(JAX_FREE), seen
  assert not external & set(JAX_PACKAGES), external & set(JAX_PACKAGES)


@pytest.mark.parametrize("module", MODULES)
def test_imported_modules_define_no_flags_at_import(module):
  # A module that another one imports must not define absl flags when imported:
  # run as `python -m`, the program is `__main__`, and a second copy of it would
  # define them again. The benchmark's flags live in the program only.
  imported = set().union(*_graph().values())
  if module not in imported:
    return
  for node in _tree(module).body:
    for call in ast.walk(node):
      if isinstance(call, ast.Call) and isinstance(call.func, ast.Attribute):
        assert not call.func.attr.startswith("DEFINE"), f"{module}.py:{call.lineno}"
