"""Training and validation of GoalNet (SPEC §5), data parallel over all devices and processes.
``model.kind`` 'det' trains the authors' deterministic GoalNet-Det (SPEC §4b) in the same loop:
its loss in ``steps``, its one future validated, no best-of-K score.

``python -m goalnet_jax.train`` with no arguments builds the synthetic dataset if needed,
trains the demo configuration (``configs/demo.py``) and its bbox module (``config.stage``),
validates every epoch (loss, C_MSE, CF_MSE next to the constant-velocity baseline) and prints
where the checkpoints and metrics are. ``train_and_evaluate(config, workdir)`` is the library entry.

The parts, in the order a batch meets them: ``input_pipeline`` (the batches), ``models``,
``losses``, ``steps`` (the jitted train and eval steps) and ``validation`` (validation metrics
and the benchmark score); ``train_state`` holds the state, the optimizer, the plateau schedule
and the weights' moving average. This module is the loop: epochs of steps with their logs and
periodic checkpoints, validation at each epoch's end (and every ``train.eval_every`` /
``train.score_every`` updates), and best/, the weights with the lowest ``train.best_metric``.

Resuming: the periodic checkpoint stores the whole training state (parameters, optimizer and
plateau state, step and PRNG key) and the epoch and position in it; the epoch's batch order is
a function of the seed and the epoch, so a resumed run sees exactly the batches the
uninterrupted run would have.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
import os
import pathlib
import sys
import time
from typing import Any, Callable, Iterable, Iterator

import jax
import ml_collections
from tqdm import tqdm

from goalnet_jax import checkpoints
from goalnet_jax import config_checks
from goalnet_jax import data_source
from goalnet_jax import input_pipeline
from goalnet_jax import parallel
from goalnet_jax import steps
from goalnet_jax import train_bbox
from goalnet_jax import train_state
from goalnet_jax import validation
from goalnet_jax import xla_defaults
# Shared with train_bbox; imported by name so that train.TrainingError etc. keep working.
from goalnet_jax.training_common import MetricsWriter, TrainingError, ensure_dataset, resolve_dtype

# The metrics of the weights' moving average (train.best_metric may rank by them).
EMA_PREFIX = 'ema_'
DEFAULT_CONFIG = str(pathlib.Path(__file__).resolve().parents[1] / 'configs' / 'demo.py')


# -------------------------------------------------------------------------------------- data


def train_batches(config: ml_collections.ConfigDict, epoch: int) -> Iterable[dict]:
  """One epoch of this process's training batches; the order depends on (seed, epoch) only."""
  return input_pipeline.create_dataset(
      config.data.data_dir, config.data.name, config.data.train_split,
      batch_size=parallel.local_batch_size(config.train.batch_size), scale=config.data.scale,
      train=True, seed=config.seed * 100003 + epoch, num_workers=config.data.num_workers,
      hflip=config.data.hflip, rotate90=config.data.rotate90,
      with_scene=config.model.scene != 'none', num_epochs=1,
      shard_index=jax.process_index(), shard_count=jax.process_count())


def steps_per_epoch(config: ml_collections.ConfigDict) -> int:
  """Training batches per epoch on this process (``train_batches`` drops the remainder)."""
  source, _ = data_source.open_split(config.data.data_dir, config.data.name,
                                     config.data.train_split)
  windows = len(range(jax.process_index(), len(source), jax.process_count()))
  return windows // parallel.local_batch_size(config.train.batch_size)


# -------------------------------------------------------------------------------------- loop


