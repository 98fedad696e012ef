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
from goalnet_jax import onednn_conv, xla_defaults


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


def test_variants_alternate_sides_and_name_their_settings():
  chosen = inputs.variants(('float32', 'bfloat16'), ('float32', 'autocast'), ('auto', 'xla'))
  assert [v.name for v in chosen] == ['ours', 'theirs', 'ours_bf16', 'theirs_autocast',
                                      'ours_xla', 'ours_bf16_xla']
  assert [(v.dtype, v.convs) for v in chosen if v.side == 'ours'] == [
      ('float32', 'auto'), ('bfloat16', 'auto'), ('float32', 'xla'), ('bfloat16', 'xla')]
  assert [v.label for v in chosen[:4]] == ['ours float32, convs auto', 'theirs float32',
                                           'ours bfloat16, convs auto', 'theirs autocast bf16']
  assert [v.name for v in inputs.variants(('bfloat16',), (), ('xla',))] == ['ours_bf16']
  # Every float32 of ours over their float32; every bf16 over their autocast and their float32.
  assert inputs.ratio_pairs([v.name for v in chosen]) == [
      ('ours', 'theirs'), ('ours_bf16', 'theirs_autocast'), ('ours_bf16', 'theirs'),
      ('ours_xla', 'theirs'), ('ours_bf16_xla', 'theirs_autocast'), ('ours_bf16_xla', 'theirs')]
  assert inputs.ratio_pairs(['ours_bf16', 'theirs']) == [('ours_bf16', 'theirs')]


def test_variant_options(tmp_path, capsys):
  repo = str(_authors_checkout(tmp_path))
  args = cli.parse_args(['--authors-repo', repo])
  assert (args.ours, args.theirs, args.convs) == (('float32', 'bfloat16'),
                                                  ('float32', 'autocast'), ('auto',))
  args = cli.parse_args(['--authors-repo', repo, '--ours', 'bfloat16', '--theirs', '',
                         '--convs', 'xla,auto'])
  assert (args.ours, args.theirs, args.convs) == (('bfloat16',), (), ('xla', 'auto'))
  for option, value, message in [('--ours', 'float16', "--ours: unknown or repeated ['float16']"),
                                 ('--theirs', 'bf16', "--theirs: unknown or repeated ['bf16']"),
                                 ('--convs', 'xla,xla', "--convs: unknown or repeated ['xla', "),
                                 ('--convs', '', '--convs: expected some of')]:
    assert cli.main(['--authors-repo', repo, option, value]) == 2
    assert message in capsys.readouterr().err
  assert cli.main(['--authors-repo', repo, '--ours', '', '--theirs', '']) == 2
  assert 'nothing to time' in capsys.readouterr().err


def _variant_rounds():
  """Two rounds of all four default variants: ours 2x / 4x their float32 in train, bf16 1.5x
  their autocast."""
  rounds = []
  for ours, ours_bf16, theirs, autocast in [(2, 6, 1, 4), (8, 12, 4, 8)]:
    entry = _round(ours, theirs, 1.0, 2.0)
    bf16 = _round(ours_bf16, autocast, 0.5, 1.0)
    entry['ours'].update(dtype='float32', convs='auto', onednn=True, onednn_version='3.9.1')
    entry['ours_bf16'] = dict(bf16['ours'], dtype='bfloat16', convs='auto', onednn=False)
    entry['theirs_autocast'] = dict(bf16['theirs'], autocast=True, onednn_version='3.12.0')
    entry['order'] = ['ours', 'theirs', 'ours_bf16', 'theirs_autocast']
    rounds.append(entry)
  return rounds


