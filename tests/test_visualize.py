"""Pictures: the PNGs exist and show the observed (cyan), true (red) and predicted (green) tracks."""

from __future__ import annotations

import json

import cv2
import numpy as np

from goalnet_jax import visualize

IMAGE_SIZE = (180, 320)


def _scenario(k: int = 3):
  """Observed boxes walking right, a true future going on, K predictions fanning out."""
  t = np.arange(60, dtype=np.float64)[:, None]
  boxes = np.concatenate([40 + 3 * t, 60 + 0 * t, 60 + 3 * t, 100 + 0 * t], axis=1)
  spread = np.linspace(-1.0, 1.0, k)[:, None, None] * np.arange(1, 46)[None, :, None]
  pred_boxes = boxes[None, 15:] + np.concatenate([0 * spread, spread] * 2, axis=-1)
  pred_centers = (pred_boxes[..., :2] + pred_boxes[..., 2:]) / 2
  return boxes[:15], boxes[15:], pred_centers, pred_boxes


def _has(image: np.ndarray, bgr) -> bool:
  return bool((np.abs(image.astype(int) - bgr).sum(axis=-1) < 30).any())


def test_draw_colours_on_blank_canvas(tmp_path):
  obs, gt, centers, boxes = _scenario()
  image = visualize.draw(obs, centers, boxes, gt, image_size=IMAGE_SIZE)
  path = visualize.write_png(tmp_path / 'a.png', image)
  back = cv2.imread(str(path))
  assert back.shape == (*IMAGE_SIZE, 3)
  for colour in (visualize.OBSERVED, visualize.TRUTH, visualize.PREDICTED, visualize.BLANK):
    assert _has(back, colour), colour
  # The best prediction is the middle one (zero spread): it coincides with the truth.
  assert visualize.best_prediction(centers, gt) == 1


def test_cli_from_prediction_files_on_a_scene(tmp_path, capsys):
  obs, gt, centers, boxes = _scenario()
  scene = np.full((1080, 1920, 3), 128, np.uint8)
  cv2.imwrite(str(tmp_path / 'frame.png'), scene)
  tracks = {'image_size': [1080, 1920], 'tracks': [
      {'id': 'ped/1', 'boxes': obs.tolist(), 'future': gt.tolist(), 'scene': 'frame.png'},
      {'id': 'ped 2', 'boxes': obs.tolist()}]}
  preds = {'predictions': [{'id': t['id'], 'centers': centers.tolist(), 'boxes': boxes.tolist()}
                           for t in tracks['tracks']]}
  (tmp_path / 'tracks.json').write_text(json.dumps(tracks))
  (tmp_path / 'preds.json').write_text(json.dumps(preds))
  out = tmp_path / 'pics'
  code = visualize.main(['--input', str(tmp_path / 'tracks.json'), '--predictions',
                         str(tmp_path / 'preds.json'), '--out-dir', str(out)])
  assert code == 0
  first, second = sorted(out.glob('*.png'))
  assert first.name == '0000_ped_1.png' and second.name == '0001_ped_2.png'
  on_scene = cv2.imread(str(first))
  assert _has(on_scene, (128, 128, 128))
  for colour in (visualize.OBSERVED, visualize.TRUTH, visualize.PREDICTED):
    assert _has(on_scene, colour), colour
  blank = cv2.imread(str(second))
  assert not _has(blank, visualize.TRUTH) and _has(blank, visualize.PREDICTED)
  # Mismatched files: one line naming the file.
  preds['predictions'].pop()
  (tmp_path / 'preds.json').write_text(json.dumps(preds))
  code = visualize.main(['--input', str(tmp_path / 'tracks.json'), '--predictions',
                         str(tmp_path / 'preds.json'), '--out-dir', str(out)])
  err = capsys.readouterr().err.strip()
  assert code == 2 and 'preds.json: 1 predictions for 2 tracks' in err
