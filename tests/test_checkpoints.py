"""Exporting the inference part of a training workdir."""

from __future__ import annotations

import jax
import numpy as np

from goalnet_jax import checkpoints
from helpers import make_workdir


def test_export_keeps_the_model_and_drops_training_state(tmp_path, capsys):
  source = make_workdir(tmp_path / 'run')
  (source / checkpoints.METRICS_FILE).write_text('{"step": 1, "train_loss": 2.0}\n')
  (source / checkpoints.PERIODIC_DIR).mkdir()
  dest = tmp_path / 'shared' / 'model'
  assert checkpoints.main(['export', str(source), str(dest), '--data-dir', 'data/tfds']) == 0
  assert 'MiB' in capsys.readouterr().out
  assert sorted(p.name for p in dest.iterdir()) == [
      checkpoints.BBOX_DIR, checkpoints.BEST_DIR, checkpoints.CONFIG_FILE,
      checkpoints.METRICS_FILE]
  config, variables, bbox = checkpoints.load_for_inference(dest)
  want_config, want_variables, want_bbox = checkpoints.load_for_inference(source)
  assert config.data.data_dir == 'data/tfds' and config.model == want_config.model
  jax.tree.map(np.testing.assert_array_equal, (variables, bbox), (want_variables, want_bbox))
  # An existing destination is never overwritten.
  assert checkpoints.main(['export', str(source), str(dest)]) == 2
  assert 'already exists' in capsys.readouterr().err
