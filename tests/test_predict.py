"""Predictor: shapes and units of predict_fn, a checkpoint round trip, the CLI and its errors."""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goalnet_jax import heatmaps, inference, predict, readouts, sampling
from goalnet_jax.predictor import Predictor, scene_canvas

import helpers

IMAGE_SIZE = helpers.TINY_IMAGE_SIZE
SCALE = helpers.TINY_SCALE
CANVAS = helpers.TINY_CANVAS


def walking_tracks(n: int) -> np.ndarray:
  """(n, 15, 4) boxes of pedestrians walking right at different places and speeds."""
  t = np.arange(15, dtype=np.float32)[None, :, None]
  start = np.stack([np.linspace(300, 1500, n), np.linspace(400, 700, n)], axis=-1)[:, None]
  speed = np.linspace(1, 6, n)[:, None, None]
  x1y1 = start + t * speed * np.array([1.0, 0.1])
  return np.concatenate([x1y1, x1y1 + [60.0, 150.0]], axis=-1).astype(np.float32)


@pytest.fixture(scope='session')
def workdir(tmp_path_factory) -> pathlib.Path:
  return helpers.make_workdir(tmp_path_factory.mktemp('workdir'))


@pytest.fixture(scope='session')
def predictor(workdir) -> Predictor:
  return Predictor(workdir, num_samples=4)


def test_predictor_shapes_units_and_determinism(predictor):
  obs = walking_tracks(3)
  key = jax.random.key(0)
  out = predictor(obs, rng=key)
  assert out['goals'].shape == (3, 4, 2)
  assert out['centers'].shape == (3, 4, 45, 2)
  assert out['boxes'].shape == (3, 4, 45, 4)
  assert all(np.isfinite(v).all() for v in out.values())
  # Original pixels: inside the (padded) canvas divided by s.
  limit = np.array(CANVAS[::-1]) / SCALE
  assert (out['centers'] >= 0).all() and (out['centers'] <= limit).all()
  np.testing.assert_allclose((out['boxes'][..., :2] + out['boxes'][..., 2:]) / 2,
                             out['centers'], atol=1e-3)
  again = predictor(obs, rng=key)
  np.testing.assert_array_equal(out['boxes'], again['boxes'])


def test_chunked_decode_and_box_fallback(predictor):
  obs = walking_tracks(3)
  key = jax.random.key(0)
  whole = predictor(obs, rng=key)  # same shapes as above: no new compilation
  chunked = inference.predict_fn(predictor.model, predictor.variables, None, jnp.asarray(obs),
                               None, jax.random.split(key, 3), num_samples=4, ttst=True,
                               rel_threshold=predictor.rel_threshold, scale=SCALE,
                               canvas=CANVAS, decode_chunk=2)
  # The goals are drawn before any decoding, so chunking cannot move them; the two programs may
  # still round them differently (helpers.GOAL_ATOL), and a goal's move carries into its centres.
  helpers.assert_same_predictions(chunked, whole, keys=('goals', 'centers'))
  # Without a bbox module every box keeps the last observed size.
  size = np.asarray(chunked['boxes'][..., 2:] - chunked['boxes'][..., :2])
  last = obs[:, -1, 2:] - obs[:, -1, :2]
  np.testing.assert_allclose(size, np.broadcast_to(last[:, None, None], size.shape), atol=1e-3)


def _step45_logits(predictor: Predictor, obs: np.ndarray) -> jnp.ndarray:
  return inference.goal_logits_fn(predictor.model, predictor.variables, jnp.asarray(obs), None,
                                scale=SCALE, canvas=CANVAS)[..., -1]


def test_futures_are_the_sampled_ones_most_probable_first(predictor):
  obs = walking_tracks(3)
  key = jax.random.key(0)
  out = predictor(obs, rng=key)  # the shapes of the first test
  # The goals of SPEC §6 in sampling order, and their probabilities, recomputed here.
  logits = _step45_logits(predictor, obs)
  goals = sampling.goals(jax.random.split(key, 3), logits, 4, ttst=True,
                         rel_threshold=predictor.rel_threshold)
  probabilities = np.asarray(sampling.goal_probabilities(logits, goals, ttst=True,
                                                         rel_threshold=predictor.rel_threshold))
  order = np.argsort(-probabilities, axis=1, kind='stable')
  want_goals = np.take_along_axis(np.asarray(goals), order[..., None], axis=1) / SCALE
  helpers.assert_same_predictions(
      out, {'probabilities': np.take_along_axis(probabilities, order, axis=1),
            'goals': want_goals})
  assert (np.diff(out['probabilities'], axis=1) <= 0).all()


