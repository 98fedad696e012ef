"""Streaming prediction: the MOT reader, the frame-rate and image-size conversions, the
StreamingPredictor's tracks (gaps, re-used ids, padded batches, seeds), the CLI and its errors,
and a replay of real JAAD test tracks against ``Predictor``."""

from __future__ import annotations

import json
import pathlib

import cv2
import numpy as np
import pytest

from goalnet_jax import inference, sampling, stream, stream_demo, tracks
from goalnet_jax.predictor import Predictor

import helpers

pytestmark = pytest.mark.optimized_xla  # frame-by-frame replays: hundreds of predictions

K = 2  # futures per track in the tiny-model tests
# Padded batch sizes of the tiny-model tests: every compiled shape costs seconds on a small CPU.
BATCH_SIZES = (4, 8)


# --- MOT reader ----------------------------------------------------------------------------


def write_lines(path: pathlib.Path, lines: list[str]) -> pathlib.Path:
  path.write_text(''.join(line + '\n' for line in lines))
  return path


def test_read_mot_boxes_empty_frames_and_extra_fields(tmp_path):
  path = write_lines(tmp_path / 't.txt', ['2,7,10,20,30,40,0.9,-1,-1,-1', '2,3,1.5,2,3,4',
                                          '', '4.0,7,11,21,30,40,-1'])
  frames = list(tracks.read_mot(path))
  assert [f for f, _ in frames] == [1, 2, 3, 4]
  assert frames[0][1] == {} and frames[2][1] == {}
  assert frames[1][1] == {7: (10, 20, 40, 60), 3: (1.5, 2, 4.5, 6)}
  assert frames[3][1] == {7: (11, 21, 41, 61)}


@pytest.mark.parametrize('bad, message', [
    ('3,1,10,20,30', 'expected at least 6'),
    ('3,1,10,abc,30,40', "y 'abc' is not a number"),
    ('3,1,10,20,0,40', 'must be positive'),
    ('3,1,10,20,30,-5', 'must be positive'),
    ('3,1.5,10,20,30,40', "id '1.5' is not an integer"),
    ('3,-1,10,20,30,40', 'without a track id'),
    ('3,1,10,20,nan,40', 'not finite'),
    ('1,2,10,20,30,40', 'frame 1 after frame 2'),
    ('2,1,10,20,30,40', 'id 1 twice in frame 2'),
])
def test_read_mot_errors_name_the_line_after_the_earlier_frames(tmp_path, bad, message):
  path = write_lines(tmp_path / 't.txt', ['1,1,10,20,30,40', '2,1,11,20,30,40', bad])
  reader = tracks.read_mot(path)
  before = [next(reader)[0]]
  if not bad.startswith(('1,', '2,')):
    before.append(next(reader)[0])  # a line of a later frame fails after frame 2 is out
  with pytest.raises(tracks.MotFormatError, match=message) as error:
    list(reader)
  assert str(error.value).startswith(f'{path}:3: ')
  assert before == [1, 2][:len(before)]


def test_read_mot_missing_file(tmp_path):
  with pytest.raises(tracks.MotFormatError, match='cannot read'):
    list(tracks.read_mot(tmp_path / 'none.txt'))


def test_format_mot_line_round_trips():
  line = tracks.format_mot_line(5, 2, (10.0, 20.0, 40.5, 60.25))
  assert tracks.parse_mot_line(line, 'x') == (5, 2, (10.0, 20.0, 40.5, 60.25))


# --- Conversions ---------------------------------------------------------------------------


def linear_boxes(t: np.ndarray, start=(500.0, 300.0), velocity=(90.0, 12.0),
                 size=(40.0, 100.0)) -> np.ndarray:
  """(..., 4) boxes moving at ``velocity`` px/s at times ``t`` seconds."""
  xy = np.asarray(start) + np.asarray(t)[..., None] * np.asarray(velocity)
  return np.concatenate([xy, xy + size], axis=-1)


