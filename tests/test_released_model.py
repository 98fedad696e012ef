"""The trained JAAD model shipped in checkpoints/jaad_trajectory_only works after install."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from goalnet_jax import checkpoints, evaluate, predict
from tests import helpers
from tests.conftest import REPO_ROOT

pytestmark = pytest.mark.optimized_xla  # best of 20 with TTST on 16 real windows

RELEASED = REPO_ROOT / 'checkpoints' / 'jaad_trajectory_only'


def test_loads_within_size_limit():
  size = sum(f.stat().st_size for f in RELEASED.rglob('*') if f.is_file())
  assert size <= 15 * 2**20, size
  config, variables, bbox = checkpoints.load_for_inference(RELEASED)
  assert config.data.name == 'jaad' and config.model.scene == 'none'
  assert bbox is not None
  count = lambda tree: sum(np.size(x) for x in jax.tree.leaves(tree))
  # SPEC §4: encoder + goal decoder + trajectory decoder, less the 6 scene input channels of
  # the encoder's first 3x3 conv (6 x 9 x 32 weights) that a trajectory-only model lacks.
  assert count(variables['params']) == 286_784 - 6 * 9 * 32 + 915_410 + 929_200
  assert count(bbox['params']) == 173_970


def test_beats_constant_velocity_on_real_test_windows(jaad_root, tmp_path):
  common = ['--data-root', str(jaad_root), '--split', 'test', '--subset', '16',
            '--subset-seed', '1', '--batch-size', '8']
  assert evaluate.main(['--checkpoint', str(RELEASED), '--nll-samples', '0',
                        '--output', str(tmp_path / 'model')] + common) == 0
  assert evaluate.main(['--baseline', 'cv', '--dataset', 'jaad', '--output',
                        str(tmp_path / 'cv')] + common) == 0
  model = json.loads((tmp_path / 'model.json').read_text())['metrics']
  cv = json.loads((tmp_path / 'cv.json').read_text())['metrics']
  assert model['num_windows'] == cv['num_windows'] == 16
  assert model['cmse'] < cv['cmse'] and model['mse_45'] < cv['mse_45'], (model, cv)


def test_predict_cli_on_a_walking_track(tmp_path):
  tracks = helpers.write_walker_input(tmp_path / 'tracks.json')
  out = tmp_path / 'preds.json'
  assert predict.main(['--checkpoint', str(RELEASED), '--input', str(tracks), '--output',
                       str(out), '--batch-size', '8']) == 0  # the scoring test's program
  future = np.asarray(json.loads(out.read_text())['predictions'][0]['boxes'])
  assert future.shape == (20, 45, 4) and np.isfinite(future).all()
  # Walking on at 6 px per frame puts the last box's x1 at 984 + 45 * 6 = 1254. The first future
  # (the most probable, probability 0.115 of the 20; the shipped model's ends 69 px short) lands
  # near it, so does the best of the 20, and none leaves the image (seed 0; the 40k model, the
  # one shipped before and the shipped one: the best within 1 / 11 / 17 px; the shipped one's
  # x1 in 665-1652).
  final_x1 = future[:, -1, 0]
  last_x1 = json.loads(tracks.read_text())['tracks'][0]['boxes'][-1][0]
  walked_on = last_x1 + 45 * 6
  assert abs(final_x1[0] - walked_on) < 100, final_x1[0]
  assert np.abs(final_x1 - walked_on).min() < 50, final_x1
  assert ((final_x1 >= 0) & (future[:, -1, 2] <= 1920)).all(), future[:, -1]


def test_the_anneal_stage_config_starts_from_the_continued_first_stage():
  from configs import jaad_cpu_anneal
  from goalnet_jax import train_state
  config = jaad_cpu_anneal.get_config()
  start, variables, _ = checkpoints.load_for_inference(REPO_ROOT / config.init.checkpoint)
  assert checkpoints.model_from_config(start) == checkpoints.model_from_config(config)
  assert start.data.scale == config.data.scale
  _, shipped, _ = checkpoints.load_for_inference(RELEASED)
  assert jax.tree.structure(variables) == jax.tree.structure(shipped)
  schedule = train_state.learning_rate_schedule(config)
  np.testing.assert_allclose([schedule(s) for s in (0, 100, 550, 1000)],
                             [2e-6, 2e-4, 1e-4, 0.0], rtol=1e-5, atol=1e-12)
  # The shipped model is that run's last update, annealed to 0.
  step, meta = checkpoints.latest_meta(RELEASED / checkpoints.BEST_DIR)
  assert step == config.train.num_train_steps and meta['metrics']['lr'] == 0.0
  # The start is update 2,000 of the first stage continued at a flat 2e-4.
  step, meta = checkpoints.latest_meta(REPO_ROOT / config.init.checkpoint / checkpoints.BEST_DIR)
  assert step == 2000 and meta['metrics']['lr'] == pytest.approx(2e-4)
  assert start.init.checkpoint == 'checkpoints/jaad_trajectory_only_40k'
  first = checkpoints.load_config(REPO_ROOT / start.init.checkpoint)
  assert checkpoints.model_from_config(first) == checkpoints.model_from_config(start)
  flat = train_state.learning_rate_schedule(start)
  np.testing.assert_allclose([flat(s) for s in (100, 1000, 2000)], 2e-4, rtol=1e-5)
