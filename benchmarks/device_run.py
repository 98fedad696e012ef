"""Everything one short accelerator window can tell: speed, a JAAD training segment at the paper's
scale and its test score, in one command.

  python -m benchmarks.device_run --out DIR [--minutes 3] [--resume WORKDIR] [--quick]

Sections, in this order, each guarded (one that fails is recorded with its error and the next
runs); ``DIR/device_run.json`` and ``DIR/device_run.md`` are rewritten after every section,
every speed case and every training chunk, so a run stopped by a time limit keeps what it had:

* ``environment``: device kind and count, platform and runtime version, jax / jaxlib / flax /
  optax / orbax versions, XLA_FLAGS, the default matmul precision.
* ``speed`` (cases started while ``--speed-minutes`` last, most wanted first, see
  ``SPEED_CASES``): the dense matmul peak; train-step samples/s at 480x288 of the trajectory
  module, the full model (frozen trunk) and the cached-trunk path, batches 8 and 32, float32 and
  bfloat16 (``benchmarks.cases.train_case``); TTST latency (batch 1) and throughput (batch 64)
  per trajectory (``cases.inference_case``). A case that fails (out of memory) keeps its error.
* ``data``: the JAAD annotations (``--jaad-root``: the .tar.xz or an unpacked folder; default
  ``data/jaad_annotations.tar.xz`` of ``../shared`` or ``$GOALNET_SHARED``) unpacked to DIR/jaad
  and built into trajectory records in DIR/tfds.
* ``training``: the best recipe (``configs/jaad_cpu.py``) at the paper's scale 0.25, trajectory
  only, in DIR/train or the workdir given with ``--resume``, for ``--minutes`` of wall time. It
  trains in chunks of whole validation periods (``--eval-every`` steps, each ending with
  validation on a fixed subset, the benchmark's best-of-20 TTST score on seeded validation
  windows and a checkpoint); every chunk resumes the workdir (resuming is exact) and is sized
  from the step rate and validation cost measured in the chunks before it.
* ``test``: best of 20 with TTST on ``--test-windows`` seeded test windows (``evaluate
  --subset``) with the best-by-validation weights, next to constant velocity on the same windows.
* ``epoch``: the time of a JAAD epoch (16,991 windows) implied by the training segment's rate
  and by each train-step case, next to the authors' 5.8 h on an RTX 2080 Ti (SPEC §5).

Every section records the device allocator's peak memory so far (where the runtime reports it)
and the process's peak RSS. Compiled programs are cached in DIR/jax_cache, so a second run into
the same DIR (``--resume DIR/train``) compiles little.

``--quick`` runs the same code at tiny sizes (64x96 canvas, two videos per split, one speed
case, two training steps, a handful of validation and test windows), compiled without XLA's
backend optimisations, in 1-2 minutes on 2 CPU cores: the CI smoke test.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import pathlib
import platform
import shlex
import shutil
import sys
import tarfile
import time
import traceback
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from benchmarks import cases, report, timing

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
JAAD_ARCHIVE = pathlib.PurePath('data', 'jaad_annotations.tar.xz')
JAAD_TRAIN_WINDOWS = 16_991  # one epoch of the JAAD training split (SPEC §2)
AUTHORS_EPOCH_HOURS = 5.8  # SPEC §5: one RTX 2080 Ti, batch 1, features recomputed per scene
AUTHORS_EPOCH_SAMPLES = 65_648  # the augmented samples of the authors' first epoch (SPEC §5)
RECIPE = 'configs/jaad_cpu.py'
TEST_SEED = 0
SECTIONS = ('speed', 'training', 'test')
RESULTS_NAME = 'device_run'
QUICK_XLA_FLAG = '--xla_backend_optimization_level=0'


class DeviceRunError(Exception):
  """Bad command line or input; the message is one line naming the option."""


class SpeedCase(NamedTuple):
  kind: str  # 'train' (samples/s of one step) or 'predict' (TTST, K = 20)
  module: str  # a key of cases.SCENE_MODULES
  batch: int
  dtype: str


# Most wanted first: the speed section starts cases while its time lasts. The training recipe's
# own step, then its bfloat16 twin and TTST, then the full model and the cached-trunk path at
# batch 8, then batch 32 (the largest programs: the likeliest out-of-memory failures) last.
SPEED_CASES = (
    SpeedCase('train', 'trajectory', 8, 'float32'),
    SpeedCase('train', 'trajectory', 8, 'bfloat16'),
    SpeedCase('predict', 'trajectory', 1, 'float32'),
    SpeedCase('predict', 'trajectory', 64, 'float32'),
    SpeedCase('train', 'full', 8, 'float32'),
    SpeedCase('train', 'cached', 8, 'float32'),
    SpeedCase('train', 'full', 8, 'bfloat16'),
    SpeedCase('train', 'cached', 8, 'bfloat16'),
    SpeedCase('predict', 'trajectory', 1, 'bfloat16'),
    SpeedCase('predict', 'trajectory', 64, 'bfloat16'),
    SpeedCase('train', 'trajectory', 32, 'float32'),
    SpeedCase('train', 'trajectory', 32, 'bfloat16'),
    SpeedCase('train', 'full', 32, 'float32'),
    SpeedCase('train', 'cached', 32, 'float32'),
    SpeedCase('train', 'full', 32, 'bfloat16'),
    SpeedCase('train', 'cached', 32, 'bfloat16'),
)


@dataclasses.dataclass(frozen=True)
class Plan:
  """The sizes of a run; ``--minutes`` and the other options default to the plan's."""
  speed_scale: str  # a key of cases.SCALES
  speed_cases: tuple[SpeedCase, ...]
  train_iters: int
  predict_iters: int
  matmul_n: int
  speed_minutes: float
  data_scale: float  # the training segment's canvas
  videos_per_split: int | None  # None: all of JAAD
  minutes: float
  eval_every: int  # training steps per validation, score and checkpoint
  log_every: int
  val_windows: int  # the first N validation windows (data.max_eval_examples)
  score_windows: int  # seeded validation windows scored best of 20 with TTST
  eval_batch_size: int  # validation and test batches; TTST of 8 at 480x288 needs ~17 GiB
  test_windows: int


