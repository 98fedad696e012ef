"""Pictures: the PNGs exist and show the observed (cyan), true (red) and predicted (green) tracks,
the goals, a legend and the goal heatmap."""

from __future__ import annotations

import json

import cv2
import numpy as np

from goalnet_jax import visualize

import helpers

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
  image = visualize.draw(obs, centers, boxes, gt, image_size=IMAGE_SIZE, legend=False)
  path = visualize.write_png(tmp_path / 'a.png', image)
  back = cv2.imread(str(path))
  assert back.shape == (*IMAGE_SIZE, 3)
  for colour in (visualize.OBSERVED, visualize.TRUTH, visualize.PREDICTED, visualize.BLANK):
    assert _has(back, colour), colour
  # The best prediction is the middle one (zero spread): it coincides with the truth.
  assert visualize.best_prediction(centers, gt) == 1


def test_legend_names_what_is_drawn():
  obs, gt, centers, boxes = _scenario()
  goals = centers[:, -1]
  size = (1080, 1920)  # the legend scales with the picture; this is the JAAD frame size
  shift = np.array([1000.0, 400.0])  # tracks away from the legend corner
  box_shift = np.tile(shift, 2)
  args = (obs + box_shift, centers + shift, boxes + box_shift, gt + box_shift)
  bare = visualize.draw(*args, goals=goals + shift, image_size=size, legend=False)
  with_legend = visualize.draw(*args, goals=goals + shift, image_size=size)
  changed = np.abs(with_legend.astype(int) - bare).sum(axis=-1) > 0
  rows, cols = np.nonzero(changed)
  # Only the top-left corner changes: white labels and a swatch of each colour.
  assert rows.max() < size[0] // 4 and cols.max() < size[1] // 4
  corner = with_legend[:rows.max() + 1, :cols.max() + 1]
  for colour in (visualize.OBSERVED, visualize.TRUTH, visualize.PREDICTED, (255, 255, 255)):
    assert _has(corner, colour), colour
  # Without ground truth the legend has no red entry.
  no_truth = visualize.draw(*args[:3], image_size=size)
  assert not _has(no_truth, visualize.TRUTH)


def test_the_most_probable_prediction_is_drawn_boldest():
  obs, gt, centers, boxes = _scenario()

  def width(image, track):
    """Drawn pixels in the image column through the middle of a predicted track."""
    x, y = np.round(centers[track, 25]).astype(int)
    column = image[max(0, y - 11):y + 12, x]
    return int((np.abs(column.astype(int) - visualize.BLANK).sum(axis=-1) > 0).sum())

  for top in (0, 2):
    probabilities = np.full(3, 0.2)
    probabilities[top] = 0.6
    image = visualize.draw(obs, centers, boxes, image_size=IMAGE_SIZE, legend=False,
                           probabilities=probabilities)
    others = [k for k in range(3) if k != top]
    assert width(image, top) > max(width(image, k) for k in others) > 0, top
  plain = visualize.draw(obs, centers, boxes, image_size=IMAGE_SIZE, legend=False)
  assert width(plain, 0) == width(plain, 2)


def _green_shift(image: np.ndarray, point: np.ndarray) -> float:
  """How far the pixel at ``point`` went from the blank canvas to the predictions' green (0:
  not at all, 1: all the way)."""
  x, y = np.round(point).astype(int)
  blank, green = np.asarray(visualize.BLANK, float), np.asarray(visualize.PREDICTED, float)
  return float((image[y, x] - blank) @ (green - blank) / ((green - blank) @ (green - blank)))


def test_each_future_is_drawn_with_the_opacity_of_its_probability():
  obs, gt, centers, boxes = _scenario()
  probabilities = np.array([0.1, 0.6, 0.3])  # the middle future the most probable
  image = visualize.draw(obs, centers, boxes, image_size=IMAGE_SIZE, legend=False,
                         probabilities=probabilities)
  # On each line (step 25: the lines 25 px apart), green in proportion to the probability
  # over the largest.
  shifts = [_green_shift(image, centers[k, 25]) for k in range(3)]
  np.testing.assert_allclose(shifts, [0.1 / 0.6, 1.0, 0.3 / 0.6], atol=0.02)
  np.testing.assert_allclose(visualize.future_opacities(probabilities), [1 / 6, 1.0, 0.5])
  # Where the lines meet (step 1: 1 px apart), the most probable one is on top.
  assert _green_shift(image, centers[0, 0]) > 0.98
  # A future far less probable than the first is faint, not gone.
  faint = visualize.draw(obs, centers, boxes, image_size=IMAGE_SIZE, legend=False,
                         probabilities=np.array([0.001, 0.989, 0.01]))
  assert abs(_green_shift(faint, centers[0, 25]) - visualize.FAINTEST_OPACITY) < 0.02
  # Away from the futures the picture is as it was.
  plain = np.empty_like(image)
  plain[:] = visualize.BLANK
  visualize.draw_observed(plain, obs)
  far = np.abs(np.arange(IMAGE_SIZE[0]) - centers[1, 0, 1]) > 70  # rows beyond the fan
  np.testing.assert_array_equal(image[far], plain[far])
  assert visualize.legend_entries(3, ranked=True)[1][0] == '3 predictions (opacity: probability)'


