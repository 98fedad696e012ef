"""Training: loss goes down, exact resume, non-finite stop, plateau, frozen trunk; GoalNet-Det
(``model.kind`` 'det') in the same loop (config errors: test_bad_inputs.py).

All GoalNet tests share one small configuration (canvas 32x32, batch 4) so that the train and
eval steps compile once per session (``steps.make_train_step`` caches on the entries of the
config that the steps read, ``steps.STEP_CONFIG``: not on logging or validation settings).
"""

from __future__ import annotations

import ast
import json
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import demo, jaad, jaad_cpu, jaad_det, jaad_det_cpu, pie, pie_det
from goalnet_jax import checkpoints
from goalnet_jax import config_checks
from goalnet_jax import heatmaps
from goalnet_jax import models
from goalnet_jax import parallel
from goalnet_jax import precision
from goalnet_jax import steps
from goalnet_jax import train
from goalnet_jax import train_state
from goalnet_jax import train_bbox
from goalnet_jax import training_common
from tests.conftest import REPO_ROOT

pytestmark = pytest.mark.optimized_xla  # the training loops run tens of steps each


@pytest.fixture(scope='session')
def data_dir(tmp_path_factory):
  from data_prep import build
  path = tmp_path_factory.mktemp('tfds')
  # 30 training videos: a 69-window test split, about the size the tests were tuned on.
  build.build('synthetic', data_dir=path, size=30, scale=1 / 16, show_progress=False)
  return path


def small_config(data_dir):
  """The demo (the smallest GoalNet) at scale 1/64 (32x32 canvas); trains on the 69-window test
  split (17 steps an epoch), checkpoints at step 25, the epoch ends and the stop.

  These tests are about the training loop (resuming, validating, scoring, checkpoints), which
  does not depend on the layers: test_models covers those.
  """
  config = demo.get_config()
  config.stage = 'goalnet'
  config.data.data_dir = str(data_dir)
  config.data.build_if_missing = False
  config.data.scale = 1 / 64
  config.data.train_split = 'test'
  config.data.max_eval_examples = 16
  config.train.batch_size = 4
  config.train.eval_batch_size = 8
  config.train.warmup_steps = 2
  config.train.num_epochs = 2
  config.train.log_every = 1
  # Few saves: each costs seconds (Orbax writes the state's 754 arrays one by one).
  config.train.checkpoint_every = 25
  return config


def det_config(data_dir):
  """``small_config`` with GoalNet-Det, whose encoder downsamples by max-pools (SPEC §4b)."""
  config = small_config(data_dir)
  config.model.kind = 'det'
  config.model.downsample = 'max'
  return config


def _params(workdir, step=None):
  """Params of the latest periodic checkpoint, or of ``step``."""
  folder = workdir / checkpoints.PERIODIC_DIR
  _, variables, _ = checkpoints.load_for_inference(folder if step is None else folder / str(step))
  return variables['params']


def two_epoch_config(data_dir):
  """``small_config``'s two epochs (34 steps), every periodic checkpoint kept."""
  config = small_config(data_dir)
  config.train.max_to_keep = None
  return config


@pytest.fixture(scope='module')
def two_epochs(data_dir, tmp_path_factory):
  """One uninterrupted two-epoch run, shared: (workdir, returned metrics)."""
  workdir = tmp_path_factory.mktemp('two_epochs')
  return workdir, train.train_and_evaluate(two_epoch_config(data_dir), workdir)


@pytest.mark.parametrize('make_config', [small_config, det_config], ids=['goalnet', 'det'])
def test_a_few_steps_lower_the_loss(data_dir, make_config):
  config = make_config(data_dir)
  mesh = parallel.make_mesh()
  model = checkpoints.model_from_config(config)
  state = train_state.create_train_state(config, model, mesh)
  step = steps.make_train_step(model, config, mesh)
  batch = parallel.global_batch(next(iter(train.train_batches(config, 0))), mesh,
                                steps.batch_keys(config, train=True))
  losses = []
  for _ in range(8):
    state, metrics = step(state, batch)
    losses.append(float(metrics['loss']))
  assert np.isfinite(losses).all()
  # Every step on the same batch lowers its loss (by about 1e-3 each at this learning rate).
  assert np.all(np.diff(losses) < 0), losses


