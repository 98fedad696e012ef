"""Helpers shared by several test modules (plain functions; fixtures live in conftest.py)."""

from __future__ import annotations

import json
import pathlib

import jax.numpy as jnp
import ml_collections
import numpy as np

from goalnet_jax import checkpoints, geometry, models

TINY_IMAGE_SIZE = (1080, 1920)
TINY_SCALE = 0.05  # 54x96 -> canvas 64x96
TINY_CANVAS = geometry.padded_size(*TINY_IMAGE_SIZE, TINY_SCALE)

# The one rule for comparing TTST predictions of two compiled programs (a checkpoint and its
# exported file, chunked and whole decoding, oneDNN's and XLA's convolutions, two batch sizes).
# TTST goals are k-means centres of sampled pixels: the programs may round a distance
# differently and so assign a pixel at a near-tie to the other centre, which moves that centre
# by a few thousandths of a pixel (seen: 289.5217 against 289.5290 px on one CI machine, and
# 529.8334 against 529.8405 on an AVX2-only EPYC), and the move carries into the decoded
# centres and boxes. A tenth of an original pixel is well above such a move and far below the
# distance between two goals of one track (tens to hundreds of pixels). A goal's probability
# is the map's mass nearest to it, so the same flip moves one pixel's share of that mass
# between two goals: at most the largest pixel's probability, under a hundredth on the maps of
# these tests.
GOAL_ATOL = 0.1  # original px: goals, centres, boxes
PROBABILITY_ATOL = 0.01


def assert_same_predictions(got, want, keys=('goals', 'centers', 'boxes', 'probabilities')):
  """``got`` and ``want`` (mappings of arrays) equal under the rule above, for ``keys`` that
  ``want`` has."""
  for key in keys:
    if key in want:
      atol = PROBABILITY_ATOL if key == 'probabilities' else GOAL_ATOL
      np.testing.assert_allclose(np.asarray(got[key]), np.asarray(want[key]), rtol=0,
                                 atol=atol, err_msg=key)


def make_workdir(path: pathlib.Path, *, with_bbox: bool = True, scene: str = 'none',
                 kind: str = 'goalnet') -> pathlib.Path:
  """A training workdir holding a random smallest GoalNet (no ASPP, attention gates or
  normalisation layers: its programs compile fastest), or GoalNet-Det with ``kind='det'``, and
  bbox module; ``scene`` is its ``model.scene``: 'none' (trajectory-only), 'rgb' or 'features'
  (ConvNeXt-T trunk + head). The released model's tests cover the full trajectory module."""
  model = {'kind': kind, 'scene': scene, 'aspp': False, 'attention': False, 'norm': 'none',
           'dtype': 'float32'}
  if kind == 'det':
    model['downsample'] = 'max'
  config = ml_collections.ConfigDict({
      'data': {'name': 'jaad', 'scale': TINY_SCALE, 'image_size': list(TINY_IMAGE_SIZE)},
      'model': model})
  checkpoints.save_config(config, path)
  module = checkpoints.model_from_config(config)
  variables = models.random_variables(
      module, *models.init_inputs(module, *TINY_CANVAS, with_scene=scene != 'none'),
      kernel_std=None)
  items = [(checkpoints.BEST_DIR, variables)]
  if with_bbox:
    bbox_variables = models.random_variables(models.BBoxWH(), jnp.zeros((1, models.BBOX_IN)))
    items.append((checkpoints.BBOX_DIR, bbox_variables))
  for name, item in items:
    mngr = checkpoints.manager(path / name, max_to_keep=1, best_metric='cmse', async_save=False)
    checkpoints.save(mngr, 1, 'variables', item, {}, metrics={'cmse': 1.0})
    mngr.wait_until_finished()
    mngr.close()
  return path


def write_walker_input(path: pathlib.Path) -> pathlib.Path:
  """A predict input file of one pedestrian walking right at 6 px a frame in a 1920x1080 frame:
  15 boxes 50x120, the last at x1 = 984."""
  boxes = [[900 + 6 * t, 600, 950 + 6 * t, 720] for t in range(15)]
  path.write_text(json.dumps({'image_size': [1080, 1920],
                              'tracks': [{'id': 'walker', 'boxes': boxes}]}))
  return path
