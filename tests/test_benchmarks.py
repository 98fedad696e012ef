"""The benchmark suite's quick mode runs and writes complete, finite results (not a timed test)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import cases, run, timing

TIMED_FIELDS = ('compile_s', 'median_s', 'min_s', 'gflops', 'gflops_per_s', 'memory_bytes',
                'process_peak_rss_bytes', 'peak_fraction')


@pytest.fixture(scope='module')
def results(tmp_path_factory):
  out = tmp_path_factory.mktemp('bench')
  assert run.main(['--quick', '--out', str(out)]) == 0
  return json.loads((out / 'results.json').read_text()), (out / 'results.md').read_text()


def _check_positive(entry, fields):
  for field in fields:
    assert timing.finite_positive(entry[field]), (field, entry[field])


def test_sections_and_fields(results):
  data, _ = results
  assert timing.finite_positive(data['machine']['matmul_peak']['gflops_per_s'])
  assert data['meta']['quick'] and data['meta']['command'].startswith('python -m benchmarks.run')
  (train,) = data['train']
  assert train['module'] == 'trajectory' and train['canvas'] == [64, 96]
  assert train['model_overrides'] == dict(cases.SMALLEST_GOALNET)
  _check_positive(train, TIMED_FIELDS + ('samples_per_s',))
  (infer,) = data['inference']
  assert infer['num_samples'] == 20 and infer['goals'] == 'ttst'
  assert infer['model_overrides'] == dict(cases.SMALLEST_GOALNET)
  _check_positive(infer, TIMED_FIELDS + ('s_per_trajectory', 'trajectories_per_s'))
  ops = {e['op']: e for e in data['ops']}
  assert set(ops) == {'render_inputs', 'soft_argmax', 'ttst_goals', 'kmeans', 'upsample_x2_32ch'}
  for entry in ops.values():
    _check_positive(entry, ('compile_s', 'median_s'))


def test_module_costs(results):
  data, _ = results
  modules = data['flops']['modules']
  assert modules['encoder']['params'] == 286_784
  assert modules['goal_decoder']['params'] == 915_410
  assert modules['traj_decoder']['params'] == 929_200
  assert modules['trunk']['params'] == 27_818_592
  assert modules['head']['params'] == 3_528_438
  assert modules['bbox']['params'] == 173_970
  for entry in modules.values():
    _check_positive(entry, ('gflops', 'gmacs'))
  assert set(data['flops']['table1']) == {'extract', 'trajectory', 'bbox'}


def test_markdown_has_every_section(results):
  _, text = results
  for heading in ('## Parameters and FLOPs', '## Training step', '## Inference',
                  '## Ops alone'):
    assert heading in text
  # The quick run's model is named in its rows.
  assert text.count('| trajectory (aspp=False, attention=False, norm=none) |') == 2


def test_bad_option_is_a_one_line_error(capsys):
  assert run.main(['--sections', 'train,speed']) == 2
  assert "--sections: unknown ['speed']" in capsys.readouterr().err


def test_init_compile_measures_differences_in_units_in_the_last_place():
  from benchmarks import init_compile
  one_up = np.nextafter(np.float32(1), np.float32(2))
  three_toward_zero = np.float32(-0.5) - 3 * np.spacing(np.float32(-0.5))
  got = np.array([one_up, three_toward_zero, 0.0], np.float32)
  assert init_compile.ulps(np.array([1.0, -0.5, 0.0], np.float32), got) == 3.0
  assert init_compile.ulps(got, got) == 0.0


def test_the_det_module_has_a_train_and_a_one_future_inference_case(tmp_path):
  assert run.main(['--quick', '--modules', 'det', '--sections', 'train,inference',
                   '--out', str(tmp_path)]) == 0
  data = json.loads((tmp_path / 'results.json').read_text())
  (train,) = data['train']
  assert train['module'] == 'det'
  _check_positive(train, TIMED_FIELDS + ('samples_per_s',))
  (infer,) = data['inference']  # no goals to sample: one case, not one per goal method
  assert infer['module'] == 'det' and infer['num_samples'] == 1
  assert infer['goals'] == 'one future'
  _check_positive(infer, TIMED_FIELDS + ('s_per_trajectory',))
