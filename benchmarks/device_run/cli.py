"""``python -m benchmarks.device_run``: the command line, and the sections run in order."""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import os
import pathlib
import shlex
import sys

import jax

import benchmarks.device_run
from benchmarks.device_run import data, environment, scoring, speed, training
from benchmarks.device_run.plan import (FULL, JAAD_ARCHIVE, QUICK, QUICK_XLA_FLAG, RESULTS_NAME,
                                        SECTIONS, DeviceRunError)
from benchmarks.device_run.results import Run

class _Parser(argparse.ArgumentParser):
  def error(self, message: str):
    raise DeviceRunError(message)


def parse_args(argv: list[str]) -> argparse.Namespace:
  parser = _Parser(prog='python -m benchmarks.device_run',
                   description=benchmarks.device_run.__doc__.split('\n\n')[0])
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
    args.jaad_root = pathlib.Path(args.jaad_root) if args.jaad_root else data.default_jaad_root()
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


def run_sections(args: argparse.Namespace, argv: list[str]) -> int:
  """The sections of ``args``; 0 if every one that ran succeeded, 1 otherwise."""
  plan, out = args.plan, args.out
  workdir = args.resume or out / 'train'
  config = training.training_config(plan, out / 'tfds', args.eval_every)
  if args.resume is not None:
    training.check_resumable(args.resume, config)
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
  record = Run(out, meta)
  record.section('environment', environment.environment)
  if 'speed' in args.sections:
    record.section('speed', lambda s: speed.speed(s, plan, 60 * args.speed_minutes, record))
  if 'stream' in args.sections:
    record.section('stream', lambda s: speed.stream(s, plan))
  prepared = {'status': 'skipped'}
  if {'training', 'test'} & set(args.sections):
    prepared = record.section('data', lambda s: data.prepare_data(s, args.jaad_root, out, plan))
  no_data = None if prepared['status'] == 'ok' else 'no records (see the data section)'
  if 'training' in args.sections:
    record.section('training', lambda s: training.train_segment(
        s, config, workdir, args.minutes, record), skip=no_data)
  if 'test' in args.sections:
    untrained = None if (workdir / 'config.json').exists() else f'no training workdir {workdir}'
    record.section('test', lambda s: scoring.score_test_split(
        s, workdir, out / 'tfds', out, args.test_windows, plan.eval_batch_size,
        config.train.score_decode_chunk),
                   skip=no_data or untrained)
  record.section('epoch', lambda s: scoring.epoch_times(s, record.results))
  record.log(f"wrote {out / (RESULTS_NAME + '.json')} and {out / (RESULTS_NAME + '.md')}")
  failed = [n for n, s in record.results['sections'].items() if s['status'] == 'error']
  return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
  argv = sys.argv[1:] if argv is None else argv
  try:
    args = parse_args(argv)
    if args.quick:
      # A smoke test's time is compile time: half of it without the backend's optimisations
      # (effective when JAX has not started its backend yet, as in a fresh process).
      os.environ['XLA_FLAGS'] = f"{os.environ.get('XLA_FLAGS', '')} {QUICK_XLA_FLAG}".strip()
    return run_sections(args, argv)
  except DeviceRunError as e:
    print(f'error: {e}', file=sys.stderr)
    return 2

