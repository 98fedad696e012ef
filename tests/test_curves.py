"""Learning-curve PNGs from training workdirs."""

from __future__ import annotations

import json

import cv2
import ml_collections
import pytest

from goalnet_jax import checkpoints, curves


def _workdir(path, records):
  config = ml_collections.ConfigDict({'train': {'batch_size': 8}})
  checkpoints.save_config(config, path)
  (path / checkpoints.METRICS_FILE).write_text(''.join(json.dumps(r) + '\n' for r in records))
  return path


def test_reads_windows_seen_and_writes_png(tmp_path):
  run = _workdir(tmp_path / 'run', [
      {'step': 10, 'epoch': 0, 'train_loss': 2.5},
      {'step': 20, 'epoch': 0, 'train_loss': 2.0},
      {'step': 20, 'epoch': 0, 'val_loss': 2.1, 'cmse': 5000.0, 'cfmse': 9000.0,
       'score_cmse': 700.0, 'score_cfmse': 1500.0, 'score_cv_cmse': 900.0},
      # Resumed from the step-10 checkpoint: step 20 again; then the bbox stage's own epochs.
      {'step': 20, 'epoch': 0, 'train_loss': 1.9},
      {'step': 30, 'epoch': 0, 'train_loss': 1.5},
      {'step': 1, 'stage': 'bbox', 'epoch': 0, 'train_loss': 40.0}])
  data = curves.read_run(run)
  assert data == {'train_loss': [(80, 2.5), (160, 1.9), (240, 1.5)], 'cmse': [(160, 5000.0)],
                  'score_cmse': [(160, 700.0)], 'score_cv_cmse': [(160, 900.0)]}
  output = tmp_path / 'out' / 'curves.png'
  assert curves.main([f'{run}=mine', '--output', str(output), '--baseline-cmse', '1569',
                      '--target-cmse', '146']) == 0
  image = cv2.imread(str(output))
  assert image is not None and image.shape[0] > 100 and image.shape[1] > 100
  # Without scored records the best-of-20 panel is left out: a narrower picture.
  unscored = _workdir(tmp_path / 'unscored', [{'step': 10, 'train_loss': 2.5},
                                              {'step': 10, 'cmse': 5000.0}])
  narrow = tmp_path / 'out' / 'narrow.png'
  assert curves.main([str(unscored), '--output', str(narrow)]) == 0
  assert cv2.imread(str(narrow)).shape[1] < image.shape[1]


def test_missing_or_malformed_metrics_are_one_line_errors(tmp_path, capsys):
  assert curves.main([str(tmp_path / 'nowhere'), '--output', str(tmp_path / 'x.png')]) == 2
  assert 'metrics.jsonl: no such file' in capsys.readouterr().err
  run = _workdir(tmp_path / 'bad', [{'step': 1, 'train_loss': 1.0}])
  (run / checkpoints.METRICS_FILE).write_text('{"step": 1, "train_loss": 1.0}\nnot json\n')
  with pytest.raises(curves.CurvesError, match=r'metrics.jsonl:2: not JSON'):
    curves.read_run(run)
