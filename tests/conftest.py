"""Shared test fixtures.

Reference material lives in ``../shared`` next to the repository (or where ``GOALNET_SHARED``
points). Without it the tests that need it skip with a reason, except under ``CI=true``, where a
missing fixture is a failure: CI must never pass by skipping the equivalence tests.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import shutil
import tarfile
import tempfile
from typing import Iterator

import pytest

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
_XLA_CACHE = pytest.StashKey[str]()
# The longest test files, longest first (``pytest --durations=0``, summed per file). The pytest
# workers take whole files in collection order, so starting these first keeps both busy to the
# end instead of leaving one to finish a long file alone. Only the speed depends on it.
LONGEST_FILES = ('test_train.py', 'test_device_run.py', 'test_train_demo.py', 'test_export.py',
                 'test_stream.py', 'test_benchmarks.py', 'test_official_train_step.py',
                 'test_released_model.py', 'test_models.py', 'test_evaluate.py',
                 'test_predictions_file.py', 'test_xla_defaults.py')


def pytest_configure(config):
  """One persistent XLA compilation cache for the session and the CLI processes it starts.

  The tests and the command lines they run build many programs alike (the same model's steps
  or predictions, in a test and in the ``evaluate`` or ``train`` process it starts, or in
  jits of another configuration); with the cache XLA compiles each once per session. A cache
  the user set up (``JAX_COMPILATION_CACHE_DIR``) is used and left in place. The pytest-xdist
  workers start after this ran in the main process, so they inherit its variable and share its
  cache.
  """
  if os.environ.get('JAX_COMPILATION_CACHE_DIR'):
    return
  cache = tempfile.mkdtemp(prefix='goalnet-jax-test-xla-cache-')
  config.stash[_XLA_CACHE] = cache
  os.environ['JAX_COMPILATION_CACHE_DIR'] = cache  # inherited by subprocesses
  import jax
  jax.config.update('jax_compilation_cache_dir', cache)


# Whether the user chose the optimisation level (JAX_DISABLE_MOST_OPTIMIZATIONS) for the run.
_USER_OPTIMISATION = 'JAX_DISABLE_MOST_OPTIMIZATIONS' in os.environ


@contextlib.contextmanager
def _compiled_optimised(optimised: bool) -> Iterator[None]:
  """The level of the programs compiled inside, here and in the CLI processes started; the
  level and the variable before it after."""
  import jax
  previous = jax.config.read('jax_disable_most_optimizations')
  with pytest.MonkeyPatch.context() as patch:
    patch.setenv('JAX_DISABLE_MOST_OPTIMIZATIONS', '0' if optimised else '1')
    jax.config.update('jax_disable_most_optimizations', not optimised)
    try:
      yield
    finally:
      jax.config.update('jax_disable_most_optimizations', previous)


def _marked_optimized(node) -> bool:
  return node.get_closest_marker('optimized_xla') is not None


@pytest.fixture(scope='module', autouse=True)
def _module_optimisation(request):
  """Compiles without the backend's (LLVM's) optimisations, unless marked ``optimized_xla``.

  Most tests run each large program once or twice, and its compile is most of their time: the
  authors' train step compiles in 12.8 s unoptimised against 21.7 s and then runs in 1.0 s
  against 0.5 s (``tests/test_official_train_step.py``'s step, one process, one after the
  other). The modules and tests marked ``optimized_xla`` run hundreds of steps or predictions
  (or float64 convolutions, which unoptimised code runs several times slower), and would lose
  more than the compile gains. The HLO is the same either way: results differ by float32
  rounding at most. A level the user set (JAX_DISABLE_MOST_OPTIMIZATIONS) is left as it is.
  Programs that JAX holds in memory are reused at the level they were compiled at.
  """
  if _USER_OPTIMISATION:
    yield
    return
  with _compiled_optimised(_marked_optimized(request.node)):
    yield


@pytest.fixture(autouse=True)
def _test_optimisation(request, _module_optimisation):
  """A test marked ``optimized_xla`` in a module that is not compiles optimised."""
  marked = _marked_optimized(request.node)
  if _USER_OPTIMISATION or marked == _marked_optimized(request.node.parent):
    yield
    return
  with _compiled_optimised(marked):
    yield


def pytest_unconfigure(config):
  cache = config.stash.get(_XLA_CACHE, None)
  if cache is not None:
    os.environ.pop('JAX_COMPILATION_CACHE_DIR', None)
    shutil.rmtree(cache, ignore_errors=True)


def pytest_collection_modifyitems(config, items):
  """The files of ``LONGEST_FILES`` first, in that order; the others after them, as collected."""
  rank = {name: i for i, name in enumerate(LONGEST_FILES)}
  items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


def _shared_root() -> pathlib.Path:
  return pathlib.Path(os.environ.get('GOALNET_SHARED', REPO_ROOT.parent / 'shared'))


def require_shared(relative: str) -> pathlib.Path:
  """Path of ``relative`` inside the shared folder; skip (or fail under CI) if absent."""
  path = _shared_root() / relative
  if not path.exists():
    message = (f'{path} not found: the reference fixtures live in ../shared '
               '(set GOALNET_SHARED to point elsewhere)')
    if os.environ.get('CI', '').lower() == 'true':
      pytest.fail(message)
    pytest.skip(message)
  return path


@pytest.fixture(scope='session')
def official_reference():
  """The authors' weights and input/output tensors, as a dict of numpy arrays."""
  import numpy as np
  path = require_shared('fixtures/official/official_reference.npz')
  with np.load(path) as data:
    return {k: data[k] for k in data.files}


@pytest.fixture(scope='session')
def official_det_reference():
  """The authors' GoalNet-Det: weights, a forward pass and one training step (numpy arrays)."""
  import numpy as np
  path = require_shared('fixtures/official/official_det_reference.npz')
  with np.load(path) as data:
    return {k: data[k] for k in data.files}


@pytest.fixture(scope='session')
def metrics_reference():
  import numpy as np
  path = require_shared('fixtures/metrics_reference.npz')
  with np.load(path) as data:
    return {k: data[k] for k in data.files}


def _unpack(archive: pathlib.Path, dest: pathlib.Path) -> pathlib.Path:
  with tarfile.open(archive) as tar:
    tar.extractall(dest, filter='data')
  entries = [p for p in dest.iterdir()]
  # The archives hold either the dataset folders directly or one top folder around them.
  return entries[0] if len(entries) == 1 and entries[0].is_dir() else dest


@pytest.fixture(scope='session')
def jaad_root(tmp_path_factory) -> pathlib.Path:
  """The real JAAD 2.0 annotations, unpacked once per test session."""
  archive = require_shared('data/jaad_annotations.tar.xz')
  return _unpack(archive, tmp_path_factory.mktemp('jaad'))


@pytest.fixture(scope='session')
def pie_root(tmp_path_factory) -> pathlib.Path:
  """The PIE-layout fixture, unpacked once per test session."""
  archive = require_shared('data/pie_format_fixture.tar.xz')
  return _unpack(archive, tmp_path_factory.mktemp('pie'))