def test_every_ratio_is_a_median_of_per_round_ratios():
  summary = compare.summarize(_variant_rounds(), ('train', 'ttst'))
  train = summary['train']
  assert list(train['variants']) == ['ours', 'theirs', 'ours_bf16', 'theirs_autocast']
  assert train['variants']['ours_bf16']['per_round'] == [6, 12]
  assert list(train['ratios']) == ['ours/theirs', 'ours_bf16/theirs_autocast',
                                   'ours_bf16/theirs']
  assert train['ratios']['ours/theirs']['speed_ratio']['per_round'] == [2, 2]
  assert train['ratios']['ours_bf16/theirs_autocast']['speed_ratio']['per_round'] == [1.5, 1.5]
  assert train['ratios']['ours_bf16/theirs']['speed_ratio']['per_round'] == [6, 3]
  assert train['ratios']['ours_bf16/theirs']['speed_ratio']['median'] == 4.5
  # The fields of the float32 pair stay where they were.
  assert train['speed_ratio'] == train['ratios']['ours/theirs']['speed_ratio']
  assert train['ours'] == train['variants']['ours']
  ttst = summary['ttst']  # ours bf16 0.5 s, their autocast 1 s, their float32 2 s a trajectory
  assert ttst['ratios']['ours_bf16/theirs']['speed_ratio']['median'] == 4
  assert ttst['ratios']['ours_bf16/theirs_autocast']['cpu_ratio']['median'] == 2
  # Without their float32 there is no top-level pair, only the ratios there are.
  alone = [{k: v for k, v in r.items() if k not in ('ours', 'theirs')} for r in _variant_rounds()]
  summary = compare.summarize(alone, ('train',))['train']
  assert list(summary['ratios']) == ['ours_bf16/theirs_autocast']
  assert 'speed_ratio' not in summary and 'ours' not in summary


def test_markdown_has_every_variant_the_cpu_and_where_convolutions_ran(tmp_path):
  cpuinfo = tmp_path / 'cpuinfo'
  cpuinfo.write_text('processor\t: 0\ncpu family\t: 26\nmodel\t\t: 2\nmodel name\t: Test CPU 9000\n'
                     'flags\t\t: fpu avx2 avx512f avx512_bf16\n\nprocessor\t: 1\n'
                     'cpu family\t: 25\nmodel\t\t: 1\nmodel name\t: Test CPU 9000\n')
  cpu = machine.cpu(str(cpuinfo))
  assert cpu['name'] == 'Test CPU 9000'
  assert (cpu['family'], cpu['model']) == (26, 2)  # the first processor's, as for the name
  assert cpu['flags'] == ['avx512_bf16', 'avx512f', 'avx2']
  assert cpu['missing_flags'] == ['amx_bf16']
  missing = machine.cpu(str(tmp_path / 'missing'))
  assert missing['flags'] == [] and missing['family'] is None and missing['model'] is None
  chosen = inputs.variants(('float32', 'bfloat16'), ('float32', 'autocast'), ('auto',))
  rounds = _variant_rounds()
  meta = {'canvas': [96, 128], 'batch': 8, 'infer_batch': 1, 'num_samples': 20, 'rounds': 2,
          'steps': 1, 'infer_iters': 1, 'nproc': 2, 'load_average_start': [0.1],
          'load_average_end': [0.2], 'busy_warning': None, 'cpu': cpu,
          'variants': [dict(v._asdict(), label=v.label) for v in chosen], 'jax': 'x',
          'torch': 'y', 'onednn': '3.9.1', 'torch_onednn': '3.12.0',
          'onednn_active': {'ours': True, 'ours_bf16': False}}
  text = compare.markdown({'meta': meta, 'rounds': rounds,
                           'summary': compare.summarize(rounds, ('train', 'ttst'))})
  assert ('CPU: Test CPU 9000 (family 26, model 2), 2 cores; has avx512_bf16 avx512f avx2, '
          'lacks amx_bf16. jax x, oneDNN 3.9.1 (ours: ours on oneDNN, ours_bf16 on XLA); '
          'torch y (oneDNN 3.12.0).') in text
  assert ('| train step, batch 8 | samples/s | 5 | 2.5 | 2x | 2-2 | 2x | ours float32, convs '
          'auto / theirs float32 |') in text
  assert ('| train step, batch 8 | samples/s | 9 | 2.5 | 4.5x | 3-6 | 4.5x | ours bfloat16, '
          'convs auto / theirs float32 |') in text
  assert '| ours float32, convs auto | 5 | 2-8 | oneDNN 3.9.1 |' in text
  assert ('| ours bfloat16, convs auto | 9 | 6-12 | XLA (GOALNET_CONV=auto: oneDNN did not '
          'load) |') in text
  assert '| theirs autocast bf16 | 6 | 4-8 | torch (oneDNN 3.12.0) |' in text
  assert text.count('TTST: k-means') == 2  # theirs float32 and theirs autocast