def test_the_goal_mean_term_adds_its_weight_times_the_soft_argmax_error(data_dir):
  config, weighted = small_config(data_dir), small_config(data_dir)
  weighted.train.goal_mean_loss_weight = 0.25
  model = checkpoints.model_from_config(config)
  state = train_state.create_train_state(config, model, parallel.make_mesh())
  batch = next(iter(train.train_batches(config, 0)))
  batch = {k: jnp.asarray(batch[k]) for k in steps.batch_keys(config, train=True)}
  rng = jax.random.key(3)
  authors, _ = steps.train_loss(state.params, state, batch, rng, model=model, config=config)
  total, _ = steps.train_loss(state.params, state, batch, rng, model=model, config=weighted)
  obs_maps, goal_map, _ = steps.render_batch(batch['centers'], config)
  (goal_logits, _), _ = model.apply({'params': state.params, **state.model_state}, obs_maps,
                                    goal_map, None, train=True, rngs={'dropout': rng},
                                    mutable=list(state.model_state))
  xy = np.asarray(heatmaps.soft_argmax(goal_logits))
  error = ((xy - np.asarray(batch['centers'][:, 15:])) ** 2).sum(-1).mean(-1)
  term = error[np.asarray(batch['mask'])].mean()
  assert term > 1.0  # an untrained map's mean is pixels away from the centres
  np.testing.assert_allclose(float(total) - float(authors), 0.25 * term, rtol=1e-4)


def test_runs_that_differ_outside_the_steps_share_their_programs(data_dir):
  config, other = small_config(data_dir), small_config(data_dir)
  other.train.log_every, other.train.eval_every, other.train.num_train_steps = 7, 5, 3
  other.data.max_eval_examples = -1
  mesh = parallel.make_mesh()
  model = checkpoints.model_from_config(config)
  for make_step in (steps.make_train_step, steps.make_eval_step):
    assert make_step(model, config, mesh) is make_step(model, other, mesh)
  other.train.learning_rate = 0.5
  assert steps.make_train_step(model, config, mesh) is not steps.make_train_step(model, other,
                                                                                  mesh)


class _Interrupted(Exception):
  pass


def _interrupt_after(monkeypatch, num_batches):
  """Makes training raise after ``num_batches`` batches, like a killed run."""
  original = train.train_batches
  seen = [0]

  def batches(config, epoch):
    for batch in original(config, epoch):
      if seen[0] == num_batches:
        raise _Interrupted
      seen[0] += 1
      yield batch

  monkeypatch.setattr(train, 'train_batches', batches)


def test_resume_continues_exactly(data_dir, two_epochs, tmp_path, monkeypatch):
  config = two_epoch_config(data_dir)
  full_dir, full = two_epochs
  with monkeypatch.context() as m:
    # Step 28 is in epoch 2; the last checkpoint (step 25) is after the first plateau step.
    _interrupt_after(m, 28)
    with pytest.raises(_Interrupted):
      train.train_and_evaluate(config, tmp_path / 'resumed')
  resumed = train.train_and_evaluate(config, tmp_path / 'resumed')
  jax.tree.map(np.testing.assert_array_equal, _params(full_dir), _params(tmp_path / 'resumed'))
  assert resumed == full
  lines = [json.loads(l) for l in (full_dir / 'metrics.jsonl').read_text().splitlines()]
  validations = [l for l in lines if 'cmse' in l]
  assert [v['epoch'] for v in validations] == [0, 1]
  assert all(np.isfinite(v['cmse']) and v['cmse'] > 0 for v in validations)
  # Best-by-C_MSE variables and the config are what inference loads.
  loaded_config, variables, bbox = checkpoints.load_for_inference(full_dir)
  assert loaded_config.data.scale == config.data.scale and bbox is None
  assert set(variables['params']) == {'encoder', 'goal_decoder', 'traj_decoder'}


def zero_state(config, mesh):
  """A training state of ``config``'s model with zero variables, which ``start_from_checkpoint``
  replaces: only their shapes and dtypes matter there (compiling the seeded initialisation of
  each model would take seconds)."""
  model = checkpoints.model_from_config(config)
  height, width = checkpoints.canvas_size(config)
  shapes = jax.eval_shape(train_state.init_fn(model, height, width, False),
                          jax.random.PRNGKey(0))
  params, model_state, _ = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
  return train_state.create_train_state(config, model, mesh, {'params': params, **model_state})