@dataclasses.dataclass
class Progress:
  """Where a run stands; its periodic checkpoints' meta (``meta``) is all but the steps.

  Attributes:
    step: train steps done; saved_step: that of the last periodic checkpoint, written or
      restored.
    epoch: the epoch under way (0-based); position: its batches done.
    metrics: the validation metrics of the last epoch.
    train_seconds: wall time spent in train steps (and data) until ``since``, summed over
      resumed runs; validation and scoring are not counted (``clock_paused``).
  """
  step: int
  epoch: int = 0
  position: int = 0
  metrics: dict[str, float] = dataclasses.field(default_factory=dict)
  train_seconds: float = 0.0
  since: float = dataclasses.field(default_factory=time.perf_counter)
  saved_step: int = dataclasses.field(init=False)

  def __post_init__(self):
    self.saved_step = self.step

  def train_time(self) -> float:
    return self.train_seconds + time.perf_counter() - self.since

  @contextlib.contextmanager
  def clock_paused(self) -> Iterator[None]:
    self.train_seconds = self.train_time()
    yield
    self.since = time.perf_counter()

  def meta(self) -> dict[str, Any]:
    return {'epoch': self.epoch, 'position': self.position, 'metrics': self.metrics,
            'train_seconds': self.train_time()}

  def fields(self, batch_size: int) -> dict[str, Any]:
    """What each line of metrics.jsonl says of the run's progress."""
    return {'epoch': self.epoch, 'windows_seen': self.step * batch_size,
            'train_hours': self.train_time() / 3600}


@dataclasses.dataclass(frozen=True)
class Run:
  """What stays fixed while a run trains: its config and workdir, the mesh and the model, the
  jitted steps, the periodic and best/ checkpoint managers, the metrics log and the windows
  that ``validation.score`` predicts."""
  config: ml_collections.ConfigDict
  workdir: pathlib.Path
  mesh: Any
  model: Any
  train_fn: Callable
  eval_fn: Callable
  periodic: Any
  best: Any
  writer: MetricsWriter
  scored: list[dict]

  def out_of_steps(self, step: int) -> bool:
    """Whether ``step`` reached ``train.num_train_steps`` (never when it is -1)."""
    return 0 <= self.config.train.num_train_steps <= step

  def close(self) -> None:
    for mngr in (self.periodic, self.best):
      mngr.wait_until_finished()
      mngr.close()


def check_best_metric(config: ml_collections.ConfigDict, best_dir: pathlib.Path) -> None:
  """``train.best_metric`` is the metric that ranked ``best_dir`` (whether the run computes it
  is a matter of the config: ``configs/base.COMBINATIONS``)."""
  best_metric = config.train.best_metric
  if best_dir.exists() and any(best_dir.iterdir()):
    # Weights ranked by one metric cannot be compared with another's (folders written before
    # train.best_metric existed were ranked by 'cmse').
    ranked_by = checkpoints.latest_meta(best_dir)[1].get('ranked_by', 'cmse')
    if ranked_by != best_metric:
      raise TrainingError(f'{best_dir} holds weights ranked by {ranked_by!r}, not by '
                          f'train.best_metric {best_metric!r}: move it aside to rank anew, or '
                          f'set --config.train.best_metric={ranked_by}')


def start(config: ml_collections.ConfigDict, workdir: pathlib.Path
          ) -> tuple[Run, train_state.TrainState, Progress]:
  """The run's fixed parts, and the state and progress it starts from: the latest periodic
  checkpoint in ``workdir`` (resuming), else the weights of ``init.checkpoint``, else the
  seeded initialisation."""
  mesh = parallel.make_mesh()
  model = checkpoints.model_from_config(config)
  state = train_state.create_train_state(config, model, mesh)
  async_save = config.train.async_checkpointing
  run = Run(config=config, workdir=workdir, mesh=mesh, model=model,
            train_fn=steps.make_train_step(model, config, mesh),
            eval_fn=steps.make_eval_step(model, config, mesh),
            periodic=checkpoints.manager(workdir / checkpoints.PERIODIC_DIR,
                                         max_to_keep=config.train.max_to_keep,
                                         async_save=async_save),
            best=checkpoints.manager(workdir / checkpoints.BEST_DIR, max_to_keep=1,
                                     best_metric=config.train.best_metric,
                                     async_save=async_save),
            writer=MetricsWriter(workdir),
            scored=validation.score_batches(config) if config.train.score_every > 0 else [])
  latest = run.periodic.latest_step()
  if latest is None:
    if config.init.checkpoint:
      state = train_state.start_from_checkpoint(config, state, mesh)
    return run, state, Progress(step=int(state.step))
  try:
    state, meta = checkpoints.restore(run.periodic, latest, 'state', state)
  except checkpoints.CheckpointError as e:
    raise TrainingError(
        f'{e}; if it holds another training state than this config builds (another model, or '
        'train.ema_decay switched on or off since it was saved), resume with the config it was '
        'trained with, or train in a new workdir') from None
  return run, state, Progress(step=int(state.step), **meta)


