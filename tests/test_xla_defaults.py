"""The fast XLA:CPU defaults: chosen by canvas, set before the backend, never over the user's."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from goalnet_jax import host_memory, xla_defaults
from tests import helpers
from tests.conftest import REPO_ROOT

EIGEN = xla_defaults.EIGEN_CONVOLUTIONS
YNNPACK = xla_defaults.YNNPACK_CONVOLUTIONS


@pytest.fixture(autouse=True)
def _test_process_allocator_unchanged(monkeypatch):
  # apply() with the backend 'not started' would set mallopt in this test process too
  # (tests/test_host_memory.py tests that in processes of its own).
  monkeypatch.setattr(host_memory, 'apply', lambda: host_memory.state())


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


def test_a_training_process_also_turns_off_ynnpack_reductions(monkeypatch):
  assert xla_defaults.convolution_flag((96, 128), training=True) == f'{EIGEN},-reduce'
  assert xla_defaults.convolution_flag((64, 64), training=True) == f'{YNNPACK},-reduce'
  monkeypatch.setattr(xla_defaults, 'backend_started', lambda: False)
  monkeypatch.setattr(xla_defaults, 'USER_XLA_FLAGS', '')
  monkeypatch.setenv('XLA_FLAGS', EIGEN)  # an inference default set earlier in the process
  xla_defaults.apply((96, 128), training=True)
  assert os.environ['XLA_FLAGS'] == f'{EIGEN},-reduce'
  monkeypatch.setattr(xla_defaults, 'USER_XLA_FLAGS', YNNPACK)  # the user's choice stands
  monkeypatch.setenv('XLA_FLAGS', YNNPACK)
  xla_defaults.apply((96, 128), training=True)
  assert os.environ['XLA_FLAGS'] == YNNPACK


def test_the_training_flag_leaves_no_ynnpack_reduction_in_a_layer_norm():
  # In a process of its own (XLA reads XLA_FLAGS once): XLA takes the value, and LayerNorm's
  # channel sums over a 96x128 map stay in XLA's own fusions.
  code = textwrap.dedent('''
      import jax, jax.numpy as jnp
      def norm(x):
        mean = jnp.mean(x, axis=-1, keepdims=True)
        return (x - mean) * jax.lax.rsqrt(jnp.var(x, axis=-1, keepdims=True) + 1e-6)
      hlo = jax.jit(norm).lower(jnp.zeros((2, 96, 128, 32))).compile().as_text()
      print(hlo.count('__ynn_fusion'))
  ''')
  env = dict(os.environ, XLA_FLAGS=xla_defaults.convolution_flag((96, 128), training=True))
  out = subprocess.run([sys.executable, '-c', code], cwd=REPO_ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
  assert out.returncode == 0, out.stderr[-3000:]
  assert out.stdout.split()[-1] == '0', out.stdout


def test_train_sets_the_training_flags_for_its_canvas(tmp_path, monkeypatch):
  from absl import flags
  from goalnet_jax import train
  applied = []
  monkeypatch.setattr(xla_defaults, 'apply',
                      lambda canvas=None, training=False: applied.append((canvas, training)))

  def stop(config, workdir):
    raise train.TrainingError('stopped after the flags were set')

  monkeypatch.setattr(train, 'run', stop)
  flag_values = flags.FlagValues()
  argv = ['train', '--config', 'configs/jaad_cpu.py', '--workdir', str(tmp_path / 'run')]
  train.define_flags(flag_values, argv)
  train.parse_flags(argv, flag_values)
  assert train.main([], flag_values) == 2
  assert applied == [((96, 128), True)]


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