def test_a_run_starts_from_another_runs_weights_at_another_scale(data_dir, two_epochs):
  trained_dir, _ = two_epochs
  _, trained, _ = checkpoints.load_for_inference(trained_dir)
  config = small_config(data_dir)
  config.data.scale = 1 / 32  # progressive resolution: the same layers on a 64x64 canvas
  config.init.checkpoint = str(trained_dir)
  mesh = parallel.make_mesh()
  fresh = zero_state(config, mesh)
  state = train_state.start_from_checkpoint(config, fresh, mesh)
  jax.tree.map(np.testing.assert_array_equal, jax.device_get(state.params), trained['params'])
  assert int(state.step) == 0 and state.opt_state is fresh.opt_state
  # Another model is refused, naming a parameter it does not have.
  config.model.aspp = True
  other = zero_state(config, mesh)
  with pytest.raises(train.TrainingError,
                     match=r"\['center'\]\['branch1'\]\['bias'\] is missing there and \(128,\)"):
    train_state.start_from_checkpoint(config, other, mesh)
  config.init.checkpoint = str(trained_dir / 'nowhere')
  with pytest.raises(train.TrainingError, match='init.checkpoint: .*no such file'):
    train_state.start_from_checkpoint(config, fresh, mesh)



def test_training_from_a_checkpoint_starts_where_it_ended(data_dir, two_epochs, tmp_path):
  trained_dir, _ = two_epochs
  config = small_config(data_dir)
  config.init.checkpoint = str(trained_dir)
  config.train.num_train_steps = 1
  train.train_and_evaluate(config, tmp_path / 'continued')
  first_loss = lambda workdir: next(json.loads(l)['train_loss'] for l in (
      workdir / 'metrics.jsonl').read_text().splitlines() if '"train_loss"' in l)
  # The seeded run's first batch (same seed and epoch): on the seeded weights its loss is exactly
  # the trained run's first; the trained weights lower it.
  assert first_loss(tmp_path / 'continued') < first_loss(trained_dir) - 1


def test_mid_epoch_validation_only_records(data_dir, two_epochs, tmp_path):
  plain_dir, _ = two_epochs
  config = two_epoch_config(data_dir)
  config.train.eval_every = 5
  # One epoch and 8 steps: past the end-of-epoch plateau step at 17, two validations later.
  config.train.num_train_steps = 25
  train.train_and_evaluate(config, tmp_path / 'curve')
  read = lambda workdir: [json.loads(l) for l in (workdir / 'metrics.jsonl').read_text(
      ).splitlines()]
  lines, plain = read(tmp_path / 'curve'), read(plain_dir)
  # 17 steps per epoch: validation at 5, 10, 15, the epoch end and 20, 25 (the stop).
  assert [l['step'] for l in lines if 'cmse' in l] == [5, 10, 15, 17, 20, 25]
  # The training itself (losses, learning rate after the plateau step, the epoch's validation,
  # the weights) is that of the run without mid-epoch validation.
  training = lambda rows: [(r['step'], r['train_loss'], r['lr']) for r in rows
                           if 'train_loss' in r and r['step'] <= 25]
  assert training(lines) == training(plain)
  epoch_end = lambda rows: next({k: r[k] for k in ('val_loss', 'cmse', 'cfmse', 'lr')}
                                for r in rows if r['step'] == 17 and 'cmse' in r)
  assert epoch_end(lines) == epoch_end(plain)
  jax.tree.map(np.testing.assert_array_equal, _params(plain_dir, 25), _params(tmp_path / 'curve'))
  best_step = min((l for l in lines if 'cmse' in l), key=lambda l: l['cmse'])['step']
  best = checkpoints.manager(tmp_path / 'curve' / checkpoints.BEST_DIR, max_to_keep=1,
                             best_metric='cmse')
  assert best.all_steps() == [best_step]