FULL = Plan(speed_scale='paper', speed_cases=SPEED_CASES, train_iters=5, predict_iters=3,
            matmul_n=4096, speed_minutes=3.0, data_scale=0.25, videos_per_split=None,
            minutes=3.0, eval_every=500, log_every=20, val_windows=1000, score_windows=300,
            eval_batch_size=8, test_windows=500)
# --quick's time is compile time: one speed case (the training segment compiles a train step).
QUICK = Plan(speed_scale='tiny', speed_cases=(SpeedCase('predict', 'trajectory', 1, 'float32'),),
             train_iters=1, predict_iters=1, matmul_n=256, speed_minutes=1.0,
             data_scale=cases.SCALES['tiny'], videos_per_split=2, minutes=0.5, eval_every=2,
             log_every=1, val_windows=8, score_windows=4, eval_batch_size=4, test_windows=4)


# ------------------------------------------------------------------------------------ output


def error_text(error: BaseException) -> str:
  """'Type: first line of the message' (XLA's out-of-memory reports run to pages)."""
  lines = str(error).strip().splitlines()
  return f'{type(error).__name__}: {lines[0] if lines else ""}'[:500]


def write_results(results: dict[str, Any], out: pathlib.Path) -> None:
  """DIR/device_run.json and .md, each written whole to a temporary name and renamed (a run
  killed mid-write keeps the previous complete files)."""
  for suffix, text in (('.json', json.dumps(results, indent=1) + '\n'),
                       ('.md', markdown(results))):
    path = out / (RESULTS_NAME + suffix)
    partial = path.with_name(path.name + '.partial')
    partial.write_text(text)
    partial.replace(path)


class Run:
  """The results of one run, their files and the progress log."""

  def __init__(self, out: pathlib.Path, meta: dict[str, Any]):
    self.out = out
    self.results: dict[str, Any] = {'meta': meta, 'sections': {}}
    self._start = time.perf_counter()

  def log(self, message: str) -> None:
    print(f'[{time.perf_counter() - self._start:7.1f}s] {message}', flush=True)

  def save(self) -> None:
    self.results['meta']['wall_s'] = time.perf_counter() - self._start
    write_results(self.results, self.out)

  def section(self, name: str, fn: Callable[[dict[str, Any]], None], *,
              skip: str | None = None) -> dict[str, Any]:
    """Runs ``fn(section)``, which fills the section's dict; any exception is recorded."""
    section = self.results['sections'][name] = {'status': 'running'}
    if skip:
      section['status'] = 'skipped'
      section['reason'] = skip
      self.log(f'{name}: skipped ({skip})')
      self.save()
      return section
    self.log(f'{name}: start')
    self.save()
    start = time.perf_counter()
    try:
      fn(section)
      section['status'] = 'ok'
    except Exception as e:  # a failing section must not cost the sections after it
      traceback.print_exc()
      section['status'] = 'error'
      section['error'] = error_text(e)
    section['wall_s'] = time.perf_counter() - start
    section['device_peak_bytes'] = timing.device_peak_bytes()
    section['process_peak_rss_bytes'] = timing.process_peak_rss_bytes()
    self.save()
    self.log(f"{name}: {section['status']} in {section['wall_s']:.1f} s"
             + (f" ({section['error']})" if 'error' in section else ''))
    return section