def check_finite(value: float, step: int, workdir: pathlib.Path) -> None:
  if not math.isfinite(value):
    raise TrainingError(
        f'non-finite training loss ({value}) at step {step}; stopped without saving. The last '
        f'good checkpoint is in {workdir / checkpoints.PERIODIC_DIR} (lower '
        'train.learning_rate or set train.grad_clip_norm)')


def save_periodic(run: Run, state: train_state.TrainState, progress: Progress) -> None:
  checkpoints.save(run.periodic, progress.step, 'state', state, progress.meta())
  progress.saved_step = progress.step


def train_epoch(run: Run, state: train_state.TrainState, progress: Progress, epoch_steps: int
                ) -> train_state.TrainState:
  """The rest of epoch ``progress.epoch`` (or up to ``train.num_train_steps``): its steps with
  their logs, the periodic checkpoints and the mid-epoch validations."""
  config, total_steps = run.config, run.config.train.num_train_steps
  batches = itertools.islice(iter(train_batches(config, progress.epoch)), progress.position, None)
  # With train.num_train_steps the run ends inside this epoch or a later one, not after
  # train.num_epochs: the bar counts the updates this epoch will run.
  if total_steps >= 0:
    desc = f'epoch {progress.epoch + 1}, to update {total_steps}'
    bar_end = min(epoch_steps, progress.position + total_steps - progress.step)
  else:
    desc, bar_end = f'epoch {progress.epoch + 1}/{config.train.num_epochs}', epoch_steps
  bar = tqdm(batches, desc=desc, initial=progress.position, total=bar_end,
             disable=jax.process_index() != 0, dynamic_ncols=True)
  loss_sum, loss_count, tick = 0.0, 0, progress.train_time()
  for batch in bar:
    # Saving before a step (not after) never writes a step twice when the epoch ends here.
    if progress.step % config.train.checkpoint_every == 0 and progress.step > progress.saved_step:
      if loss_count:
        check_finite(float(loss_sum) / loss_count, progress.step, run.workdir)
      save_periodic(run, state, progress)
    state, step_metrics = run.train_fn(
        state, parallel.global_batch(batch, run.mesh, steps.batch_keys(config, train=True)))
    progress.step += 1
    progress.position += 1
    # Summed on device: a NaN in any step since the last log shows in the sum.
    loss_sum = loss_sum + step_metrics['loss']
    loss_count += 1
    if progress.step % config.train.log_every == 0 or run.out_of_steps(progress.step):
      mean_loss = float(loss_sum) / loss_count
      check_finite(mean_loss, progress.step, run.workdir)
      rate = loss_count * config.train.batch_size / (progress.train_time() - tick)
      bar.set_postfix(loss=f'{mean_loss:.3f}', samples_per_s=f'{rate:.1f}')
      run.writer.write(progress.step, {
          **progress.fields(config.train.batch_size), 'train_loss': mean_loss,
          'lr': train_state.current_learning_rate(config, state),
          'grad_norm': float(step_metrics['grad_norm']), 'samples_per_s': rate})
      loss_sum, loss_count, tick = 0.0, 0, progress.train_time()
    if run.out_of_steps(progress.step):
      break
    due = [every > 0 and progress.step % every == 0 for every in
           (config.train.eval_every, config.train.score_every)]
    if any(due) and progress.position < epoch_steps:
      # Mid-epoch validation only records (curves, best checkpoint): the plateau schedule
      # still steps once per epoch, so training is the same with or without it.
      metrics, averaged = validate(run, state, progress)
      keep(run, state, progress, metrics | {
          'lr': train_state.current_learning_rate(config, state)}, averaged)
  bar.close()
  if loss_count:
    check_finite(float(loss_sum) / loss_count, progress.step, run.workdir)
  if progress.position == 0:
    raise TrainingError(f'split {config.data.train_split!r} of {config.data.name!r} has '
                        f'fewer windows than one batch ({config.train.batch_size})')
  return state