def test_scoring_during_training_equals_evaluate_on_the_same_weights(data_dir, tmp_path):
  from goalnet_jax import evaluate
  config = small_config(data_dir)
  config.train.score_every = 5
  config.train.score_windows = 8
  config.train.num_train_steps = 10
  config.train.best_metric = 'score_cmse'
  train.train_and_evaluate(config, tmp_path / 'run')
  lines = [json.loads(l) for l in (tmp_path / 'run' / 'metrics.jsonl').read_text().splitlines()]
  assert all(l['windows_seen'] == l['step'] * 4 and l['train_hours'] > 0 for l in lines)
  hours = [l['train_hours'] for l in lines]
  assert hours == sorted(hours)
  scored = [l for l in lines if 'score_cmse' in l]
  assert [l['step'] for l in scored] == [5, 10]
  assert all(l['score_cv_cmse'] > 0 for l in scored)
  prefix = tmp_path / 'eval'
  assert evaluate.main([
      '--checkpoint', str(tmp_path / 'run' / checkpoints.PERIODIC_DIR / '10'),
      '--data-dir', str(data_dir), '--split', config.data.eval_split, '--subset', '8',
      '--subset-seed', '0', '--nll-samples', '0', '--batch-size', '8',
      # The goals per decoder call of the scoring (train.score_decode_chunk): its program.
      '--decode-chunk', str(config.train.score_decode_chunk), '--output', str(prefix)]) == 0
  result = json.loads(prefix.with_suffix('.json').read_text())['metrics']
  np.testing.assert_allclose([scored[-1]['score_cmse'], scored[-1]['score_cfmse']],
                             [result['cmse'], result['cfmse']], rtol=1e-5)
  # best/ follows the score: the scored step with the lowest best-of-20 C_MSE, not the
  # validations that only computed the deterministic figure.
  best = checkpoints.manager(tmp_path / 'run' / checkpoints.BEST_DIR, max_to_keep=1,
                             best_metric='score_cmse')
  assert best.all_steps() == [min(scored, key=lambda l: l['score_cmse'])['step']]


def test_best_folder_ranked_by_another_metric_is_an_error(data_dir, tmp_path):
  # A best/ folder as runs wrote it before train.best_metric existed: ranked by 'cmse'.
  with checkpoints.manager(tmp_path / 'run' / checkpoints.BEST_DIR, max_to_keep=1,
                           best_metric='cmse', async_save=False) as best:
    checkpoints.save(best, 5, 'variables', {'w': np.zeros(2, np.float32)},
                     {'epoch': 0, 'metrics': {'cmse': 1.0}}, metrics={'cmse': 1.0})
  config = small_config(data_dir)
  config.train.score_every = 5
  config.train.num_train_steps = 10
  config.train.best_metric = 'score_cmse'
  with pytest.raises(train.TrainingError, match=r"ranked by 'cmse', not by .*'score_cmse'"):
    train.train_and_evaluate(config, tmp_path / 'run')


def test_moving_average_is_validated_kept_and_resumed_exactly(data_dir, tmp_path, monkeypatch):
  config = small_config(data_dir)
  config.train.ema_decay = 0.5
  config.train.best_metric = 'ema_cmse'
  config.train.eval_every = 5
  config.train.checkpoint_every = 5
  config.train.num_train_steps = 10
  averaged_at, average = [], train_state.averaged_params
  with monkeypatch.context() as m:
    m.setattr(train_state, 'averaged_params',
              lambda c, s: averaged_at.append(int(s.step)) or average(c, s))
    full = train.train_and_evaluate(config, tmp_path / 'full')
  assert averaged_at == [5, 10]  # once per validation, kept in best/ or not
  with monkeypatch.context() as m:
    _interrupt_after(m, 7)
    with pytest.raises(_Interrupted):
      train.train_and_evaluate(config, tmp_path / 'resumed')
  assert train.train_and_evaluate(config, tmp_path / 'resumed') == full
  read = lambda workdir: [json.loads(l) for l in (workdir / 'metrics.jsonl').read_text(
      ).splitlines() if 'cmse' in l]
  lines = read(tmp_path / 'full')
  assert [l['step'] for l in lines] == [5, 10]
  assert [l['step'] for l in read(tmp_path / 'resumed')][-1] == 10
  for line in lines:
    # The average is other weights than the trained ones, scored on the same windows.
    assert line['ema_cmse'] != line['cmse'] and np.isfinite(line['ema_val_loss'])
    assert not any(k.startswith('ema_cv_') for k in line)
  # best/ holds the average of the step with the lowest ema_cmse: the debiased optax.ema of
  # the parameters after each step, restored with the rest of that step's training state.
  best_step = min(lines, key=lambda l: l['ema_cmse'])['step']
  mesh = parallel.make_mesh()
  model = checkpoints.model_from_config(config)
  with checkpoints.manager(tmp_path / 'full' / checkpoints.PERIODIC_DIR, max_to_keep=None) as m:
    state, _ = checkpoints.restore(m, best_step, 'state',
                                   train_state.create_train_state(config, model, mesh))
  assert int(state.ema.count) == best_step
  _, kept, _ = checkpoints.load_for_inference(tmp_path / 'full')
  jax.tree.map(np.testing.assert_array_equal, kept['params'],
               jax.device_get(train_state.averaged_params(config, state)))
  jax.tree.map(lambda a, b: np.testing.assert_raises(AssertionError,
                                                     np.testing.assert_array_equal, a, b),
               kept['params'], jax.device_get(state.params))
  # Its training state holds the average: a run without one cannot resume it.
  shutil.rmtree(tmp_path / 'resumed' / checkpoints.BEST_DIR)
  config.train.ema_decay = 0.0
  config.train.best_metric = 'cmse'
  with pytest.raises(train.TrainingError, match='ema_decay switched on or off'):
    train.train_and_evaluate(config, tmp_path / 'resumed')