def test_interpolate_exact_at_nodes_linear_between_and_held_beyond():
  times = np.array([[0.0, 0.0, 1.0, 3.0], [0.0, 1.0, 2.0, 4.0]])  # row 0 padded in front
  values = np.array([[[0.1], [0.1], [0.7], [2.3]], [[1.0], [3.0], [-1.0], [0.3]]], np.float32)
  at = np.array([[0.0, 1.0, 3.0, 2.0, -1.0, 9.0], [1.0, 2.0, 4.0, 0.5, 3.0, -5.0]])
  out = tracks.interpolate(times, values, at)[..., 0]
  np.testing.assert_array_equal(out[:, :3], [values[0, [1, 2, 3], 0], values[1, [1, 2, 3], 0]])
  np.testing.assert_allclose(out[:, 3:], [[1.5, 0.1, 2.3], [2.0, -0.35, 1.0]], rtol=1e-6)


@pytest.mark.parametrize('fps', [15.0, 25.0, 30.0, 60.0])
def test_observed_window_resamples_at_the_model_steps(fps):
  current = 40
  count = int(np.ceil(14 * fps / 30)) + 1
  frames = np.arange(current - count + 1, current + 1)
  boxes = linear_boxes(frames / fps)
  assert tracks.has_window(frames[0], current, fps) and not tracks.has_window(
      frames[1], current, fps)
  window = tracks.observed_window(frames[None], boxes[None], np.array([current]), fps)[0]
  want = linear_boxes(current / fps + np.arange(-14, 1) / 30)
  if fps == 30.0:
    np.testing.assert_array_equal(window, boxes)  # the boxes themselves
  np.testing.assert_allclose(window, want, rtol=1e-9)


@pytest.mark.parametrize('fps, count', [(15.0, 22), (25.0, 37), (30.0, 45), (60.0, 90)])
def test_future_at_source_frames(fps, count):
  steps = np.arange(1, 46)
  future = linear_boxes(steps / 30)[None, None]  # (1, 1, 45, 4)
  out = tracks.future_at_source_frames(future, linear_boxes(0.0)[None, None], fps)
  assert out.shape == (1, 1, count, 4)
  np.testing.assert_array_equal(tracks.future_frames(fps), np.arange(1, count + 1))
  np.testing.assert_allclose(out[0, 0], linear_boxes(np.arange(1, count + 1) / fps),
                             rtol=1e-9)
  if fps == 30.0:
    np.testing.assert_array_equal(out, future)


def test_image_size_fit_and_round_trip():
  box = np.array([[100.0, 50.0, 140.0, 150.0]], np.float32)
  model = (1080, 1920)
  np.testing.assert_array_equal(tracks.to_model_frame(box, (1080, 1920), model), box)
  np.testing.assert_array_equal(tracks.to_model_frame(box, (540, 960), model), box * 2)
  # 4:3 is letterboxed: scale 2.25, centred horizontally (offset 240 px).
  np.testing.assert_allclose(tracks.to_model_frame(box, (480, 640), model),
                             [[465.0, 112.5, 555.0, 337.5]])
  for size in [(480, 640), (720, 1280), (1200, 1600)]:
    points = np.random.default_rng(0).uniform(0, 500, (3, 5, 2))
    back = tracks.from_model_frame(tracks.to_model_frame(points, size, model), size, model)
    np.testing.assert_allclose(back, points, rtol=1e-12)


def test_padded_batch_sizes_and_seeds():
  sizes = (1, 4, 8)
  assert [stream.padded_batch_size(n, sizes) for n in (1, 2, 4, 5, 8, 9, 17)] == [
      1, 4, 4, 8, 8, 16, 24]
  seeds = sampling.prediction_seeds(0, [1, 2, 1, 1], [10, 10, 11, 10])
  assert seeds.dtype == np.uint32 and len(set(seeds[:3].tolist())) == 3
  assert seeds[3] == seeds[0]
  assert sampling.prediction_seeds(1, [1], [10])[0] != seeds[0]


