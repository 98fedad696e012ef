"""Exporting the inference part of a workdir; loading one from a read-only folder quietly."""

from __future__ import annotations

import logging
import os
import shutil
import stat

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
import pytest

from goalnet_jax import checkpoints, config_checks, models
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


def test_export_of_a_periodic_checkpoint_ships_that_steps_trained_weights(tmp_path):
  # E.g. the trained weights at the end of a decay when best/ keeps their moving average.
  source = make_workdir(tmp_path / 'run')
  _, best, bbox = checkpoints.load_for_inference(source)
  trained = {step: jax.tree.map(lambda x, s=step: x + s, best) for step in (20, 30)}
  meta = {step: {'epoch': 0, 'position': step, 'metrics': {'score_cmse': 100.0 - step}}
          for step in (20, 30)}
  with checkpoints.manager(source / checkpoints.PERIODIC_DIR, max_to_keep=2,
                           async_save=False) as mngr:
    for step in (20, 30):
      state = {'params': trained[step]['params'], 'model_state': {}, 'step': step}
      checkpoints.save(mngr, step, 'state', state, meta[step])
  dest = tmp_path / 'model'
  assert checkpoints.main(['export', str(source / checkpoints.PERIODIC_DIR / '20'),
                           str(dest)]) == 0
  _, variables, exported_bbox = checkpoints.load_for_inference(dest)
  jax.tree.map(np.testing.assert_array_equal, (variables, exported_bbox), (trained[20], bbox))
  assert checkpoints.latest_meta(dest / checkpoints.BEST_DIR) == (20, meta[20])
  # Without a step: the latest.
  checkpoints.export_for_inference(source / checkpoints.PERIODIC_DIR, tmp_path / 'latest')
  jax.tree.map(np.testing.assert_array_equal,
               checkpoints.load_for_inference(tmp_path / 'latest')[1], trained[30])
  with pytest.raises(checkpoints.CheckpointError, match='no such file'):
    checkpoints.export_for_inference(source / checkpoints.PERIODIC_DIR / '40', tmp_path / 'x')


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


def test_model_kind_builds_goalnet_or_goalnet_det():
  fields = {'scene': 'none', 'downsample': 'max'}
  # A config.json written before model.kind existed holds a GoalNet.
  for kind, expected in ((None, models.GoalNet), ('goalnet', models.GoalNet),
                         ('det', models.GoalNetDet)):
    model = {**fields, **({'kind': kind} if kind else {})}
    config = ml_collections.ConfigDict({'model': model})
    built = checkpoints.model_from_config(config)
    assert type(built) is expected and built.downsample == 'max' and built.scene == 'none'
  # Another kind is refused where the config is loaded (configs/base.RULES).
  assert config_checks.problems({'model': {'kind': 'sgnet'}}) == [
      "model.kind='sgnet': must be one of 'goalnet', 'det'"]
