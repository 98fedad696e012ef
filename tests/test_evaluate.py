"""Evaluation: the constant-velocity reference numbers on JAAD, batch-size independence, CLI."""

from __future__ import annotations

import functools
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goalnet_jax import baselines, evaluate, scoring, windows
from helpers import make_workdir


def test_cv_baseline_reproduces_reference_on_jaad_test(jaad_root, tmp_path, capsys):
  prefix = tmp_path / 'cv'
  code = evaluate.main(['--baseline', 'cv', '--dataset', 'jaad', '--data-root', str(jaad_root),
                        '--split', 'test', '--batch-size', '1024', '--output', str(prefix)])
  assert code == 0
  result = json.loads((prefix.with_suffix('.json')).read_text())['metrics']
  assert result['num_windows'] == 13624
  got = [round(result[k]) for k in ('mse_15', 'mse_30', 'mse_45', 'cmse', 'cfmse')]
  assert got == [221, 841, 2270, 1569, 6149]  # SPEC §8
  row = '| Constant velocity | 221 | 841 | 2270 | 1569 | 6149 | – |'
  assert row in prefix.with_suffix('.md').read_text()
  assert row in capsys.readouterr().out


def test_constant_velocity_extrapolates_each_coordinate():
  obs = jnp.asarray(np.arange(15, dtype=np.float32)[None, :, None] * [1.0, 2.0, 3.0, 5.0])
  future = np.asarray(baselines.constant_velocity(obs + 100.0))
  np.testing.assert_allclose(future[0, 0], 100.0 + 15 * np.array([1.0, 2.0, 3.0, 5.0]))
  np.testing.assert_allclose(future[0, -1], 100.0 + 59 * np.array([1.0, 2.0, 3.0, 5.0]))


@functools.partial(jax.jit, static_argnames=('num_samples', 'salt'))
def _noisy_futures(boxes, index, num_samples, salt):
  keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(salt), i))(index)
  noise = jax.vmap(lambda k: jax.random.normal(k, (num_samples, 45, 4)))(keys) * 20.0
  return baselines.constant_velocity(boxes[:, :15])[:, None] + noise


def _noisy_cv(batch, num_samples, ttst, salt):
  """K noisy constant-velocity futures; the noise of a window depends on its index only."""
  del ttst
  return _noisy_futures(jnp.asarray(batch['boxes'], jnp.float32),
                        jnp.asarray(batch['index'], jnp.int32), num_samples, salt)


def test_results_do_not_depend_on_batch_size():
  from data_prep import synthetic
  boxes = synthetic.load_windows('test').boxes[:12]
  results = [scoring.evaluate_batches(windows.window_batches(boxes, b), _noisy_cv,
                                       num_samples=6, nll_samples=8)
             for b in (4, 5)]
  assert results[0]['num_windows'] == results[1]['num_windows'] == 12
  for key in ('mse_15', 'mse_30', 'mse_45', 'cmse', 'cfmse', 'kde_nll'):
    np.testing.assert_allclose(results[0][key], results[1][key], rtol=1e-5, err_msg=key)
  limited = scoring.evaluate_batches(
      windows.limit_windows(windows.window_batches(boxes, 4), 7), _noisy_cv, num_samples=6)
  assert limited['num_windows'] == 7


def test_top1_metrics_score_the_first_of_ranked_futures():
  from data_prep import synthetic
  boxes = synthetic.load_windows('test').boxes[:12]
  batches = lambda: windows.window_batches(boxes, 4)
  ranked = scoring.evaluate_batches(batches(), _noisy_cv, num_samples=6, ranked=True)
  first = scoring.evaluate_batches(batches(), lambda *a: _noisy_cv(*a)[:, :1], num_samples=6)
  for key in ('mse_15', 'mse_30', 'mse_45', 'cmse', 'cfmse'):
    np.testing.assert_allclose(ranked[f'top1_{key}'], first[key], rtol=1e-6, err_msg=key)
    assert ranked[key] < ranked[f'top1_{key}']  # the best of 6 beats any one of them
  assert not any(key.startswith('top1_') for key in scoring.evaluate_batches(
      batches(), _noisy_cv, num_samples=6))
  table = evaluate.markdown_table('m', ranked)
  assert table.splitlines()[3].startswith('| m, top-1 (the most probable future) | ')


