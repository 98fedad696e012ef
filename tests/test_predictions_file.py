"""Predictions files: any method's futures scored by evaluate --predictions, written by predict."""

from __future__ import annotations

import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goalnet_jax import evaluate, export, metrics, predict, sampling
from goalnet_jax.predictor import Predictor
from goalnet_jax.windows import annotation_split, random_subset

import helpers

pytestmark = pytest.mark.optimized_xla  # metrics over the 13,624 windows of JAAD test

K = 4  # as in test_predict and test_export: shapes compiled once per session


def numpy_constant_velocity(windows) -> np.ndarray:
  """(N, 1, 45, 4) constant-velocity futures (SPEC §8) in plain float32 numpy."""
  obs = windows.boxes[:, :15].astype(np.float32)
  velocity = (obs[:, -1] - obs[:, -5]) / np.float32(4)
  steps = np.arange(1, 46, dtype=np.float32)[None, :, None]
  return (obs[:, -1:] + steps * velocity[:, None])[:, None]


def write_file(path: pathlib.Path, windows, boxes: np.ndarray, **fields) -> pathlib.Path:
  arrays = {'boxes': boxes, 'video': windows.video_ids, 'ped': windows.ped_ids,
            'frame': windows.scene_frames, **fields}
  np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
  return path


def scores(prefix: pathlib.Path) -> dict:
  return json.loads(prefix.with_suffix('.json').read_text())['metrics']


def test_constant_velocity_file_scores_like_the_baseline(jaad_root, tmp_path):
  windows = annotation_split('jaad', str(jaad_root), 'test')  # parsed once for the CLIs too
  path = write_file(tmp_path / 'cv.npz', windows, numpy_constant_velocity(windows))
  common = ['--dataset', 'jaad', '--data-root', str(jaad_root), '--split', 'test',
            '--batch-size', '1024']
  assert evaluate.main(['--predictions', str(path), '--output', str(tmp_path / 'file')]
                       + common) == 0
  assert evaluate.main(['--baseline', 'cv', '--output', str(tmp_path / 'cv')] + common) == 0
  from_file, baseline = scores(tmp_path / 'file'), scores(tmp_path / 'cv')
  assert from_file['num_windows'] == baseline['num_windows'] == 13624
  assert 'kde_nll' not in from_file  # K = 1
  for key in metrics.TRAJECTORY_METRICS:
    np.testing.assert_allclose(from_file[key], baseline[key], rtol=1e-6, err_msg=key)


@pytest.fixture(scope='module')
def synthetic_windows():
  from data_prep import synthetic
  return synthetic.load_windows('test')


def take(windows, rows):
  """The windows (boxes and ids) at ``rows``."""
  return dataclasses.replace(windows, boxes=windows.boxes[rows],
                             video_ids=windows.video_ids[rows], ped_ids=windows.ped_ids[rows],
                             scene_frames=windows.scene_frames[rows])


def test_subset_and_kde_nll_from_enough_samples(synthetic_windows, tmp_path):
  picked = take(synthetic_windows, random_subset(len(synthetic_windows), 5, 0))
  path = write_file(tmp_path / 'subset.npz', picked, numpy_constant_velocity(picked))
  common = ['--dataset', 'synthetic', '--subset', '5', '--subset-seed', '0']
  assert evaluate.main(['--predictions', str(path), '--output', str(tmp_path / 'file')]
                       + common) == 0
  assert evaluate.main(['--baseline', 'cv', '--output', str(tmp_path / 'cv')] + common) == 0
  for key in metrics.TRAJECTORY_METRICS:
    np.testing.assert_allclose(scores(tmp_path / 'file')[key], scores(tmp_path / 'cv')[key],
                               rtol=1e-6, err_msg=key)
  # 2,000 noisy futures for each of the first two windows: the KDE-NLL (SPEC §7) is added.
  first = take(synthetic_windows, slice(0, 2))
  noise = np.random.default_rng(0).normal(0, 5, (2, 2000, 45, 4)).astype(np.float32)
  boxes = numpy_constant_velocity(first) + noise
  path = write_file(tmp_path / 'many.npz', first, boxes)
  assert evaluate.main(['--predictions', str(path), '--dataset', 'synthetic',
                        '--max-windows', '2']) == 0
  result = json.loads((tmp_path / 'many_eval_test.json').read_text())
  assert result['settings']['nll_samples'] == 2000 and result['metrics']['num_windows'] == 2
  gt = first.boxes[:, 15:]
  with jax.enable_x64(True):
    want = np.mean(metrics.kde_nll_per_sample(jnp.asarray(boxes, jnp.float64),
                                              jnp.asarray(gt, jnp.float64)))
  np.testing.assert_allclose(result['metrics']['kde_nll'], want, rtol=1e-6)
  direct = metrics.trajectory_metrics(jnp.asarray(boxes), jnp.asarray(gt, jnp.float32))
  for key in metrics.TRAJECTORY_METRICS:
    np.testing.assert_allclose(result['metrics'][key], float(direct[key]), rtol=1e-5,
                               err_msg=key)


