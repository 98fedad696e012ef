"""``python -m benchmarks.vs_authors``: the command line (also the workers')."""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys

import benchmarks.vs_authors
from benchmarks.vs_authors import compare, machine
from benchmarks.vs_authors.inputs import (AUTHORS_PACKAGES, CONV_ROUTES, DEFAULT_OUT, MODULES,
                                         OUR_DTYPES, SIDES, THEIR_DTYPES, BenchmarkError)


def _choices(option: str, text: str, allowed: tuple[str, ...]) -> tuple[str, ...]:
  """A comma-separated subset of ``allowed`` (in the order given, no repeats)."""
  chosen = tuple(c for c in text.split(',') if c)
  bad = [c for c in chosen if c not in allowed]
  if bad or len(set(chosen)) != len(chosen):
    raise BenchmarkError(f'{option}: unknown or repeated {bad or list(chosen)}, expected some of '
                         f'{list(allowed)}')
  return chosen

def parse_args(argv: list[str]) -> argparse.Namespace:
  parser = argparse.ArgumentParser(prog='python -m benchmarks.vs_authors',
                                   description=benchmarks.vs_authors.__doc__.split('\n\n')[0])
  parser.add_argument('--authors-repo', type=pathlib.Path,
                      help="checkout of the authors' GoalNet repository (has model/model.py and "
                           'model_det/model.py)')
  parser.add_argument('--authors-python', default=sys.executable,
                      help='interpreter with torch for their side (default: this one)')
  parser.add_argument('--canvas', default='480x288',
                      help='WxH of a canvas of benchmarks.cases (480x288 = scale 0.25, 128x96, '
                           '64x64, 96x64) or its scale name (paper, reduced, demo, tiny)')
  parser.add_argument('--batch', type=int, default=8, help='training batch (default 8)')
  parser.add_argument('--infer-batch', type=int, default=1,
                      help='tracks per TTST prediction call (default 1)')
  parser.add_argument('--rounds', type=int, default=3,
                      help='rounds; each runs both sides once, the order alternating')
  parser.add_argument('--steps', type=int, default=3,
                      help='timed training steps per process (after 1 untimed)')
  parser.add_argument('--infer-iters', type=int, default=2,
                      help='timed TTST prediction calls per process (after 1 untimed)')
  parser.add_argument('--num-samples', type=int, default=20, help='K futures per track')
  parser.add_argument('--threads', type=int, default=os.cpu_count() or 1,
                      help='torch.set_num_threads for their side (default: every core)')
  parser.add_argument('--module', default='trajectory', choices=tuple(MODULES),
                      help="GoalNet's trajectory module (their model/) or GoalNet-Det (their "
                           'model_det/, train only)')
  parser.add_argument('--cases', default=None,
                      help='comma-separated subset of train,ttst (default: every case of the '
                           'module; GoalNet-Det has train only)')
  parser.add_argument('--ours', default=','.join(OUR_DTYPES),
                      help='our variants, model dtypes: comma-separated subset of '
                           f'{",".join(OUR_DTYPES)} (default: both; "" for none)')
  parser.add_argument('--theirs', default=','.join(THEIR_DTYPES),
                      help="their variants: float32, autocast (their forward and loss under "
                           "torch.autocast('cpu', dtype=torch.bfloat16)); default both, "
                           '"" for none')
  parser.add_argument('--convs', default='auto',
                      help='GOALNET_CONV of our variants, comma-separated subset of '
                           f'{",".join(CONV_ROUTES)}; each one more variant per dtype (default '
                           'auto: oneDNN where it loads; xla: the XLA-only baseline)')
  parser.add_argument('--out', type=pathlib.Path, default=DEFAULT_OUT,
                      help='folder for results.json and results.md')
  parser.add_argument('--worker', choices=SIDES, help=argparse.SUPPRESS)
  parser.add_argument('--spec', help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  if args.worker:
    return args
  cases = MODULES[args.module]
  args.cases = cases if args.cases is None else tuple(c for c in args.cases.split(',') if c)
  bad = [c for c in args.cases if c not in cases]
  if bad or not args.cases:
    raise BenchmarkError(f'--cases: unknown {bad}, expected some of {list(cases)}'
                         + (' (GoalNet-Det predicts one future: no TTST)'
                            if args.module == 'det' and 'ttst' in bad else ''))
  args.ours = _choices('--ours', args.ours, OUR_DTYPES)
  args.theirs = _choices('--theirs', args.theirs, THEIR_DTYPES)
  args.convs = _choices('--convs', args.convs, CONV_ROUTES)
  if not args.convs:
    raise BenchmarkError(f'--convs: expected some of {list(CONV_ROUTES)}')
  if not args.ours and not args.theirs:
    raise BenchmarkError('--ours and --theirs are both empty: nothing to time')
  for name in ('batch', 'infer_batch', 'rounds', 'steps', 'infer_iters', 'threads'):
    if getattr(args, name) < 1:
      raise BenchmarkError(f'--{name.replace("_", "-")} must be >= 1')
  if args.num_samples < 2:
    raise BenchmarkError('--num-samples must be >= 2 (TTST: 1 soft-argmax goal + k-means)')
  if args.authors_repo is None:
    raise BenchmarkError("--authors-repo is required (a checkout of the authors' GoalNet)")
  package = AUTHORS_PACKAGES[args.module]
  if not (args.authors_repo / package / 'model.py').is_file():
    raise BenchmarkError(f'--authors-repo: no {package}/model.py under {args.authors_repo}')
  return args


def main(argv: list[str] | None = None) -> int:
  argv = sys.argv[1:] if argv is None else argv
  try:
    args = parse_args(argv)
    if args.worker:
      spec = json.loads(args.spec)
      if args.worker == 'ours':
        from benchmarks.vs_authors import ours
        result = ours.ours_worker(spec)
      else:
        from benchmarks.vs_authors import theirs
        result = theirs.theirs_worker(spec)
      print(json.dumps(result))
      return 0
    result = compare.compare(args, machine.worker_env(), argv)
  except BenchmarkError as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  args.out.mkdir(parents=True, exist_ok=True)
  (args.out / 'results.json').write_text(json.dumps(result, indent=1) + '\n')
  (args.out / 'results.md').write_text(compare.markdown(result))
  print(compare.markdown(result), end='')
  print(f'wrote {args.out / "results.json"} and {args.out / "results.md"}')
  return 0
