"""``python -m benchmarks.device_run --quick`` on the real JAAD annotations: every section runs
and writes finite results and a training workdir that a second run resumes (not a timed test)."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import subprocess
import sys

import pytest

from benchmarks import timing
from benchmarks.device_run import cli, plan, speed
from benchmarks.device_run import results as run_results
from benchmarks.device_run import training as run_training
from tests.conftest import REPO_ROOT, require_shared

SECTIONS = ('environment', 'speed', 'stream', 'data', 'training', 'test', 'epoch')


def _device_run(*args: str) -> dict:
  """Runs the command in a fresh process (its XLA flags apply before JAX starts)."""
  done = subprocess.run([sys.executable, '-m', 'benchmarks.device_run', '--quick', *args],
                        cwd=REPO_ROOT, capture_output=True, text=True, timeout=1800)
  assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
  return done


@pytest.fixture(scope='module')
def quick_run(tmp_path_factory):
  archive = require_shared('data/jaad_annotations.tar.xz')
  out = tmp_path_factory.mktemp('device_run')
  _device_run('--out', str(out), '--jaad-root', str(archive))
  # Read now: the resume test runs into the same folder (its compilation cache) later.
  return (out, json.loads((out / 'device_run.json').read_text()),
          (out / 'device_run.md').read_text(), archive)


def _finite_positive(entry: dict, *fields: str) -> None:
  for field in fields:
    assert timing.finite_positive(entry[field]), (field, entry[field])


def test_every_section_ran(quick_run):
  _, results, text, _ = quick_run
  sections = results['sections']
  assert tuple(sections) == SECTIONS
  assert all(s['status'] == 'ok' for s in sections.values()), sections
  env = sections['environment']
  assert env['jax'] and env['flax'] and env['optax'] and env['device_kind']
  assert plan.QUICK_XLA_FLAG in env['xla_flags']
  for section in sections.values():
    _finite_positive(section, 'process_peak_rss_bytes')
  for heading in ('## Environment', '## Speed', '## Streaming latency', '## Training segment',
                  '## Test split',
                  '## Epoch time', '## Peak memory'):
    assert heading in text


def test_stream_latency_case(quick_run):
  _, results, _, _ = quick_run
  (case,) = results['sections']['stream']['cases']
  assert case['mode'] == 'deterministic' and case['tracks'] == 1 and case['num_samples'] == 1
  _finite_positive(case, 'frame_ms', 'first_frame_s')


def test_speed_cases(quick_run):
  _, results, _, _ = quick_run
  speed = results['sections']['speed']
  (case,) = speed['cases']
  assert case['kind'] == 'predict' and case['canvas'] == [32, 64] and case['num_samples'] == 20
  assert case['model_overrides'] == dict(plan.QUICK.model_overrides)
  _finite_positive(case, 'compile_s', 'median_s', 's_per_trajectory', 'trajectories_per_s',
                   'gflops', 'memory_bytes', 'peak_fraction')
  _finite_positive(speed['matmul_peak']['float32'], 'gflops_per_s')


def test_training_workdir(quick_run):
  out, results, _, _ = quick_run
  training = results['sections']['training']
  assert training['resumed_from_step'] == 0 and training['end_step'] >= 2
  assert dict(plan.QUICK.model_overrides).items() <= training['model'].items()
  assert training['end_step'] % training['eval_every'] == 0
  _finite_positive(training, 'windows_per_s', 'steps_per_s', 'windows')
  workdir = out / 'train'
  rows = [json.loads(line) for line in (workdir / 'metrics.jsonl').read_text().splitlines()]
  validations = [row for row in rows if 'cmse' in row]
  assert validations and [(r['step'], r['cmse']) for r in validations] == [
      (r['step'], r['cmse']) for r in training['validations']]
  for row in validations:  # every chunk ends with validation and the benchmark score
    _finite_positive(row, 'val_loss', 'cmse', 'score_cmse', 'cv_cmse')
  assert run_training.latest_step(workdir) == training['end_step']
  assert any((workdir / 'best').iterdir())


def test_test_scores_and_epoch_time(quick_run):
  out, results, _, _ = quick_run
  test = results['sections']['test']
  assert test['goalnet']['num_windows'] == test['constant_velocity']['num_windows'] == 4
  _finite_positive(test['goalnet'], 'cmse', 'cfmse', 'mse_45')
  _finite_positive(test['constant_velocity'], 'cmse')
  assert json.loads((out / 'eval_test.json').read_text())['metrics'] == test['goalnet']
  (row,) = results['sections']['epoch']['rows']  # the training segment's (no train-step case)
  _finite_positive(row, 'windows_per_s', 'epoch_hours', 'speedup_over_authors')
  assert math.isclose(row['epoch_hours'] * row['windows_per_s'] * 3600, 16_991)


def test_resume_continues_a_workdir(quick_run, tmp_path):
  out, results, _, archive = quick_run
  first = results['sections']['training']['end_step']
  workdir = shutil.copytree(out / 'train', tmp_path / 'train')
  _device_run('--out', str(out), '--jaad-root', str(archive), '--resume', str(workdir),
              '--sections', 'training')
  training = json.loads((out / 'device_run.json').read_text())['sections']['training']
  assert training['status'] == 'ok' and training['resumed_from_step'] == first
  assert training['end_step'] > first


@pytest.mark.parametrize('argv, message', [
    (['--minutes', '0'], '--minutes: must be a positive number'),
    (['--minutes', 'soon'], "--minutes: invalid float value: 'soon'"),
    (['--jaad-root', '/nonexistent/jaad.tar.xz'],
     '--jaad-root: /nonexistent/jaad.tar.xz not found'),
    (['--sections', 'speed,train'], "--sections: unknown ['train']"),
])
def test_bad_option_is_a_one_line_error(argv, message, tmp_path, capsys):
  assert cli.main(['--out', str(tmp_path)] + argv) == 2
  err = capsys.readouterr().err
  assert message in err and err.count('\n') == 1, err


def test_resuming_a_quick_workdir_at_full_size_is_refused(quick_run, capsys):
  out, _, _, archive = quick_run
  assert cli.main(['--out', str(out / 'full'), '--jaad-root', str(archive),
                          '--resume', str(out / 'train'), '--sections', 'training']) == 2
  err = capsys.readouterr().err
  assert 'was trained with another model' in err or 'data.scale' in err, err
  assert not (out / 'full').exists()


def test_chunk_planning():
  # 500 steps at 25 steps/s plus 10 s of validation per period: 30 s a period.
  assert run_training.periods_that_fit(100, 500, 25.0, 10.0, 1) == 3
  # A chunk of 4 periods shares its recurring cost between them.
  assert run_training.periods_that_fit(100, 500, 25.0, 40.0, 4) == 3
  assert run_training.periods_that_fit(-5, 500, 25.0, 10.0, 1) == 0
  rows = [{'step': 20, 'train_hours': 0.01, 'train_loss': 1.0},
          {'step': 20, 'train_hours': 0.01, 'cmse': 5.0},
          {'step': 40, 'train_hours': 0.01 + 4 / 3600, 'train_loss': 1.0}]
  (steps, seconds), = run_training.steady_intervals(rows)
  assert steps == 20 and math.isclose(seconds, 4)


def test_a_failing_speed_case_is_recorded_and_the_next_runs(tmp_path, monkeypatch):
  def out_of_memory(*args, **kwargs):
    raise RuntimeError('RESOURCE_EXHAUSTED: Out of memory allocating 68 GiB\n(details)')

  measured = {'median_s': 0.5, 's_per_trajectory': 0.5, 'trajectories_per_s': 2.0,
              'compile_s': 1.0, 'memory_bytes': 2 ** 20, 'gflops_per_s': 1.0,
              'canvas': [288, 480], 'num_samples': 20}
  monkeypatch.setattr(speed.cases, 'train_case', out_of_memory)
  monkeypatch.setattr(speed.cases, 'inference_case', lambda *a, **k: dict(measured))
  quick = dataclasses.replace(plan.QUICK, speed_cases=(
      plan.SpeedCase('train', 'full', 32, 'float32'),
      plan.SpeedCase('predict', 'trajectory', 64, 'float32')))
  run = run_results.Run(tmp_path, {'command': 'test', 'date_utc': 'now'})
  section = run.section('speed', lambda s: speed.speed(s, quick, 60.0, run))
  assert section['status'] == 'ok'
  failed, predicted = section['cases']
  assert failed['error'] == 'RuntimeError: RESOURCE_EXHAUSTED: Out of memory allocating 68 GiB'
  assert predicted['trajectories_per_s'] == 2.0 and predicted['peak_fraction'] > 0
  text = (tmp_path / 'device_run.md').read_text()
  assert '- train full batch 32 float32: RuntimeError: RESOURCE_EXHAUSTED' in text
  assert json.loads((tmp_path / 'device_run.json').read_text())['sections']['speed'] == section


def test_a_failing_section_is_recorded(tmp_path):
  run = run_results.Run(tmp_path, {'command': 'test', 'date_utc': 'now'})

  def broken(section):
    section['partial'] = 1
    raise ValueError('no records\nsecond line')

  section = run.section('data', broken)
  assert section['status'] == 'error' and section['error'] == 'ValueError: no records'
  assert section['partial'] == 1 and section['wall_s'] >= 0
  assert '**data: error** — ValueError: no records' in (tmp_path / 'device_run.md').read_text()