def test_prediction_record_with_and_without_probabilities():
  frames, goals = np.arange(31, 34), np.array([[10.004, 20.0], [30.0, 40.0]])
  boxes = np.zeros((2, 3, 4))
  ranked = stream.Future(frames, boxes, boxes[..., :2], goals, np.array([0.61234, 0.38766]))
  record = stream.prediction_record(30, {4: ranked})
  assert record == {'frame': 30, 'predictions': [{
      'id': 4, 'frames': [31, 32, 33], 'probabilities': [0.6123, 0.3877],
      'goals': [[10.0, 20.0], [30.0, 40.0]], 'boxes': boxes.tolist()}]}
  # A file exported before the ranking gives no probabilities: the line has none.
  unranked = stream.Future(frames, boxes, boxes[..., :2], goals)
  assert 'probabilities' not in stream.prediction_record(30, {4: unranked})['predictions'][0]
  # The model's float32 values are written as rounded, not as the float64 nearest the float32.
  single = stream.Future(frames, np.full((1, 3, 4), 827.02, np.float32), boxes[:1, :, :2],
                         goals[:1].astype(np.float32), np.array([0.12370001], np.float32))
  line = json.dumps(stream.prediction_record(30, {4: single}))
  assert '827.02,' in line and '"probabilities": [0.1237]' in line and '[10.0, 20.0]' in line


def test_prediction_record_top_and_decimals():
  frames = np.arange(31, 33)
  boxes = np.random.default_rng(0).uniform(0, 1000, (5, 2, 4))
  goals = boxes[:, -1, :2]
  probabilities = np.array([0.4, 0.3, 0.15, 0.1, 0.05])
  future = stream.Future(frames, boxes, boxes[..., :2], goals, probabilities)
  full = stream.prediction_record(30, {4: future})['predictions'][0]
  top = stream.prediction_record(30, {4: future}, top=3, decimals=1)['predictions'][0]
  assert top['probabilities'] == [0.4, 0.3, 0.15]
  np.testing.assert_allclose(top['boxes'], np.round(boxes[:3], 1))
  np.testing.assert_allclose(top['goals'], np.round(goals[:3], 1))
  assert top['frames'] == full['frames'] == [31, 32]
  whole = stream.prediction_record(30, {4: future}, decimals=0)['predictions'][0]
  assert all(type(v) is int for v in np.ravel(whole['boxes']).tolist())
  np.testing.assert_array_equal(whole['boxes'], np.round(boxes))
  with pytest.raises(stream.StreamError, match='top 0: must be >= 1'):
    stream.prediction_record(30, {}, top=0)
  with pytest.raises(stream.StreamError, match='decimals 3: must be 0, 1 or 2'):
    stream.prediction_record(30, {}, decimals=3)
  unranked = stream.Future(frames, boxes, boxes[..., :2], goals)
  with pytest.raises(stream.StreamError, match='top 1: track 4 has no probabilities'):
    stream.prediction_record(30, {4: unranked}, top=1)


# --- StreamingPredictor on a tiny model ----------------------------------------------------


class Recorder:
  """A predictor that records what it is called with and what it returns."""

  def __init__(self, predictor):
    self.predictor = predictor
    self.calls = []

  def __getattr__(self, name):
    return getattr(self.predictor, name)

  def __call__(self, obs_boxes, **kwargs):
    out = self.predictor(obs_boxes, **kwargs)
    self.calls.append({'obs': obs_boxes, 'seeds': kwargs['seeds'], 'out': out})
    return out


@pytest.fixture(scope='module')
def workdir(tmp_path_factory) -> pathlib.Path:
  return helpers.make_workdir(tmp_path_factory.mktemp('workdir'))


@pytest.fixture(scope='module')
def tiny(workdir) -> Predictor:
  return Predictor(workdir, num_samples=K)


def recording_stream(tiny, **kwargs) -> tuple[stream.StreamingPredictor, Recorder]:
  s = stream.StreamingPredictor(tiny, num_samples=K, **{'batch_sizes': BATCH_SIZES, **kwargs})
  s.predictor = recorder = Recorder(s.predictor)
  return s, recorder


def walker(track_id: int, frame: np.ndarray, fps: float = 30.0) -> np.ndarray:
  return linear_boxes(frame / fps, start=(200.0 + 150 * track_id, 300.0 + 40 * track_id),
                      velocity=(60.0 + 10 * track_id, 5.0))


