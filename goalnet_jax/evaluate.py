"""Scores a trained GoalNet or GoalNet-Det (or constant velocity) with the paper's Table 2 metrics.

Command line::

  # A trained model on the TFDS records of its config (test split, best of 20, TTST):
  python -m goalnet_jax.evaluate --checkpoint workdir/jaad [--split test] [--num-samples 20] \\
      [--no-ttst] [--ttst-threshold T] [--nll-samples 2000] [--batch-size 8] \\
      [--max-windows N | --subset N] [--output PREFIX]
  # One future per window, read out of the goal map by --readout (goalnet_jax.readouts):
  python -m goalnet_jax.evaluate --checkpoint workdir/jaad --num-samples 1 [--readout NAME]
  # GoalNet-Det's one future (SPEC §4b; its K is 1, it has no readout and no KDE-NLL):
  python -m goalnet_jax.evaluate --checkpoint checkpoints/jaad_det
  # The constant-velocity baseline straight from the annotations (no checkpoint, no records):
  python -m goalnet_jax.evaluate --baseline cv --dataset jaad --data-root data/JAAD --split test
  # A split too slow for one sitting, in blocks scored apart (any machine, any day), then added up:
  python -m goalnet_jax.evaluate --checkpoint workdir/jaad --shard 0/4   # ... --shard 3/4
  python -m goalnet_jax.evaluate --merge results/eval_jaad_test_shard*of4.json
  # Predictions of any method, from a file:
  python -m goalnet_jax.evaluate --predictions preds.npz --dataset jaad --data-root data/JAAD \\
      --split test

A predictions file (``goalnet_jax.windows``) holds K futures for every window of the split in
the order of SPEC §2 (``--max-windows N``: the first N; ``--subset N``: the drawn ones, in
order). The ids are checked against the split's windows (annotations under ``--data-root``, or
the records under ``--data-dir``); the first window that differs, is missing or is extra is
named, and so is the first box more than an image size outside its image.
The best-of-K metrics use all K futures; the KDE-NLL is computed from them when K is at least
``--nll-samples`` (2,000, as in the papers). ``python -m goalnet_jax.predict --split`` writes
this format for GoalNet. The default output prefix is ``<file>_eval_<split>`` beside the file.

It prints one row of Table 2 (MSE 0.5/1.0/1.5 s, C_MSE, CF_MSE, NLL; SPEC §7) and, for a model
with K > 1, a top-1 row below it: the same metrics of the most probable of the K futures alone
(``top1_<metric>`` in the JSON; ``sampling.goal_probabilities`` ranks them), and writes them to
``PREFIX.json`` and ``PREFIX.md`` (default prefix, in the current directory:
``results/eval_<checkpoint folder name>_<split>``, or ``results/eval_cv_<split>`` for the
baseline; the checkpoint's folder is never written to).

``--subset N`` scores N windows drawn at random without replacement (``--subset-seed``; the
record indices are written to the JSON), for numbers on a representative sample of a split that
is too slow to score whole; ``--max-windows N`` takes the first N, which come from few videos.

``--shard I/N`` scores block I (from 0) of the selected windows cut into N contiguous blocks,
and writes ``PREFIX_shardIofN``; ``--merge`` adds the N results up to the result of the whole
selection, after checking that they are blocks 0..N-1 of one selection scored with the same
settings. Every window's sampling key comes from its record index, so the merged figures are
those of one run over the whole selection (to float rounding of the sums).

``--dataset synthetic`` without ``--data-dir`` scores the windows of ``data_prep.synthetic``'s
generator (default size and seed).

Settings come from ``--config`` (a config file like ``configs/jaad.py``) or else the checkpoint's
``config.json``; ``--dataset``/``--data-dir`` override ``config.data.name``/``data_dir``. The
model (and its scale) always come from the checkpoint.

Sums of per-window metrics are accumulated under the padding mask and divided once at the end,
and every window's sampling key is derived from its record index, so the numbers do not depend
on the batch size. The KDE-NLL uses ``--nll-samples`` futures per window drawn without TTST (the
trick clusters goals for best-of-K and has no meaning for 2,000 draws), computed in float64; it
needs the bbox module: with constant box sizes the 4-D box samples are degenerate and the KDE
undefined. A window whose K boxes are degenerate all the same gives NaN, as scipy's
``LinAlgError`` does in the BiTraP code.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import re
import sys
from typing import Any, Callable, Iterable, Sequence

import jax
import ml_collections
import numpy as np
import tqdm

from goalnet_jax import (config_checks, data_source, host_memory, inference, readouts, scoring,
                         windows)
from goalnet_jax.scoring import EvaluationError
from goalnet_jax.windows import Batch, split_windows

COLUMNS = (('mse_15', 'MSE 0.5s'), ('mse_30', 'MSE 1.0s'), ('mse_45', 'MSE 1.5s'),
           ('cmse', 'C_MSE'), ('cfmse', 'CF_MSE'), ('kde_nll', 'NLL'))


# --- Output --------------------------------------------------------------------------------


def format_row(name: str, result: dict[str, float]) -> str:
  """Markdown table row; MSEs rounded to integers as in the paper, NLL to one decimal."""
  cells = []
  for key, _ in COLUMNS:
    value = result.get(key)
    if value is None or not math.isfinite(value):
      cells.append('–')
    else:
      cells.append(f'{value:.1f}' if key == 'kde_nll' else f'{value:.0f}')
  return f'| {name} | ' + ' | '.join(cells) + ' |'


def markdown_table(name: str, result: dict[str, float]) -> str:
  """The header and the row of ``result``; with ``top1_`` metrics, their row below it."""
  header = '| method | ' + ' | '.join(title for _, title in COLUMNS) + ' |'
  rule = '|---|' + '---:|' * len(COLUMNS)
  rows = [format_row(name, result)]
  top1 = {key[len(scoring.TOP1):]: value for key, value in result.items()
          if key.startswith(scoring.TOP1)}
  if top1:
    rows.append(format_row(f'{name}, top-1 (the most probable future)', top1))
  return '\n'.join([header, rule, *rows]) + '\n'


def write_results(prefix: str | pathlib.Path, name: str, result: dict[str, Any],
                  settings: dict[str, Any], environment: Any = None
                  ) -> tuple[pathlib.Path, pathlib.Path]:
  """``PREFIX.json`` (method, metrics, settings, environment) and ``PREFIX.md`` (the row);
  ``environment`` defaults to this process's: where the numbers were computed, e.g. which
  XLA:CPU flags it ran with."""
  prefix = pathlib.Path(prefix)
  prefix.parent.mkdir(parents=True, exist_ok=True)
  json_path, md_path = prefix.with_name(prefix.name + '.json'), prefix.with_name(
      prefix.name + '.md')
  if environment is None:
    environment = {'jax': jax.__version__, 'device': jax.devices()[0].device_kind,
                   'xla_flags': os.environ.get('XLA_FLAGS', ''), 'host_memory': host_memory.state()}
  json_path.write_text(json.dumps({'method': name, 'metrics': result, 'settings': settings,
                                   'environment': environment}, indent=2) + '\n')
  md_path.write_text(markdown_table(name, result))
  return json_path, md_path


# --- Command line --------------------------------------------------------------------------


def readout_name(args: argparse.Namespace) -> str:
  """``--readout``, with its temperature for ``tempered``."""
  if args.readout == 'tempered':
    return f'tempered, T={args.readout_temperature:g}'
  return args.readout


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
  from goalnet_jax import predict
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--checkpoint', help='training workdir or checkpoint folder')
  parser.add_argument('--config', help='config file: a .py with get_config() or a JSON config '
                      '(default: the checkpoint\'s config.json)')
  parser.add_argument('--baseline', choices=['cv'], help='score constant velocity instead')
  parser.add_argument('--predictions', help='score this predictions file (.npz, any method; '
                      'see the module docstring) instead')
  parser.add_argument('--split', default='test', choices=['train', 'val', 'test'])
  parser.add_argument('--dataset', help='override config.data.name (jaad, pie, synthetic)')
  parser.add_argument('--data-dir', help='override config.data.data_dir (TFDS records)')
  parser.add_argument('--data-root', help='parse these annotations instead of reading records '
                      '(baseline or trajectory-only models)')
  parser.add_argument('--num-samples', type=int,
                      help=f'K of best-of-K (default {inference.DEFAULT_NUM_SAMPLES}; 1: the one '
                      'future of --readout; a GoalNet-Det checkpoint predicts one future)')
  parser.add_argument('--readout', choices=readouts.READOUTS, default=readouts.DEFAULT,
                      help='with --num-samples 1: how the one future is read out of the goal '
                      f'map (goalnet_jax.readouts; default {readouts.DEFAULT})')
  parser.add_argument('--readout-temperature', type=float,
                      default=readouts.DEFAULT_TEMPERATURE,
                      help='the temperature of --readout tempered (default '
                      f'{readouts.DEFAULT_TEMPERATURE:g})')
  parser.add_argument('--no-ttst', action='store_true', help='goals without TTST')
  parser.add_argument('--ttst-threshold', type=float, help=predict.TTST_THRESHOLD_HELP)
  parser.add_argument('--nll-samples', type=int, default=2000,
                      help='futures per window for the KDE-NLL (0: skip)')
  parser.add_argument('--decode-chunk', type=int, default=20,
                      help=predict.DECODE_CHUNK_HELP.replace('(default: all K at once)',
                                                             '(default 20: bounds the NLL draws)'))
  parser.add_argument('--batch-size', type=int, default=8)
  parser.add_argument('--max-windows', type=int, help='only the first N windows of the split')
  parser.add_argument('--subset', type=int,
                      help='N windows drawn at random from the split (see --subset-seed)')
  parser.add_argument('--subset-seed', type=int, default=0, help='seed of --subset')
  parser.add_argument('--shard', metavar='I/N',
                      help='score only block I (from 0) of the selected windows cut into N '
                      'contiguous blocks; --merge adds the N results up')
  parser.add_argument('--merge', nargs='+', metavar='JSON',
                      help='add up the results of --shard 0/N ... N-1/N (no scoring)')
  parser.add_argument('--seed', type=int, default=0,
                      help='goal-sampling seeds: window r of the split (its record index) is '
                      'sampled with the key of seed sampling.prediction_seeds(SEED, [r]) (its '
                      'NLL draws: ([r], [1])), as predict --seed and visualize --seed (default 0)')
  parser.add_argument('--output', help='output prefix for .json and .md')
  return parser.parse_args(argv)


# Settings in which the blocks of one --shard selection may differ: the block, and where the
# records were read (the same built records on another machine, in another folder).
SHARD_SETTINGS = ('shard', 'source')


def merge_shards(paths: Sequence[str], output: str | None
                 ) -> tuple[str, dict[str, Any], pathlib.Path]:
  """Adds up the results of ``--shard 0/N`` ... ``N-1/N``; returns like ``run``."""
  shards = []
  for path in paths:
    try:
      data = json.loads(pathlib.Path(path).read_text())
      shard = tuple(data['settings']['shard'])
      # The other fields the merge reads: a hand-edited file fails here, in one line.
      missing = [key for key, where in (('method', data), ('selected_windows', data['settings']),
                                        ('num_windows', data['metrics'])) if key not in where]
      if missing:
        raise KeyError(', '.join(missing))
    except (OSError, ValueError, KeyError, TypeError) as e:
      raise EvaluationError(f'--merge: {path} is not a result of evaluate --shard '
                            f'({type(e).__name__}: {e})') from None
    shards.append((path, shard, data))
  count = shards[0][1][1]
  found = sorted(shard for _, shard, _ in shards)
  if found != [(i, count) for i in range(count)]:
    names = ', '.join(f'{i}/{n}' for i, n in found)
    raise EvaluationError(f'--merge: needs blocks 0/{count} to {count - 1}/{count} once each, '
                          f'got {names}')
  first = shards[0][2]
  common = {k: v for k, v in first['settings'].items() if k not in SHARD_SETTINGS}
  for path, _, data in shards[1:]:
    settings = {k: v for k, v in data['settings'].items() if k not in SHARD_SETTINGS}
    differ = sorted(k for k in set(common) | set(settings) if common.get(k) != settings.get(k))
    if data['method'] != first['method']:
      differ.insert(0, 'method')
    if differ:
      raise EvaluationError(f'--merge: {path} and {shards[0][0]} differ in '
                            f'{", ".join(differ)}')
  total = sum(data['metrics']['num_windows'] for _, _, data in shards)
  if total != common['selected_windows']:
    raise EvaluationError(f'--merge: the blocks hold {total} windows, the selection '
                          f'{common["selected_windows"]}')
  result = {key: sum(data['metrics'][key] * data['metrics']['num_windows']
                     for _, _, data in shards) / total
            for key in first['metrics'] if key != 'num_windows'}
  result['num_windows'] = total
  ordered = sorted(shards, key=lambda item: item[1])
  settings = {**common, 'merged': [str(path) for path, _, _ in ordered],
              'sources': [data['settings'].get('source') for _, _, data in ordered]}
  prefix = pathlib.Path(output or re.sub(r'_shard\d+of\d+$', '',
                                         str(pathlib.Path(paths[0]).with_suffix(''))))
  write_results(prefix, first['method'], result, settings,
                environment=[data['environment'] for _, _, data in ordered])
  return first['method'], result, prefix


def score_predictions(args: argparse.Namespace, config: ml_collections.ConfigDict | None
                      ) -> tuple[str, dict[str, Any], pathlib.Path]:
  """Scores ``--predictions`` against the windows of the split; returns like ``run``."""
  path = pathlib.Path(args.predictions)
  name = args.dataset or (config.data.name if config else None)
  if name is None:
    raise EvaluationError('--dataset: needed with --predictions (jaad, pie or synthetic)')
  predictions = windows.load_predictions(path)
  data_dir = args.data_dir or (config.data.get('data_dir') if config else None)
  split = split_windows(name, args.split, data_root=args.data_root, data_dir=data_dir)
  records = windows.selected_records(len(split), subset=args.subset,
                                     subset_seed=args.subset_seed, max_windows=args.max_windows)
  what = windows.selection_name(f'the {name} {args.split} split', len(split), records,
                                args.subset, args.subset_seed)
  windows.check_window_ids(path, predictions, split, records, what)
  windows.check_boxes_near_image(path, predictions.boxes, split.image_sizes[records])
  num_samples = predictions.boxes.shape[1]
  # The KDE-NLL is fitted to all K futures of the file, when there are enough of them.
  nll_samples = num_samples if args.nll_samples and num_samples >= args.nll_samples else 0
  positions = np.arange(len(records))  # batch 'index' = row of the file
  result = scoring.evaluate_batches(
      windows.window_batches(split.boxes[records], args.batch_size, positions),
      scoring.predictions_batch_fn(predictions.boxes), num_samples=num_samples,
      nll_samples=nll_samples, total=math.ceil(len(records) / args.batch_size))
  settings = {'dataset': name, 'split': args.split, 'predictions': str(path),
              'num_samples': num_samples, 'nll_samples': nll_samples,
              'source': str(args.data_root or data_dir or 'synthetic generator'),
              'max_windows': args.max_windows, 'batch_size': args.batch_size}
  if args.subset is not None:
    settings.update(subset=args.subset, subset_seed=args.subset_seed,
                    subset_records=[int(i) for i in records])
  prefix = pathlib.Path(args.output or path.with_name(f'{path.stem}_eval_{args.split}'))
  write_results(prefix, path.name, result, settings)
  return path.name, result, prefix


def run(args: argparse.Namespace) -> tuple[str, dict[str, Any], pathlib.Path]:
  """Evaluates as the flags say; returns (method name, metrics, output prefix)."""
  from goalnet_jax import predictor as predictors
  sources = (args.checkpoint, args.baseline, args.predictions, args.merge)
  if sum(flag is not None for flag in sources) != 1:
    raise EvaluationError('pass exactly one of --checkpoint, --baseline, --predictions and '
                          '--merge')
  if args.merge is not None:
    return merge_shards(args.merge, args.output)
  check_scoring_flags(args)
  shard = windows.parse_shard(args.shard) if args.shard is not None else None
  config = config_checks.load_file(args.config) if args.config else None
  if args.predictions is not None:
    if shard is not None:
      raise EvaluationError('--shard: scores a model or the baseline; a predictions file is '
                            'scored whole')
    return score_predictions(args, config)
  predictor = None
  if args.checkpoint:
    if not args.readout_temperature > 0:
      raise EvaluationError(f'--readout-temperature must be positive, got '
                            f'{args.readout_temperature:g}')
    predictor = predictors.Predictor(args.checkpoint, num_samples=args.num_samples,
                                     ttst=not args.no_ttst, seed=args.seed,
                                     ttst_threshold=args.ttst_threshold, readout=args.readout,
                                     temperature=args.readout_temperature)
    config = config or predictor.config
  name = args.dataset or (config.data.name if config else None)
  if name is None:
    raise EvaluationError('--dataset: needed without --config or --checkpoint')
  settings = {'dataset': name, 'split': args.split, 'max_windows': args.max_windows,
              'batch_size': args.batch_size}
  method, predict_batch, num_samples, nll_samples, prefix = scored_method(args, predictor,
                                                                          settings)
  num_windows, batches_of = split_source(args, name, config, predictor, settings)
  records = windows.selected_records(num_windows, subset=args.subset,
                                     subset_seed=args.subset_seed, max_windows=args.max_windows)
  if args.subset is not None:
    settings.update(subset=args.subset, subset_seed=args.subset_seed,
                    subset_records=[int(i) for i in records])
  if shard is not None:
    settings.update(shard=list(shard), selected_windows=len(records))
    records = windows.shard_block(records, *shard)
    if not len(records):
      raise EvaluationError(f'--shard {args.shard}: block {shard[0]} of '
                            f'{settings["selected_windows"]} windows in {shard[1]} is empty')
    prefix = f'{prefix}_shard{shard[0]}of{shard[1]}'
  result = scoring.evaluate_batches(batches_of(records), predict_batch, num_samples=num_samples,
                                    ttst=not args.no_ttst, nll_samples=nll_samples,
                                    ranked=predictor is not None,
                                    total=math.ceil(len(records) / args.batch_size))
  write_results(prefix, method, result, settings)
  return method, result, pathlib.Path(prefix)


def check_scoring_flags(args: argparse.Namespace) -> None:
  """The sizes, thresholds and selections of a scoring run are ones it can use."""
  from goalnet_jax import predict
  for flag in ('num_samples', 'batch_size'):
    if getattr(args, flag) is not None and getattr(args, flag) < 1:
      raise EvaluationError(f'--{flag.replace("_", "-")} must be positive')
  if args.nll_samples < 0 or 0 < args.nll_samples < 5:
    raise EvaluationError('--nll-samples must be 0 (skip) or at least 5 (a 4-D KDE)')
  if args.subset is not None and args.max_windows is not None:
    raise EvaluationError('pass at most one of --subset and --max-windows')
  predict.check_ttst_threshold(args.ttst_threshold, EvaluationError)
  predict.check_decode_chunk(args.decode_chunk, EvaluationError)


def scored_method(args: argparse.Namespace, predictor, settings: dict[str, Any]
                  ) -> tuple[str, Callable, int, int, str]:
  """(name, batch prediction, K, NLL samples, default output prefix) of the method scored:
  ``predictor`` (GoalNet or GoalNet-Det), or constant velocity when it is None; its settings go
  into
  ``settings``."""
  if predictor is None:
    return ('Constant velocity', scoring.constant_velocity_batch, 1, 0,
            args.output or f'results/eval_cv_{args.split}')
  nll_samples = args.nll_samples
  if nll_samples and predictor.is_det:
    tqdm.tqdm.write(f'{predictor.name} predicts one future: the KDE-NLL (a density over '
                    f'{nll_samples} drawn futures) is skipped')
    nll_samples = 0
  elif nll_samples and predictor.bbox_variables is None:
    tqdm.tqdm.write('no bbox module in the checkpoint: the KDE-NLL is skipped (constant box '
                    'sizes make the 4-D KDE degenerate)')
    nll_samples = 0
  settings.update(checkpoint=str(args.checkpoint), num_samples=predictor.num_samples,
                  ttst=predictor.ttst, ttst_threshold=predictor.rel_threshold,
                  nll_samples=nll_samples, seed=args.seed, scale=predictor.scale)
  scene = predictor.model.scene
  if predictor.is_det:
    settings.update(model='det')
    method = f'{predictor.name} ({scene}, one future)'
  elif predictor.num_samples == 1:
    method = f'GoalNet ({scene}, one future: {readout_name(args)})'
    settings.update(readout=args.readout)
    if args.readout == 'tempered':
      settings.update(readout_temperature=args.readout_temperature)
  else:
    method = f'GoalNet ({scene}, {"TTST" if predictor.ttst else "no TTST"})'
  prefix = args.output or (f'results/eval_{pathlib.Path(args.checkpoint).resolve().name}_'
                           f'{args.split}')
  return (method, scoring.model_batch_fn(predictor, args.seed, args.decode_chunk),
          predictor.num_samples, nll_samples, prefix)


def split_source(args: argparse.Namespace, name: str, config, predictor,
                 settings: dict[str, Any]
                 ) -> tuple[int, Callable[[np.ndarray], Iterable[Batch]]]:
  """The number of windows of the split, and the batches of the records selected of them:
  parsed from the annotations (``--data-root``, or the synthetic generator without
  ``--data-dir``) or read from the TFDS records. ``settings['source']`` says which."""
  if args.data_root or (name == 'synthetic' and not args.data_dir):
    if predictor is not None and predictor.uses_scene:
      raise EvaluationError('--data-root: annotations have no scenes; this model needs the '
                            'TFDS records built with clips')
    boxes = windows.annotation_windows(name, args.data_root, args.split)
    settings['source'] = args.data_root or 'synthetic generator'
    return len(boxes), lambda records: windows.window_batches(boxes[records], args.batch_size,
                                                              records)
  from goalnet_jax import input_pipeline
  data_dir = args.data_dir or (config.data.get('data_dir') if config else None)
  if data_dir is None:
    raise EvaluationError(f'--data-root or --data-dir: needed to find the {name} windows')
  # The baseline reads only the boxes, which do not depend on the scale.
  scale = predictor.scale if predictor else float(config.data.scale if config else 1.0)
  try:
    source, _ = data_source.open_split(data_dir, name, args.split)
  except data_source.DatasetNotFoundError as e:
    raise EvaluationError(f'--data-dir: {e}') from None
  settings['source'] = str(data_dir)

  def batches_of(records: np.ndarray) -> Iterable[Batch]:
    try:
      return input_pipeline.create_dataset(
          data_dir, name, args.split, batch_size=args.batch_size, scale=scale, train=False,
          with_scene=bool(predictor and predictor.uses_scene), records=records)
    except ValueError as e:
      raise EvaluationError(f'--data-dir: {e}') from None

  return len(source), batches_of


def main(argv: Sequence[str] | None = None) -> int:
  from data_prep import common as data_common
  from goalnet_jax import checkpoints
  args = parse_args(argv)
  try:
    method, result, prefix = run(args)
  except (EvaluationError, inference.ModelKindError, config_checks.ConfigError,
          windows.SplitError, checkpoints.CheckpointError, data_common.DatasetError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  print(markdown_table(method, result), end='')
  print(f'{result["num_windows"]} windows; wrote {prefix}.json and {prefix}.md')
  return 0


if __name__ == '__main__':
  sys.exit(main())
