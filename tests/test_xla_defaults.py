"""The fast XLA:CPU defaults: chosen by canvas, set before the backend, never over the user's."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from goalnet_jax import xla_defaults
from tests import helpers
from tests.conftest import REPO_ROOT

EIGEN = xla_defaults.EIGEN_CONVOLUTIONS
YNNPACK = xla_defaults.YNNPACK_CONVOLUTIONS


@pytest.mark.parametrize('canvas, expected', [
    (None, EIGEN), ((64, 64), YNNPACK), ((64, 96), YNNPACK), ((96, 128), EIGEN),
    ((288, 480), EIGEN)])
def test_the_convolution_library_follows_the_canvas(canvas, expected):
  assert xla_defaults.convolution_flag(canvas) == expected


def test_the_default_replaces_only_its_own_flag():
  assert xla_defaults.with_default('', EIGEN) == EIGEN
  assert xla_defaults.with_default('--xla_dump_to=/tmp/x', EIGEN) == f'--xla_dump_to=/tmp/x {EIGEN}'
  assert xla_defaults.with_default(f'--a=1 {EIGEN} --b', YNNPACK) == f'--a=1 --b {YNNPACK}'


def test_a_flag_the_user_started_with_is_kept_as_given():
  assert xla_defaults.with_default(YNNPACK, EIGEN, user_flags=YNNPACK) == YNNPACK
  assert xla_defaults.with_default(f'--a=1 {YNNPACK}', EIGEN,
                                   user_flags=f'--a=1 {YNNPACK}') == f'--a=1 {YNNPACK}'


def test_apply_sets_the_flag_for_the_canvas(monkeypatch):
  monkeypatch.setattr(xla_defaults, 'backend_started', lambda: False)
  monkeypatch.setattr(xla_defaults, 'USER_XLA_FLAGS', '--xla_dump_to=/tmp/x')
  monkeypatch.setenv('XLA_FLAGS', f'--xla_dump_to=/tmp/x {EIGEN}')
  xla_defaults.apply((64, 64))
  assert os.environ['XLA_FLAGS'] == f'--xla_dump_to=/tmp/x {YNNPACK}'
  xla_defaults.apply((96, 128))
  xla_defaults.apply((96, 128))
  assert os.environ['XLA_FLAGS'] == f'--xla_dump_to=/tmp/x {EIGEN}'
  monkeypatch.setattr(xla_defaults, 'USER_XLA_FLAGS', YNNPACK)
  monkeypatch.setenv('XLA_FLAGS', YNNPACK)
  xla_defaults.apply((288, 480))
  assert os.environ['XLA_FLAGS'] == YNNPACK


def test_apply_leaves_the_flags_alone_once_a_backend_started(monkeypatch):
  import jax
  jax.numpy.zeros(1).block_until_ready()  # starts the backend (if no test did before)
  assert xla_defaults.backend_started()
  monkeypatch.setattr(xla_defaults, 'USER_XLA_FLAGS', '')
  monkeypatch.setenv('XLA_FLAGS', EIGEN)
  xla_defaults.apply((64, 64))
  assert os.environ['XLA_FLAGS'] == EIGEN


def _cli_xla_flags(tmp_path, args: list[str], xla_flags: str | None) -> str:
  """XLA_FLAGS that an ``evaluate`` CLI process ran its computation with (from its JSON)."""
  env = {k: v for k, v in os.environ.items() if k != 'XLA_FLAGS'}
  if xla_flags is not None:
    env['XLA_FLAGS'] = xla_flags
  prefix = tmp_path / 'result'
  subprocess.run([sys.executable, '-m', 'goalnet_jax.evaluate', *args, '--output', str(prefix)],
                 cwd=REPO_ROOT, env=env, check=True, capture_output=True, text=True)
  return json.loads(prefix.with_suffix('.json').read_text())['environment']['xla_flags']


BASELINE = ['--baseline', 'cv', '--dataset', 'synthetic', '--split', 'val']


@pytest.mark.parametrize('users', [None, '--xla_cpu_enable_fast_math=false', YNNPACK])
def test_a_cli_process_without_a_model_keeps_the_users_flags(tmp_path, users):
  # Constant velocity runs no convolution: nothing picks a library for it.
  assert _cli_xla_flags(tmp_path, BASELINE, users) == (users or '')


def test_importing_the_package_leaves_the_environment_unchanged():
  code = textwrap.dedent('''
      import importlib, os, pkgutil
      import cv2  # OpenCV's loader sets LD_LIBRARY_PATH when imported: its change, not ours
      before = dict(os.environ)
      import goalnet_jax
      for module in pkgutil.iter_modules(goalnet_jax.__path__):
        importlib.import_module(f'goalnet_jax.{module.name}')
      changed = {k for k in set(before) | set(os.environ) if before.get(k) != os.environ.get(k)}
      print(sorted(changed))
  ''')
  env = {k: v for k, v in os.environ.items() if k != 'XLA_FLAGS'}
  out = subprocess.run([sys.executable, '-c', code], cwd=REPO_ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
  assert out.returncode == 0, out.stderr[-3000:]
  assert out.stdout.strip().splitlines()[-1] == '[]', out.stdout


def test_evaluating_a_small_canvas_model_picks_ynnpack(tmp_path):
  # The user's own flag standing over this choice is the same ``with_default`` as the
  # baseline's above (and ``test_apply_sets_the_flag_for_the_canvas``): one model run suffices.
  workdir = helpers.make_workdir(tmp_path / 'model')  # a 64x96 canvas
  args = ['--checkpoint', str(workdir), '--dataset', 'synthetic', '--split', 'val',
          '--max-windows', '2', '--num-samples', '2', '--nll-samples', '0', '--batch-size', '2']
  assert _cli_xla_flags(tmp_path, args, None) == YNNPACK