# ------------------------------------------------------------------------------- environment


def environment(section: dict[str, Any]) -> None:
  """The device, its runtime and the software versions and flags that shape the numbers."""
  import flax
  import jaxlib
  import numpy as np
  import optax
  from importlib import metadata
  device = jax.devices()[0]
  stats = device.memory_stats() or {}
  section.update({
      'platform': device.platform, 'device_kind': device.device_kind,
      'device_count': jax.device_count(), 'process_count': jax.process_count(),
      'platform_version': device.client.platform_version,
      'compute_capability': getattr(device, 'compute_capability', None),
      'device_memory_bytes': stats.get('bytes_limit'),
      'jax': jax.__version__, 'jaxlib': jaxlib.__version__, 'flax': flax.__version__,
      'optax': optax.__version__, 'orbax_checkpoint': metadata.version('orbax-checkpoint'),
      'numpy': np.__version__, 'python': platform.python_version(),
      'os': platform.platform(), 'cpu_count': os.cpu_count(),
      'xla_flags': os.environ.get('XLA_FLAGS', ''),
      'jax_platforms': os.environ.get('JAX_PLATFORMS', ''),
      'default_matmul_precision': jax.config.jax_default_matmul_precision,
  })


# ------------------------------------------------------------------------------------- speed


def speed(section: dict[str, Any], plan: Plan, budget_s: float, run: Run) -> None:
  """The speed cases of ``plan`` started while ``budget_s`` lasts (the last one may overrun)."""
  start = time.perf_counter()
  dtypes = sorted({case.dtype for case in plan.speed_cases})
  section.update({'scale': plan.speed_scale, 'budget_s': budget_s, 'matmul_peak': {
      dtype: timing.matmul_peak(plan.matmul_n, dtype=jnp.dtype(dtype)) for dtype in dtypes},
                  'cases': []})
  for case in plan.speed_cases:
    entry: dict[str, Any] = case._asdict()
    name = f'{case.kind} {case.module} b{case.batch} {case.dtype}'
    if time.perf_counter() - start > budget_s:
      entry['skipped'] = f'the speed budget of {budget_s:.0f} s was spent'
    else:
      try:
        entry.update(speed_case(case, plan))
      except Exception as e:  # out of memory, say: the next cases still run
        traceback.print_exc()
        entry['error'] = error_text(e)
    if 'gflops_per_s' in entry:
      entry['peak_fraction'] = (entry['gflops_per_s']
                                / section['matmul_peak'][case.dtype]['gflops_per_s'])
    section['cases'].append(entry)
    run.save()
    run.log(f'speed: {name}: {speed_summary(entry)}')
  section['cache'] = [row | {'dtype': dtype} for dtype in dtypes for row in report.cache_summary(
      {'train': [e for e in section['cases'] if e['kind'] == 'train' and e['dtype'] == dtype
                 and 'median_s' in e]})]


def speed_case(case: SpeedCase, plan: Plan) -> dict[str, Any]:
  """The fields of ``cases.train_case`` or ``cases.inference_case`` for ``case``."""
  if case.kind == 'train':
    fields = cases.train_case(case.module, plan.speed_scale, case.batch, dtype=case.dtype,
                              iters=plan.train_iters)
    fields['epoch_hours'] = epoch_hours(fields['samples_per_s'])
    return fields
  return cases.inference_case(case.module, plan.speed_scale, case.batch, dtype=case.dtype,
                              iters=plan.predict_iters)


def speed_summary(entry: dict[str, Any]) -> str:
  """One line of progress for a speed case."""
  if 'skipped' in entry or 'error' in entry:
    return entry.get('skipped') or entry['error']
  if entry['kind'] == 'train':
    rate = f"{entry['samples_per_s']:.2f} samples/s (step {1e3 * entry['median_s']:.1f} ms)"
  else:
    rate = (f"{1e3 * entry['s_per_trajectory']:.2f} ms/trajectory "
            f"({entry['trajectories_per_s']:.2f} trajectories/s)")
  return (f"{rate}, compile {entry['compile_s']:.1f} s, XLA memory "
          f"{report.mib(entry['memory_bytes'])} MiB")