def test_stream_gaps_restarts_and_seeds(tiny):
  s, recorder = recording_stream(tiny)  # 30 fps, 1920x1080, gaps up to 6 frames filled
  missed = {8, 9, 10}  # track 0: a short gap
  futures = {}
  for frame in range(32):
    boxes = {}
    if frame not in missed:
      boxes[0] = walker(0, frame)
    if frame <= 5 or frame >= 13:  # track 1: gone for 7 frames, then an id re-used
      boxes[1] = walker(1, frame) + (0 if frame <= 5 else 700.0)
    futures[frame] = s.update(frame, boxes)
  predicted = {f: sorted(v) for f, v in futures.items() if v}
  assert min(predicted) == 14 and predicted[14] == [0]
  assert all(0 not in v for f, v in predicted.items() if f in missed)
  # The re-used id starts again at frame 13: 15 boxes later it is predicted.
  assert [f for f, v in predicted.items() if 1 in v] == list(range(27, 32))
  # Across the gap the window holds the interpolated boxes: the walker's own (it is linear).
  call = recorder.calls[list(predicted).index(14)]
  np.testing.assert_allclose(call['obs'][0], walker(0, np.arange(15)), rtol=1e-6)
  call = recorder.calls[list(predicted).index(27)]
  np.testing.assert_allclose(call['obs'][1], walker(1, np.arange(13, 28)) + 700.0,
                             rtol=1e-6)
  np.testing.assert_array_equal(call['seeds'][:2], sampling.prediction_seeds(0, [0, 1], [27, 27]))
  # Each track's futures are Predictor's on its own window and seed, whatever else is in the
  # batch (here: the track 4 times).
  alone = tiny(call['obs'][[1, 1, 1, 1]], seeds=call['seeds'][[1, 1, 1, 1]])
  np.testing.assert_allclose(futures[27][1].boxes, alone['boxes'][0], atol=1e-3)
  np.testing.assert_allclose(futures[27][1].goals, alone['goals'][0], atol=1e-3)
  np.testing.assert_array_equal(futures[27][1].frames, np.arange(28, 73))


def test_changing_number_of_tracks_reuses_compiled_shapes(tiny):
  s, recorder = recording_stream(tiny, batch_sizes=(4,))
  counts = [1, 3, 4, 2, 6, 8, 5, 7, 1, 2]
  before = inference.predict_fn._cache_size()
  for frame in range(14 + len(counts)):
    active = counts[max(0, frame - 14)]
    s.update(frame, {i: walker(i, frame) for i in range(8) if i < active or frame < 14})
  assert [len(c['obs']) for c in recorder.calls] == [
      stream.padded_batch_size(n, (4,)) for n in counts]
  assert {len(c['obs']) for c in recorder.calls} == {4, 8}
  assert inference.predict_fn._cache_size() - before <= 2  # batch 4 and 8 at most


def test_frame_rate_image_size_and_predict_every(tiny):
  fps, size = 15.0, (540, 960)
  s, recorder = recording_stream(tiny, fps=fps, image_size=size, predict_every=2)
  boxes = lambda frame: linear_boxes(frame / fps, start=(300.0, 200.0), velocity=(30.0, 4.0))
  predicted = {}
  for frame in range(16):
    out = s.update(frame, {5: boxes(frame)})
    if out:
      predicted[frame] = out[5]
  assert sorted(predicted) == [8, 10, 12, 14]  # 8 boxes at 15 fps span 0.5 s; even frames
  call = recorder.calls[-1]
  np.testing.assert_allclose(call['obs'][0], 2 * boxes(14 + np.arange(-14, 1) / 2), rtol=1e-6)
  future = predicted[14]
  np.testing.assert_array_equal(future.frames, np.arange(15, 37))
  np.testing.assert_allclose(future.boxes, call['out']['boxes'][0][:, 1::2] / 2, rtol=1e-6)
  np.testing.assert_allclose(future.goals, call['out']['goals'][0] / 2, rtol=1e-6)
  np.testing.assert_allclose(future.centers, (future.boxes[..., :2] + future.boxes[..., 2:]) / 2)