def _swapped(windows):
  rows = np.arange(len(windows))
  rows[[3, 4]] = [4, 3]
  return take(windows, rows)


@pytest.mark.parametrize('edit, message', [
    (lambda w, b: (_swapped(w), b, {}),
     'window 3: expected video test_0000 ped test_0000_0 frame 35, got video test_0000 ped '
     'test_0000_0 frame 42'),
    (lambda w, b: (take(w, slice(0, -1)), b[:-1], {}), 'is missing'),
    (lambda w, b: (take(w, np.r_[np.arange(len(w)), 0]), b[np.r_[np.arange(len(b)), 0]], {}),
     'is extra'),
    (lambda w, b: (w, b[:, :, :44], {}), 'boxes: expected float (N, K, 45, 4)'),
    (lambda w, b: (w, b.astype(np.int32), {}), 'boxes: expected float'),
    (lambda w, b: (w, np.where(np.arange(len(b))[:, None, None, None] == 5, np.nan, b), {}),
     'boxes: non-finite values in window 5'),
    (lambda w, b: (w, np.where((np.arange(len(b)) == 2)[:, None, None, None]
                               & (np.arange(45) == 7)[None, None, :, None], 1e30, b), {}),
     'boxes: window 2, future 0, step 7: [1e+30, 1e+30, 1e+30, 1e+30] lies more than an image '
     'size outside the'),
    (lambda w, b: (w, b, {'ped': None}), 'ped: missing field'),
    (lambda w, b: (w, b, {'video': w.video_ids.astype(object)}), 'video: Object arrays'),
    (lambda w, b: (w, b, {'frame': w.scene_frames.astype(np.float64)}),
     'frame: expected a 1-D integer array'),
    (lambda w, b: (w, b, {'frame': w.scene_frames[:-1]}), 'frame: 166 entries, boxes has 167'),
])
def test_bad_files_name_the_file_and_field(synthetic_windows, tmp_path, capsys, edit, message):
  windows, boxes, fields = edit(synthetic_windows, numpy_constant_velocity(synthetic_windows))
  path = write_file(tmp_path / 'bad.npz', windows, boxes, **fields)
  assert evaluate.main(['--predictions', str(path), '--dataset', 'synthetic']) == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and err.startswith(f'error: {path}: '), err
  assert message in err, err


def test_not_an_npz(tmp_path, capsys):
  (tmp_path / 'preds.npz').write_text('boxes')
  assert evaluate.main(['--predictions', str(tmp_path / 'preds.npz'), '--dataset',
                        'synthetic']) == 2
  assert evaluate.main(['--predictions', str(tmp_path / 'none.npz'), '--dataset',
                        'synthetic']) == 2
  lines = capsys.readouterr().err.strip().splitlines()
  assert 'not a readable .npz' in lines[0] and 'no such file' in lines[1]