def validate(run: Run, state: train_state.TrainState, progress: Progress
             ) -> tuple[dict[str, float], Any]:
  """Validation (and the benchmark score when due) with the train clock paused, of the
  trained weights and, with ``train.ema_decay``, of their average (``ema_`` metrics).

  Returns:
    The metrics, and the averaged parameters (None without ``train.ema_decay``).
  """
  config = run.config
  due = config.train.score_every > 0 and progress.step % config.train.score_every == 0

  def metrics_of(params: Any) -> dict[str, float]:
    variables = train_state.model_variables(state, params)
    metrics = validation.validation_metrics(variables, run.eval_fn, config, run.mesh)
    if due:
      metrics |= validation.score(variables, run.model, config, run.scored)
    return metrics

  averaged = None
  with progress.clock_paused():
    metrics = metrics_of(None)
    if state.ema is not None:
      averaged = train_state.averaged_params(config, state)
      # Constant velocity's figures are the same windows' again.
      metrics |= {EMA_PREFIX + k: v for k, v in metrics_of(averaged).items() if 'cv_' not in k}
  return metrics, averaged


def keep(run: Run, state: train_state.TrainState, progress: Progress,
         metrics: dict[str, float], averaged: Any) -> None:
  """Logs validation metrics and keeps the weights (``averaged`` for an ``ema_`` metric) in
  best/ if their ``train.best_metric`` is the lowest so far (steps that did not compute it
  are only logged)."""
  step, best_metric = progress.step, run.config.train.best_metric
  run.writer.write(step, {**progress.fields(run.config.train.batch_size), **metrics})
  if jax.process_index() == 0:
    tqdm.write(f'epoch {progress.epoch + 1}, step {step}: ' + ', '.join(
        f'{k} {v:.4g}' for k, v in metrics.items()))
  if best_metric in metrics and step not in run.best.all_steps():
    params = averaged if best_metric.startswith(EMA_PREFIX) else None
    checkpoints.save(run.best, step, 'variables', train_state.model_variables(state, params),
                     {'epoch': progress.epoch, 'metrics': metrics, 'ranked_by': best_metric},
                     metrics={best_metric: metrics[best_metric]})


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | os.PathLike
                       ) -> dict[str, float]:
  """Trains GoalNet per ``config`` in ``workdir`` (resuming from its latest checkpoint).

  Returns:
    The validation metrics of the last epoch (val_loss, cmse, cfmse, cv_cmse, cv_cfmse).
  """
  workdir = pathlib.Path(workdir)
  check_best_metric(config, workdir / checkpoints.BEST_DIR)
  resolve_dtype(config, workdir)
  if jax.process_index() == 0:
    checkpoints.save_config(config, workdir)
  ensure_dataset(config)
  run, state, progress = start(config, workdir)
  epoch_steps = steps_per_epoch(config)
  try:
    while progress.epoch < config.train.num_epochs and not run.out_of_steps(progress.step):
      state = train_epoch(run, state, progress, epoch_steps)
      metrics, averaged = validate(run, state, progress)
      epoch_done = not run.out_of_steps(progress.step)
      if epoch_done:
        # Only whole epochs step the plateau: stopping at num_train_steps and resuming later
        # then trains exactly like one uninterrupted run.
        state = train_state.step_plateau(config, state, metrics['val_loss'])
      metrics['lr'] = train_state.current_learning_rate(config, state)
      keep(run, state, progress, metrics, averaged)
      progress.metrics = metrics
      if epoch_done:
        progress.epoch, progress.position = progress.epoch + 1, 0
      if progress.step not in run.periodic.all_steps():
        save_periodic(run, state, progress)
  finally:
    run.close()
  return progress.metrics


# ------------------------------------------------------------------------------------- CLI


def run(config: ml_collections.ConfigDict, workdir: str | os.PathLike) -> dict[str, float]:
  """Trains the stage(s) of ``config.stage`` ('all': GoalNet then the bbox module); ``config``
  passed ``config_checks.check``."""
  results = {}
  if config.stage in ('all', 'goalnet'):
    results.update(train_and_evaluate(config, workdir))
  if config.stage in ('all', 'bbox'):
    results.update(train_bbox.train_and_evaluate(config, workdir))
  return results