def epoch_hours(windows_per_s: float) -> float:
  """Hours per JAAD epoch (16,991 training windows) at ``windows_per_s``."""
  return JAAD_TRAIN_WINDOWS / windows_per_s / 3600


# -------------------------------------------------------------------------------------- data


def default_jaad_root() -> pathlib.Path:
  """The archive where the tests find it: ``$GOALNET_SHARED`` or ``../shared``."""
  shared = os.environ.get('GOALNET_SHARED', REPO_ROOT.parent / 'shared')
  return pathlib.Path(shared) / JAAD_ARCHIVE


def unpack(archive: pathlib.Path, dest: pathlib.Path) -> pathlib.Path:
  """The annotations root inside ``dest`` (unpacked there unless already): its
  ``annotations/`` and ``split_ids/``, all that the windows need."""
  if not dest.exists() or not any(dest.iterdir()):
    partial = dest.with_name(dest.name + '.partial')
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    with tarfile.open(archive) as tar:
      # The archive holds either the dataset folders directly or one top folder around them.
      needed = [m for m in tar if {'annotations', 'split_ids'} & set(m.name.split('/')[:2])]
      tar.extractall(partial, members=needed, filter='data')
    shutil.rmtree(dest, ignore_errors=True)
    partial.rename(dest)
  entries = list(dest.iterdir())
  return entries[0] if len(entries) == 1 and entries[0].is_dir() else dest


def reduced_root(root: pathlib.Path, dest: pathlib.Path, videos: int) -> pathlib.Path:
  """A JAAD root holding the first ``videos`` videos of each split only (``--quick``)."""
  from data_prep import jaad
  (dest / 'annotations').mkdir(parents=True, exist_ok=True)
  (dest / 'split_ids' / 'default').mkdir(parents=True, exist_ok=True)
  for split in jaad.SPLITS:
    chosen = jaad.split_videos(root, split)[:videos]
    (dest / 'split_ids' / 'default' / f'{split}.txt').write_text('\n'.join(chosen) + '\n')
    for video in chosen:
      shutil.copyfile(root / 'annotations' / f'{video}.xml',
                      dest / 'annotations' / f'{video}.xml')
  return dest


def prepare_data(section: dict[str, Any], jaad_root: pathlib.Path, out: pathlib.Path,
                 plan: Plan) -> None:
  """Trajectory records (no scenes) of every JAAD split in DIR/tfds, built unless present."""
  from data_prep import build
  from goalnet_jax import input_pipeline
  root = unpack(jaad_root, out / 'jaad') if jaad_root.is_file() else jaad_root
  if plan.videos_per_split is not None:
    root = reduced_root(root, out / 'jaad_quick', plan.videos_per_split)
  data_dir = out / 'tfds'
  built = not build.dataset_exists(data_dir, 'jaad')
  if built:
    build.build('jaad', data_dir=data_dir, root=root, show_progress=False)
  section.update({'jaad_root': str(jaad_root), 'annotations': str(root),
                  'data_dir': str(data_dir), 'built': built, 'windows': {
                      split: len(input_pipeline.open_split(str(data_dir), 'jaad', split)[0])
                      for split in ('train', 'val', 'test')}})


# ---------------------------------------------------------------------------------- training


