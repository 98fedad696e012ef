"""Exporting the inference part of a workdir; loading one from a read-only folder quietly."""

from __future__ import annotations

import logging
import os
import shutil
import stat

import jax
import numpy as np
import orbax.checkpoint as ocp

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


def test_export_keeps_the_ranking_of_a_score_ranked_best(tmp_path):
  source = make_workdir(tmp_path / 'run', with_bbox=False)
  _, variables, _ = checkpoints.load_for_inference(source)
  shutil.rmtree(source / checkpoints.BEST_DIR)
  meta = {'epoch': 1, 'metrics': {'cmse': 9.0, 'score_cmse': 3.0}, 'ranked_by': 'score_cmse'}
  with checkpoints.manager(source / checkpoints.BEST_DIR, max_to_keep=1,
                           best_metric='score_cmse', async_save=False) as mngr:
    checkpoints.save(mngr, 7, 'variables', variables, meta, metrics={'score_cmse': 3.0})
  dest = tmp_path / 'model'
  checkpoints.export_for_inference(source, dest)
  assert checkpoints.latest_meta(dest / checkpoints.BEST_DIR) == (7, meta)
  with checkpoints.manager(dest / checkpoints.BEST_DIR, max_to_keep=1,
                           best_metric='score_cmse', async_save=False) as mngr:
    assert mngr.best_step() == 7


def test_loading_a_read_only_checkpoint_logs_no_orbax_warnings(tmp_path, caplog, capfd):
  source = make_workdir(tmp_path / 'run')
  shared = tmp_path / 'shared' / 'model'
  shutil.copytree(source, shared)
  for path in (shared, *shared.rglob('*')):
    os.chmod(path, path.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
  warnings = lambda: [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
  caplog.set_level(logging.WARNING)
  # What the check would catch: a plain read-only Orbax manager warns.
  with ocp.CheckpointManager(shared / checkpoints.BEST_DIR,
                             options=ocp.CheckpointManagerOptions(read_only=True)):
    pass
  assert any(m.startswith('Given directory is read only') for m in warnings()), warnings()
  caplog.clear()
  capfd.readouterr()
  _, variables, bbox = checkpoints.load_for_inference(shared)
  printed = capfd.readouterr()
  assert not warnings()
  assert 'read only' not in printed.out + printed.err
  assert 'read_only' not in printed.out + printed.err
  _, want_variables, want_bbox = checkpoints.load_for_inference(source)
  jax.tree.map(np.testing.assert_array_equal, (variables, bbox), (want_variables, want_bbox))


def test_config_json_says_what_the_workdir_holds(tmp_path):
  config = checkpoints.load_config(make_workdir(tmp_path / 'goalnet', with_bbox=False))
  config.stage = 'bbox'
  checkpoints.save_config(config, tmp_path / 'fresh')  # an empty folder: only what ran
  assert checkpoints.load_config(tmp_path / 'fresh').stage == 'bbox'
  # The bbox stage trained in a GoalNet workdir: the folder holds both.
  checkpoints.save_config(config, tmp_path / 'goalnet')
  assert checkpoints.load_config(tmp_path / 'goalnet').stage == 'all'
  config.stage = 'goalnet'
  checkpoints.save_config(config, tmp_path / 'goalnet')
  assert checkpoints.load_config(tmp_path / 'goalnet').stage == 'goalnet'
  (tmp_path / 'goalnet' / checkpoints.BBOX_DIR / '1').mkdir(parents=True)
  checkpoints.save_config(config, tmp_path / 'goalnet')
  assert checkpoints.load_config(tmp_path / 'goalnet').stage == 'all'