def test_det_validates_its_one_future_averages_and_resumes_exactly(data_dir, tmp_path,
                                                                   monkeypatch):
  config = det_config(data_dir)
  config.train.ema_decay = 0.5
  config.train.eval_every = 5
  config.train.checkpoint_every = 10
  config.train.num_train_steps = 20  # past the end of the first epoch (17), a plateau step
  full = train.train_and_evaluate(config, tmp_path / 'full')
  with monkeypatch.context() as m:
    _interrupt_after(m, 12)
    with pytest.raises(_Interrupted):
      train.train_and_evaluate(config, tmp_path / 'resumed')
  assert train.train_and_evaluate(config, tmp_path / 'resumed') == full
  jax.tree.map(np.testing.assert_array_equal, _params(tmp_path / 'full'),
               _params(tmp_path / 'resumed'))
  lines = [json.loads(l) for l in (tmp_path / 'full' / 'metrics.jsonl').read_text(
      ).splitlines()]
  validations = [l for l in lines if 'cmse' in l]
  assert [l['step'] for l in validations] == [5, 10, 15, 17, 20]
  for line in validations:
    assert all(np.isfinite(line[k]) and line[k] > 0
               for k in ('val_loss', 'cmse', 'cfmse', 'ema_val_loss', 'ema_cmse'))
    assert not any('score' in k for k in line)
  # The plateau schedule took the epoch's validation loss (the det loss).
  epoch_end = next(l for l in validations if l['step'] == 17)
  mesh = parallel.make_mesh()
  model = checkpoints.model_from_config(config)
  with checkpoints.manager(tmp_path / 'full' / checkpoints.PERIODIC_DIR, max_to_keep=None) as m:
    state, _ = checkpoints.restore(m, 20, 'state',
                                   train_state.create_train_state(config, model, mesh))
  np.testing.assert_allclose(float(state.plateau_state.best_value), epoch_end['val_loss'],
                             rtol=1e-6)
  # best/ holds a GoalNet-Det ranked by its one future's C_MSE, as inference loads it.
  loaded_config, variables, _ = checkpoints.load_for_inference(tmp_path / 'full')
  assert isinstance(checkpoints.model_from_config(loaded_config), models.GoalNetDet)
  assert set(variables['params']) == {'encoder', 'decoder'}
  assert checkpoints.latest_meta(tmp_path / 'full' / checkpoints.BEST_DIR)[0] == min(
      validations, key=lambda l: l['cmse'])['step']


@pytest.mark.parametrize('score_every, best_metric, problem', [
    (5, 'cmse', "train.score_every=5: must be 0 for GoalNet-Det, whose one future every "
                "validation scores (model.kind='det')"),
    (0, 'score_cmse', "train.best_metric='score_cmse': ranks by the score, which needs "
                      "train.score_every > 0 (train.score_every=0)"),
    (5, 'ema_score_cmse', 'train.score_every=5: must be 0 for GoalNet-Det')])