def test_tracks_outside_the_image_are_skipped(tiny):
  s, recorder = recording_stream(tiny)
  for frame in range(15):
    out = s.update(frame, {0: walker(0, frame), 1: walker(0, frame) + 5000.0})
  assert list(out) == [0] and len(recorder.calls) == 1


def test_update_errors(tiny):
  s = stream.StreamingPredictor(tiny, num_samples=K)
  s.update(3, {0: walker(0, 3)})
  with pytest.raises(stream.StreamError, match='frame 3: after frame 3'):
    s.update(3, {})
  with pytest.raises(stream.StreamError, match='frame 4: track 1: box'):
    s.update(4, {0: walker(0, 4), 1: (10, 10, 5, 20)})
  np.testing.assert_array_equal(s.observed(0), walker(0, np.array([3])))  # nothing taken
  s.update(4, {0: walker(0, 4)})
  with pytest.raises(stream.StreamError, match="track id 'a'"):
    s.update(5, {'a': (1, 2, 3, 4)})
  with pytest.raises(stream.StreamError, match='num_samples 1'):
    stream.StreamingPredictor(tiny, num_samples=1)
  with pytest.raises(stream.StreamError, match='no such checkpoint'):
    stream.StreamingPredictor('/nonexistent/checkpoint')


def test_deterministic_mode_is_one_seed_independent_future(tiny):
  def run(seed):
    s = stream.StreamingPredictor(tiny, deterministic=True, seed=seed, batch_sizes=BATCH_SIZES)
    for frame in range(15):
      out = s.update(frame, {i: walker(i, frame) for i in range(2)})
    return out

  a, b = run(0), run(7)
  assert a[0].boxes.shape == (1, 45, 4) and a[0].goals.shape == (1, 2)
  np.testing.assert_array_equal(a[0].probabilities, [1.0])
  for i in (0, 1):
    np.testing.assert_array_equal(a[i].boxes, b[i].boxes)


def test_stream_from_an_exported_file_matches_the_checkpoint(workdir, tiny, tmp_path):
  from goalnet_jax import export
  path = tmp_path / 'tiny.jaxexport'
  assert export.main(['--checkpoint', str(workdir), '--out', str(path), '--num-samples',
                      str(K)]) == 0
  streams = [stream.StreamingPredictor(path, batch_sizes=BATCH_SIZES),
             stream.StreamingPredictor(tiny, num_samples=K, batch_sizes=BATCH_SIZES)]
  for frame in range(15):
    out = [s.update(frame, {i: walker(i, frame) for i in range(3)}) for s in streams]
  assert sorted(out[0]) == [0, 1, 2]
  for i in range(3):
    np.testing.assert_allclose(out[0][i].boxes, out[1][i].boxes, atol=1e-3)
    np.testing.assert_allclose(out[0][i].probabilities, out[1][i].probabilities, atol=1e-6)
  with pytest.raises(stream.StreamError, match='exported predictor draws 2 futures'):
    stream.StreamingPredictor(path, deterministic=True)


# --- Command line --------------------------------------------------------------------------


@pytest.fixture(scope='module')
def demo(tmp_path_factory) -> tuple[pathlib.Path, pathlib.Path]:
  """A 30-frame 192x108 synthetic video and its tracks."""
  return stream_demo.write_demo(tmp_path_factory.mktemp('demo'), num_frames=30, scale=0.1)


def run_cli(workdir, tmp_path, tracks_path, *extra, video=None) -> tuple[int, list, int]:
  """(exit code, JSON lines written, frames in the annotated video)."""
  predictions = tmp_path / 'preds.jsonl'
  args = ['--checkpoint', str(workdir), '--tracks', str(tracks_path), '--predictions',
          str(predictions), '--num-samples', str(K),
          '--batch-sizes', ','.join(map(str, BATCH_SIZES)), '--predict-every', '5', *extra]
  if video is not None:
    args += ['--video', str(video), '--out', str(tmp_path / 'out.mp4')]
  code = stream.main(args)
  lines = [json.loads(line) for line in predictions.read_text().splitlines()] \
      if predictions.exists() else []
  frames = 0
  if video is not None and (tmp_path / 'out.mp4').exists():
    capture = cv2.VideoCapture(str(tmp_path / 'out.mp4'))
    while capture.read()[0]:
      frames += 1
    capture.release()
  return code, lines, frames


