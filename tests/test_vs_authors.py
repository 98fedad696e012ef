"""benchmarks.vs_authors without the authors' code: options, inputs, ratios, our worker process.

Their side needs torch and their repository, neither of which is in the test environment; what
is tested here is everything the comparison does around it (not a timed test).
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from benchmarks import cases
from benchmarks.vs_authors import cli, compare, inputs, machine, theirs
from goalnet_jax import xla_defaults


@pytest.mark.parametrize('text, expected', [
    ('480x288', ('paper', 0.25, (288, 480))), ('paper', ('paper', 0.25, (288, 480))),
    ('128x96', ('reduced', 1 / 16, (96, 128))), ('96X64', ('tiny', 0.05, (64, 96)))])
def test_canvas_is_a_benchmark_scale(text, expected):
  assert inputs.resolve_canvas(text) == expected


def test_unknown_canvas_names_the_choices():
  with pytest.raises(inputs.BenchmarkError, match=r"'480x270'.*480x288 \(paper\)"):
    inputs.resolve_canvas('480x270')


def _authors_checkout(tmp_path):
  (tmp_path / 'model').mkdir()
  (tmp_path / 'model' / 'model.py').write_text('')
  return tmp_path


def test_bad_options_are_one_line_errors(tmp_path, capsys):
  assert cli.main(['--authors-repo', str(tmp_path)]) == 2
  assert 'no model/model.py under' in capsys.readouterr().err
  repo = str(_authors_checkout(tmp_path))
  assert cli.main(['--authors-repo', repo, '--cases', 'train,speed']) == 2
  assert "--cases: unknown ['speed']" in capsys.readouterr().err
  assert cli.main(['--authors-repo', repo, '--rounds', '0']) == 2
  assert '--rounds must be >= 1' in capsys.readouterr().err
  assert cli.main(['--authors-repo', repo, '--canvas', '100x100']) == 2
  assert "--canvas: '100x100'" in capsys.readouterr().err


def test_their_tracks_are_the_ones_our_cases_use(tmp_path):
  paths = inputs.write_inputs(tmp_path, 0.05, 3, 2)
  config = cases.make_config('trajectory', 0.05, 3, 'float32')
  ours = cases.train_batch(config, 3, with_scene=False)['centers']
  np.testing.assert_array_equal(np.load(paths['train']), ours)
  observed = np.load(paths['ttst'])
  assert observed.shape == (2, inputs.OBS_LEN, 2)
  boxes = cases.synthetic_boxes(2)[:, :inputs.OBS_LEN]
  np.testing.assert_allclose(observed, (boxes[..., :2] + boxes[..., 2:]) / 2 * 0.05, rtol=1e-6)


def _round(ours_train, theirs_train, ours_ttst, theirs_ttst):
  side = lambda train, ttst: {
      'train': {'samples_per_s': train, 'cpu_s': 8 / train, 'median_s': 8 / train,
                'heatmaps_s': 0.1, 'input_channels': 21},
      'ttst': {'s_per_trajectory': ttst, 'cpu_s_per_trajectory': 2 * ttst,
               'kmeans_s_per_trajectory': 0.5, 'kmeans_iterations': [47], 'rel_threshold': 1e-4}}
  ours, theirs = side(ours_train, ours_ttst), side(theirs_train, theirs_ttst)
  ours.update(jax='x', xla_flags='')
  theirs.update(torch='y', torch_threads=2, stand_ins=[])
  return {'ours': ours, 'theirs': theirs}


def test_the_ratio_is_the_median_of_per_round_ratios():
  rounds = [_round(2, 1, 1.0, 2.0), _round(4, 4, 1.0, 1.0), _round(9, 3, 2.0, 1.0)]
  summary = compare.summarize(rounds, ('train', 'ttst'))
  train = summary['train']
  assert train['speed_ratio']['per_round'] == [2, 1, 3]
  assert train['speed_ratio']['median'] == 2  # the ratio of the medians would be 4 / 3
  assert (train['ours']['median'], train['theirs']['median']) == (4, 3)
  assert train['cpu_ratio']['median'] == pytest.approx(2)
  ttst = summary['ttst']  # trajectories/s: the inverse of s/trajectory, > 1 = ours faster
  assert ttst['speed_ratio']['per_round'] == [2, 1, 0.5]
  assert ttst['speed_ratio']['median'] == 1
  assert ttst['unit'] == 'trajectories/s'


def test_markdown_reports_the_ratios_and_a_busy_machine():
  rounds = [_round(2, 1, 1.0, 3.0)]
  meta = {'canvas': [64, 96], 'batch': 2, 'infer_batch': 1, 'num_samples': 20, 'rounds': 1,
          'steps': 1, 'infer_iters': 1, 'nproc': 2, 'load_average_start': [2.0],
          'load_average_end': [2.0], 'busy_warning': machine.busy_machine(2.0, 2)}
  text = compare.markdown({'meta': meta, 'rounds': rounds,
                              'summary': compare.summarize(rounds, ('train', 'ttst'))})
  assert '96x64' in text and '**Warning: 2.00 of 2 cores busy' in text
  assert '| train step, batch 2 | samples/s | 2 | 1 | 2x |' in text
  assert '| TTST K=20, batch 1 | trajectories/s | 1 | 0.3333 | 3x |' in text
  assert machine.busy_machine(0.3, 2) is None


def test_busy_cores_reads_the_interval_not_the_load_average(tmp_path, monkeypatch):
  stat = tmp_path / 'stat'
  # user nice system idle iowait ...: 400 jiffies pass, 100 of them idle or iowait.
  stat.write_text('cpu  1000 0 500 8000 0 0 0 0 0 0\ncpu0 1 2 3 4\n')
  monkeypatch.setattr(machine.time, 'sleep', lambda _: stat.write_text(
      'cpu  1200 0 600 8080 20 0 0 0 0 0\ncpu0 1 2 3 4\n'))
  monkeypatch.setattr(machine.os, 'cpu_count', lambda: 2)
  assert machine.busy_cores(1.0, str(stat)) == pytest.approx(0.75 * 2)
  monkeypatch.setattr(machine.os, 'getloadavg', lambda: (3.5, 0, 0))
  assert machine.busy_cores(1.0, str(tmp_path / 'missing')) == 3.5


def test_stand_in_modules_import_and_refuse_to_run():
  name = 'vs_authors_test_missing.ops'
  try:
    theirs._stand_in(name, {'deform': theirs._unavailable('deform')})
    from vs_authors_test_missing import ops  # pylint: disable=import-outside-toplevel
    with pytest.raises(RuntimeError, match='deform is a stand-in'):
      ops.deform()
  finally:
    for key in [k for k in sys.modules if k.startswith('vs_authors_test_missing')]:
      del sys.modules[key]


@pytest.mark.parametrize('scale_name, flag', [('tiny', xla_defaults.YNNPACK_CONVOLUTIONS),
                                              ('paper', xla_defaults.EIGEN_CONVOLUTIONS)])
def test_our_worker_picks_the_convolutions_of_its_canvas(scale_name, flag, monkeypatch):
  # This test process imported goalnet_jax, which put a convolution flag in XLA_FLAGS: the
  # worker must get the user's XLA_FLAGS, not that one.
  monkeypatch.setattr(xla_defaults, 'USER_XLA_FLAGS', '')
  monkeypatch.setenv('XLA_FLAGS', xla_defaults.EIGEN_CONVOLUTIONS)
  result = compare.run_side('ours', {'scale_name': scale_name, 'cases': []}, sys.executable,
                               machine.worker_env())
  assert flag in result['xla_flags'].split()
  assert result['jax'] and 'train' not in result and 'ttst' not in result
