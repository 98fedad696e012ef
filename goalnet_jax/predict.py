"""Trajectory prediction from the command line: the futures of the tracks of a JSON file, or
of every window of a split, from a checkpoint of either kind (``predictor.Predictor``: GoalNet,
K futures; GoalNet-Det, one) or an exported file (``predictor.ExportedPredictor``). The jitted
core is ``inference.predict_fn``.

Tracks whose observed boxes all lie outside the image are an input error
(``inference.tracks_outside_image``).

Command line::

  python -m goalnet_jax.predict --checkpoint WORKDIR --input tracks.json --output preds.json
  # The same predictions from a file of python -m goalnet_jax.export (jax alone runs it):
  python -m goalnet_jax.predict --exported goalnet.jaxexport --input tracks.json \\
      --output preds.json
  # Every window of a split, as the predictions file that evaluate --predictions scores:
  python -m goalnet_jax.predict --checkpoint WORKDIR --split test --format npz \\
      --data-root data/JAAD --output preds.npz [--max-windows N | --subset N --subset-seed 0]

Input JSON::

  {"image_size": [1080, 1920],                  # (height, width) of the camera frames
   "tracks": [{"id": "ped_1",                    # any JSON value, copied to the output
               "boxes": [[x1, y1, x2, y2], ...], # 15 observed boxes, original pixels
               "scene": "frames/000123.png"}]}   # frame at the last observed step; required
                                                 # when the model uses the scene (relative
                                                 # paths are relative to the input file)

Other keys are ignored (``goalnet_jax.visualize`` reads an optional ``"future"``: 45 ground-truth
boxes per track).

Output JSON: ``{"image_size", "num_samples", "ttst", "predictions": [{"id", "probabilities" (K,),
"goals" (K, 2), "centers" (K, 45, 2), "boxes" (K, 45, 4)}]}`` in original pixels, the K futures
most probable first (``sampling.goal_probabilities``: under TTST each goal's share of the
thresholded goal map's mass). ``--num-samples 1`` is one deterministic future
(``readouts.DEFAULT``), of probability 1; a GoalNet-Det checkpoint always gives that one future
(its ``--num-samples`` is 1; any other is an error). Files of an exported predictor written before the
ranking give futures in sampling order and no ``probabilities``.

Track i of an input file (or the window of record i of a split) is predicted with the uint32
seed ``sampling.prediction_seeds(--seed, [i])`` and the key ``sampling.seed_keys`` of it, as an
exported predictor does: ``--checkpoint`` and ``--exported`` write the same futures, ``evaluate
--checkpoint`` draws the same for a split's windows, and the other tracks of a batch change
them only by float rounding.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
from typing import Any, Sequence

import numpy as np
import tqdm

from goalnet_jax import inference, readouts, sampling, windows
from goalnet_jax.predictor import ExportedPredictor, PredictInputError, Predictor
from goalnet_jax.predictor import read_scene, scene_canvas
from goalnet_jax.windows import FUTURE_STEPS, OBSERVED_STEPS


# --- Input file ----------------------------------------------------------------------------


def _number(value: Any, field: str) -> float:
  if isinstance(value, bool) or not isinstance(value, (int, float)):
    raise PredictInputError(f'{field}: expected a number, got {json.dumps(value)}')
  if not math.isfinite(value):
    raise PredictInputError(f'{field}: expected a finite number, got {value}')
  return float(value)


def _box(value: Any, field: str) -> list[float]:
  if not isinstance(value, list) or len(value) != 4:
    raise PredictInputError(f'{field}: expected [x1, y1, x2, y2], got {json.dumps(value)}')
  box = [_number(v, f'{field}[{i}]') for i, v in enumerate(value)]
  if not (box[2] > box[0] and box[3] > box[1]):
    raise PredictInputError(f'{field}: inverted or empty box {box} (need x2 > x1 and y2 > y1)')
  return box


def parse_tracks(data: Any, *, need_scene: bool, base_dir: pathlib.Path
                 ) -> tuple[tuple[int, int], list[Any], np.ndarray, list[pathlib.Path | None]]:
  """Validates the input JSON (see the module docstring).

  Returns:
    ``(image_size, ids, boxes (N, 15, 4) float32, scene paths or None)``.

  Raises:
    PredictInputError: naming the first bad field, e.g. ``tracks[3].boxes[7]``.
  """
  if not isinstance(data, dict):
    raise PredictInputError('input: expected a JSON object with "image_size" and "tracks"')
  for key in ('image_size', 'tracks'):
    if key not in data:
      raise PredictInputError(f'{key}: missing field')
  size = data['image_size']
  if (not isinstance(size, list) or len(size) != 2
      or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
    raise PredictInputError(f'image_size: expected [height, width] positive integers, '
                            f'got {json.dumps(size)}')
  tracks = data['tracks']
  if not isinstance(tracks, list) or not tracks:
    raise PredictInputError('tracks: expected a non-empty list')
  ids, boxes, scenes = [], [], []
  for n, track in enumerate(tracks):
    field = f'tracks[{n}]'
    if not isinstance(track, dict):
      raise PredictInputError(f'{field}: expected an object with "boxes"')
    if 'boxes' not in track:
      raise PredictInputError(f'{field}.boxes: missing field')
    track_boxes = track['boxes']
    if not isinstance(track_boxes, list) or len(track_boxes) != OBSERVED_STEPS:
      got = len(track_boxes) if isinstance(track_boxes, list) else json.dumps(track_boxes)
      raise PredictInputError(f'{field}.boxes: expected {OBSERVED_STEPS} boxes, got {got}')
    boxes.append([_box(b, f'{field}.boxes[{t}]') for t, b in enumerate(track_boxes)])
    if inference.tracks_outside_image(np.asarray(boxes[-1])[None], size)[0]:
      raise PredictInputError(f'{field}.boxes: {inference.outside_image_message(size)}')
    ids.append(track.get('id', n))
    scene = track.get('scene')
    if scene is None:
      if need_scene:
        raise PredictInputError(f'{field}.scene: missing field (this model uses the scene)')
      scenes.append(None)
    elif not isinstance(scene, str):
      raise PredictInputError(f'{field}.scene: expected an image path, got {json.dumps(scene)}')
    else:
      path = base_dir / scene
      if need_scene and not path.is_file():
        raise PredictInputError(f'{field}.scene: no such file {path}')
      scenes.append(path)
  return tuple(size), ids, np.asarray(boxes, np.float32), scenes


def load_input(path: str | pathlib.Path, *, need_scene: bool):
  """``parse_tracks`` of a JSON file; errors name the file."""
  path = pathlib.Path(path)
  try:
    data = json.loads(path.read_text())
  except FileNotFoundError:
    raise PredictInputError(f'{path}: no such file') from None
  except json.JSONDecodeError as e:
    raise PredictInputError(f'{path}: not valid JSON ({e})') from None
  try:
    return parse_tracks(data, need_scene=need_scene, base_dir=path.parent)
  except PredictInputError as e:
    raise PredictInputError(f'{path}: {e}') from None


def predict_file(predictor: Predictor | ExportedPredictor, input_path: str | pathlib.Path,
                 output_path: str | pathlib.Path, *, batch_size: int = 8, seed: int = 0
                 ) -> dict[str, Any]:
  """Predicts every track of an input file and writes the output JSON; returns it.

  Track i is predicted with seed ``sampling.prediction_seeds(seed, [i])``, so a checkpoint and
  its export give the same futures.
  """
  image_size, ids, boxes, scene_paths = load_input(input_path, need_scene=predictor.uses_scene)
  try:
    canvas = predictor.canvas(image_size)
  except PredictInputError as e:
    raise PredictInputError(f'{input_path}: {e}') from None
  seeds = sampling.prediction_seeds(seed, np.arange(len(ids)))
  predictions = []
  for start in tqdm.trange(0, len(ids), batch_size, desc='predict', unit='batch'):
    stop = min(start + batch_size, len(ids))
    # Pad the last batch by repeating its last track: one compiled shape for every batch.
    take = np.minimum(np.arange(start, start + batch_size), stop - 1)
    scenes = None
    if predictor.uses_scene:
      scenes = np.stack([
          scene_canvas(read_scene(scene_paths[i], image_size, f'{input_path}: tracks[{i}].scene'),
                       predictor.scale, canvas) for i in take])
    out = predictor(boxes[take], scenes, image_size=image_size, seeds=seeds[take])
    for j, i in enumerate(range(start, stop)):
      prediction = {'id': ids[i]}
      # An exported file from before the ranking has no probabilities (and unsorted futures).
      for name in ('probabilities', 'goals', 'centers', 'boxes'):
        if name in out:
          prediction[name] = out[name][j].tolist()
      predictions.append(prediction)
  result = {'image_size': list(image_size), 'num_samples': predictor.num_samples,
            'ttst': predictor.ttst, 'predictions': predictions}
  output_path = pathlib.Path(output_path)
  output_path.parent.mkdir(parents=True, exist_ok=True)
  output_path.write_text(json.dumps(result))
  return result


def predict_split(predictor: Predictor | ExportedPredictor, output_path: str | pathlib.Path, *,
                  dataset: str, split: str, data_root: str | None = None,
                  data_dir: str | None = None, batch_size: int = 8, seed: int = 0,
                  max_windows: int | None = None, subset: int | None = None,
                  subset_seed: int = 0) -> int:
  """Predicts the windows of a split and writes the predictions file of ``evaluate
  --predictions`` (boxes, video, ped, frame); returns the number of windows.

  Windows come from the annotations under ``data_root`` or the records under ``data_dir``
  (``windows.split_windows``; scenes only from records), in SPEC §2 order: all of them, the
  first ``max_windows`` or the ``subset`` drawn with ``subset_seed``
  (``windows.selected_records``: the windows ``evaluate --subset`` scores). The window of
  record r is predicted with seed ``sampling.window_seeds(seed, [r])``, the seed of its best-of-K
  draws in ``evaluate``, so its futures do not depend on which others are selected and
  ``evaluate --predictions`` of the file scores what ``evaluate --checkpoint`` does.

  Raises:
    PredictInputError: a scene model without records.
    windows.SplitError: no such split, or a selection it cannot hold.
  """
  split_windows = windows.split_windows(dataset, split, data_root=data_root, data_dir=data_dir)
  records = windows.selected_records(len(split_windows), subset=subset, subset_seed=subset_seed,
                                     max_windows=max_windows)
  if predictor.uses_scene:
    from goalnet_jax import input_pipeline
    if data_root is not None or data_dir is None:
      raise PredictInputError('--data-dir: this model uses the scene, which only the TFDS '
                              'records built with clips hold')
    batches = windows.limit_windows(input_pipeline.create_dataset(
        data_dir, dataset, split, batch_size=batch_size, scale=predictor.scale, train=False,
        with_scene=True, records=records if subset is not None else None), max_windows)
  else:
    batches = windows.window_batches(split_windows.boxes[records].astype(np.float32),
                                     batch_size, records)
  boxes = np.zeros((len(records), predictor.num_samples, FUTURE_STEPS, 4), np.float32)
  for batch in tqdm.tqdm(batches, total=math.ceil(len(records) / batch_size), desc='predict',
                         unit='batch'):
    index = np.asarray(batch['index'])
    valid = np.asarray(batch['mask'], bool) & (index >= 0)
    # Padding rows borrow record 0's seed; their futures are dropped.
    out = predictor(np.asarray(batch['boxes'][:, :OBSERVED_STEPS]), batch.get('scene'),
                    seeds=sampling.window_seeds(seed, np.where(valid, index, -1)))
    boxes[np.searchsorted(records, index[valid])] = out['boxes'][valid]
  windows.write_predictions(output_path, boxes, split_windows.video_ids[records],
                            split_windows.ped_ids[records], split_windows.scene_frames[records])
  return len(records)


def load_predictor(args: argparse.Namespace) -> Predictor | ExportedPredictor:
  """The ``--checkpoint`` model, or the ``--exported`` file (K, TTST and decode chunks fixed
  at export: a flag asking for others is an error)."""
  if args.exported is not None:
    predictor = ExportedPredictor(args.exported)
    if args.num_samples is not None and args.num_samples != predictor.num_samples:
      raise PredictInputError(f'--num-samples {args.num_samples}: {args.exported} draws '
                              f'{predictor.num_samples} futures (set at export)')
    if args.no_ttst and predictor.ttst:
      raise PredictInputError(f'--no-ttst: {args.exported} was exported with TTST')
    if args.decode_chunk is not None:
      raise PredictInputError(f'--decode-chunk: fixed at export for {args.exported}')
    if args.ttst_threshold is not None and args.ttst_threshold != predictor.rel_threshold:
      raise PredictInputError(f'--ttst-threshold {args.ttst_threshold:g}: {args.exported} '
                              f'samples at {predictor.rel_threshold:g} (set at export)')
    return predictor
  if args.num_samples is not None and args.num_samples < 1:
    raise PredictInputError('--num-samples must be >= 1')
  check_ttst_threshold(args.ttst_threshold, PredictInputError)
  check_decode_chunk(args.decode_chunk, PredictInputError)
  return Predictor(args.checkpoint, num_samples=args.num_samples, ttst=not args.no_ttst,
                   seed=args.seed, decode_chunk=args.decode_chunk,
                   ttst_threshold=args.ttst_threshold)


TTST_THRESHOLD_HELP = ("TTST: never sample goal pixels below this times the map's maximum "
                       "(default: the model's dataset setting, config.data.ttst_threshold; "
                       'JAAD and PIE 1e-4)')


def check_ttst_threshold(value: float | None, error: type[Exception]) -> None:
  """``error`` unless ``value`` (a ``--ttst-threshold``) is None or in [0, 1)."""
  if value is not None and not 0 <= value < 1:
    raise error(f'--ttst-threshold must be in [0, 1), got {value:g}')


DECODE_CHUNK_HELP = ('at most this many goals per trajectory-decoder call, to bound memory: '
                     'gcd(K, CHUNK) goals per call when K > CHUNK (default: all K at once). At '
                     "the paper's 480x288, K=20 at batch 8 needs ~17 GiB at once, ~3.4 GiB in "
                     'chunks of 4')


def check_decode_chunk(value: int | None, error: type[Exception]) -> None:
  """``error`` unless ``value`` (a ``--decode-chunk``) is None or positive."""
  if value is not None and value < 1:
    raise error(f'--decode-chunk must be >= 1, got {value}')


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
  """The model a command predicts with: ``--checkpoint`` or ``--exported``, one of them."""
  model = parser.add_mutually_exclusive_group(required=True)
  model.add_argument('--checkpoint', help='training workdir or checkpoint folder')
  model.add_argument('--exported', help='file of python -m goalnet_jax.export')


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  add_model_arguments(parser)
  source = parser.add_mutually_exclusive_group(required=True)
  source.add_argument('--input', help='tracks JSON (see module docstring)')
  source.add_argument('--split', choices=['train', 'val', 'test'],
                      help='predict every window of this split (see --dataset)')
  parser.add_argument('--output', required=True, help='predictions file to write')
  parser.add_argument('--format', choices=['json', 'npz'],
                      help='output format: json for --input, npz for --split (the default)')
  parser.add_argument('--dataset', help='with --split: jaad, pie or synthetic (default: the '
                      "model's training set)")
  parser.add_argument('--data-root', help='with --split: parse these annotations '
                      '(trajectory-only models)')
  parser.add_argument('--data-dir', help="with --split: the TFDS records (default: the "
                      "checkpoint config's data_dir)")
  parser.add_argument('--max-windows', type=int, help='with --split: the first N windows only')
  parser.add_argument('--subset', type=int, help='with --split: N windows drawn at random from '
                      'the split (see --subset-seed), the ones evaluate --subset scores')
  parser.add_argument('--subset-seed', type=int, default=0, help='seed of --subset')
  parser.add_argument('--num-samples', type=int,
                      help=f'K futures per track (default {inference.DEFAULT_NUM_SAMPLES}; 1: '
                      f'the one future of the {readouts.DEFAULT} readout; a GoalNet-Det '
                      'checkpoint predicts one future, an exported file has its own K)')
  parser.add_argument('--no-ttst', action='store_true', help='sample goals without TTST')
  parser.add_argument('--ttst-threshold', type=float, help=TTST_THRESHOLD_HELP)
  parser.add_argument('--batch-size', type=int, default=8)
  parser.add_argument('--seed', type=int, default=0,
                      help='goal-sampling seeds: track (or record) i is sampled with the key '
                      'of seed sampling.prediction_seeds(SEED, [i]), as an exported file is '
                      'called and evaluate --checkpoint draws (default 0)')
  parser.add_argument('--decode-chunk', type=int, help=DECODE_CHUNK_HELP)
  args = parser.parse_args(argv)
  from data_prep import common as data_common
  from goalnet_jax import checkpoints
  try:
    output_format = args.format or ('json' if args.input else 'npz')
    if output_format != ('json' if args.input else 'npz'):
      raise PredictInputError(f'--format {output_format}: --input writes json, --split npz')
    if args.batch_size < 1:
      raise PredictInputError('--batch-size must be >= 1')
    if args.input and any(v is not None for v in (args.dataset, args.data_root, args.data_dir,
                                                  args.max_windows, args.subset)):
      raise PredictInputError('--dataset, --data-root, --data-dir, --max-windows and --subset '
                              'go with --split')
    if args.max_windows is not None and args.max_windows < 1:
      raise PredictInputError('--max-windows must be >= 1')
    predictor = load_predictor(args)
    if args.input:
      result = predict_file(predictor, args.input, args.output, batch_size=args.batch_size,
                            seed=args.seed)
      count = len(result['predictions'])
    else:
      if isinstance(predictor, Predictor):
        dataset = args.dataset or predictor.config.data.name
        data_dir = args.data_dir or predictor.config.data.get('data_dir')
      else:
        dataset = args.dataset or predictor.function.metadata['dataset']
        data_dir = args.data_dir
      count = predict_split(predictor, args.output, dataset=dataset, split=args.split,
                            data_root=args.data_root, data_dir=data_dir,
                            batch_size=args.batch_size, seed=args.seed,
                            max_windows=args.max_windows, subset=args.subset,
                            subset_seed=args.subset_seed)
  except (PredictInputError, inference.ModelKindError, checkpoints.CheckpointError,
          windows.SplitError, data_common.DatasetError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  print(f'wrote {count} predictions to {args.output}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
