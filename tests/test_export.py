"""Exported predictor: a file that jax alone runs, giving the checkpoint's predictions."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest

from goalnet_jax import export, exported, inference, predict, readouts, sampling
from goalnet_jax.predictor import Predictor, scene_canvas

import helpers
from conftest import REPO_ROOT
from test_predict import walking_tracks

K = 4  # K and the batch sizes of test_predict: shapes compiled once per session


@pytest.fixture(scope='module')
def workdir(tmp_path_factory) -> pathlib.Path:
  return helpers.make_workdir(tmp_path_factory.mktemp('workdir'))


@pytest.fixture(scope='module')
def exported_file(workdir, tmp_path_factory) -> pathlib.Path:
  path = tmp_path_factory.mktemp('exported') / 'tiny.jaxexport'
  assert export.main(['--checkpoint', str(workdir), '--out', str(path), '--num-samples',
                      str(K)]) == 0
  return path


# Loads the file in a process where flax, orbax, ml_collections and the model code cannot be
# imported, and saves the predictions for argv[2] (boxes, seeds and, for a scene model, scenes)
# to argv[3]; with scenes also those for the scenes in reverse order, as 'reversed_<output>'.
_FRESH_PROCESS = textwrap.dedent('''
    import sys

    class Blocked:
      def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('flax', 'orbax', 'ml_collections') or name.startswith(
            'goalnet_jax.models'):
          raise ImportError(f'{name} is blocked in this test')

    sys.meta_path.insert(0, Blocked())
    import numpy as np
    from goalnet_jax import exported

    predictor = exported.load(sys.argv[1])
    with np.load(sys.argv[2]) as inputs:
      inputs = dict(inputs)
    out = predictor(inputs['boxes'], inputs['seeds'], scenes=inputs.get('scenes'))
    if 'scenes' in inputs:
      reversed_scenes = predictor(inputs['boxes'], inputs['seeds'],
                                  scenes=inputs['scenes'][::-1].copy())
      out.update({f'reversed_{k}': v for k, v in reversed_scenes.items()})
    np.savez(sys.argv[3], **out)
    heavy = [m for m in sys.modules if m.split('.')[0] in ('flax', 'orbax', 'ml_collections')
             or m.startswith('goalnet_jax.models')]
    print(','.join(heavy) or 'clean')
''')


def _predict_in_fresh_process(path: pathlib.Path, tmp_path: pathlib.Path, **inputs: np.ndarray
                              ) -> dict[str, np.ndarray]:
  np.savez(tmp_path / 'inputs.npz', **inputs)
  run = subprocess.run([sys.executable, '-c', _FRESH_PROCESS, str(path),
                        str(tmp_path / 'inputs.npz'), str(tmp_path / 'out.npz')],
                       capture_output=True, text=True, timeout=600)
  assert run.returncode == 0, run.stderr[-3000:]
  assert run.stdout.strip().splitlines()[-1] == 'clean'
  with np.load(tmp_path / 'out.npz') as out:
    return dict(out)


def _assert_same_predictions(got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> None:
  # Two compiled programs (helpers.assert_same_predictions): the file holds XLA's
  # convolutions, the checkpoint runs oneDNN's where they load, and the child sets XLA's
  # convolution library for the file's canvas before its backend starts.
  helpers.assert_same_predictions(got, want)


def test_loads_without_flax_and_predicts_like_the_checkpoint(workdir, exported_file, tmp_path):
  metadata, _, serialized = exported_file.read_bytes().partition(b'\n')
  metadata = json.loads(metadata)
  assert metadata['format'] == exported.FORMAT and metadata['num_samples'] == K
  assert b'GoalnetOnednnConv' not in serialized  # XLA's convolutions: the file runs anywhere
  assert metadata['ttst'] is True and metadata['bbox_module'] is True
  assert metadata['uses_scene'] is False
  # The workdir's config predates data.ttst_threshold: the authors' JAAD setting.
  assert metadata['ttst_threshold'] == 1e-4
  assert metadata['platforms'] == ['cpu'] and metadata['canvas'] == list(helpers.TINY_CANVAS)
  assert metadata['readout'] == readouts.DEFAULT
  boxes = walking_tracks(3)
  seeds = np.array([0, 7, 2**32 - 1], np.uint32)
  got = _predict_in_fresh_process(exported_file, tmp_path, boxes=boxes, seeds=seeds)
  assert got['goals'].shape == (3, K, 2) and got['boxes'].shape == (3, K, 45, 4)
  assert (np.diff(got['probabilities'], axis=1) <= 0).all()  # most probable first
  _assert_same_predictions(got, Predictor(workdir, num_samples=K)(boxes, seeds=seeds))


def _write_frames(folder: pathlib.Path, count: int) -> list[str]:
  """``count`` PNG frames of the tiny model's image size, 12x16 blocks of random colours."""
  rng = np.random.default_rng(1)
  names = []
  for i in range(count):
    blocks = rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)
    frame = cv2.resize(blocks, helpers.TINY_IMAGE_SIZE[::-1], interpolation=cv2.INTER_NEAREST)
    names.append(f'frame_{i}.png')
    cv2.imwrite(str(folder / names[-1]), frame)
  return names


