"""A GoalNet-Det checkpoint wherever a checkpoint goes: its one future (the soft-argmax of each
of its 45 maps, probability 1) from ``Predictor``, the CLIs, an exported file and the stream,
and one error line for K futures it cannot give."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

from goalnet_jax import evaluate, export, exported, geometry, heatmaps, inference, metrics
from goalnet_jax import predict, sampling, stream, visualize
from goalnet_jax.predictor import Predictor

import helpers
from test_predict import walking_tracks


@pytest.fixture(scope='module')
def det_workdir(tmp_path_factory):
  return helpers.make_workdir(tmp_path_factory.mktemp('det'), kind='det')


@pytest.fixture(scope='module')
def det(det_workdir) -> Predictor:
  return Predictor(det_workdir)


def _one_unet_pass(model: Predictor, obs: np.ndarray) -> np.ndarray:
  """(N, 45, 2) original-pixel centres: the model's maps of the observed tracks, soft-argmaxed,
  computed here from the module itself (no inference code)."""
  scale = model.scale
  maps = heatmaps.distance_maps(jnp.asarray(metrics.box_centers(obs)) * scale,
                                *helpers.TINY_CANVAS, geometry.template_side(scale))
  logits = model.model.apply(model.variables, maps)
  return np.asarray(heatmaps.soft_argmax(logits)) / scale


def test_the_one_future_is_the_soft_argmax_of_each_map(det):
  obs = walking_tracks(3)
  out = det(obs, seeds=np.arange(3))
  assert det.num_samples == 1 and det.is_det and det.name == 'GoalNet-Det'
  assert out['centers'].shape == (3, 1, 45, 2) and out['boxes'].shape == (3, 1, 45, 4)
  np.testing.assert_array_equal(out['probabilities'], np.ones((3, 1), np.float32))
  np.testing.assert_allclose(out['centers'][:, 0], _one_unet_pass(det, obs), rtol=0, atol=1e-3)
  np.testing.assert_array_equal(out['goals'][:, 0], out['centers'][:, 0, -1])
  np.testing.assert_allclose((out['boxes'][..., :2] + out['boxes'][..., 2:]) / 2, out['centers'],
                             rtol=0, atol=1e-3)
  # Nothing is drawn: other seeds, and the track alone instead of in a batch, give the same.
  again = det(obs, seeds=np.arange(3) + 100)
  np.testing.assert_array_equal(again['centers'], out['centers'])
  np.testing.assert_allclose(det(obs[1:2], seeds=[7])['centers'][0], out['centers'][1],
                             rtol=0, atol=1e-3)
  heatmap = det.goal_heatmap(obs)
  assert heatmap.shape == (3, *helpers.TINY_CANVAS)


@pytest.mark.parametrize('num_samples', [0, 2, 20])
def test_k_futures_of_goalnet_det_is_one_error(det_workdir, det, num_samples):
  with pytest.raises(inference.ModelKindError, match='GoalNet-Det|must be >= 1') as error:
    Predictor(det_workdir, num_samples=num_samples)
  assert '\n' not in str(error.value)
  if num_samples > 1:
    with pytest.raises(inference.ModelKindError, match='predicts one future'):
      det(walking_tracks(1), seeds=[0], num_samples=num_samples)


def _tracks_file(path, n=3):
  path.write_text(json.dumps({'image_size': list(helpers.TINY_IMAGE_SIZE),
                              'tracks': [{'id': i, 'boxes': b.tolist()}
                                         for i, b in enumerate(walking_tracks(n))]}))
  return path


@pytest.mark.parametrize('cli', ['predict', 'evaluate', 'export', 'visualize', 'stream'])
def test_every_cli_refuses_k_futures_of_a_det_checkpoint_in_one_line(det_workdir, tmp_path,
                                                                     capsys, cli):
  out = str(tmp_path / 'out')
  mot = tmp_path / 'tracks.txt'
  mot.write_text('1,1,10,20,30,60,1,-1,-1,-1\n')
  argv = {'predict': ['--checkpoint', str(det_workdir), '--input',
                      str(_tracks_file(tmp_path / 'tracks.json')), '--output', out],
          'evaluate': ['--checkpoint', str(det_workdir), '--dataset', 'synthetic', '--output', out],
          'export': ['--checkpoint', str(det_workdir), '--output', out],
          'visualize': ['--checkpoint', str(det_workdir), '--dataset', 'synthetic', '--out-dir',
                        out],
          'stream': ['--checkpoint', str(det_workdir), '--tracks', str(mot)]}[cli]
  main = {'predict': predict.main, 'evaluate': evaluate.main, 'export': export.main,
          'visualize': visualize.main, 'stream': stream.main}[cli]
  assert main(argv + ['--num-samples', '20']) == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1, err
  assert err.startswith('error: ') and 'GoalNet-Det' in err and 'one future' in err


@pytest.mark.parametrize('flag', [['--readout', 'mode'], ['--no-ttst']])
def test_evaluate_refuses_goal_map_flags_on_a_det_checkpoint(det_workdir, tmp_path, capsys,
                                                             flag):
  assert evaluate.main(['--checkpoint', str(det_workdir), '--dataset', 'synthetic', '--output',
                        str(tmp_path / 'out'), *flag]) == 2
  err = capsys.readouterr().err.strip()
  assert err.startswith(f'error: {flag[0]}') and 'GoalNet-Det' in err and '\n' not in err


def test_predict_refuses_no_ttst_on_a_det_checkpoint(det_workdir, tmp_path, capsys):
  assert predict.main(['--checkpoint', str(det_workdir), '--input',
                       str(_tracks_file(tmp_path / 'tracks.json')), '--output',
                       str(tmp_path / 'out.json'), '--no-ttst']) == 2
  err = capsys.readouterr().err.strip()
  assert err.startswith('error: --no-ttst') and 'GoalNet-Det' in err and '\n' not in err


def test_predict_and_evaluate_a_det_checkpoint(det_workdir, det, tmp_path):
  preds = tmp_path / 'preds.json'
  assert predict.main(['--checkpoint', str(det_workdir), '--input',
                       str(_tracks_file(tmp_path / 'tracks.json')), '--output', str(preds)]) == 0
  written = json.loads(preds.read_text())
  assert written['num_samples'] == 1
  want = det(walking_tracks(3), seeds=sampling.prediction_seeds(0, np.arange(3)))
  for i, prediction in enumerate(written['predictions']):
    assert prediction['probabilities'] == [1.0]
    np.testing.assert_allclose(prediction['boxes'], want['boxes'][i], rtol=0, atol=1e-3)
  # evaluate scores the one future (no top-1 row: there is one; no KDE-NLL: nothing to fit),
  # as the file of predict --split holds it.
  common = ['--split', 'test', '--dataset', 'synthetic', '--max-windows', '5']
  assert predict.main(['--checkpoint', str(det_workdir), '--output', str(tmp_path / 'd.npz')]
                      + common) == 0
  assert evaluate.main(['--checkpoint', str(det_workdir), '--output', str(tmp_path / 'direct')]
                       + common) == 0
  assert evaluate.main(['--predictions', str(tmp_path / 'd.npz'), '--output',
                        str(tmp_path / 'file')] + common) == 0
  direct = json.loads((tmp_path / 'direct.json').read_text())
  assert direct['method'] == 'GoalNet-Det (none, one future)'
  assert direct['settings']['num_samples'] == 1 and direct['settings']['nll_samples'] == 0
  assert not any(key.startswith('top1_') for key in direct['metrics'])
  scored = json.loads((tmp_path / 'file.json').read_text())['metrics']
  for key in metrics.TRAJECTORY_METRICS:
    np.testing.assert_allclose(direct['metrics'][key], scored[key], rtol=1e-6, err_msg=key)
  md = (tmp_path / 'direct.md').read_text().splitlines()
  assert len(md) == 3 and md[2].startswith('| GoalNet-Det')


def test_an_exported_det_checkpoint_predicts_what_the_checkpoint_does(det_workdir, det,
                                                                      tmp_path):
  path = tmp_path / 'det.jaxexport'
  assert export.main(['--checkpoint', str(det_workdir), '--output', str(path)]) == 0
  loaded = exported.load(path)
  assert loaded.is_det and loaded.num_samples == 1 and loaded.metadata['model'] == 'det'
  obs = walking_tracks(4)
  seeds = np.arange(4, dtype=np.uint32)
  helpers.assert_same_predictions(loaded(obs, seeds), det(obs, seeds=seeds))


def test_the_stream_predicts_one_unet_pass_per_track(det_workdir, det):
  plain = stream.StreamingPredictor(det, batch_sizes=(1, 4))
  asked = stream.StreamingPredictor(det_workdir, deterministic=True, batch_sizes=(1, 4))
  assert plain.num_samples == asked.num_samples == 1
  track = {0: (300.0, 400.0, 360.0, 550.0)}
  for frame in range(15):
    boxes = {0: tuple(v + 3 * frame * (i % 2 == 0) for i, v in enumerate(track[0]))}
    futures, again = plain.update(frame, boxes), asked.update(frame, boxes)
  assert set(futures) == {0}
  future = futures[0]
  assert future.boxes.shape == (1, 45, 4) and future.probabilities.tolist() == [1.0]
  np.testing.assert_array_equal(again[0].boxes, future.boxes)
  # The stream's 15 boxes at 30 fps are the track's: Predictor gives the same future.
  want = det(plain.observed(0)[None].astype(np.float32), seeds=[0])
  np.testing.assert_allclose(future.boxes, want['boxes'][0], rtol=0, atol=1e-3)
  with pytest.raises(stream.StreamError, match='GoalNet-Det'):
    stream.StreamingPredictor(det, num_samples=20)


def test_visualize_draws_the_one_future(det_workdir, tmp_path):
  assert visualize.main(['--checkpoint', str(det_workdir), '--dataset', 'synthetic',
                         '--windows', '0', '--out-dir', str(tmp_path), '--goal-heatmap']) == 0
  assert len(list(tmp_path.glob('*.png'))) == 1
