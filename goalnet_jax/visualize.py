"""Pictures of predictions like the paper's Fig. 6 and 7, written as PNG with OpenCV.

Observed centres and the last observed box in cyan, the ground-truth future centres and final box
in red, the K predicted centre tracks in green, and the K sampled goals as white dots. When the
futures come with their probabilities (``predict`` JSON, ``Predictor``), each is drawn with an
opacity of its probability over the most probable one's (at least ``FAINTEST_OPACITY``, so that
none vanishes), the most probable opaque and boldest, with its final box and its probability;
without them (prediction files from before the ranking), all are opaque and the final box is the
best prediction's (the one closest to the ground truth by C_MSE; without ground truth,
prediction 0). A legend in the top-left corner names them. The background is the scene frame, or
a dark blank canvas.

``--goal-heatmap`` (with ``--checkpoint``) lays the step-45 goal heatmap under the tracks, as in
the paper's Fig. 6: the sigmoid of the goal decoder's last map, which the goals are sampled from,
scaled to its maximum and drawn as a translucent colour map (transparent where it is near 0).

Command line::

  # From the files of the predict CLI (a track may carry "future": 45 ground-truth boxes):
  python -m goalnet_jax.visualize --input tracks.json --predictions preds.json --out-dir pics
  # Predict and draw windows of a split (scenes from the TFDS records when they have them):
  python -m goalnet_jax.visualize --checkpoint workdir/jaad --windows 0 100 200 --out-dir pics \\
      [--split test] [--data-root data/JAAD | --data-dir data/tfds] [--goal-heatmap]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Any, Sequence

import cv2
import numpy as np

from goalnet_jax import geometry

OBSERVED = (255, 255, 0)  # BGR cyan
TRUTH = (0, 0, 255)  # BGR red
PREDICTED = (0, 255, 0)  # BGR green
GOAL = (255, 255, 255)  # BGR white
BLANK = (40, 40, 40)
HEATMAP_COLORMAP = cv2.COLORMAP_PLASMA  # blue-purple-yellow: apart from the track colours
HEATMAP_OPACITY = 0.7  # at the heatmap's maximum
FAINTEST_OPACITY = 0.15  # of a future far less probable than the most probable one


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


def _dot(image: np.ndarray, point: np.ndarray, color, radius: int) -> None:
  center = tuple(int(v) for v in np.round(point))
  cv2.circle(image, center, radius + 1, (0, 0, 0), -1, cv2.LINE_AA)
  cv2.circle(image, center, radius, color, -1, cv2.LINE_AA)


def _heatmap_colours(values: np.ndarray) -> np.ndarray:
  """(..., 3) uint8 BGR colours of values in [0, 1]."""
  levels = np.round(np.clip(values, 0.0, 1.0) * 255).astype(np.uint8)
  return cv2.applyColorMap(levels.reshape(-1, 1), HEATMAP_COLORMAP).reshape(*values.shape, 3)


def overlay_heatmap(image: np.ndarray, heatmap: np.ndarray) -> np.ndarray:
  """``image`` with ``heatmap`` (any size, resized to the image) as a translucent colour map.

  The map is divided by its maximum; the opacity grows with the value, so the picture shows
  through where the map is near 0.
  """
  height, width = image.shape[:2]
  values = cv2.resize(np.asarray(heatmap, np.float32), (width, height),
                      interpolation=cv2.INTER_LINEAR)
  values = values / max(float(values.max()), 1e-12)
  alpha = (HEATMAP_OPACITY * values)[..., None]
  blended = image * (1 - alpha) + _heatmap_colours(values) * alpha
  return np.round(blended).astype(np.uint8)


def draw_legend(image: np.ndarray, entries: Sequence[tuple[str, Any]]) -> None:
  """Draws ``(label, colour)`` entries in the top-left corner, in place.

  A colour is a BGR tuple (drawn as a line), ``'dot'`` (a goal dot) or ``'heatmap'`` (a strip
  of the heatmap colours).
  """
  font, scale = cv2.FONT_HERSHEY_SIMPLEX, max(0.35, image.shape[0] / 1400)
  thickness = max(1, round(image.shape[0] / 700))
  (_, text_height), baseline = cv2.getTextSize('Ag', font, scale, thickness)
  row = text_height + baseline + max(2, text_height // 2)
  swatch = 2 * text_height
  margin = max(4, text_height // 2)
  text_width = max(cv2.getTextSize(label, font, scale, thickness)[0][0] for label, _ in entries)
  x2, y2 = 3 * margin + swatch + text_width, 2 * margin + row * len(entries)
  # A translucent dark panel keeps the labels readable on any scene.
  panel = image[:y2, :x2]
  panel[:] = (panel * 0.35 + np.asarray(BLANK) * 0.65).astype(np.uint8)
  for i, (label, colour) in enumerate(entries):
    y = margin + i * row + row // 2
    x = margin
    if colour == 'dot':
      _dot(image, np.array([x + swatch / 2, y]), GOAL, max(2, text_height // 3))
    elif colour == 'heatmap':
      strip = _heatmap_colours(np.linspace(0.0, 1.0, swatch))[None]
      image[y - text_height // 2:y + text_height // 2 + 1, x:x + swatch] = strip
    else:
      cv2.line(image, (x, y), (x + swatch, y), colour, max(2, thickness + 1), cv2.LINE_AA)
    cv2.putText(image, label, (x + swatch + margin, y + text_height // 2), font, scale,
                (255, 255, 255), thickness, cv2.LINE_AA)


def best_prediction(pred_centers: np.ndarray, gt_boxes: np.ndarray | None) -> int:
  """Index of the prediction with the smallest centre MSE to the truth (0 without truth)."""
  if gt_boxes is None:
    return 0
  return int(np.argmin(np.square(pred_centers - _centers(gt_boxes)[None]).mean(axis=(1, 2))))


def draw(obs_boxes: np.ndarray, pred_centers: np.ndarray, pred_boxes: np.ndarray,
         gt_boxes: np.ndarray | None = None, *, goals: np.ndarray | None = None,
         probabilities: np.ndarray | None = None, goal_heatmap: np.ndarray | None = None,
         scene_bgr: np.ndarray | None = None, image_size: Sequence[int] = (1080, 1920),
         legend: bool = True) -> np.ndarray:
  """One picture.

  Args:
    obs_boxes: (15, 4) observed boxes, original pixels.
    pred_centers: (K, 45, 2) predicted centres.
    pred_boxes: (K, 45, 4) predicted boxes.
    gt_boxes: (45, 4) ground-truth future boxes, or None.
    goals: (K, 2) sampled goals, or None.
    probabilities: (K,) the predictions' probabilities, or None.
    goal_heatmap: step-45 goal probabilities covering the picture (any resolution), or None.
    scene_bgr: (H, W, 3) uint8 frame, or None for a blank canvas of ``image_size``.
    image_size: (height, width) of the blank canvas.
    legend: name the colours in the top-left corner.

  Returns:
    (H, W, 3) uint8 BGR image.
  """
  if scene_bgr is None:
    image = np.empty((*image_size, 3), np.uint8)
    image[:] = BLANK
  else:
    image = scene_bgr.copy()
  if goal_heatmap is not None:
    image = overlay_heatmap(image, goal_heatmap)
  draw_tracks(image, obs_boxes, pred_centers, pred_boxes, gt_boxes, goals=goals,
              probabilities=probabilities)
  if legend:
    draw_legend(image, legend_entries(len(pred_centers), truth=gt_boxes is not None,
                                      goals=goals is not None,
                                      heatmap=goal_heatmap is not None,
                                      ranked=probabilities is not None))
  return image


def line_thickness(image: np.ndarray) -> int:
  """Track line width for an image of this height."""
  return max(2, round(image.shape[0] / 360))


def bold_thickness(image: np.ndarray) -> int:
  """Line width of the most probable prediction: twice the other predictions'."""
  return 2 * max(2, line_thickness(image) - 1)