def test_det_scores_no_best_of_k(data_dir, score_every, best_metric, problem):
  config = det_config(data_dir)
  config.train.score_every = score_every
  config.train.best_metric = best_metric
  config.train.ema_decay = 0.5
  assert config_checks.problems(det_config(data_dir)) == []
  assert config_checks.problems(config)[0].startswith(problem), config_checks.problems(config)


def test_det_configs_are_their_goalnet_recipes_with_the_det_model():
  def flat(config):
    return {f'{section}.{key}': value for section, entries in config.to_dict().items()
            if isinstance(entries, dict) for key, value in entries.items()}

  det_model = {'model.kind': ('goalnet', 'det'), 'model.downsample': ('conv', 'max')}
  no_score = {'train.score_every': (1000, 0), 'train.best_metric': ('score_cmse', 'cmse')}
  float32 = {'model.dtype': ('auto', 'float32')}  # bf16 parity is measured for GoalNet only
  for goalnet, det, changed in ((jaad, jaad_det, det_model), (pie, pie_det, det_model),
                                (jaad_cpu, jaad_det_cpu, det_model | no_score | float32)):
    before, after = flat(goalnet.get_config()), flat(det.get_config())
    assert {k: (before[k], after[k]) for k in before if before[k] != after[k]} == changed
    model = checkpoints.model_from_config(det.get_config())
    assert isinstance(model, models.GoalNetDet) and model.downsample == 'max'


def test_training_records_the_dtype_auto_resolved_to(data_dir, tmp_path, capsys):
  config = small_config(data_dir)
  config.model.dtype = precision.AUTO
  config.train.num_train_steps = 1
  expected = precision.resolve(precision.AUTO)
  train.train_and_evaluate(config, tmp_path / 'run')
  recorded = json.loads((tmp_path / 'run' / checkpoints.CONFIG_FILE).read_text())
  assert recorded['model']['dtype'] == expected != precision.AUTO
  assert f'model.dtype auto: {expected} (for this machine)' in capsys.readouterr().err
  # The bbox stage, run later in the same workdir, keeps the record.
  config.model.dtype = precision.AUTO
  config.stage, config.data.train_split, config.bbox.num_epochs = 'bbox', 'train', 1
  train.run(config, tmp_path / 'run')
  recorded = json.loads((tmp_path / 'run' / checkpoints.CONFIG_FILE).read_text())
  assert recorded['model']['dtype'] == expected
  assert f'model.dtype auto: {expected} (as this workdir recorded)' in capsys.readouterr().err


def test_non_finite_loss_stops_and_keeps_last_good_checkpoint(data_dir, tmp_path, monkeypatch):
  config = small_config(data_dir)
  original = train.train_batches

  def batches(config, epoch):
    for i, batch in enumerate(original(config, epoch)):
      if i == 7:
        batch = {**batch, 'centers': np.full_like(batch['centers'], np.nan)}
      yield batch

  monkeypatch.setattr(train, 'train_batches', batches)
  config.train.checkpoint_every = 5
  with pytest.raises(train.TrainingError, match='non-finite training loss'):
    train.train_and_evaluate(config, tmp_path)
  params = _params(tmp_path)
  assert all(np.isfinite(p).all() for p in jax.tree.leaves(params))
  with checkpoints.manager(tmp_path / checkpoints.PERIODIC_DIR, max_to_keep=None) as mngr:
    assert mngr.latest_step() == 5


def _train_in_a_fresh_process(data_dir, workdir, steps: int) -> list[dict]:
  """``small_config``'s run through the CLI, stopped after ``steps`` updates (checkpoints every
  3); the logged training lines (loss, gradient norm, learning rate) of every update."""
  overrides = {'stage': 'goalnet', 'data.data_dir': data_dir, 'data.build_if_missing': False,
               'data.scale': 1 / 64, 'data.train_split': 'test', 'train.batch_size': 4,
               'train.warmup_steps': 2, 'train.log_every': 1, 'train.checkpoint_every': 3,
               'train.num_train_steps': steps}
  result = subprocess.run(
      [sys.executable, '-m', 'goalnet_jax.train', '--config', 'configs/demo.py', '--workdir',
       str(workdir)] + [f'--config.{k}={v}' for k, v in overrides.items()],
      cwd=REPO_ROOT, capture_output=True, text=True, timeout=600)
  assert result.returncode == 0, result.stderr[-3000:]
  lines = [json.loads(l) for l in (workdir / 'metrics.jsonl').read_text().splitlines()]
  return [{k: l[k] for k in ('step', 'train_loss', 'grad_norm', 'lr')} for l in lines
          if 'train_loss' in l]