def test_cli_writes_predictions_and_annotated_video(workdir, demo, tmp_path):
  video, tracks_path = demo
  code, lines, frames = run_cli(workdir, tmp_path, tracks_path, video=video)
  assert code == 0 and frames == 30
  assert [line['frame'] for line in lines] == list(range(1, 31))
  predicted = [line['frame'] for line in lines if line['predictions']]
  assert predicted == [15, 20, 25, 30]
  first = lines[14]['predictions'][0]
  assert np.asarray(first['boxes']).shape == (K, 45, 4)
  assert np.asarray(first['goals']).shape == (K, 2)
  probabilities = np.asarray(first['probabilities'])
  assert probabilities.shape == (K,) and (np.diff(probabilities) <= 0).all()
  np.testing.assert_allclose(probabilities.sum(), 1.0, atol=1e-3)  # rounded to 1e-4 each
  # Source pixels of the 192x108 video, not the model's frame.
  assert np.abs(np.asarray(first['boxes'])).max() < 250


def test_cli_bad_line_keeps_the_frames_before_it(workdir, demo, tmp_path, capsys):
  video, tracks_path = demo
  lines = tracks_path.read_text().splitlines()
  bad = next(n for n, line in enumerate(lines) if line.startswith('20,'))
  fields = lines[bad].split(',')
  fields[4] = '0'
  lines[bad] = ','.join(fields)
  broken = write_lines(tmp_path / 'broken.txt', lines)
  code, written, frames = run_cli(workdir, tmp_path, broken, video=video)
  assert code == 2
  assert f'{broken}:{bad + 1}: width 0' in capsys.readouterr().err
  assert [line['frame'] for line in written] == list(range(1, 20)) and frames == 19


def test_cli_video_shorter_than_the_tracks(workdir, demo, tmp_path, capsys):
  video, tracks_path = demo
  longer = write_lines(tmp_path / 'longer.txt',
                       tracks_path.read_text().splitlines() + ['35,1,10,10,5,10'])
  code, written, frames = run_cli(workdir, tmp_path, longer, video=video)
  assert code == 2
  assert 'ends after frame 30' in capsys.readouterr().err
  assert len(written) == 30 and frames == 30


def test_cli_top_and_decimals_are_the_full_file_cut_and_rounded(workdir, demo, tmp_path):
  _, tracks_path = demo
  runs = {name: run_cli(workdir, tmp_path, tracks_path, '--num-samples', '4', *extra)
          for name, extra in [('full', []), ('top', ['--top', '3']),
                              ('decimals', ['--decimals', '1'])]}
  assert [code for code, _, _ in runs.values()] == [0, 0, 0]
  full, top, decimals = ([p for line in lines for p in line['predictions']]
                         for _, lines, _ in runs.values())
  assert len(full) == len(top) == len(decimals) > 0
  for whole, cut, rounded in zip(full, top, decimals):
    assert np.asarray(whole['boxes']).shape == (4, 45, 4)
    assert np.asarray(cut['boxes']).shape == (3, 45, 4)
    assert cut['probabilities'] == whole['probabilities'][:3]
    assert (np.diff(cut['probabilities']) <= 0).all()  # the most probable first
    assert cut['boxes'] == whole['boxes'][:3] and cut['goals'] == whole['goals'][:3]
    assert rounded['probabilities'] == whole['probabilities']
    for key in ('boxes', 'goals'):
      tenths = np.asarray(rounded[key]) * 10
      np.testing.assert_allclose(tenths, np.round(tenths), atol=1e-6)  # multiples of 0.1
      # Within 0.05 of the 0.01-px value: rounding to 0.01 never crosses a 0.05 boundary.
      np.testing.assert_allclose(rounded[key], whole[key], rtol=0, atol=0.05 + 1e-9)


@pytest.mark.parametrize('case', ['unreadable video', 'out of order', 'video without out',
                                  'fps 0', 'fps -25', 'fps inf', 'fps nan', 'top 0', 'top 3',
                                  'decimals 3', 'decimals -1'])
