"""The GoalNet-Det shipped in checkpoints/jaad_det works after install: the one-future model."""

from __future__ import annotations

import json

import jax
import numpy as np

from goalnet_jax import checkpoints, evaluate, predict
from tests import helpers
from tests.conftest import REPO_ROOT

RELEASED = REPO_ROOT / 'checkpoints' / 'jaad_det'
GOALNET = REPO_ROOT / 'checkpoints' / 'jaad_trajectory_only'


def _count(tree) -> int:
  return sum(np.size(x) for x in jax.tree.leaves(tree))


def test_loads_with_the_spec_parameter_counts_and_the_shared_bbox_module():
  size = sum(f.stat().st_size for f in RELEASED.rglob('*') if f.is_file())
  assert size <= 8 * 2**20, size
  config, variables, bbox = checkpoints.load_for_inference(RELEASED)
  assert config.data.name == 'jaad' and config.model.kind == 'det'
  assert config.model.scene == 'none' and config.model.downsample == 'max'
  # SPEC §4b: max-pool encoder 228,672 + decoder 915,410, less the 6 scene input channels of
  # the first 3x3 conv (6 x 9 x 32 weights) that a trajectory-only model lacks.
  assert _count(variables['params']) == 228_672 - 6 * 9 * 32 + 915_410
  # The bbox module learns from ground-truth boxes only: GoalNet's, value for value.
  _, _, goalnet_bbox = checkpoints.load_for_inference(GOALNET)
  jax.tree.map(np.testing.assert_array_equal, bbox, goalnet_bbox)


def test_one_future_below_constant_velocity_on_real_test_windows(jaad_root, tmp_path):
  common = ['--data-root', str(jaad_root), '--split', 'test', '--subset', '64',
            '--subset-seed', '1', '--batch-size', '16']
  assert evaluate.main(['--checkpoint', str(RELEASED), '--output', str(tmp_path / 'det')]
                       + common) == 0
  assert evaluate.main(['--baseline', 'cv', '--dataset', 'jaad', '--output',
                        str(tmp_path / 'cv')] + common) == 0
  det = json.loads((tmp_path / 'det.json').read_text())
  cv = json.loads((tmp_path / 'cv.json').read_text())['metrics']
  assert det['method'] == 'GoalNet-Det (none, one future)'
  assert det['metrics']['num_windows'] == cv['num_windows'] == 64
  assert det['metrics']['cmse'] < cv['cmse'], (det['metrics'], cv)


def test_predict_cli_gives_one_future_of_probability_one(tmp_path):
  tracks = helpers.write_walker_input(tmp_path / 'tracks.json')
  out = tmp_path / 'preds.json'
  assert predict.main(['--checkpoint', str(RELEASED), '--input', str(tracks), '--output',
                       str(out)]) == 0
  prediction = json.loads(out.read_text())['predictions'][0]
  future = np.asarray(prediction['boxes'])
  assert prediction['probabilities'] == [1.0] and future.shape == (1, 45, 4)
  # Walking on at 6 px per frame puts the last box's x1 at 984 + 45 * 6 = 1254; the future
  # walks on to the right and stays in the image.
  assert 984 < future[0, -1, 0] < 1920 and np.all(np.diff(future[0, :, 0]) > -5)