def test_goalnet_det_trains_only_and_needs_their_model_det(tmp_path, capsys):
  repo = str(_authors_checkout(tmp_path))
  assert cli.main(['--authors-repo', repo, '--module', 'det']) == 2
  assert 'no model_det/model.py under' in capsys.readouterr().err
  (tmp_path / 'model_det').mkdir()
  (tmp_path / 'model_det' / 'model.py').write_text('')
  assert cli.main(['--authors-repo', repo, '--module', 'det', '--cases', 'train,ttst']) == 2
  assert ("--cases: unknown ['ttst'], expected some of ['train'] (GoalNet-Det predicts one "
          'future: no TTST)') in capsys.readouterr().err
  assert cli.parse_args(['--authors-repo', repo, '--module', 'det']).cases == ('train',)
  assert cli.parse_args(['--authors-repo', repo]).cases == ('train', 'ttst')


def test_the_module_reaches_both_workers_and_the_report(tmp_path, monkeypatch):
  seen = []

  def fake_side(side, spec, python, env):
    seen.append((side, spec['module'], spec['cases']))
    result = dict(_round(4.0, 2.0, 1.0, 1.0)[side], process_wall_s=1.0)
    result.pop('ttst')
    if side == 'ours':
      result.update(flax='z', dtype=spec['dtype'], convs='auto', onednn=True,
                    onednn_version='3.2.0')
    return result

  monkeypatch.setattr(compare, 'run_side', fake_side)
  monkeypatch.setattr(machine, 'busy_cores', lambda: 0.0)
  (tmp_path / 'model_det').mkdir()
  (tmp_path / 'model_det' / 'model.py').write_text('')
  argv = ['--authors-repo', str(tmp_path), '--module', 'det', '--canvas', '96x64', '--rounds',
          '1', '--ours', 'float32', '--theirs', 'float32']
  result = compare.compare(cli.parse_args(argv), {}, argv)
  assert seen == [('ours', 'det', ['train']), ('theirs', 'det', ['train'])]
  assert result['meta']['module'] == 'det'
  assert compare.markdown(result).startswith(
      "# Ours vs the authors' PyTorch code, GoalNet-Det, 96x64")


def test_our_worker_trains_the_module_it_is_given(monkeypatch):
  from benchmarks import run
  from benchmarks.vs_authors import ours
  trained = []

  def fake_train_case(module, scale_name, batch, *, dtype, iters):
    trained.append((module, scale_name, batch, dtype, iters))
    return {'times_s': [1.0], 'median_s': 1.0, 'cpu_s': 1.0, 'compile_s': 1.0,
            'samples_per_s': batch / 1.0, 'gflops': 1.0, 'page_faults': 0}

  selected = []
  monkeypatch.setattr(run, 'select_cpu_convs',
                      lambda library, scales, training: selected.append(training))
  monkeypatch.setattr(cases, 'train_case', fake_train_case)
  spec = {'scale_name': 'tiny', 'cases': ['train'], 'batch': 2, 'steps': 3}
  ours.ours_worker(dict(spec, module='det'))
  ours.ours_worker(spec)  # a spec from before --module: the trajectory module
  assert trained == [('det', 'tiny', 2, 'float32', 3), ('trajectory', 'tiny', 2, 'float32', 3)]
  assert selected == [True, True]  # a training worker: goalnet_jax.train's XLA fusions


