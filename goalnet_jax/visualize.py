"""Pictures of predictions like the paper's Fig. 6 and 7, written as PNG with OpenCV.

Observed centres and the last observed box in cyan, the ground-truth future centres and final box
in red, the K predicted centre tracks in green with the final box of the best prediction (the one
closest to the ground truth by C_MSE; without ground truth, prediction 0, the soft-argmax goal
under TTST) drawn thicker. The background is the scene frame, or a dark blank canvas.

Command line::

  # From the files of the predict CLI (a track may carry "future": 45 ground-truth boxes):
  python -m goalnet_jax.visualize --input tracks.json --predictions preds.json --out-dir pics
  # Predict and draw windows of a split (scenes from the TFDS records when they have them):
  python -m goalnet_jax.visualize --checkpoint workdir/jaad --windows 0 100 200 --out-dir pics \\
      [--split test] [--data-root data/JAAD | --data-dir data/tfds]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Any, Sequence

import cv2
import numpy as np

OBSERVED = (255, 255, 0)  # BGR cyan
TRUTH = (0, 0, 255)  # BGR red
PREDICTED = (0, 255, 0)  # BGR green
BLANK = (40, 40, 40)


class VisualizeError(Exception):
  """Unusable input; the message is one line naming the file or field."""


def _centers(boxes: np.ndarray) -> np.ndarray:
  return (boxes[..., :2] + boxes[..., 2:]) / 2


def _polyline(image: np.ndarray, points: np.ndarray, color, thickness: int) -> None:
  pts = np.round(points).astype(np.int32).reshape(-1, 1, 2)
  cv2.polylines(image, [pts], False, color, thickness, cv2.LINE_AA)


def _box(image: np.ndarray, box: np.ndarray, color, thickness: int) -> None:
  x1, y1, x2, y2 = np.round(box).astype(int)
  cv2.rectangle(image, (x1, y1), (x2, y2), color, thickness, cv2.LINE_AA)


def best_prediction(pred_centers: np.ndarray, gt_boxes: np.ndarray | None) -> int:
  """Index of the prediction with the smallest centre MSE to the truth (0 without truth)."""
  if gt_boxes is None:
    return 0
  return int(np.argmin(np.square(pred_centers - _centers(gt_boxes)[None]).mean(axis=(1, 2))))


def draw(obs_boxes: np.ndarray, pred_centers: np.ndarray, pred_boxes: np.ndarray,
         gt_boxes: np.ndarray | None = None, *, scene_bgr: np.ndarray | None = None,
         image_size: Sequence[int] = (1080, 1920)) -> np.ndarray:
  """One picture.

  Args:
    obs_boxes: (15, 4) observed boxes, original pixels.
    pred_centers: (K, 45, 2) predicted centres.
    pred_boxes: (K, 45, 4) predicted boxes.
    gt_boxes: (45, 4) ground-truth future boxes, or None.
    scene_bgr: (H, W, 3) uint8 frame, or None for a blank canvas of ``image_size``.
    image_size: (height, width) of the blank canvas.

  Returns:
    (H, W, 3) uint8 BGR image.
  """
  if scene_bgr is None:
    image = np.empty((*image_size, 3), np.uint8)
    image[:] = BLANK
  else:
    image = scene_bgr.copy()
  thick = max(2, round(image.shape[0] / 360))
  for track in pred_centers:
    _polyline(image, track, PREDICTED, max(2, thick - 1))
  best = best_prediction(pred_centers, gt_boxes)
  _box(image, pred_boxes[best, -1], PREDICTED, thick)
  if gt_boxes is not None:
    _polyline(image, np.concatenate([_centers(obs_boxes[-1:]), _centers(gt_boxes)]), TRUTH,
              thick)
    _box(image, gt_boxes[-1], TRUTH, thick)
  _polyline(image, _centers(obs_boxes), OBSERVED, thick)
  _box(image, obs_boxes[-1], OBSERVED, thick)
  return image


def write_png(path: str | pathlib.Path, image: np.ndarray) -> pathlib.Path:
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  if not cv2.imwrite(str(path), image):
    raise VisualizeError(f'{path}: OpenCV could not write the PNG')
  return path


def _safe_name(value: Any) -> str:
  return ''.join(c if c.isalnum() or c in '-_.' else '_' for c in str(value))


# --- From prediction files -----------------------------------------------------------------


def from_files(input_path: str | pathlib.Path, predictions_path: str | pathlib.Path,
               out_dir: str | pathlib.Path) -> list[pathlib.Path]:
  """One PNG per track of a predict-CLI input file and its predictions file."""
  from goalnet_jax import predict
  input_path, predictions_path = pathlib.Path(input_path), pathlib.Path(predictions_path)
  image_size, ids, boxes, scenes = predict.load_input(input_path, need_scene=False)
  try:
    predictions = json.loads(predictions_path.read_text())['predictions']
  except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
    raise VisualizeError(f'{predictions_path}: not a predictions file ({e})') from None
  if len(predictions) != len(ids):
    raise VisualizeError(f'{predictions_path}: {len(predictions)} predictions for '
                         f'{len(ids)} tracks in {input_path}')
  tracks = json.loads(input_path.read_text())['tracks']
  written = []
  for n, (track_id, obs, scene, pred) in enumerate(zip(ids, boxes, scenes, predictions)):
    future = tracks[n].get('future')
    gt = None
    if future is not None:
      gt = np.asarray(future, np.float64)
      if gt.shape != (45, 4) or not np.isfinite(gt).all():
        raise VisualizeError(f'{input_path}: tracks[{n}].future: expected 45 finite boxes')
    scene_bgr = None
    if scene is not None:
      scene_bgr = cv2.imread(str(scene), cv2.IMREAD_COLOR)
      if scene_bgr is None:
        raise VisualizeError(f'{input_path}: tracks[{n}].scene: cannot read {scene}')
    image = draw(obs, np.asarray(pred['centers']), np.asarray(pred['boxes']), gt,
                 scene_bgr=scene_bgr, image_size=image_size)
    written.append(write_png(pathlib.Path(out_dir) / f'{n:04d}_{_safe_name(track_id)}.png',
                             image))
  return written


# --- From a checkpoint and a split ---------------------------------------------------------


def _windows_with_scenes(predictor, name: str, split: str, data_dir: str, wanted: set[int]):
  """(index, boxes (60, 4), scene canvas or None) of the wanted record indices, from records."""
  from goalnet_jax import input_pipeline
  dataset = input_pipeline.create_dataset(data_dir, name, split, batch_size=1,
                                          scale=predictor.scale, train=False)
  for batch in dataset:
    index = int(batch['index'][0])
    if index in wanted:
      yield index, batch['boxes'][0], batch.get('scene', [None])[0]
      wanted = wanted - {index}
    if not wanted:
      return


def from_checkpoint(checkpoint: str, windows: Sequence[int], out_dir: str | pathlib.Path, *,
                    split: str = 'test', dataset: str | None = None,
                    data_root: str | None = None, data_dir: str | None = None,
                    num_samples: int = 20, ttst: bool = True, seed: int = 0
                    ) -> list[pathlib.Path]:
  """Predicts and draws the given windows (record indices) of a split."""
  from goalnet_jax import evaluate, predict
  predictor = predict.Predictor(checkpoint, num_samples=num_samples, ttst=ttst, seed=seed)
  name = dataset or predictor.config.data.name
  height, width = predictor.image_size
  if data_root is not None or (name == 'synthetic' and data_dir is None):
    all_boxes = evaluate.annotation_windows(name, data_root, split)
    bad = [i for i in windows if not 0 <= i < len(all_boxes)]
    if bad:
      raise VisualizeError(f'--windows: {bad[0]} out of range (split has {len(all_boxes)})')
    items = [(i, all_boxes[i], None) for i in windows]
  else:
    items = list(_windows_with_scenes(predictor, name, split,
                                      data_dir or predictor.config.data.data_dir, set(windows)))
  if predictor.uses_scene and any(scene is None for _, _, scene in items):
    raise VisualizeError('this model needs scenes: use --data-dir with records built from clips')
  written = []
  for index, boxes, scene in items:
    scenes = None if scene is None else np.asarray(scene)[None]
    out = predictor(np.asarray(boxes[None, :15], np.float32), scenes,
                    rng=evaluate.window_keys(seed, 0, np.array([index])))
    scene_bgr = None
    if scene is not None:
      # The canvas holds the frame resized by s at its top-left; blow that part back up.
      h, w = round(height * predictor.scale), round(width * predictor.scale)
      rgb = cv2.resize(np.asarray(scene)[:h, :w], (width, height), interpolation=cv2.INTER_LINEAR)
      scene_bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    image = draw(boxes[:15], out['centers'][0], out['boxes'][0], boxes[15:],
                 scene_bgr=scene_bgr, image_size=(height, width))
    written.append(write_png(pathlib.Path(out_dir) / f'{split}_{index:06d}.png', image))
  return written


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--out-dir', required=True)
  parser.add_argument('--input', help='tracks JSON given to the predict CLI')
  parser.add_argument('--predictions', help='its predictions JSON')
  parser.add_argument('--checkpoint', help='predict windows of a split with this model')
  parser.add_argument('--windows', type=int, nargs='+', default=[0], help='record indices')
  parser.add_argument('--split', default='test', choices=['train', 'val', 'test'])
  parser.add_argument('--dataset')
  parser.add_argument('--data-root', help='parse annotations (blank canvas)')
  parser.add_argument('--data-dir', help='TFDS records (scenes when built from clips)')
  parser.add_argument('--num-samples', type=int, default=20)
  parser.add_argument('--no-ttst', action='store_true')
  parser.add_argument('--seed', type=int, default=0)
  args = parser.parse_args(argv)
  from data_prep import common as data_common
  from goalnet_jax import checkpoints, evaluate, predict
  try:
    if args.checkpoint:
      written = from_checkpoint(args.checkpoint, args.windows, args.out_dir, split=args.split,
                                dataset=args.dataset, data_root=args.data_root,
                                data_dir=args.data_dir, num_samples=args.num_samples,
                                ttst=not args.no_ttst, seed=args.seed)
    elif args.input and args.predictions:
      written = from_files(args.input, args.predictions, args.out_dir)
    else:
      raise VisualizeError('pass --checkpoint, or --input and --predictions')
  except (VisualizeError, predict.PredictInputError, evaluate.EvaluationError,
          checkpoints.CheckpointError, data_common.DatasetError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  print(f'wrote {len(written)} PNG files to {args.out_dir}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