def test_one_future_readouts(workdir, predictor):
  obs = walking_tracks(3)
  keys = jax.random.split(jax.random.key(0), 3)
  logits = _step45_logits(predictor, obs)

  def one(readout: str, rng=keys, **kwargs) -> dict[str, np.ndarray]:
    out = Predictor(workdir, num_samples=1, readout=readout, **kwargs)(obs, rng=rng)
    assert out['boxes'].shape == (3, 1, 45, 4) and (out['probabilities'] == 1).all()
    return out

  for readout, kwargs in (('soft_argmax', {}), ('mode', {}), ('tempered', {'temperature': 0.3}),
                          ('map_mean', {})):
    out = one(readout, **kwargs)
    want = readouts.map_goal(logits, readout, temperature=kwargs.get('temperature', 1.0),
                             rel_threshold=predictor.rel_threshold)
    np.testing.assert_allclose(out['goals'][:, 0], np.asarray(want) / SCALE, rtol=1e-5,
                               err_msg=readout)
  # No sampling: the key does not matter.
  np.testing.assert_array_equal(one('mode')['boxes'], one('mode', jax.random.split(
      jax.random.key(9), 3))['boxes'])
  soft = one('soft_argmax')
  np.testing.assert_allclose(soft['goals'][:, 0],
                             np.asarray(heatmaps.soft_argmax(logits[..., None])[:, 0]) / SCALE,
                             rtol=1e-6)
  # Over the K = 20 futures of the same keys.
  futures = predictor(obs, rng=keys, num_samples=readouts.NUM_FUTURES)
  p = futures['probabilities'][:, :, None, None]
  top1 = one('top1')
  # Another compiled program than the K futures': the rule for TTST outputs (helpers).
  helpers.assert_same_predictions(top1, {name: futures[name][:, :1]
                                         for name in ('goals', 'centers', 'boxes')})
  mean = one('mean')
  helpers.assert_same_predictions(mean, {name: (futures[name] * p).sum(1, keepdims=True)
                                         for name in ('centers', 'boxes')})
  helpers.assert_same_predictions(
      one('mean_goal'), {'goals': (futures['goals'] * p[..., 0]).sum(1, keepdims=True)})
  with pytest.raises(ValueError, match='readout'):
    Predictor(workdir, num_samples=1, readout='median')


def _track_json(boxes: np.ndarray, **extra) -> dict:
  return {'image_size': list(IMAGE_SIZE),
          'tracks': [{'id': f'p{i}', 'boxes': b.tolist(), **extra} for i, b in enumerate(boxes)]}


def test_cli_writes_predictions(workdir, tmp_path):
  tracks = tmp_path / 'tracks.json'
  # 5 tracks in batches of 3 (the last one padded): the shapes compiled above.
  tracks.write_text(json.dumps(_track_json(walking_tracks(5))))
  out = tmp_path / 'preds.json'
  args = ['--checkpoint', str(workdir), '--input', str(tracks), '--output', str(out),
          '--num-samples', '4', '--batch-size', '3']
  assert predict.main(args) == 0
  result = json.loads(out.read_text())
  assert [p['id'] for p in result['predictions']] == ['p0', 'p1', 'p2', 'p3', 'p4']
  first = result['predictions'][0]
  assert np.asarray(first['boxes']).shape == (4, 45, 4)
  assert np.asarray(first['goals']).shape == (4, 2)
  assert result['ttst'] is True and result['num_samples'] == 4
  probabilities = np.asarray(first['probabilities'])
  assert probabilities.shape == (4,) and (np.diff(probabilities) <= 0).all()
  np.testing.assert_allclose(probabilities.sum(), 1.0, rtol=1e-6)
  # One future: the default readout's, of probability 1.
  one = tmp_path / 'one.json'
  assert predict.main(args[:5] + [str(one), '--num-samples', '1', '--batch-size', '3']) == 0
  single = json.loads(one.read_text())
  assert single['num_samples'] == 1
  assert np.asarray(single['predictions'][0]['boxes']).shape == (1, 45, 4)
  assert single['predictions'][0]['probabilities'] == [1.0]
  # Decoding the goals two at a time bounds memory and gives the same futures.
  chunked = tmp_path / 'chunked.json'
  assert predict.main(args[:5] + [str(chunked)] + args[6:] + ['--decode-chunk', '2']) == 0
  for want, got in zip(result['predictions'], json.loads(chunked.read_text())['predictions']):
    np.testing.assert_allclose(got['boxes'], want['boxes'], rtol=1e-5, atol=1e-3)


def _bad(data_edit):
  data = _track_json(walking_tracks(4))
  data_edit(data)
  return data