def test_the_run_alternates_every_variant_and_gives_each_its_settings(tmp_path, monkeypatch):
  calls = []

  def fake_side(side, spec, python, env):
    calls.append((side, spec.get('dtype'), spec.get('autocast'), env.get('GOALNET_CONV'),
                  python, tuple(spec['cases'])))
    rate = {'ours': 4.0, 'theirs': 2.0}[side] * (2 if spec.get('dtype') == 'bfloat16'
                                                 or spec.get('autocast') else 1)
    result = dict(_round(rate, rate, 1.0, 1.0)[side], process_wall_s=1.0)
    if side == 'ours':
      result.update(flax='z', dtype=spec['dtype'], convs=env['GOALNET_CONV'],
                    onednn=env['GOALNET_CONV'] != 'xla', onednn_version='3.9.1')
    else:
      result.update(autocast=spec['autocast'], onednn_version='3.12.0')
    return result

  monkeypatch.setattr(compare, 'run_side', fake_side)
  monkeypatch.setattr(machine, 'busy_cores', lambda: 0.0)
  argv = ['--authors-repo', str(_authors_checkout(tmp_path)), '--authors-python', 'torch-py',
          '--canvas', '96x64', '--batch', '2', '--rounds', '2', '--convs', 'auto,xla',
          '--theirs', 'autocast,float32']
  result = compare.compare(cli.parse_args(argv), {'GOALNET_CONV': 'onednn'}, argv)
  first = [('ours', 'float32', None, 'auto', sys.executable),
           ('theirs', None, True, None, 'torch-py'),
           ('ours', 'bfloat16', None, 'auto', sys.executable),
           ('theirs', None, False, None, 'torch-py'),
           ('ours', 'float32', None, 'xla', sys.executable),
           ('ours', 'bfloat16', None, 'xla', sys.executable)]
  # Ours: a worker per case (a training worker runs with other XLA fusions); theirs: one.
  per_case = lambda variants: [v + (cases,) for v in variants for cases in (
      [('train',), ('ttst',)] if v[0] == 'ours' else [('train', 'ttst')])]
  assert ([c[:3] + (c[3] if c[0] == 'ours' else None,) + c[4:] for c in calls]
          == per_case(first) + per_case(first[::-1]))
  assert all(c[3] == 'onednn' for c in calls if c[0] == 'theirs')  # theirs: the env as it was
  names = ['ours', 'theirs_autocast', 'ours_bf16', 'theirs', 'ours_xla', 'ours_bf16_xla']
  assert result['rounds'][0]['order'] == names and result['rounds'][1]['order'] == names[::-1]
  meta = result['meta']
  assert [v['name'] for v in meta['variants']] == names
  assert meta['onednn_active'] == {'ours': True, 'ours_bf16': True, 'ours_xla': False,
                                   'ours_bf16_xla': False}
  assert (meta['onednn'], meta['torch_onednn'], meta['jax'], meta['torch']) == (
      '3.9.1', '3.12.0', 'x', 'y')
  assert set(meta['cpu']) == {'name', 'family', 'model', 'flags', 'missing_flags', 'cores'}
  ratios = result['summary']['train']['ratios']
  assert {k: v['speed_ratio']['median'] for k, v in ratios.items()} == {
      'ours/theirs': 2, 'ours_bf16/theirs_autocast': 2, 'ours_bf16/theirs': 4,
      'ours_xla/theirs': 2, 'ours_bf16_xla/theirs_autocast': 2, 'ours_bf16_xla/theirs': 4}
  assert result['summary']['train']['speed_ratio']['median'] == 2


@pytest.mark.parametrize('convs', ['xla', 'onednn'])
def test_our_worker_takes_its_dtype_and_reports_where_convolutions_go(convs, monkeypatch):
  monkeypatch.setattr(xla_defaults, 'USER_XLA_FLAGS', '')
  env = dict(machine.worker_env(), GOALNET_CONV=convs)
  result = compare.run_side('ours', {'scale_name': 'tiny', 'cases': [], 'dtype': 'bfloat16'},
                            sys.executable, env)
  assert (result['dtype'], result['convs']) == ('bfloat16', convs)
  if convs == 'xla':
    assert result['onednn'] is False and result['onednn_version'] is None
  else:  # oneDNN where it loads here and has bf16 kernels; its version whenever it loads
    assert result['onednn'] == (onednn_conv.active() and onednn_conv.dtype_supported(True))
    assert bool(result['onednn_version']) == onednn_conv.active()
