"""The package's imports form layers: no module imports one that imports it back.

Imports inside functions count: one made lazily to dodge a circle is the circle.
"""

from __future__ import annotations

import ast
import graphlib

import pytest

from tests.conftest import REPO_ROOT

PACKAGES = ('goalnet_jax', 'data_prep', 'configs', 'benchmarks')


def _module_name(path) -> str:
  parts = path.relative_to(REPO_ROOT).with_suffix('').parts
  return '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)


def _imports(path, modules: set[str]) -> set[str]:
  """The project's modules that ``path`` imports anywhere (top level or in a function)."""
  found = set()
  for node in ast.walk(ast.parse(path.read_text())):
    if isinstance(node, ast.Import):
      names = [alias.name for alias in node.names]
    elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
      names = [node.module] + [f'{node.module}.{alias.name}' for alias in node.names]
    else:
      continue
    found |= {name for name in names if name in modules}
  return found


def import_graph() -> dict[str, set[str]]:
  """Module -> the project's modules it imports (a package's ``__init__`` is left out as a
  target: importing ``pkg.mod`` runs it, but it is no layer of its own)."""
  paths = {_module_name(p): p for package in PACKAGES
           for p in (REPO_ROOT / package).rglob('*.py')}
  modules = {name for name, path in paths.items() if path.name != '__init__.py'}
  return {name: _imports(path, modules) - {name} for name, path in paths.items()}


def test_the_imports_have_no_circle():
  try:
    order = list(graphlib.TopologicalSorter(import_graph()).static_order())
  except graphlib.CycleError as e:
    pytest.fail(f'import circle: {" -> ".join(e.args[1])}')
  assert 'goalnet_jax.windows' in order and 'goalnet_jax.input_pipeline' in order


def test_the_records_open_below_both_of_their_readers():
  graph = import_graph()
  assert 'goalnet_jax.data_source' in graph['goalnet_jax.windows']
  assert 'goalnet_jax.data_source' in graph['goalnet_jax.input_pipeline']
  assert 'goalnet_jax.input_pipeline' not in graph['goalnet_jax.windows']


# The command lines of inference and scoring: the cores below them must not reach up into one.
PREDICTION_CLIS = {f'goalnet_jax.{name}' for name in
                   ('predict', 'evaluate', 'stream', 'visualize', 'export', 'train', 'train_bbox')}


def _reachable(graph: dict[str, set[str]], start: str) -> set[str]:
  seen, stack = set(), [start]
  while stack:
    for module in graph.get(stack.pop(), ()):
      if module not in seen:
        seen.add(module)
        stack.append(module)
  return seen


@pytest.mark.parametrize('core', ['goalnet_jax.inference', 'goalnet_jax.predictor',
                                  'goalnet_jax.scoring', 'goalnet_jax.validation'])
def test_the_prediction_and_scoring_cores_import_no_command_line(core):
  graph = import_graph()
  assert core in graph
  assert not _reachable(graph, core) & PREDICTION_CLIS