def test_scene_model_exports_with_scenes_as_an_input(tmp_path_factory, tmp_path, capsys):
  # 'rgb' (the normalised frame as encoder channels): the scene path of 'features' without the
  # ConvNeXt-T trunk, whose compilation would take minutes on a small CPU.
  workdir = helpers.make_workdir(tmp_path_factory.mktemp('rgb_workdir'), scene='rgb')
  path = tmp_path / 'rgb.jaxexport'
  assert export.main(['--checkpoint', str(workdir), '--output', str(path), '--num-samples',
                      str(K)]) == 0
  assert 'inputs obs_boxes, scenes, seeds' in capsys.readouterr().out
  metadata = json.loads(path.read_bytes().partition(b'\n')[0])
  assert metadata['uses_scene'] is True and metadata['canvas'] == list(helpers.TINY_CANVAS)
  loaded = exported.load(path)
  h, w = helpers.TINY_CANVAS
  assert [(str(a.dtype), str(a.shape)) for a in loaded.exported.in_avals] == [
      ('float32', '(N, 15, 4)'), ('uint8', f'(N, {h}, {w}, 3)'), ('uint32', '(N,)')]
  boxes, seeds = walking_tracks(3), sampling.prediction_seeds(3, np.arange(3))
  with pytest.raises(ValueError, match='uses the scene'):
    loaded(boxes, seeds)
  with pytest.raises(ValueError, match=rf'scenes: expected uint8 of shape \(3, {h}, {w}, 3\)'):
    loaded(boxes, seeds, scenes=np.zeros((3, h, w, 3), np.float32))

  # predict --input with scene paths: the checkpoint's and the export's files are the same.
  frames = _write_frames(tmp_path, 3)
  tracks = tmp_path / 'tracks.json'
  tracks.write_text(json.dumps({'image_size': list(helpers.TINY_IMAGE_SIZE), 'tracks': [
      {'id': i, 'boxes': b.tolist(), 'scene': frames[i]} for i, b in enumerate(boxes)]}))
  outputs = {}
  for flag, model in (('--checkpoint', workdir), ('--exported', path)):
    out = tmp_path / f'{flag[2:]}.json'
    assert predict.main([flag, str(model), '--input', str(tracks), '--output', str(out),
                         '--num-samples', str(K), '--batch-size', '3', '--seed', '3']) == 0
    outputs[flag] = json.loads(out.read_text())['predictions']
  for want, got in zip(outputs['--checkpoint'], outputs['--exported']):
    helpers.assert_same_predictions(got, want, keys=('goals', 'centers', 'boxes'))

  # Without flax or the model code, from the canvases predict makes of the frames.
  scenes = np.stack([scene_canvas(cv2.cvtColor(cv2.imread(str(tmp_path / f)),
                                                       cv2.COLOR_BGR2RGB),
                                          helpers.TINY_SCALE, helpers.TINY_CANVAS)
                     for f in frames])
  got = _predict_in_fresh_process(path, tmp_path, boxes=boxes, scenes=scenes, seeds=seeds)
  want = {key: np.array([p[key] for p in outputs['--checkpoint']], np.float32)
          for key in ('goals', 'centers', 'boxes', 'probabilities')}
  _assert_same_predictions(got, want)
  # The scene is an input that counts: tracks 0 and 2 swap frames and move; track 1 keeps its own.
  reversed_scenes = {k[len('reversed_'):]: v for k, v in got.items() if k.startswith('reversed_')}
  assert np.abs(reversed_scenes['boxes'][[0, 2]] - got['boxes'][[0, 2]]).max() > 1.0
  _assert_same_predictions({k: v[1:2] for k, v in reversed_scenes.items()},
                           {k: v[1:2] for k, v in got.items()})

  # A track without its frame is a one-line error of the CLI, as with the checkpoint.
  tracks.write_text(json.dumps({'image_size': list(helpers.TINY_IMAGE_SIZE),
                                'tracks': [{'boxes': boxes[0].tolist()}]}))
  assert predict.main(['--exported', str(path), '--input', str(tracks), '--output',
                       str(tmp_path / 'o.json')]) == 2
  assert 'tracks[0].scene: missing field' in capsys.readouterr().err


