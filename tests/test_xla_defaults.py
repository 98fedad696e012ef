"""The fast XLA:CPU defaults: set by importing the package, never over a user's own flag."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from goalnet_jax import xla_defaults
from tests.conftest import REPO_ROOT

EIGEN = xla_defaults.EIGEN_CONVOLUTIONS
YNNPACK = '--xla_cpu_experimental_ynn_fusion_type=+individual_convolution'


def test_defaults_are_added_after_the_users_flags():
  assert xla_defaults.with_defaults('') == EIGEN
  assert xla_defaults.with_defaults('--xla_dump_to=/tmp/x') == f'--xla_dump_to=/tmp/x {EIGEN}'


def test_a_flag_the_user_sets_is_kept_as_given():
  assert xla_defaults.with_defaults(YNNPACK) == YNNPACK
  assert xla_defaults.with_defaults(f'--a=1 {YNNPACK} --b') == f'--a=1 {YNNPACK} --b'
  assert xla_defaults.with_defaults(EIGEN) == EIGEN  # not added twice


def test_applying_twice_changes_nothing(monkeypatch):
  monkeypatch.setenv('XLA_FLAGS', '--xla_dump_to=/tmp/x')
  xla_defaults.apply()
  once = os.environ['XLA_FLAGS']
  xla_defaults.apply()
  assert os.environ['XLA_FLAGS'] == once == f'--xla_dump_to=/tmp/x {EIGEN}'


def _cli_xla_flags(tmp_path, xla_flags: str | None) -> str:
  """XLA_FLAGS that an ``evaluate`` CLI process ran its computation with (from its JSON)."""
  env = {k: v for k, v in os.environ.items() if k != 'XLA_FLAGS'}
  if xla_flags is not None:
    env['XLA_FLAGS'] = xla_flags
  prefix = tmp_path / 'cv'
  subprocess.run([sys.executable, '-m', 'goalnet_jax.evaluate', '--baseline', 'cv',
                  '--dataset', 'synthetic', '--split', 'val', '--output', str(prefix)],
                 cwd=REPO_ROOT, env=env, check=True, capture_output=True, text=True)
  return json.loads(prefix.with_suffix('.json').read_text())['environment']['xla_flags']


@pytest.mark.parametrize('users, expected', [
    (None, EIGEN),
    ('--xla_cpu_enable_fast_math=false', f'--xla_cpu_enable_fast_math=false {EIGEN}'),
    (YNNPACK, YNNPACK),
])
def test_a_cli_process_runs_with_the_defaults_unless_the_user_set_the_flag(
    tmp_path, users, expected):
  assert _cli_xla_flags(tmp_path, users) == expected