def main(argv: list[str], flag_values=None) -> int:
  """The command: trains as the parsed ``flag_values`` say (default: absl's ``FLAGS``)."""
  from absl import flags
  from absl import logging
  from data_prep import common as data_common
  del argv
  # Orbax logs every save at INFO; progress is in the bars and metrics.jsonl.
  logging.set_verbosity(logging.WARNING)
  flags_ = flags.FLAGS if flag_values is None else flag_values
  try:
    config = config_checks.flag_config(flags_)
    workdir = pathlib.Path(flags_.workdir or f'workdir/{config.data.name}')
    if workdir.exists() and not workdir.is_dir():
      raise TrainingError(f'--workdir {workdir}: is a file, not a folder')
    # Before anything starts JAX's backend: the CPU convolutions for this canvas, and the
    # fusions for training.
    xla_defaults.apply(checkpoints.canvas_size(config), training=True)
    parallel.initialize_distributed(flags_.coordinator_address, flags_.num_processes,
                                    flags_.process_id)
    config_checks.check_devices(config, jax.device_count())
    start = time.perf_counter()
    results = run(config, workdir)
  except (config_checks.ConfigError, TrainingError, checkpoints.CheckpointError,
          data_common.DatasetError, FileNotFoundError, ValueError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  except OSError as e:  # a path under the workdir that is not what training writes there
    print(f'error: {e.filename}: {e.strerror}' if e.filename else f'error: {e}', file=sys.stderr)
    return 2
  if jax.process_index() == 0:
    print(f'done in {time.perf_counter() - start:.0f} s; workdir {workdir.absolute()}')
    for key, value in results.items():
      print(f'  {key}: {value:.6g}')
    for name in (checkpoints.BEST_DIR, checkpoints.PERIODIC_DIR, checkpoints.BBOX_DIR,
                 checkpoints.METRICS_FILE, checkpoints.CONFIG_FILE):
      if (workdir / name).exists():
        print(f'  {name}: {(workdir / name).absolute()}')
    if checkpoints.model_kind(config) == 'goalnet':  # evaluate predicts GoalNet's futures
      print('test-split scores (Table 2 metrics, best of 20 with TTST): python -m '
            f'goalnet_jax.evaluate --checkpoint {workdir}')
  return 0


def parse_flags(argv: list[str], flag_values=None) -> list[str]:
  """absl's flag parsing (of ``flag_values``, default ``FLAGS``), a bad flag one line and exit
  code 2 like every other error of the command: an override of the wrong type, or of a key the
  config does not have."""
  from absl import flags
  try:
    return (flags.FLAGS if flag_values is None else flag_values)(argv)
  except flags.Error as e:
    message = config_checks.one_line(e)
  except (KeyError, AttributeError) as e:  # an override of a key the config does not have
    message = f'--config: {config_checks.load_error_line(e)}'
  print(f'error: {message}', file=sys.stderr)
  sys.exit(2)


def define_flags(flag_values=None, argv: list[str] | None = None) -> None:
  """The command's flags, in ``flag_values`` (default: absl's ``FLAGS``) for the command line
  ``argv`` (default: ``sys.argv``), whose ``--config.key=value`` overrides become flags too;
  the tests parse command lines of their own."""
  from absl import flags
  from ml_collections import config_flags
  flag_values = flags.FLAGS if flag_values is None else flag_values
  config_flags.DEFINE_config_file('config', DEFAULT_CONFIG, 'Training configuration file.',
                                  flag_values=flag_values, lock_config=True, sys_argv=argv)
  flags.DEFINE_string('workdir', None, 'Output folder (default: workdir/<dataset name>).',
                      flag_values=flag_values)
  flags.DEFINE_string('coordinator_address', '', 'host:port of process 0 (multi-process).',
                      flag_values=flag_values)
  flags.DEFINE_integer('num_processes', 1, 'Number of processes (multi-process).',
                       flag_values=flag_values)
  flags.DEFINE_integer('process_id', 0, 'Index of this process (multi-process).',
                       flag_values=flag_values)


if __name__ == '__main__':
  from absl import app
  define_flags()
  app.run(lambda argv: sys.exit(main(argv)), flags_parser=parse_flags)