@pytest.mark.slow
def test_predict_cli_exported_writes_the_checkpoint_json(workdir, exported_file, tmp_path):
  tracks = tmp_path / 'tracks.json'
  tracks.write_text(json.dumps({
      'image_size': list(helpers.TINY_IMAGE_SIZE),
      'tracks': [{'id': f'p{i}', 'boxes': b.tolist()} for i, b in enumerate(walking_tracks(5))]}))
  outputs = {}
  # 5 tracks: the last batch padded either way. The checkpoint runs at batch 3 only, the
  # program the other tests of this file compile.
  for flag, model, batch_size in (('--checkpoint', workdir, 3), ('--exported', exported_file, 3),
                                  ('--exported', exported_file, 2)):
    out = tmp_path / f'{flag[2:]}_{batch_size}.json'
    assert predict.main([flag, str(model), '--input', str(tracks), '--output', str(out),
                         '--num-samples', str(K), '--batch-size', str(batch_size),
                         '--seed', '3']) == 0
    outputs[flag, batch_size] = json.loads(out.read_text())
  want = outputs['--checkpoint', 3]
  for batch_size in (3, 2):
    got = outputs['--exported', batch_size]
    assert {k: v for k, v in got.items() if k != 'predictions'} == {
        k: v for k, v in want.items() if k != 'predictions'}
    assert [p['id'] for p in got['predictions']] == ['p0', 'p1', 'p2', 'p3', 'p4']
  # Two compiled programs: the file holds XLA's convolutions, the checkpoint runs oneDNN's.
  for a, b in zip(want['predictions'], outputs['--exported', 3]['predictions']):
    helpers.assert_same_predictions(b, a, keys=('boxes', 'goals'))
  # A track's futures depend on its seed, not on the batch it is in (another program).
  for a, b in zip(outputs['--exported', 3]['predictions'],
                  outputs['--exported', 2]['predictions']):
    helpers.assert_same_predictions(b, a, keys=('boxes', 'goals'))