def test_predict_split_writes_what_evaluate_scores(synthetic_windows, tmp_path):
  workdir = helpers.make_workdir(tmp_path / 'workdir')
  exported_path = tmp_path / 'tiny.jaxexport'
  assert export.main(['--checkpoint', str(workdir), '--out', str(exported_path),
                      '--num-samples', str(K)]) == 0
  common = ['--split', 'test', '--dataset', 'synthetic', '--max-windows', '5', '--batch-size',
            '3', '--seed', '1']
  assert predict.main(['--checkpoint', str(workdir), '--output', str(tmp_path / 'ckpt.npz'),
                       '--num-samples', str(K), '--format', 'npz'] + common) == 0
  # The exported file knows its dataset (jaad): --dataset says synthetic.
  assert predict.main(['--exported', str(exported_path), '--output',
                       str(tmp_path / 'exported.npz')] + common) == 0
  with np.load(tmp_path / 'ckpt.npz') as ckpt, np.load(tmp_path / 'exported.npz') as exp:
    assert ckpt['boxes'].shape == (5, K, 45, 4)
    # Two compiled programs (helpers.assert_same_predictions).
    helpers.assert_same_predictions(exp, ckpt, keys=('boxes',))
    np.testing.assert_array_equal(ckpt['video'], synthetic_windows.video_ids[:5])
    np.testing.assert_array_equal(ckpt['frame'], synthetic_windows.scene_frames[:5])
    boxes = ckpt['boxes']
  # Window i has seed prediction_seeds(1, [i]), as the JSON path gives track i.
  want = Predictor(workdir, num_samples=K)(
      synthetic_windows.boxes[:3, :15], seeds=sampling.prediction_seeds(1, np.arange(3)))
  np.testing.assert_allclose(boxes[:3], want['boxes'], rtol=0, atol=1e-4)
  assert evaluate.main(['--predictions', str(tmp_path / 'ckpt.npz'), '--dataset', 'synthetic',
                        '--max-windows', '5', '--output', str(tmp_path / 'scored')]) == 0
  result = scores(tmp_path / 'scored')
  direct = metrics.trajectory_metrics(jnp.asarray(boxes),
                                      jnp.asarray(synthetic_windows.boxes[:5, 15:], jnp.float32))
  assert result['num_windows'] == 5
  for key in metrics.TRAJECTORY_METRICS:
    np.testing.assert_allclose(result[key], float(direct[key]), rtol=1e-5, err_msg=key)
  # One seed rule: evaluate --checkpoint at the same seed draws the same futures, so it prints
  # the file's figures to the digit.
  assert evaluate.main(['--checkpoint', str(workdir), '--num-samples', str(K), '--nll-samples',
                        '0', '--output', str(tmp_path / 'direct')] + common) == 0
  printed = lambda prefix: prefix.with_suffix('.md').read_text().splitlines()[2].split('|')[2:]
  assert printed(tmp_path / 'direct') == printed(tmp_path / 'scored')
  np.testing.assert_allclose([scores(tmp_path / 'direct')[k] for k in metrics.TRAJECTORY_METRICS],
                             [result[k] for k in metrics.TRAJECTORY_METRICS], rtol=1e-6)


def test_predict_split_subset_is_what_evaluate_subset_scores(synthetic_windows, tmp_path):
  workdir = helpers.make_workdir(tmp_path / 'workdir')
  subset = ['--split', 'test', '--dataset', 'synthetic', '--subset', '4', '--subset-seed', '2']
  assert predict.main(['--checkpoint', str(workdir), '--output', str(tmp_path / 'subset.npz'),
                       '--num-samples', str(K), '--batch-size', '3', '--seed', '1']
                      + subset) == 0
  # The file's ids are checked against the same draw (a different seed would fail).
  assert evaluate.main(['--predictions', str(tmp_path / 'subset.npz'), '--output',
                        str(tmp_path / 'scored')] + subset) == 0
  records = random_subset(len(synthetic_windows), 4, 2)
  assert scores(tmp_path / 'scored')['num_windows'] == 4
  with np.load(tmp_path / 'subset.npz') as got:
    np.testing.assert_array_equal(got['ped'], synthetic_windows.ped_ids[records])
    boxes = got['boxes']
  # Record r keeps its seed window_seeds(1, [r]), whichever windows are drawn with it. The
  # check predicts in the command's batches of 3, the second one padded (its compiled program).
  predictor = Predictor(workdir, num_samples=K)
  take = np.minimum(np.arange(6), 3)
  obs = synthetic_windows.boxes[records, :15][take]
  seeds = sampling.window_seeds(1, records)[take]
  want = np.concatenate([predictor(obs[i:i + 3], seeds=seeds[i:i + 3])['boxes']
                         for i in (0, 3)])[:4]
  np.testing.assert_allclose(boxes, want, rtol=1e-6, atol=0)