def test_cli_input_errors(workdir, demo, tmp_path, capsys, case):
  video, tracks_path = demo
  extra, video_arg = [], None
  if case == 'unreadable video':
    video_arg = write_lines(tmp_path / 'fake.mp4', ['not a video'])
  elif case == 'out of order':
    tracks_path = write_lines(tmp_path / 'order.txt', ['2,1,10,10,5,10', '1,1,10,10,5,10'])
  elif case == 'video without out':
    extra = ['--video', str(video)]
  else:
    flag, value = case.split()
    extra = [f'--{flag}', value]
  code, written, _ = run_cli(workdir, tmp_path, tracks_path, *extra, video=video_arg)
  err = capsys.readouterr().err
  errors = [line for line in err.splitlines() if line.startswith('error: ')]
  assert code == 2 and len(errors) == 1
  want = {'unreadable video': f'{tmp_path / "fake.mp4"}: OpenCV cannot read',
          'out of order': f'{tracks_path}:2: frame 1 after frame 2',
          'video without out': '--video and --out go together',
          'top 0': '--top 0: must be >= 1',
          'top 3': f'--top 3: more than the {K} futures per track',
          'decimals 3': '--decimals 3: must be 0, 1 or 2',
          'decimals -1': '--decimals -1: must be 0, 1 or 2'}.get(
              case, f'--{case}: must be a positive, finite frame rate')
  assert want in errors[0]
  if case == 'out of order':
    assert [line['frame'] for line in written] == [1]
  if case.startswith(('fps', 'top', 'decimals')):  # refused before any prediction is written
    assert written == []


# --- Replay of real JAAD test tracks -------------------------------------------------------


def test_replay_jaad_test_tracks_equals_predictor(jaad_root, tiny):
  """Three pedestrians of a JAAD test video fed frame by frame (appearing at different
  frames, one vanishing) give Predictor's futures on the same windows with the same seeds.
  The module's tiny model stands in for a trained one: the windows and seeds are under test,
  not the weights, and its batch-4 program is compiled already."""
  from data_prep import common
  # One video's annotations (parsing the whole test split would take seconds more).
  tracks = {t.ped_id: t for t in common.parse_cvat_tracks(
      jaad_root / 'annotations' / 'video_0016.xml', video_id='video_0016')}
  peds = ['0_16_71', '0_16_67', '0_16_73']  # all in view from frame 0 to at least 171
  track_boxes = {i: dict(zip(tracks[ped].frames.tolist(), tracks[ped].boxes))
                 for i, ped in enumerate(peds)}  # track id -> {frame: box}
  starts, ends = {0: 0, 1: 3, 2: 6}, {0: 20, 1: 22, 2: 22}
  s = stream.StreamingPredictor(tiny, num_samples=K, seed=3, batch_sizes=(4,))
  results, windows_seen = {}, []
  for frame in range(23):
    boxes = {i: tuple(track_boxes[i][frame]) for i in range(len(peds))
             if starts[i] <= frame <= ends[i]}
    for i, future in s.update(frame, boxes).items():
      results[(i, frame)] = future
      windows_seen.append((i, frame))
  assert sorted({f for _, f in windows_seen}) == list(range(14, 23))
  assert {len([1 for _, f in windows_seen if f == frame]) for frame in range(14, 23)} == {1, 2, 3}
  obs = np.array([[track_boxes[i][f - 14 + t] for t in range(15)] for i, f in windows_seen],
                 np.float32)
  ids, frames = zip(*windows_seen)
  seeds = sampling.prediction_seeds(3, ids, frames)
  # In batches of 4 (the last one padded), a shape the stream compiled already.
  want = {'boxes': [], 'goals': []}
  for start in range(0, len(obs), 4):
    rows = np.minimum(np.arange(start, start + 4), len(obs) - 1)
    out = tiny(obs[rows], seeds=seeds[rows])
    for key in want:
      want[key].append(out[key][:len(obs) - start])
  for key in want:
    got = np.stack([getattr(results[window], key) for window in windows_seen])
    np.testing.assert_allclose(got, np.concatenate(want[key])[:len(obs)], atol=1e-2)