@pytest.mark.slow
def test_released_model_exports_to_the_same_boxes(tmp_path):
  # The shipped weights (unlike the tiny random ones) expose XLA folding constant weights into
  # the bbox module's matmuls, one float32 ulp away from the checkpoint's boxes.
  released = REPO_ROOT / 'checkpoints' / 'jaad_trajectory_only'
  path = tmp_path / 'released.jaxexport'
  assert export.main(['--checkpoint', str(released), '--out', str(path), '--num-samples',
                      str(K)]) == 0
  tracks = tmp_path / 'tracks.json'
  tracks.write_text(json.dumps({'image_size': [1080, 1920], 'tracks': [
      {'boxes': b.tolist()} for b in walking_tracks(2)]}))
  results = []
  for flag, model in (('--checkpoint', released), ('--exported', path)):
    out = tmp_path / f'{flag[2:]}.json'
    assert predict.main([flag, str(model), '--input', str(tracks), '--output', str(out),
                         '--num-samples', str(K), '--batch-size', '2']) == 0
    results.append(json.loads(out.read_text())['predictions'])
  for want, got in zip(*results):  # two compiled programs, as in the test above
    helpers.assert_same_predictions(got, want, keys=('boxes',))


def test_several_platforms_lower_on_a_cpu_machine(workdir, tmp_path):
  metadata, serialized = export.export_predictor(str(workdir), num_samples=K,
                                                 ttst_threshold=2e-3,
                                                 platforms=('cpu', 'cuda', 'tpu'))
  assert metadata['platforms'] == ['cpu', 'cuda', 'tpu'] and metadata['ttst_threshold'] == 2e-3
  path = tmp_path / 'multi.jaxexport'
  exported.write(path, metadata, serialized)
  loaded = exported.load(path)
  assert loaded.num_samples == K and tuple(loaded.exported.platforms) == ('cpu', 'cuda', 'tpu')
  assert loaded.rel_threshold == 2e-3
  # Files written before these fields existed sampled at 0.002 and took no scenes.
  del metadata['ttst_threshold'], metadata['uses_scene']
  exported.write(path, metadata, serialized)
  old = exported.load(path)
  assert old.rel_threshold == 2e-3 and old.uses_scene is False


def test_files_exported_before_the_ranking_still_predict(workdir, tmp_path, monkeypatch):
  # Such a file returns goals, centres and boxes in sampling order, and has no readout field.
  unranked = inference.predict_fn

  def predict_fn(*args, **kwargs):
    return {k: v for k, v in unranked(*args, **kwargs).items() if k != 'probabilities'}

  monkeypatch.setattr(inference, 'predict_fn', predict_fn)
  metadata, serialized = export.export_predictor(str(workdir), num_samples=K)
  monkeypatch.undo()
  del metadata['readout']
  path = tmp_path / 'old.jaxexport'
  exported.write(path, metadata, serialized)
  old = exported.load(path)
  assert old.ranked is False and old.metadata['readout'] == 'soft_argmax'
  boxes, seeds = walking_tracks(3), sampling.prediction_seeds(0, np.arange(3))
  out = old(boxes, seeds)
  assert sorted(out) == ['boxes', 'centers', 'goals']
  # The same futures as the checkpoint's, in another order.
  want = Predictor(workdir, num_samples=K)(boxes, seeds=seeds)
  helpers.assert_same_predictions({'goals': np.sort(out['goals'][..., 0], axis=1)},
                                  {'goals': np.sort(want['goals'][..., 0], axis=1)})
  tracks = tmp_path / 'tracks.json'
  tracks.write_text(json.dumps({'image_size': list(helpers.TINY_IMAGE_SIZE),
                                'tracks': [{'boxes': b.tolist()} for b in boxes]}))
  assert predict.main(['--exported', str(path), '--input', str(tracks), '--output',
                       str(tmp_path / 'o.json'), '--batch-size', '3']) == 0
  prediction = json.loads((tmp_path / 'o.json').read_text())['predictions'][0]
  assert sorted(prediction) == ['boxes', 'centers', 'goals', 'id']


