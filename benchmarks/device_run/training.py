"""The ``training`` section: the best recipe trained in whole validation periods for
``--minutes``."""

from __future__ import annotations

import json
import pathlib
import time
from typing import Any

import jax

from benchmarks import cases
from benchmarks.device_run.plan import RECIPE, DeviceRunError, Plan
from benchmarks.device_run.results import Run
from goalnet_jax import config_checks, precision

def training_config(plan: Plan, data_dir: pathlib.Path, eval_every: int):
  """The best recipe (``configs/jaad_cpu.py``) at the plan's scale and validation sizes, with
  the plan's model fields."""
  from configs import jaad_cpu
  config = jaad_cpu.get_config()
  config.stage = 'goalnet'
  config.data.data_dir = str(data_dir.absolute())
  config.data.scale = plan.data_scale
  cases.override_model(config, plan.model_overrides)
  config.data.max_eval_examples = plan.val_windows
  config.train.score_windows = plan.score_windows
  config.train.eval_batch_size = plan.eval_batch_size
  config.train.log_every = min(plan.log_every, eval_every // 2)
  config.train.eval_every = config.train.score_every = eval_every
  config.train.checkpoint_every = eval_every
  config_checks.check(config, 'device_run training config')
  return config


def check_resumable(workdir: pathlib.Path, config) -> None:
  """The workdir was trained with the model and scale of ``config`` (else restoring fails)."""
  from goalnet_jax import checkpoints
  try:
    trained = checkpoints.load_config(workdir)
  except checkpoints.CheckpointError as e:
    raise DeviceRunError(f'--resume: {e}') from None
  config = config.copy_and_resolve_references()
  config.model.dtype = precision.for_run(config, trained)  # 'auto': what the workdir ran in
  for key in ('model', 'data.scale'):
    ours, theirs = config, trained
    for part in key.split('.'):
      ours, theirs = ours[part], theirs[part]
    ours = ours.to_dict() if hasattr(ours, 'to_dict') else ours
    theirs = theirs.to_dict() if hasattr(theirs, 'to_dict') else theirs
    if ours != theirs:
      raise DeviceRunError(f'--resume: {workdir} was trained with another {key} ({theirs}; '
                           f'this run: {ours}; --quick and full runs do not mix)')


def latest_step(workdir: pathlib.Path) -> int:
  """Step of the latest periodic checkpoint, 0 without one."""
  import orbax.checkpoint as ocp
  from goalnet_jax import checkpoints
  folder = workdir / checkpoints.PERIODIC_DIR
  return max(ocp.utils.checkpoint_steps(folder), default=0) if folder.exists() else 0


def read_rows(path: pathlib.Path) -> list[dict[str, Any]]:
  """The rows of a metrics.jsonl, [] when there is none yet."""
  if not path.exists():
    return []
  return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def steady_intervals(rows: list[dict[str, Any]]) -> list[tuple[int, float]]:
  """(steps, training seconds) between consecutive training-loss rows of one chunk.

  The steps before a chunk's first row also compiled (or loaded) the step and restored the
  state: they are not steady training. ``train_hours`` stops during validation.
  """
  logged = [row for row in rows if 'train_loss' in row]
  return [(b['step'] - a['step'], 3600 * (b['train_hours'] - a['train_hours']))
          for a, b in zip(logged, logged[1:])]


class CompileTime:
  """Seconds spent compiling XLA programs (or loading them from the cache) while active."""

  EVENT = '/jax/core/compile/backend_compile_duration'  # jax._src.dispatch.BACKEND_COMPILE_EVENT

  def __enter__(self) -> CompileTime:
    self.seconds = 0.0
    jax.monitoring.register_event_duration_secs_listener(self._listen)
    return self

  def __exit__(self, *exc_info) -> None:
    jax.monitoring.unregister_event_duration_listener(self._listen)

  def _listen(self, event: str, duration: float, **kwargs) -> None:
    if event == self.EVENT:
      self.seconds += duration


def periods_that_fit(seconds_left: float, every: int, steps_per_s: float, recurring_s: float,
                     units: int) -> int:
  """Whole validation periods of ``every`` steps that fit in ``seconds_left``, at the costs of
  the last chunk of ``units`` periods: its steps at the steady rate and its ``recurring_s``
  (restoring, tracing, validating, scoring, saving) shared by its periods."""
  period_s = every / steps_per_s + recurring_s / units
  return max(int(seconds_left // period_s), 0)


VALIDATION_KEYS = ('step', 'epoch', 'windows_seen', 'val_loss', 'cmse', 'cfmse', 'cv_cmse',
                   'cv_cfmse', 'score_cmse', 'score_cfmse', 'lr')


def train_segment(section: dict[str, Any], config, workdir: pathlib.Path, minutes: float,
                  run: Run) -> None:
  """Trains in whole validation periods until the next one would end after ``minutes``."""
  from goalnet_jax import checkpoints, train
  deadline = time.perf_counter() + 60 * minutes
  every = config.train.eval_every
  metrics_path = workdir / checkpoints.METRICS_FILE
  height, width = checkpoints.canvas_size(config)
  step = latest_step(workdir)
  section.update({
      'recipe': RECIPE, 'model': config.model.to_dict(), 'workdir': str(workdir),
      'resumed_from_step': step,
      'scale': config.data.scale, 'canvas': [height, width],
      'batch_size': config.train.batch_size, 'eval_every': every,
      'val_windows': config.data.max_eval_examples, 'score_windows': config.train.score_windows,
      'minutes': minutes, 'chunks': [], 'validations': []})
  intervals: list[tuple[int, float]] = []
  units = 1  # the first chunk measures the step rate and the cost of a validation
  while units > 0:
    target = (step // every + units) * every
    config.train.num_train_steps = target
    known = len(read_rows(metrics_path))
    run.log(f'training: steps {step} -> {target}')
    start = time.perf_counter()
    with CompileTime() as compiling:
      train.train_and_evaluate(config, workdir)
    wall = time.perf_counter() - start
    rows = read_rows(metrics_path)[known:]
    intervals += steady_intervals(rows)
    steps_per_s = sum(n for n, _ in intervals) / max(sum(t for _, t in intervals), 1e-9)
    done = latest_step(workdir) - step
    # What recurs besides the steps in every chunk: restoring, tracing, validating, scoring,
    # saving. Compiling happens once (later chunks load the programs from the cache).
    recurring_s = max(wall - done / steps_per_s - compiling.seconds, 0.0)
    section['chunks'].append({'from_step': step, 'to_step': step + done, 'wall_s': wall,
                              'compile_s': compiling.seconds, 'recurring_s': recurring_s})
    section['validations'] += [{k: row[k] for k in VALIDATION_KEYS if k in row}
                               for row in rows if 'cmse' in row]
    step += done
    section.update({'end_step': step, 'steps_per_s': steps_per_s,
                    'windows_per_s': steps_per_s * config.train.batch_size,
                    'windows': (step - section['resumed_from_step']) * config.train.batch_size})
    run.save()
    run.log(f"training: step {step}, {section['windows_per_s']:.1f} windows/s, compiling "
            f'{compiling.seconds:.1f} s, validation and the rest {recurring_s:.1f} s')
    if step < target:  # the recipe's epochs are done
      break
    units = periods_that_fit(deadline - time.perf_counter(), every, steps_per_s, recurring_s,
                             units)
  validations = [row for row in read_rows(metrics_path) if 'cmse' in row]
  if validations:
    best = min(validations, key=lambda row: row['cmse'])
    section['best_validation'] = {k: best[k] for k in VALIDATION_KEYS if k in best}
  if section['validations']:
    section['last_validation'] = section['validations'][-1]