def _label(image: np.ndarray, text: str, box: np.ndarray, color) -> None:
  """``text`` above the top-left corner of ``box``, outlined in black to read on any scene."""
  font, scale = cv2.FONT_HERSHEY_SIMPLEX, max(0.4, image.shape[0] / 1800)
  thickness = max(1, round(image.shape[0] / 900))
  x, y = int(round(box[0])), int(round(box[1])) - 4
  cv2.putText(image, text, (x, y), font, scale, (0, 0, 0), thickness + 2, cv2.LINE_AA)
  cv2.putText(image, text, (x, y), font, scale, color, thickness, cv2.LINE_AA)


def future_opacities(probabilities: np.ndarray) -> np.ndarray:
  """(K,) the opacity of each future: its probability over the largest, at least
  ``FAINTEST_OPACITY``."""
  probabilities = np.asarray(probabilities, np.float64)
  return np.clip(probabilities / max(float(probabilities.max()), 1e-12), FAINTEST_OPACITY, 1.0)


def _translucent_polylines(image: np.ndarray, tracks: np.ndarray, opacities: Sequence[float],
                           thicknesses: Sequence[int], color) -> None:
  """Draws the (K, M, 2) polylines ``tracks`` in ``color``, each with its opacity and
  thickness, in place; where they cross, the later one is on top.

  The lines go into one alpha mask covering their bounding box, blended into the image once:
  blending the image once per line would cost K image-sized blends per track of a video frame.
  """
  height, width = image.shape[:2]
  margin = max(thicknesses)
  points = np.round(tracks).astype(np.int32)
  x1, y1 = corner = np.maximum(points.min(axis=(0, 1)) - margin, 0)
  x2, y2 = np.minimum(points.max(axis=(0, 1)) + margin + 1, (width, height))
  if x1 >= x2 or y1 >= y2:
    return  # wholly outside the image
  mask = np.zeros((y2 - y1, x2 - x1), np.uint8)
  for pts, opacity, thickness in zip(points - corner, opacities, thicknesses):
    # Anti-aliased edges mix into what is under them, as they would in colour.
    cv2.polylines(mask, [pts.reshape(-1, 1, 2)], False, int(round(255 * opacity)), thickness,
                  cv2.LINE_AA)
  weights = mask.astype(np.float32) / 255
  region = image[y1:y2, x1:x2]
  # One pass in C: the same blend in numpy floats took 3-4 times as long.
  region[:] = cv2.blendLinear(np.full_like(region, color), region, weights, 1 - weights)