def test_fresh_processes_and_a_resume_in_one_train_bit_identically(data_dir, tmp_path):
  """Same seed, same machine: two fresh processes log the same losses and gradient norms and
  end with the same parameters, to the bit, and so does a run stopped and resumed in a third
  process (oneDNN's convolutions included: their threads and kernels are a rule of the shape,
  not a timing, csrc/onednn_conv.cc)."""
  whole = _train_in_a_fresh_process(data_dir, tmp_path / 'whole', 6)
  first = _train_in_a_fresh_process(data_dir, tmp_path / 'resumed', 3)
  resumed = _train_in_a_fresh_process(data_dir, tmp_path / 'resumed', 6)
  assert [l['step'] for l in whole] == list(range(1, 7)), whole
  assert first + [l for l in resumed if l['step'] > 3] == whole
  jax.tree.map(np.testing.assert_array_equal, _params(tmp_path / 'whole', 6),
               _params(tmp_path / 'resumed', 6))


def test_plateau_reduces_lr_after_patience(data_dir):
  config = small_config(data_dir)
  config.train.plateau_patience = 2
  params = {'encoder': {'w': jnp.zeros(3)}}
  state = train_state.TrainState(step=jnp.zeros((), jnp.int32), params=params, model_state={},
                           opt_state=None, plateau_state=train_state.make_plateau(config).init(params),
                           rng=jax.random.PRNGKey(0))
  scales = []
  # As PyTorch's ReduceLROnPlateau: reduce once more than `patience` epochs did not improve.
  for val_loss in (5.0, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0):
    state = train_state.step_plateau(config, state, val_loss)
    scales.append(float(state.plateau_state.scale))
  np.testing.assert_allclose(scales, [1, 1, 1, 1, 0.2, 0.2, 0.2, 0.2 * 0.2], rtol=1e-6)


def test_learning_rate_warms_up_then_steps_down(data_dir):
  config = small_config(data_dir)
  config.train.learning_rate = 1e-3
  config.train.warmup_steps = 10
  config.train.lr_decay_steps = (30, 50)
  config.train.lr_decay_factor = 0.5
  schedule = train_state.learning_rate_schedule(config)
  got = [float(schedule(step)) for step in (0, 9, 10, 29, 30, 49, 50, 1000)]
  np.testing.assert_allclose(got, [1e-4, 9.1e-4, 1e-3, 1e-3, 5e-4, 5e-4, 2.5e-4, 2.5e-4],
                             rtol=1e-6)


def test_cosine_schedule_warms_up_then_decays_to_its_end(data_dir):
  config = small_config(data_dir)
  config.train.learning_rate = 1e-3
  config.train.warmup_steps = 10
  config.train.lr_schedule = 'cosine'
  config.train.cosine_decay_steps = 110
  config.train.cosine_end_factor = 0.1
  schedule = train_state.learning_rate_schedule(config)
  got = [float(schedule(step)) for step in (0, 9, 10, 60, 110, 1000)]
  # The warm-up is the step schedule's; halfway through the cosine the rate is the mean of its
  # ends, and it stays at the end.
  np.testing.assert_allclose(got, [1e-4, 9.1e-4, 1e-3, 5.5e-4, 1e-4, 1e-4], rtol=1e-5)


def test_frozen_trunk_has_no_optimizer_state(data_dir):
  config = small_config(data_dir)
  config.train.grad_accum_steps = 2
  params = {'trunk': {'kernel': jnp.ones((7, 7))}, 'encoder': {'kernel': jnp.ones((3,))}}
  tx = train_state.make_optimizer(config)
  state = tx.init(params)
  assert not any(leaf.shape == (7, 7) for leaf in jax.tree.leaves(state))
  grads = jax.tree.map(jnp.ones_like, params)
  for _ in range(2):  # accumulated: the update comes on the second step
    updates, state = tx.update(grads, state, params)
  assert not jnp.any(updates['trunk']['kernel'])
  assert jnp.all(updates['encoder']['kernel'] != 0)