def test_one_future_exports_the_default_readout(workdir, tmp_path):
  path = tmp_path / 'one.jaxexport'
  assert export.main(['--checkpoint', str(workdir), '--out', str(path), '--num-samples',
                      '1']) == 0
  loaded = exported.load(path)
  assert loaded.num_samples == 1 and loaded.metadata['readout'] == readouts.DEFAULT
  boxes = walking_tracks(3)
  got = loaded(boxes, sampling.prediction_seeds(0, np.arange(3)))
  want = Predictor(workdir, num_samples=1)(boxes, seeds=sampling.prediction_seeds(0, np.arange(3)))
  _assert_same_predictions(got, want)
  assert (got['probabilities'] == 1).all()


def _error(path: pathlib.Path) -> str:
  with pytest.raises(exported.ExportedFileError) as info:
    exported.load(path)
  message = str(info.value)
  assert '\n' not in message and str(path) in message
  return message


def test_bad_files_and_inputs_give_one_line_errors(exported_file, tmp_path, capsys):
  assert 'no such file' in _error(tmp_path / 'missing.jaxexport')
  data = exported_file.read_bytes()
  header, _, body = data.partition(b'\n')
  metadata = json.loads(header)
  cases = {
      'not_ours': (b'{"a": 1}\n' + body, 'not an exported GoalNet predictor'),
      'binary': (body, 'not an exported GoalNet predictor'),
      'version': (json.dumps({**metadata, 'format_version': 99}).encode() + b'\n' + body,
                  'format_version 99'),
      'field': (json.dumps({**metadata, 'num_samples': 'four'}).encode() + b'\n' + body,
                'metadata num_samples: expected int'),
      'truncated': (data[:len(header) + 1 + 1000], 'cannot deserialise'),
      'signature': (json.dumps({**metadata, 'uses_scene': True}).encode() + b'\n' + body,
                    'scenes uint8[N, 64, 96, 3], seeds uint32[N]) -> dict'),
  }
  for name, (content, message) in cases.items():
    path = tmp_path / f'{name}.jaxexport'
    path.write_bytes(content)
    assert message in _error(path), name
  predictor = exported.load(exported_file)
  with pytest.raises(ValueError, match=r'obs_boxes: expected shape \(N, 15, 4\)'):
    predictor(np.zeros((2, 14, 4)), np.zeros(2, np.uint32))
  with pytest.raises(ValueError, match=r'seeds: expected shape \(2,\)'):
    predictor(walking_tracks(2), np.zeros(3, np.uint32))
  with pytest.raises(ValueError, match=r'seeds: expected integers in \[0, 2\*\*32\)'):
    predictor(walking_tracks(2), np.array([-1, 0]))
  with pytest.raises(ValueError, match='trajectory-only and takes none'):
    predictor(walking_tracks(2), np.zeros(2, np.uint32),
              scenes=np.zeros((2, *helpers.TINY_CANVAS, 3), np.uint8))
  # The CLI: settings fixed at export, and a frame size of another canvas.
  tracks = tmp_path / 'tracks.json'
  tracks.write_text(json.dumps({'image_size': [720, 1280],
                                'tracks': [{'boxes': walking_tracks(1)[0].tolist()}]}))
  common = ['--exported', str(exported_file), '--input', str(tracks), '--output',
            str(tmp_path / 'o.json')]
  assert predict.main(common + ['--num-samples', '20']) == 2
  assert predict.main(common + ['--decode-chunk', '2']) == 2
  assert predict.main(common) == 2
  assert predict.main(['--exported', str(tmp_path / 'binary.jaxexport'), '--input',
                       str(tracks), '--output', str(tmp_path / 'o.json')]) == 2
  lines = capsys.readouterr().err.strip().splitlines()
  assert len(lines) == 4 and all(line.startswith('error: ') for line in lines)
  assert 'draws 4 futures (set at export)' in lines[0] and '--decode-chunk' in lines[1]
  assert 'tracks.json: image_size: 720x1280 frames make a' in lines[2]
  assert 'not an exported GoalNet predictor' in lines[3]