def draw_observed(image: np.ndarray, obs_boxes: np.ndarray) -> None:
  """The observed centres and the last observed box of one track, in place."""
  thick = line_thickness(image)
  _polyline(image, _centers(obs_boxes), OBSERVED, thick)
  _box(image, obs_boxes[-1], OBSERVED, thick)


def draw_tracks(image: np.ndarray, obs_boxes: np.ndarray, pred_centers: np.ndarray,
                pred_boxes: np.ndarray, gt_boxes: np.ndarray | None = None, *,
                goals: np.ndarray | None = None, probabilities: np.ndarray | None = None
                ) -> None:
  """One track's observed boxes, predictions (K centre tracks; with probabilities each with the
  opacity ``future_opacities`` gives it, the most probable boldest, with its final box and
  probability; without, all opaque, with the final box of the best), ground truth and goals
  drawn on ``image`` in place (arguments as ``draw``)."""
  thick = line_thickness(image)
  if probabilities is None:
    shown = best_prediction(pred_centers, gt_boxes)
    for track in pred_centers:
      _polyline(image, track, PREDICTED, max(2, thick - 1))
  else:
    shown = int(np.argmax(probabilities))
    opacities = future_opacities(probabilities)
    # The least probable first, so that the more probable are on top where lines cross; the
    # most probable last of all (argmax takes the first of equal probabilities).
    order = [k for k in np.argsort(opacities, kind='stable') if k != shown] + [shown]
    _translucent_polylines(image, pred_centers[order], opacities[order],
                           [max(2, thick - 1)] * (len(order) - 1) + [bold_thickness(image)],
                           PREDICTED)
  _box(image, pred_boxes[shown, -1], PREDICTED, thick)
  if probabilities is not None:
    _label(image, f'{probabilities[shown]:.0%}', pred_boxes[shown, -1], PREDICTED)
  if gt_boxes is not None:
    _polyline(image, np.concatenate([_centers(obs_boxes[-1:]), _centers(gt_boxes)]), TRUTH,
              thick)
    _box(image, gt_boxes[-1], TRUTH, thick)
  draw_observed(image, obs_boxes)
  for goal in [] if goals is None else goals:
    _dot(image, goal, GOAL, thick)


def legend_entries(num_predictions: int, *, truth: bool = False, goals: bool = False,
                   heatmap: bool = False, ranked: bool = False) -> list[tuple[str, Any]]:
  """The ``draw_legend`` entries of what ``draw_tracks`` drew (``ranked``: with the
  predictions' probabilities)."""
  entries = [('observed', OBSERVED)]
  if truth:
    entries.append(('ground truth', TRUTH))
  label = f'{num_predictions} prediction{"s" if num_predictions != 1 else ""}'
  if ranked and num_predictions > 1:
    label += ' (opacity: probability)'
  entries.append((label, PREDICTED))
  if goals:
    entries.append(('goals', 'dot'))
  if heatmap:
    entries.append(('goal heatmap (step 45)', 'heatmap'))
  return entries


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
    goals, probabilities = pred.get('goals'), pred.get('probabilities')
    image = draw(obs, np.asarray(pred['centers']), np.asarray(pred['boxes']), gt,
                 goals=None if goals is None else np.asarray(goals),
                 probabilities=None if probabilities is None else np.asarray(probabilities),
                 scene_bgr=scene_bgr, image_size=image_size)
    written.append(write_png(pathlib.Path(out_dir) / f'{n:04d}_{_safe_name(track_id)}.png',
                             image))
  return written