@pytest.fixture(scope='module')
def workdir(tmp_path_factory):
  return make_workdir(tmp_path_factory.mktemp('eval_workdir'))


def test_model_evaluation_cli(workdir, tmp_path, monkeypatch, capsys):
  monkeypatch.chdir(tmp_path)
  shipped = sorted(workdir.rglob('*'))
  # Batch 3 and K = 4 with TTST: the shapes test_predict compiles.
  code = evaluate.main(['--checkpoint', str(workdir), '--dataset', 'synthetic', '--split',
                        'test', '--max-windows', '5', '--batch-size', '3', '--num-samples',
                        '4', '--nll-samples', '5'])
  assert code == 0
  # By default into a results folder of the current directory; the checkpoint stays as it was.
  assert sorted(workdir.rglob('*')) == shipped
  prefix = tmp_path / 'results' / f'eval_{workdir.name}_test'
  saved = json.loads(prefix.with_suffix('.json').read_text())
  result = saved['metrics']
  assert result['num_windows'] == 5
  for key in ('mse_15', 'mse_30', 'mse_45', 'cmse', 'cfmse', 'kde_nll'):
    assert np.isfinite(result[key]) and result[key] > 0, key
  assert saved['settings']['ttst'] is True and saved['settings']['nll_samples'] == 5
  # The most probable of the K futures alone, next to the best of them.
  for key in ('mse_15', 'mse_30', 'mse_45', 'cmse', 'cfmse'):
    assert result[f'top1_{key}'] >= result[key], key
  table = prefix.with_suffix('.md').read_text()
  assert table.startswith('| method | MSE 0.5s | MSE 1.0s | MSE 1.5s | C_MSE | CF_MSE | NLL |')
  assert '| GoalNet (none, TTST), top-1 (the most probable future) |' in table
  assert 'GoalNet (none, TTST)' in capsys.readouterr().out
  # One future, read out as asked (batch 3: the shapes of test_predict's readouts); without
  # the KDE-NLL, whose default 2,000 futures a window took 90% of this test's time.
  assert evaluate.main(['--checkpoint', str(workdir), '--dataset', 'synthetic', '--split',
                        'test', '--max-windows', '5', '--batch-size', '3', '--num-samples', '1',
                        '--readout', 'tempered', '--readout-temperature', '0.3',
                        '--nll-samples', '0', '--output', str(tmp_path / 'one')]) == 0
  one = json.loads((tmp_path / 'one.json').read_text())
  assert one['method'] == 'GoalNet (none, one future: tempered, T=0.3)'
  assert one['settings']['readout'] == 'tempered'
  assert one['settings']['readout_temperature'] == 0.3
  assert not any(key.startswith('top1_') for key in one['metrics'])


def test_blocks_scored_apart_merge_to_the_whole_selection(workdir, tmp_path):
  # The model with NLL draws: every window's keys come from its record index, so blocks of 3
  # and 2 windows (batch 3 both, as test_model_evaluation_cli) add up to one run over all 5.
  common = ['--checkpoint', str(workdir), '--dataset', 'synthetic', '--split', 'test',
            '--max-windows', '5', '--batch-size', '3', '--num-samples', '4', '--nll-samples', '5']
  assert evaluate.main(common + ['--output', str(tmp_path / 'whole')]) == 0
  for i in (1, 0):
    assert evaluate.main(common + ['--shard', f'{i}/2', '--output', str(tmp_path / 'part')]) == 0
  blocks = [json.loads((tmp_path / f'part_shard{i}of2.json').read_text()) for i in (0, 1)]
  assert [b['metrics']['num_windows'] for b in blocks] == [3, 2]
  assert [b['settings']['shard'] for b in blocks] == [[0, 2], [1, 2]]
  assert evaluate.main(['--merge', str(tmp_path / 'part_shard1of2.json'),
                        str(tmp_path / 'part_shard0of2.json')]) == 0
  merged = json.loads((tmp_path / 'part.json').read_text())
  whole = json.loads((tmp_path / 'whole.json').read_text())
  assert merged['metrics']['num_windows'] == 5
  for key in ('mse_15', 'mse_30', 'mse_45', 'cmse', 'cfmse', 'kde_nll'):
    np.testing.assert_allclose(merged['metrics'][key], whole['metrics'][key], rtol=1e-6,
                               err_msg=key)
  assert merged['settings']['merged'] == [str(tmp_path / f'part_shard{i}of2.json')
                                          for i in (0, 1)]
  assert len(merged['environment']) == 2