def test_equal_probabilities_give_equal_opacity():
  obs, gt, centers, boxes = _scenario()
  image = visualize.draw(obs, centers, boxes, image_size=IMAGE_SIZE, legend=False,
                         probabilities=np.full(3, 1 / 3))
  pixels = [tuple(image[y, x]) for x, y in np.round(centers[:, 25]).astype(int)]
  assert pixels == [visualize.PREDICTED] * 3


def test_futures_partly_or_wholly_outside_the_picture():
  obs, gt, centers, boxes = _scenario()
  probabilities = np.array([0.2, 0.5, 0.3])
  draw = lambda shift, p: visualize.draw(obs, centers + shift, boxes + np.tile(shift, 2),
                                         image_size=IMAGE_SIZE, legend=False, probabilities=p)
  partly = draw(np.array([150.0, 0.0]), probabilities)  # past the right edge from step 25
  assert _green_shift(partly, centers[1, 10] + [150.0, 0.0]) > 0.98
  np.testing.assert_array_equal(draw(np.array([5000.0, 0.0]), probabilities),
                                draw(np.array([5000.0, 0.0]), None))


def test_goals_are_dots_at_the_goals():
  obs, gt, centers, boxes = _scenario()
  goals = np.array([[20.0, 150.0], [300.0, 20.0], [300.0, 160.0]])
  image = visualize.draw(obs, centers, boxes, gt, goals=goals, image_size=IMAGE_SIZE,
                         legend=False)
  for x, y in goals.astype(int):
    assert tuple(image[y, x]) == visualize.GOAL
  assert not _has(visualize.draw(obs, centers, boxes, gt, image_size=IMAGE_SIZE, legend=False),
                  visualize.GOAL)


def test_goal_heatmap_overlay_colours_where_the_map_is_high():
  obs, gt, centers, boxes = _scenario()
  # Probabilities peaked at picture pixel (x 280, y 150), away from the tracks.
  yy, xx = np.mgrid[0:IMAGE_SIZE[0], 0:IMAGE_SIZE[1]]
  heatmap = 0.05 * np.exp(-((xx - 280) ** 2 + (yy - 150) ** 2) / (2 * 15.0 ** 2))
  draw = lambda m: visualize.draw(obs, centers, boxes, gt, goal_heatmap=m,
                                  image_size=IMAGE_SIZE, legend=False)
  plain, overlaid = draw(None), draw(heatmap)
  # At the maximum: the top colour of the map at full opacity over the background.
  top = visualize._heatmap_colours(np.ones(1))[0]
  want = (np.asarray(visualize.BLANK) * (1 - visualize.HEATMAP_OPACITY)
          + top * visualize.HEATMAP_OPACITY)
  np.testing.assert_allclose(overlaid[150, 280], want, atol=1)
  # Where the map is ~0 the picture shows through unchanged.
  np.testing.assert_array_equal(overlaid[:, :100], plain[:, :100])
  # A coarse map (the model's canvas) is resized to the picture: same place.
  coarse = draw(heatmap[5::10, 5::10])
  change = np.abs(coarse.astype(int) - plain).sum(axis=-1)
  y, x = np.unravel_index(np.argmax(change), change.shape)
  assert abs(y - 150) <= 10 and abs(x - 280) <= 10, (y, x)


def test_cli_from_a_checkpoint_with_the_goal_heatmap(tmp_path, capsys):
  workdir = helpers.make_workdir(tmp_path / 'workdir')
  common = ['--checkpoint', str(workdir), '--dataset', 'synthetic', '--windows', '3',
            '--num-samples', '4']
  assert visualize.main(common + ['--out-dir', str(tmp_path / 'plain')]) == 0
  assert visualize.main(common + ['--goal-heatmap', '--out-dir', str(tmp_path / 'heat')]) == 0
  plain = cv2.imread(str(tmp_path / 'plain' / 'test_000003.png'))
  heat = cv2.imread(str(tmp_path / 'heat' / 'test_000003.png'))
  assert plain.shape == heat.shape == (*helpers.TINY_IMAGE_SIZE, 3)
  assert (np.abs(heat.astype(int) - plain).sum(axis=-1) > 30).mean() > 0.01
  capsys.readouterr()
  assert visualize.main(['--input', 'tracks.json', '--predictions', 'preds.json',
                         '--goal-heatmap', '--out-dir', str(tmp_path)]) == 2
  err = capsys.readouterr().err.strip()
  assert err == 'error: --goal-heatmap: needs --checkpoint (a predictions file has no heatmap)'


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