# --- From a checkpoint and a split ---------------------------------------------------------


def _frame_part(canvas_image: np.ndarray, scale: float, image_size: Sequence[int]) -> np.ndarray:
  """The frame resized by s at the top-left of a heatmap canvas, blown back up to
  ``image_size`` (height, width)."""
  height, width = image_size
  h, w = geometry.scaled_size(height, width, scale)
  return cv2.resize(np.asarray(canvas_image)[:h, :w], (width, height),
                    interpolation=cv2.INTER_LINEAR)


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
                    num_samples: int | None = None, ttst: bool = True,
                    ttst_threshold: float | None = None, seed: int = 0,
                    goal_heatmap: bool = False) -> list[pathlib.Path]:
  """Predicts and draws the given windows (record indices) of a split (with the step-45 goal
  heatmap under the tracks when ``goal_heatmap``), K = ``num_samples`` futures (None: the model
  kind's, 20 for GoalNet, 1 for GoalNet-Det). Window r is sampled with the seed
  ``sampling.window_seeds(seed, [r])`` of its best-of-K draws in ``evaluate``; TTST's
  threshold is ``ttst_threshold`` (None: the model's dataset setting)."""
  from goalnet_jax import predict, predictor as predictors, sampling
  from goalnet_jax.windows import annotation_windows
  predict.check_ttst_threshold(ttst_threshold, VisualizeError)
  predictor = predictors.Predictor(checkpoint, num_samples=num_samples, ttst=ttst, seed=seed,
                                   ttst_threshold=ttst_threshold)
  name = dataset or predictor.config.data.name
  height, width = predictor.image_size
  if data_root is not None or (name == 'synthetic' and data_dir is None):
    all_boxes = annotation_windows(name, data_root, split)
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
    obs = np.asarray(boxes[None, :15], np.float32)
    out = predictor(obs, scenes, seeds=sampling.window_seeds(seed, [index]))
    scene_bgr = None
    if scene is not None:
      scene_bgr = cv2.cvtColor(_frame_part(scene, predictor.scale, (height, width)),
                               cv2.COLOR_RGB2BGR)
    heatmap = None
    if goal_heatmap:
      heatmap = _frame_part(predictor.goal_heatmap(obs, scenes)[0], predictor.scale,
                            (height, width))
    image = draw(boxes[:15], out['centers'][0], out['boxes'][0], boxes[15:],
                 goals=out['goals'][0], probabilities=out['probabilities'][0],
                 goal_heatmap=heatmap, scene_bgr=scene_bgr, image_size=(height, width))
    written.append(write_png(pathlib.Path(out_dir) / f'{split}_{index:06d}.png', image))
  return written


def main(argv: Sequence[str] | None = None) -> int:
  from goalnet_jax import predict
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
  parser.add_argument('--num-samples', type=int,
                      help='with --checkpoint: K futures per window (default 20; a GoalNet-Det '
                      'checkpoint predicts one)')
  parser.add_argument('--no-ttst', action='store_true',
                      help='with --checkpoint: sample goals without TTST')
  parser.add_argument('--ttst-threshold', type=float,
                      help=f'with --checkpoint: {predict.TTST_THRESHOLD_HELP}')
  parser.add_argument('--seed', type=int, default=0,
                      help='with --checkpoint: window r (record index) is sampled with the key '
                      'of seed sampling.prediction_seeds(SEED, [r]), the best-of-K draws of '
                      'evaluate --seed SEED (default 0)')
  parser.add_argument('--goal-heatmap', action='store_true',
                      help='with --checkpoint: the step-45 goal heatmap under the tracks')
  args = parser.parse_args(argv)
  from data_prep import common as data_common
  from goalnet_jax import checkpoints, inference, windows
  try:
    if args.checkpoint:
      written = from_checkpoint(args.checkpoint, args.windows, args.out_dir, split=args.split,
                                dataset=args.dataset, data_root=args.data_root,
                                data_dir=args.data_dir, num_samples=args.num_samples,
                                ttst=not args.no_ttst, ttst_threshold=args.ttst_threshold,
                                seed=args.seed, goal_heatmap=args.goal_heatmap)
    elif args.goal_heatmap:
      raise VisualizeError('--goal-heatmap: needs --checkpoint (a predictions file has no '
                           'heatmap)')
    elif args.input and args.predictions:
      written = from_files(args.input, args.predictions, args.out_dir)
    else:
      raise VisualizeError('pass --checkpoint, or --input and --predictions')
  except (VisualizeError, predict.PredictInputError, inference.ModelKindError,
          windows.SplitError, checkpoints.CheckpointError, data_common.DatasetError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  print(f'wrote {len(written)} PNG files to {args.out_dir}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