def test_merge_refuses_incomplete_or_mixed_blocks(tmp_path, capsys):
  common = ['--baseline', 'cv', '--dataset', 'synthetic', '--max-windows', '10']
  for i in range(3):
    assert evaluate.main(common + ['--shard', f'{i}/3', '--output', str(tmp_path / 'cv')]) == 0
  assert evaluate.main(common + ['--output', str(tmp_path / 'whole')]) == 0
  assert evaluate.main(common[:-1] + ['12', '--shard', '2/3', '--output',
                                      str(tmp_path / 'other')]) == 0
  block = lambda name, i: str(tmp_path / f'{name}_shard{i}of3.json')
  assert evaluate.main(['--merge', block('cv', 0), block('cv', 1), block('cv', 2)]) == 0
  whole = json.loads((tmp_path / 'whole.json').read_text())['metrics']
  merged = json.loads((tmp_path / 'cv.json').read_text())['metrics']
  assert merged['num_windows'] == whole['num_windows'] == 10
  np.testing.assert_allclose(merged['cmse'], whole['cmse'], rtol=1e-6)  # float32 batch sums
  capsys.readouterr()
  assert evaluate.main(['--merge', block('cv', 0), block('cv', 2)]) == 2
  assert evaluate.main(['--merge', block('cv', 0), block('cv', 1), block('other', 2)]) == 2
  assert evaluate.main(['--merge', str(tmp_path / 'whole.json')]) == 2
  assert evaluate.main(common + ['--shard', '3/3']) == 2
  assert evaluate.main(common[:-1] + ['2', '--shard', '2/3']) == 2
  lines = capsys.readouterr().err.strip().splitlines()
  assert len(lines) == 5 and all(line.startswith('error: ') for line in lines), lines
  assert 'got 0/3, 2/3' in lines[0]
  assert 'differ in max_windows, selected_windows' in lines[1]
  assert 'not a result of evaluate --shard' in lines[2]
  assert '0 <= I < N' in lines[3] and 'is empty' in lines[4]
  edited = json.loads(pathlib.Path(block('cv', 1)).read_text())
  del edited['metrics']['num_windows']
  pathlib.Path(block('cv', 1)).write_text(json.dumps(edited))
  assert evaluate.main(['--merge', block('cv', 0), block('cv', 1), block('cv', 2)]) == 2
  error = capsys.readouterr().err.strip()
  assert error.count('\n') == 0 and "KeyError: 'num_windows'" in error, error


def test_cli_errors_are_one_line(tmp_path, capsys):
  assert evaluate.main(['--split', 'test']) == 2
  assert evaluate.main(['--baseline', 'cv', '--dataset', 'jaad']) == 2
  assert evaluate.main(['--baseline', 'cv', '--dataset', 'jaad', '--data-root',
                        str(tmp_path / 'missing')]) == 2
  lines = capsys.readouterr().err.strip().splitlines()
  assert len(lines) == 3 and all(line.startswith('error: ') for line in lines)
  assert '--checkpoint' in lines[0] and '--data-root' in lines[1] and 'missing' in lines[2]


