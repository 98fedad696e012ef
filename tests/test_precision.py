"""``model.dtype = 'auto'``: which dtype it resolves to (tests/test_train.py: a run records it)."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest

from configs import jaad_cpu, jaad_cpu_anneal, jaad_det_cpu
from goalnet_jax import config_checks, models, onednn_conv, precision
from tests.conftest import REPO_ROOT


def _cpu_flags() -> set[str]:
  for line in pathlib.Path('/proc/cpuinfo').read_text().splitlines():
    if line.startswith('flags'):
      return set(line.split(':', 1)[1].split())
  return set()


def test_named_dtypes_resolve_to_themselves_without_asking_the_machine(monkeypatch):
  def asked():
    raise AssertionError('a named dtype must not look at the machine')

  monkeypatch.setattr(onednn_conv, 'active', asked)
  assert [precision.resolve(name) for name in models.DTYPES] == list(models.DTYPES)


@pytest.mark.parametrize('active, native, kernels, expected', [
    (True, True, True, 'bfloat16'),
    (False, True, True, 'float32'),   # XLA's convolutions, several devices, an accelerator
    (True, False, True, 'float32'),   # AVX-512 without bf16 units: oneDNN would emulate them
    (True, True, False, 'float32'),   # no bf16 convolutions in this oneDNN
])
def test_auto_is_bfloat16_only_where_onednn_runs_it_on_bf16_units(monkeypatch, active, native,
                                                                 kernels, expected):
  monkeypatch.setattr(onednn_conv, 'active', lambda: active)
  monkeypatch.setattr(onednn_conv, 'native_bf16', lambda: native)
  monkeypatch.setattr(onednn_conv, 'dtype_supported', lambda bf16: kernels)
  assert precision.resolve(precision.AUTO) == expected


@pytest.mark.skipif(not pathlib.Path('/proc/cpuinfo').exists(), reason='reads /proc/cpuinfo')
def test_onednn_sees_the_bf16_units_the_kernel_reports_and_obeys_its_isa_cap():
  if not onednn_conv.active():  # no binding, or XLA's convolutions asked for
    assert precision.resolve(precision.AUTO) == 'float32'
    return
  assert onednn_conv.native_bf16() == ('avx512_bf16' in _cpu_flags())
  # Capped below AVX512-BF16 (as on a Skylake Xeon), oneDNN emulates bf16 and auto is float32.
  env = {**os.environ, 'ONEDNN_MAX_CPU_ISA': 'AVX512_CORE'}
  code = ('from goalnet_jax import onednn_conv, precision; '
          'print(onednn_conv.native_bf16(), precision.resolve("auto"))')
  out = subprocess.run([sys.executable, '-c', code], env=env, cwd=REPO_ROOT, text=True,
                       capture_output=True, check=True).stdout.split()
  assert out == ['False', 'float32']


def test_a_resumed_auto_run_keeps_the_dtype_its_workdir_recorded(monkeypatch):
  monkeypatch.setattr(precision, 'resolve',
                      lambda name: 'bfloat16' if name == precision.AUTO else name)
  config, recorded = jaad_cpu.get_config(), jaad_cpu.get_config()
  assert config.model.dtype == precision.AUTO
  assert precision.for_run(config, None) == 'bfloat16'
  recorded.model.dtype = 'float32'
  assert precision.for_run(config, recorded) == 'float32'
  config.model.dtype = 'bfloat16'  # a dtype named on the command line wins over the record
  assert precision.for_run(config, recorded) == 'bfloat16'


def test_recipes_that_ran_in_float32_stay_float32():
  # The shipped model's anneal continues float32 weights; GoalNet-Det's bf16 parity is not
  # measured.
  for recipe in (jaad_cpu_anneal, jaad_det_cpu):
    assert recipe.get_config().model.dtype == 'float32'
  config = jaad_cpu.get_config()
  config.model.dtype = 'float64'
  assert any(p.startswith('model.dtype') for p in config_checks.problems(config))