def training_config(plan: Plan, data_dir: pathlib.Path, eval_every: int):
  """The best recipe (``configs/jaad_cpu.py``) at the plan's scale and validation sizes."""
  from configs import jaad_cpu
  config = jaad_cpu.get_config()
  config.stage = 'goalnet'
  config.data.data_dir = str(data_dir.absolute())
  config.data.scale = plan.data_scale
  config.data.max_eval_examples = plan.val_windows
  config.train.score_windows = plan.score_windows
  config.train.eval_batch_size = plan.eval_batch_size
  config.train.log_every = min(plan.log_every, eval_every // 2)
  config.train.eval_every = config.train.score_every = eval_every
  config.train.checkpoint_every = eval_every
  return config


def check_resumable(workdir: pathlib.Path, config) -> None:
  """The workdir was trained with the model and scale of ``config`` (else restoring fails)."""
  from goalnet_jax import checkpoints
  try:
    trained = checkpoints.load_config(workdir)
  except checkpoints.CheckpointError as e:
    raise DeviceRunError(f'--resume: {e}') from None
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
  height, width = train.canvas_size(config)
  step = latest_step(workdir)
  section.update({
      'recipe': RECIPE, 'workdir': str(workdir), 'resumed_from_step': step,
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


# -------------------------------------------------------------------------------------- test


def score_test_split(section: dict[str, Any], workdir: pathlib.Path, data_dir: pathlib.Path,
                     out: pathlib.Path, windows: int, batch_size: int) -> None:
  """Best of 20 with TTST (the best-by-validation weights) and constant velocity on the same
  seeded test windows, as ``python -m goalnet_jax.evaluate --subset`` scores them."""
  from goalnet_jax import evaluate
  common = ['--data-dir', str(data_dir), '--split', 'test', '--subset', str(windows),
            '--subset-seed', str(TEST_SEED), '--batch-size', str(batch_size)]
  start = time.perf_counter()
  method, model, _ = evaluate.run(evaluate.parse_args(
      ['--checkpoint', str(workdir), '--nll-samples', '0', '--output',
       str(out / 'eval_test')] + common))
  model_s = time.perf_counter() - start
  _, baseline, _ = evaluate.run(evaluate.parse_args(
      ['--baseline', 'cv', '--dataset', 'jaad', '--output', str(out / 'eval_cv_test')]
      + common))
  section.update({'windows': windows, 'subset_seed': TEST_SEED, 'num_samples': 20,
                  'ttst': True, 'method': method, 'goalnet': model,
                  'constant_velocity': baseline, 'goalnet_wall_s': model_s,
                  'files': ['eval_test.json', 'eval_cv_test.json']})
  print(evaluate.markdown_table(method, model) + evaluate.format_row('Constant velocity',
                                                                     baseline), flush=True)


# ------------------------------------------------------------------------------------- epoch


def epoch_times(section: dict[str, Any], results: dict[str, Any]) -> None:
  """Hours per JAAD epoch implied by each measured training rate, next to the authors'."""
  sections = results['sections']
  rates = []
  training = sections.get('training', {})
  if training.get('windows_per_s'):
    rates.append((f"training segment (trajectory module, float32, batch "
                  f"{training['batch_size']}, input pipeline and checkpoints included)",
                  training['windows_per_s']))
  for entry in sections.get('speed', {}).get('cases', []):
    if entry['kind'] == 'train' and 'samples_per_s' in entry:
      rates.append((f"train step alone: {entry['module']}, {entry['dtype']}, batch "
                    f"{entry['batch']}", entry['samples_per_s']))
  authors_rate = AUTHORS_EPOCH_SAMPLES / (AUTHORS_EPOCH_HOURS * 3600)
  section.update({
      'jaad_train_windows': JAAD_TRAIN_WINDOWS, 'authors_epoch_hours': AUTHORS_EPOCH_HOURS,
      'authors_epoch_samples': AUTHORS_EPOCH_SAMPLES, 'authors_samples_per_s': authors_rate,
      'authors_setup': 'RTX 2080 Ti, full model with scene features recomputed per scene, '
                       'batch 1, heatmaps cut on the host (SPEC §5)',
      'rows': [{'what': what, 'windows_per_s': rate, 'epoch_hours': epoch_hours(rate),
                'authors_epoch_hours_here': AUTHORS_EPOCH_SAMPLES / rate / 3600,
                'speedup_over_authors': rate / authors_rate} for what, rate in rates]})


# ---------------------------------------------------------------------------------- markdown


def _number(value: Any) -> str:
  """A metric for a table: no decimals from 100 up (MSEs), else 4 significant digits."""
  if value is None:
    return '–'
  if isinstance(value, float):
    return f'{value:.0f}' if abs(value) >= 100 else f'{value:.4g}'
  return str(value)


def markdown(results: dict[str, Any]) -> str:
  """The results as a Markdown report (sections not run yet are left out)."""
  meta, sections = results['meta'], results['sections']
  parts = ['# GoalNet JAX: device run\n\n',
           f"`{meta['command']}` — {meta['date_utc']}, {meta.get('wall_s', 0):.0f} s.\n"]
  for name, section in sections.items():
    status = section['status']
    if status != 'ok':
      detail = section.get('error') or section.get('reason') or ''
      parts.append(f'\n**{name}: {status}**' + (f' — {detail}' if detail else '') + '\n')
  env = sections.get('environment', {})
  if env.get('status') == 'ok':
    parts.append(
        f"\n## Environment\n\n{env['platform']} ({env['device_kind']}, {env['device_count']} "
        f"device(s), {report.mib(env['device_memory_bytes'])} MiB, runtime "
        f"{env['platform_version']}), {env['cpu_count']} CPUs, jax {env['jax']}, jaxlib "
        f"{env['jaxlib']}, flax {env['flax']}, optax {env['optax']}, orbax "
        f"{env['orbax_checkpoint']}, Python {env['python']}, XLA_FLAGS "
        f"`{env['xla_flags'] or '-'}`, default matmul precision "
        f"{env['default_matmul_precision'] or 'default'}.\n")
  parts.append(_speed_markdown(sections.get('speed')))
  parts.append(_training_markdown(sections.get('training')))
  test = sections.get('test', {})
  if test.get('status') == 'ok':
    from goalnet_jax import evaluate
    parts.append(f"\n## Test split: {test['windows']} seeded windows (seed {test['subset_seed']}),"
                 f" best of {test['num_samples']} with TTST\n\n")
    parts.append(evaluate.markdown_table(test['method'], test['goalnet'])
                 + evaluate.format_row('Constant velocity', test['constant_velocity']) + '\n')
    parts.append(f"\nGoalNet scoring took {test['goalnet_wall_s']:.1f} s (compilation "
                 'included).\n')
  epoch = sections.get('epoch', {})
  if epoch.get('status') == 'ok' and epoch['rows']:
    parts.append(f"\n## Epoch time\n\nA JAAD epoch is {epoch['jaad_train_windows']:,} windows. "
                 f"The authors report {epoch['authors_epoch_hours']} h per epoch of "
                 f"{epoch['authors_epoch_samples']:,} augmented samples "
                 f"({epoch['authors_samples_per_s']:.2f} samples/s) on "
                 f"{epoch['authors_setup']}.\n\n")
    parts.append(report.table(
        ['rate measured', 'windows/s', 'h per 16,991-window epoch',
         "h per the authors' 65,648-sample epoch", 'x authors'],
        [[r['what'], r['windows_per_s'], r['epoch_hours'], r['authors_epoch_hours_here'],
          r['speedup_over_authors']] for r in epoch['rows']]))
  peaks = [(name, s['device_peak_bytes'], s['process_peak_rss_bytes'])
           for name, s in sections.items() if 'process_peak_rss_bytes' in s]
  if peaks:
    parts.append('\n## Peak memory (so far, after each section)\n\n')
    parts.append(report.table(['after', 'device peak MiB', 'host peak RSS MiB'],
                              [[n, report.mib(d), report.mib(h)] for n, d, h in peaks]))
  return ''.join(parts)


def _speed_markdown(speed_section: dict[str, Any] | None) -> str:
  if not speed_section or not speed_section.get('cases'):
    return ''
  peaks = ', '.join(f"{dtype} {peak['gflops_per_s'] / 1e3:.4g} TFLOP/s"
                    for dtype, peak in speed_section['matmul_peak'].items())
  entries = speed_section['cases']
  done = lambda kind: [e for e in entries if e['kind'] == kind and 'median_s' in e]
  parts = [f"\n## Speed ({speed_section['scale']} scale)\n\nMatmul peak measured in this run: "
           f'{peaks}.\n']
  if done('train'):
    parts.append('\n### Train step\n\n')
    parts.append(report.table(
        ['module', 'dtype', 'canvas', 'batch', 'samples/s', 'step ms', 'compile s',
         'GFLOP/step', 'of peak', 'XLA memory MiB', 'h per JAAD epoch'],
        [[e['module'], e['dtype'], f"{e['canvas'][1]}x{e['canvas'][0]}", e['batch'],
          e['samples_per_s'], 1e3 * e['median_s'], e['compile_s'], e['gflops'],
          f"{100 * e['peak_fraction']:.0f}%", report.mib(e['memory_bytes']), e['epoch_hours']]
         for e in done('train')]))
  if done('predict'):
    parts.append('\n### TTST prediction (K = 20)\n\n')
    parts.append(report.table(
        ['module', 'dtype', 'canvas', 'batch', 'ms/trajectory', 'trajectories/s', 'batch ms',
         'compile s', 'of peak', 'XLA memory MiB'],
        [[e['module'], e['dtype'], f"{e['canvas'][1]}x{e['canvas'][0]}", e['batch'],
          1e3 * e['s_per_trajectory'], e['trajectories_per_s'], 1e3 * e['median_s'],
          e['compile_s'], f"{100 * e['peak_fraction']:.0f}%", report.mib(e['memory_bytes'])]
         for e in done('predict')]))
  if speed_section.get('cache'):
    parts.append('\n### Cached trunk vs full model (train step)\n\n')
    parts.append(report.table(
        ['dtype', 'batch', 'full step ms', 'cached step ms', 'speed-up'],
        [[c['dtype'], c['batch'], 1e3 * c['full_step_s'], 1e3 * c['cached_step_s'],
          c['speedup']] for c in speed_section['cache']]))
  missing = [e for e in entries if 'median_s' not in e]
  if missing:
    parts.append('\nNot measured:\n\n' + ''.join(
        f"- {e['kind']} {e['module']} batch {e['batch']} {e['dtype']}: "
        f"{e.get('error') or e.get('skipped')}\n" for e in missing))
  return ''.join(parts)


def _training_markdown(training: dict[str, Any] | None) -> str:
  if not training or 'end_step' not in training:
    return ''
  height, width = training['canvas']
  parts = [f"\n## Training segment\n\n`{training['recipe']}` at scale {training['scale']} "
           f"({width}x{height}), trajectory only, batch {training['batch_size']}, in "
           f"`{training['workdir']}`: steps {training['resumed_from_step']} -> "
           f"{training['end_step']} ({training['windows']:,} windows) in "
           f"{len(training['chunks'])} chunk(s), {training['windows_per_s']:.1f} windows/s "
           'in training steps. Validation on the first '
           f"{training['val_windows']} validation windows, score (best of 20, TTST) on "
           f"{training['score_windows']} seeded ones, every {training['eval_every']} steps.\n\n"]
  columns = ('step', 'epoch', 'val_loss', 'cmse', 'cfmse', 'score_cmse', 'score_cfmse',
             'cv_cmse')
  parts.append(report.table(list(columns), [[_number(row.get(c)) for c in columns]
                                            for row in training['validations']]))
  best = training.get('best_validation')
  if best:
    parts.append(f"\nBest validation C_MSE of the workdir: {_number(best['cmse'])} at step "
                 f"{best['step']}.\n")
  return ''.join(parts)


# ------------------------------------------------------------------------------ command line


class _Parser(argparse.ArgumentParser):
  def error(self, message: str):
    raise DeviceRunError(message)


def parse_args(argv: list[str]) -> argparse.Namespace:
  parser = _Parser(prog='python -m benchmarks.device_run',
                   description=__doc__.split('\n\n')[0])
  parser.add_argument('--out', required=True, help='folder for device_run.json/.md, the '
                      'records (tfds/), the training workdir (train/) and test scores')
  parser.add_argument('--minutes', type=float,
                      help=f'training segment wall time (default {FULL.minutes:g}; '
                           f'{QUICK.minutes:g} with --quick)')
  parser.add_argument('--speed-minutes', type=float,
                      help=f'start speed cases for this long (default {FULL.speed_minutes:g})')
  parser.add_argument('--resume', help='continue this training workdir instead of DIR/train')
  parser.add_argument('--jaad-root', help='JAAD annotations: the .tar.xz or an unpacked '
                      f'folder (default: {JAAD_ARCHIVE} of $GOALNET_SHARED or ../shared)')
  parser.add_argument('--eval-every', type=int,
                      help=f'training steps per validation (default {FULL.eval_every})')
  parser.add_argument('--test-windows', type=int,
                      help=f'seeded test windows to score (default {FULL.test_windows})')
  parser.add_argument('--sections', default=','.join(SECTIONS),
                      help=f'comma-separated subset of {",".join(SECTIONS)}')
  parser.add_argument('--quick', action='store_true',
                      help='tiny sizes, a few steps (smoke test, 1-2 min on 2 CPU cores)')
  args = parser.parse_args(argv)
  plan = QUICK if args.quick else FULL
  for name in ('minutes', 'speed_minutes', 'eval_every', 'test_windows'):
    if getattr(args, name) is None:
      setattr(args, name, getattr(plan, name))
  if not (math.isfinite(args.minutes) and args.minutes > 0):
    raise DeviceRunError(f'--minutes: must be a positive number of minutes, got {args.minutes}')
  if not (math.isfinite(args.speed_minutes) and args.speed_minutes >= 0):
    raise DeviceRunError(f'--speed-minutes: must be >= 0, got {args.speed_minutes}')
  if args.eval_every < 2:
    raise DeviceRunError(f'--eval-every: must be at least 2 steps, got {args.eval_every}')
  if args.test_windows < 1:
    raise DeviceRunError(f'--test-windows: must be positive, got {args.test_windows}')
  args.sections = tuple(s for s in args.sections.split(',') if s)
  unknown = [s for s in args.sections if s not in SECTIONS]
  if unknown or not args.sections:
    raise DeviceRunError(f'--sections: unknown {unknown}, expected some of {list(SECTIONS)}')
  args.plan = plan
  args.out = pathlib.Path(args.out)
  if {'training', 'test'} & set(args.sections):
    args.jaad_root = pathlib.Path(args.jaad_root) if args.jaad_root else default_jaad_root()
    if not args.jaad_root.exists():
      raise DeviceRunError(f'--jaad-root: {args.jaad_root} not found (the JAAD annotations '
                           'archive or folder; or set GOALNET_SHARED)')
    if args.jaad_root.is_dir() and not (args.jaad_root / 'annotations').is_dir():
      raise DeviceRunError(f'--jaad-root: {args.jaad_root} has no annotations/ folder')
  if args.resume is not None:
    args.resume = pathlib.Path(args.resume)
    if not args.resume.is_dir():
      raise DeviceRunError(f'--resume: {args.resume} is not a folder')
  return args


def run(args: argparse.Namespace, argv: list[str]) -> int:
  """The sections of ``args``; 0 if every one that ran succeeded, 1 otherwise."""
  plan, out = args.plan, args.out
  workdir = args.resume or out / 'train'
  config = training_config(plan, out / 'tfds', args.eval_every)
  if args.resume is not None:
    check_resumable(args.resume, config)
  out.mkdir(parents=True, exist_ok=True)
  # Programs compiled here are reused by the training chunks and by later runs into `out`.
  jax.config.update('jax_compilation_cache_dir', str(out / 'jax_cache'))
  from absl import logging
  logging.set_verbosity(logging.WARNING)  # Orbax logs every save at INFO
  options = {k: str(v) if isinstance(v, pathlib.Path) else v for k, v in vars(args).items()
             if k != 'plan'}
  meta = {'command': 'python -m benchmarks.device_run ' + ' '.join(shlex.quote(a) for a in argv),
          'date_utc': datetime.datetime.now(datetime.timezone.utc).isoformat(
              timespec='seconds'), 'quick': args.quick, 'options': options,
          'plan': {k: v for k, v in dataclasses.asdict(plan).items() if k != 'speed_cases'}}
  session = Run(out, meta)
  session.section('environment', environment)
  if 'speed' in args.sections:
    session.section('speed', lambda s: speed(s, plan, 60 * args.speed_minutes, session))
  data = {'status': 'skipped'}
  if {'training', 'test'} & set(args.sections):
    data = session.section('data', lambda s: prepare_data(s, args.jaad_root, out, plan))
  no_data = None if data['status'] == 'ok' else 'no records (see the data section)'
  if 'training' in args.sections:
    session.section('training', lambda s: train_segment(s, config, workdir, args.minutes,
                                                        session), skip=no_data)
  if 'test' in args.sections:
    untrained = None if (workdir / 'config.json').exists() else f'no training workdir {workdir}'
    session.section('test', lambda s: score_test_split(s, workdir, out / 'tfds', out,
                                                       args.test_windows, plan.eval_batch_size),
                    skip=no_data or untrained)
  session.section('epoch', lambda s: epoch_times(s, session.results))
  session.log(f"wrote {out / (RESULTS_NAME + '.json')} and {out / (RESULTS_NAME + '.md')}")
  failed = [n for n, s in session.results['sections'].items() if s['status'] == 'error']
  return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
  argv = sys.argv[1:] if argv is None else argv
  try:
    args = parse_args(argv)
    if args.quick:
      # A smoke test's time is compile time: half of it without the backend's optimisations
      # (effective when JAX has not started its backend yet, as in a fresh process).
      os.environ['XLA_FLAGS'] = f"{os.environ.get('XLA_FLAGS', '')} {QUICK_XLA_FLAG}".strip()
    return run(args, argv)
  except DeviceRunError as e:
    print(f'error: {e}', file=sys.stderr)
    return 2


if __name__ == '__main__':
  sys.exit(main())