def test_baseline_results_go_to_a_results_folder_by_default(tmp_path, monkeypatch):
  # Outputs never land next to the sources of the directory the command runs in.
  monkeypatch.chdir(tmp_path)
  assert evaluate.main(['--baseline', 'cv', '--dataset', 'synthetic', '--max-windows', '4']) == 0
  assert sorted(p.name for p in tmp_path.iterdir()) == ['results']
  assert sorted(p.name for p in (tmp_path / 'results').iterdir()) == [
      'eval_cv_test.json', 'eval_cv_test.md']


def test_records_and_annotations_agree(tmp_path):
  from data_prep import build, synthetic
  build.build('synthetic', data_dir=tmp_path / 'tfds', size=2, scale=1 / 16,
              show_progress=False)
  prefix = tmp_path / 'records'
  config = pathlib.Path(__file__).resolve().parents[1] / 'configs' / 'demo.py'
  code = evaluate.main(['--baseline', 'cv', '--config', str(config), '--data-dir',
                        str(tmp_path / 'tfds'), '--batch-size', '16', '--output', str(prefix)])
  assert code == 0
  from_records = json.loads(prefix.with_suffix('.json').read_text())['metrics']
  boxes = synthetic.load_windows('test', size=2).boxes
  direct = scoring.evaluate_batches(windows.window_batches(boxes, 7),
                                     scoring.constant_velocity_batch, num_samples=1)
  assert from_records['num_windows'] == direct['num_windows'] == len(boxes)
  for key in ('mse_15', 'mse_30', 'mse_45', 'cmse', 'cfmse'):
    np.testing.assert_allclose(from_records[key], direct[key], rtol=1e-5, err_msg=key)


def test_random_subset_scores_exactly_the_drawn_windows(tmp_path, capsys):
  from data_prep import build, synthetic
  build.build('synthetic', data_dir=tmp_path / 'tfds', size=2, scale=1 / 16,
              show_progress=False)
  config = pathlib.Path(__file__).resolve().parents[1] / 'configs' / 'demo.py'
  common = ['--baseline', 'cv', '--config', str(config), '--batch-size', '4', '--subset', '9',
            '--subset-seed', '3']
  assert evaluate.main(common + ['--data-dir', str(tmp_path / 'tfds'), '--output',
                                 str(tmp_path / 'records')]) == 0
  assert evaluate.main(common + ['--dataset', 'synthetic', '--output',
                                 str(tmp_path / 'annotations')]) == 0
  records = json.loads((tmp_path / 'records.json').read_text())
  annotations = json.loads((tmp_path / 'annotations.json').read_text())
  boxes = synthetic.load_windows('test', size=2).boxes
  chosen = windows.random_subset(len(boxes), 9, 3)
  assert records['settings']['subset_records'] == chosen.tolist()
  assert len(set(chosen.tolist())) == 9 and chosen.max() > 9  # random, not the first nine
  direct = scoring.evaluate_batches(windows.window_batches(boxes[chosen], 5, chosen),
                                     scoring.constant_velocity_batch, num_samples=1)
  # Without --data-dir the synthetic windows come from the generator at its default size.
  generated = synthetic.load_windows('test').boxes
  picked = windows.random_subset(len(generated), 9, 3)
  assert annotations['settings']['subset_records'] == picked.tolist()
  direct_generated = scoring.evaluate_batches(
      windows.window_batches(generated[picked], 5, picked), scoring.constant_velocity_batch,
      num_samples=1)
  for key in ('mse_15', 'mse_45', 'cmse', 'cfmse'):
    np.testing.assert_allclose(records['metrics'][key], direct[key], rtol=1e-5, err_msg=key)
    np.testing.assert_allclose(annotations['metrics'][key], direct_generated[key], rtol=1e-5,
                               err_msg=key)
  assert records['metrics']['num_windows'] == 9
  assert evaluate.main(common[:-4] + ['--subset', str(len(generated) + 1), '--dataset',
                                      'synthetic']) == 2
  assert '--subset' in capsys.readouterr().err