def test_the_moving_average_leaves_the_frozen_trunk_out(data_dir):
  config = small_config(data_dir)
  config.train.ema_decay = 0.5
  params = {'trunk': {'kernel': jnp.ones((7, 7))}, 'encoder': {'kernel': jnp.ones((3,))}}
  state = train_state.create_train_state(config, None, parallel.make_mesh(), {'params': params})
  assert not any(leaf.shape == (7, 7) for leaf in jax.tree.leaves(state.ema))
  moved = {**params, 'encoder': {'kernel': jnp.full((3,), 3.0)}}
  _, ema = train_state.make_ema(config).update(train_state.trainable(moved), state.ema)
  averaged = train_state.averaged_params(config, state.replace(params=moved, ema=ema))
  # The debiased average of one update is its value; the trunk is the frozen weights.
  np.testing.assert_allclose(averaged['encoder']['kernel'], 3.0, rtol=1e-6)
  np.testing.assert_array_equal(averaged['trunk']['kernel'], params['trunk']['kernel'])


def test_bbox_dropout_follows_the_authors_schedule():
  config = demo.get_config()
  config.unlock()
  config.bbox.dropout_p0, config.bbox.dropout_epochs = 0.05, 500
  # Their module starts at p0 and takes np.linspace(p0, 0, 500)[e] after each epoch e < 500.
  schedule = np.linspace(0.05, 0.0, 500)
  want = [0.05] + [schedule[min(e - 1, 499)] for e in range(1, 700)]
  got = [train_bbox.dropout_rate(config, e) for e in range(700)]
  np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
  config.bbox.dropout_epochs = 0
  assert train_bbox.dropout_rate(config, 0) == 0.0


def test_bbox_batches_in_record_order_keep_the_partial_batch():
  key = jax.random.key(0)
  order, valid = train_bbox.batch_order(key, 10, 4, shuffle=False, drop_remainder=False)
  np.testing.assert_array_equal(np.asarray(order)[np.asarray(valid)], np.arange(10))
  assert order.shape == (3, 4) and np.asarray(valid).sum(axis=1).tolist() == [4, 4, 2]
  order, valid = train_bbox.batch_order(key, 10, 4, shuffle=True, drop_remainder=True)
  assert order.shape == (2, 4) and np.asarray(valid).all()
  assert len(set(np.asarray(order).ravel())) == 8
  assert not np.array_equal(np.sort(np.asarray(order).ravel()), np.asarray(order).ravel())


@pytest.mark.parametrize('loop', ['authors', 'ours'])
def test_bbox_stage_trains_with_early_dropout(data_dir, tmp_path, loop):
  config = small_config(data_dir)
  config.data.train_split = 'train'
  config.bbox.num_epochs = 6
  config.bbox.dropout_epochs = 4
  config.bbox.eval_every = 1
  if loop == 'authors':  # configs/base.py: record order, partial batch kept, best wh_mse
    config.bbox.shuffle, config.bbox.drop_remainder, config.bbox.select_by = (
        False, False, 'wh_mse')
  best = train_bbox.train_and_evaluate(config, tmp_path)
  lines = [json.loads(l) for l in (tmp_path / 'metrics.jsonl').read_text().splitlines()]
  assert len(lines) == 6 and lines[-1]['val_loss'] < lines[0]['val_loss']
  select_by = config.bbox.select_by
  chosen = min(lines, key=lambda l: l[select_by])
  assert best['bbox_epoch'] == chosen['epoch'] and best['bbox_wh_mse'] == chosen['wh_mse']
  step, meta = checkpoints.latest_meta(tmp_path / checkpoints.BBOX_DIR)
  assert step == chosen['epoch'] + 1 and meta['metrics'][select_by] == chosen[select_by]


def test_the_bbox_stage_does_not_import_the_goalnet_trainer():
  # train runs train_bbox (stage 'all'); what both need lives in training_common.
  tree = ast.parse((REPO_ROOT / 'goalnet_jax' / 'train_bbox.py').read_text())
  imported = {alias.name for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)
              for alias in node.names if node.module == 'goalnet_jax'}
  imported |= {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
  assert 'train' not in imported and 'goalnet_jax.train' not in imported, imported
  # The names callers know from train stay there.
  assert train.TrainingError is training_common.TrainingError
  assert train.MetricsWriter is training_common.MetricsWriter