@pytest.mark.parametrize('edit, field', [
    (lambda d: d['tracks'][3]['boxes'].pop(), 'tracks[3].boxes: expected 15 boxes, got 14'),
    (lambda d: d['tracks'][3]['boxes'][7].__setitem__(2, float('nan')), 'tracks[3].boxes[7][2]'),
    (lambda d: d['tracks'][1]['boxes'][7].__setitem__(1, 'a'), 'tracks[1].boxes[7][1]'),
    (lambda d: d['tracks'][2]['boxes'].__setitem__(0, [10, 10, 5, 20]),
     'tracks[2].boxes[0]: inverted'),
    (lambda d: d['tracks'][0]['boxes'].__setitem__(4, [1, 2, 3]), 'tracks[0].boxes[4]'),
    (lambda d: d['tracks'][2].pop('boxes'), 'tracks[2].boxes: missing field'),
    (lambda d: d['tracks'][2].__setitem__('boxes', [[1e30, 1e30, 2e30, 2e30]] * 15),
     'tracks[2].boxes: all 15 observed boxes lie outside the 1920x1080 image'),
    (lambda d: d['tracks'][1].__setitem__('boxes', [[-90, 10, -30, 20]] * 15),
     'tracks[1].boxes: all 15 observed boxes lie outside'),
    (lambda d: d.pop('image_size'), 'image_size: missing field'),
    (lambda d: d.__setitem__('image_size', [1080]), 'image_size: expected'),
    (lambda d: d.__setitem__('tracks', []), 'tracks: expected a non-empty list'),
])
def test_bad_input_names_the_field(edit, field):
  with pytest.raises(predict.PredictInputError, match=None) as info:
    predict.parse_tracks(_bad(edit), need_scene=False, base_dir=pathlib.Path('.'))
  message = str(info.value)
  assert field in message and '\n' not in message


def test_tracks_partly_in_the_image_are_predicted(predictor):
  # Walking out of the frame: the first observed box still overlaps the image.
  obs = walking_tracks(3)
  obs[1] += [1000.0, 0.0, 1000.0, 0.0]
  assert inference.tracks_outside_image(obs, IMAGE_SIZE).tolist() == [False, False, False]
  data = _track_json(obs)
  predict.parse_tracks(data, need_scene=False, base_dir=pathlib.Path('.'))
  assert predictor(obs, rng=jax.random.key(0))['boxes'].shape == (3, 4, 45, 4)


def test_python_api_rejects_tracks_outside_the_image(predictor):
  obs = walking_tracks(3)
  obs[2] = 1e30
  for call in (predictor, predictor.goal_heatmap):
    with pytest.raises(ValueError, match=r'^obs_boxes\[2\]: all 15 observed boxes lie outside '
                                         r'the 1920x1080 image$'):
      call(obs)
  # The image size of the call, not the training frames', decides.
  obs = walking_tracks(1) + 1000.0
  with pytest.raises(ValueError, match='outside the 960x540 image'):
    predictor(obs, image_size=(540, 960))


def test_goal_heatmap_is_the_step_45_goal_map(predictor):
  obs = walking_tracks(3)
  heatmap = predictor.goal_heatmap(obs)
  assert heatmap.shape == (3, *CANVAS) and heatmap.dtype == np.float32
  assert (heatmap > 0).all() and (heatmap < 1).all()
  logits = inference.goal_logits_fn(predictor.model, predictor.variables, jnp.asarray(obs), None,
                                  scale=SCALE, canvas=CANVAS)
  assert logits.shape == (3, *CANVAS, 45)
  np.testing.assert_allclose(heatmap, jax.nn.sigmoid(logits[..., -1]), rtol=1e-6)
  # A track's map does not depend on the other tracks of the batch.
  np.testing.assert_allclose(predictor.goal_heatmap(obs[1:2])[0], heatmap[1], atol=1e-6)


def test_scene_required_and_cli_error_exit(workdir, tmp_path, capsys):
  with pytest.raises(predict.PredictInputError, match=r'tracks\[0\]\.scene: missing field'):
    predict.parse_tracks(_track_json(walking_tracks(1)), need_scene=True, base_dir=tmp_path)
  with pytest.raises(predict.PredictInputError, match=r'tracks\[0\]\.scene: no such file'):
    predict.parse_tracks(_track_json(walking_tracks(1), scene='missing.png'), need_scene=True,
                         base_dir=tmp_path)
  bad = tmp_path / 'bad.json'
  data = _track_json(walking_tracks(2))
  data['tracks'][1]['boxes'][7][0] = float('inf')
  bad.write_text(json.dumps(data))
  code = predict.main(['--checkpoint', str(workdir), '--input', str(bad),
                       '--output', str(tmp_path / 'o.json')])
  err = capsys.readouterr().err.strip()
  assert code == 2
  assert err.startswith('error: ') and 'bad.json: tracks[1].boxes[7][0]' in err
  assert len(err.splitlines()) == 1
  code = predict.main(['--checkpoint', str(tmp_path / 'nowhere'), '--input', str(bad),
                       '--output', str(tmp_path / 'o.json')])
  assert code == 2
  code = predict.main(['--checkpoint', str(workdir), '--input', str(bad), '--output',
                       str(tmp_path / 'o.json'), '--num-samples', '4', '--decode-chunk', '0'])
  assert code == 2 and '--decode-chunk must be >= 1, got 0' in capsys.readouterr().err


def test_scene_canvas_pads_bottom_right():
  image = np.full((1080, 1920, 3), 200, np.uint8)
  canvas = scene_canvas(image, SCALE, CANVAS)
  assert canvas.shape == (*CANVAS, 3)
  assert (canvas[:54, :96] == 200).all() and (canvas[54:] == 0).all()
