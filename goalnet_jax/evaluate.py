"""Scores a trained GoalNet (or the constant-velocity baseline) with the paper's Table 2 metrics.

Command line::

  # A trained model on the TFDS records of its config (test split, best of 20, TTST):
  python -m goalnet_jax.evaluate --checkpoint workdir/jaad [--split test] [--num-samples 20] \\
      [--no-ttst] [--ttst-threshold T] [--nll-samples 2000] [--batch-size 8] \\
      [--max-windows N | --subset N] [--output PREFIX]
  # The constant-velocity baseline straight from the annotations (no checkpoint, no records):
  python -m goalnet_jax.evaluate --baseline cv --dataset jaad --data-root data/JAAD --split test
  # Predictions of any method, from a file:
  python -m goalnet_jax.evaluate --predictions preds.npz --dataset jaad --data-root data/JAAD \\
      --split test

A predictions file is an ``.npz`` (``np.savez``) holding, for every window of the split in the
order of SPEC §2 (``--max-windows N``: the first N; ``--subset N``: the drawn ones, in order):

  boxes  (N, K, 45, 4) float   K >= 1 futures ``[x1, y1, x2, y2]``, original pixels
  video  (N,) str              e.g. ``video_0005``
  ped    (N,) str              e.g. ``0_5_12b``
  frame  (N,) int              frame of the last observed box (the window's 15th)

The ids are checked against the split's windows (annotations under ``--data-root``, or the
records under ``--data-dir``); the first window that differs, is missing or is extra is named.
The best-of-K metrics use all K futures; the KDE-NLL is computed from them when K is at least
``--nll-samples`` (2,000, as in the papers). ``python -m goalnet_jax.predict --split`` writes
this format for GoalNet. The default output prefix is ``<file>_eval_<split>`` beside the file.

It prints one row of Table 2 (MSE 0.5/1.0/1.5 s, C_MSE, CF_MSE, NLL; SPEC §7) and writes it to
``PREFIX.json`` and ``PREFIX.md`` (default prefix: ``<checkpoint>/eval_<split>``, or
``results/eval_cv_<split>`` in the current directory for the baseline).

``--subset N`` scores N windows drawn at random without replacement (``--subset-seed``; the
record indices are written to the JSON), for numbers on a representative sample of a split that
is too slow to score whole; ``--max-windows N`` takes the first N, which come from few videos.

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
import dataclasses
import importlib.util
import json
import math
import os
import pathlib
import sys
import zipfile
from typing import Any, Callable, Iterable, Iterator, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import tqdm

from goalnet_jax import baselines, metrics

OBSERVED_STEPS = 15
FUTURE_STEPS = 45
COLUMNS = (('mse_15', 'MSE 0.5s'), ('mse_30', 'MSE 1.0s'), ('mse_45', 'MSE 1.5s'),
           ('cmse', 'C_MSE'), ('cfmse', 'CF_MSE'), ('kde_nll', 'NLL'))
Batch = dict[str, np.ndarray]
PredictBatch = Callable[[Batch, int, bool, int], np.ndarray]


class EvaluationError(Exception):
  """Evaluation cannot run; the message is one line naming the flag, file or field."""


# --- Accumulation --------------------------------------------------------------------------


@jax.jit
def _trajectory_sums(pred_bbox: jax.Array, gt_bbox: jax.Array, mask: jax.Array):
  return metrics.masked_sums(metrics.trajectory_metrics_per_sample(pred_bbox, gt_bbox), mask)


@jax.jit
def _nll_sum_jit(pred_bbox: jax.Array, gt_bbox: jax.Array, mask: jax.Array):
  return metrics.masked_sums({'kde_nll': metrics.kde_nll_per_sample(pred_bbox, gt_bbox)}, mask)


def _nll_sum(pred_bbox: np.ndarray, gt_bbox: np.ndarray, mask: np.ndarray):
  """KDE-NLL sum in float64: box samples a few pixels apart around coordinates of ~1000
  (x1 and x2 moving together) give covariances that float32 Cholesky cannot factor."""
  with jax.enable_x64(True):
    sums = _nll_sum_jit(jnp.asarray(pred_bbox, jnp.float64), jnp.asarray(gt_bbox, jnp.float64),
                        jnp.asarray(mask))
    return {k: float(v) for k, v in sums.items()}


def evaluate_batches(batches: Iterable[Batch], predict_batch: PredictBatch, *,
                     num_samples: int, ttst: bool = True, nll_samples: int = 0,
                     total: int | None = None, leave: bool = True) -> dict[str, float]:
  """Table 2 metrics over batches.

  Args:
    batches: dicts with ``boxes`` (B, 60, 4) original pixels, ``mask`` (B,) bool and ``index``
      (B,) record indices (fixed B, padding masked out).
    predict_batch: ``(batch, num_samples, ttst, salt) -> (B, K, 45, 4)`` predicted boxes;
      ``salt`` separates the random streams of the best-of-K and the NLL draws.
    num_samples: K of the best-of-K metrics.
    ttst: passed to ``predict_batch`` for the best-of-K draws.
    nll_samples: futures per window for the KDE-NLL (0: no NLL).
    total: number of batches, for the progress bar.
    leave: keep the progress bar on screen when done.

  Returns:
    Means over the valid windows of ``metrics.TRAJECTORY_METRICS`` (+ ``kde_nll``) and
    ``num_windows``.
  """
  sums: dict[str, float] = {}
  count = 0
  for batch in tqdm.tqdm(batches, total=total, desc='evaluate', unit='batch',
                         dynamic_ncols=True, leave=leave):
    mask = np.asarray(batch['mask'], bool)
    gt = np.asarray(batch['boxes'][:, OBSERVED_STEPS:])
    parts = [_trajectory_sums(jnp.asarray(predict_batch(batch, num_samples, ttst, 0)),
                              jnp.asarray(gt, jnp.float32), mask)]
    if nll_samples:
      parts.append(_nll_sum(np.asarray(predict_batch(batch, nll_samples, False, 1)), gt, mask))
    for part in parts:
      for key, value in part.items():
        # Python floats (double) accumulate: no float32 drift over thousands of windows.
        sums[key] = sums.get(key, 0.0) + float(value)
    count += int(mask.sum())
  if count == 0:
    raise EvaluationError('no windows to evaluate')
  result = {key: value / count for key, value in sums.items()}
  result['num_windows'] = count
  return result


# --- Batches -------------------------------------------------------------------------------


def window_batches(boxes: np.ndarray, batch_size: int, indices: np.ndarray | None = None
                   ) -> Iterator[Batch]:
  """Fixed-size batches of (N, 60, 4) windows, the last padded (mask False, index -1).

  ``indices`` are the windows' record indices (default 0…N-1); they seed the sampling.
  """
  indices = np.arange(len(boxes)) if indices is None else np.asarray(indices)
  for start in range(0, len(boxes), batch_size):
    chunk = boxes[start:start + batch_size]
    valid = len(chunk)
    pad = batch_size - valid
    yield {'boxes': np.concatenate([chunk, np.repeat(chunk[-1:], pad, axis=0)]),
           'mask': np.arange(batch_size) < valid,
           'index': np.concatenate([indices[start:start + valid], np.full(pad, -1)])}


def random_subset(num_windows: int, size: int, seed: int) -> np.ndarray:
  """``size`` sorted record indices drawn without replacement from ``num_windows``."""
  if not 0 < size <= num_windows:
    raise EvaluationError(f'--subset: {size} windows asked of a split of {num_windows}')
  return np.sort(np.random.default_rng(seed).choice(num_windows, size, replace=False))


def limit_windows(batches: Iterable[Batch], max_windows: int | None) -> Iterator[Batch]:
  """The windows with record index < max_windows (all when None), in batches of one size."""
  for batch in batches:
    if max_windows is None:
      yield batch
      continue
    index = np.asarray(batch['index'])
    mask = np.asarray(batch['mask'], bool) & (index >= 0) & (index < max_windows)
    if not mask.any():
      return
    yield {**batch, 'mask': mask}


def annotation_split(name: str, root: str | None, split: str):
  """The ``data_prep.common.Windows`` (boxes and ids) of a split parsed from the annotations
  (the synthetic generator at its default size for ``'synthetic'``)."""
  from data_prep import jaad, pie, synthetic
  if name == 'synthetic':
    return synthetic.load_windows(split)
  loaders = {'jaad': jaad.load_windows, 'pie': pie.load_windows}
  if name not in loaders:
    raise EvaluationError(f'--dataset: unknown dataset {name!r} (jaad, pie or synthetic)')
  if root is None:
    raise EvaluationError(f'--data-root: needed to parse {name} annotations')
  return loaders[name](root, split)


def annotation_windows(name: str, root: str | None, split: str) -> np.ndarray:
  """(N, 60, 4) windows of a split parsed from the annotations (``data_prep``)."""
  return annotation_split(name, root, split).boxes


def record_split(data_dir: str, name: str, split: str):
  """The ``data_prep.common.Windows`` (boxes and ids) of a split of the TFDS records."""
  from data_prep import common
  from goalnet_jax import input_pipeline
  try:
    source, _ = input_pipeline.open_split(data_dir, name, split)
  except input_pipeline.DatasetNotFoundError as e:
    raise EvaluationError(f'--data-dir: {e}') from None
  records = [source[i] for i in range(len(source))]
  text = lambda key: np.asarray([bytes(r[key]).decode() for r in records], str)
  sizes = np.asarray([r['image_size'] for r in records], np.int64).reshape(-1, 2)
  return common.Windows(
      boxes=np.asarray([r['boxes'] for r in records], np.float64).reshape(
          -1, common.WINDOW_LENGTH, 4),
      video_ids=text('video_id'), set_ids=text('set_id'), ped_ids=text('ped_id'),
      scene_frames=np.asarray([r['scene_frame'] for r in records], np.int64),
      image_size=tuple(int(v) for v in sizes.max(axis=0)) if len(sizes) else (0, 0),
      image_sizes=sizes)


def split_windows(name: str, split: str, *, data_root: str | None = None,
                  data_dir: str | None = None):
  """The windows with their ids (``data_prep.common.Windows``) of a split, in SPEC §2 order:
  parsed from the annotations under ``data_root`` (the generator for ``synthetic`` without
  ``data_dir``), else read from the TFDS records under ``data_dir``."""
  if data_root is not None or (name == 'synthetic' and data_dir is None):
    return annotation_split(name, data_root, split)
  if data_dir is None:
    raise EvaluationError(f'--data-root or --data-dir: needed to find the {name} windows')
  return record_split(data_dir, name, split)


def selected_records(num_windows: int, args: argparse.Namespace) -> np.ndarray:
  """Record indices that ``--subset`` / ``--max-windows`` (or neither: all) select."""
  if args.subset is not None:
    return random_subset(num_windows, args.subset, args.subset_seed)
  return np.arange(num_windows if args.max_windows is None
                   else min(num_windows, args.max_windows))


# --- Predictions files ---------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Predictions:
  """A predictions file of any method (see the module docstring).

  Attributes:
    boxes: (N, K, 45, 4) float ``[x1, y1, x2, y2]``, original pixels.
    video, ped: (N,) str; frame: (N,) int64, the frame of the last observed box.
  """
  boxes: np.ndarray
  video: np.ndarray
  ped: np.ndarray
  frame: np.ndarray


def write_predictions(path: str | pathlib.Path, boxes: np.ndarray, video: np.ndarray,
                      ped: np.ndarray, frame: np.ndarray) -> None:
  """Writes a predictions file (uncompressed ``.npz``)."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  with path.open('wb') as file:  # np.savez would append '.npz' to any other suffix
    np.savez(file, boxes=boxes, video=np.asarray(video, str), ped=np.asarray(ped, str),
             frame=np.asarray(frame, np.int64))


def load_predictions(path: str | pathlib.Path) -> Predictions:
  """Reads and checks a predictions file.

  Raises:
    EvaluationError: one line naming the file and the field: not an ``.npz``, a missing field,
      a wrong shape or dtype, fields of different lengths, non-finite boxes.
  """
  path = pathlib.Path(path)
  if not path.is_file():
    raise EvaluationError(f'{path}: no such file')
  try:
    data = np.load(path, allow_pickle=False)
  except (OSError, ValueError, zipfile.BadZipFile) as e:
    raise EvaluationError(f'{path}: not a readable .npz file ({e})') from None
  if not isinstance(data, np.lib.npyio.NpzFile):
    raise EvaluationError(f'{path}: a single array, expected an .npz with boxes, video, ped '
                          'and frame')
  fields = {}
  with data:
    for name in ('boxes', 'video', 'ped', 'frame'):
      if name not in data.files:
        raise EvaluationError(f'{path}: {name}: missing field')
      try:
        fields[name] = data[name]
      except ValueError as e:  # object arrays need pickle
        raise EvaluationError(f'{path}: {name}: {e} (save strings as a numpy str array)'
                              ) from None
  boxes = fields['boxes']
  if (boxes.ndim != 4 or boxes.shape[2:] != (FUTURE_STEPS, 4) or 0 in boxes.shape[:2]
      or not np.issubdtype(boxes.dtype, np.floating)):
    raise EvaluationError(f'{path}: boxes: expected float (N, K, {FUTURE_STEPS}, 4) with N, K '
                          f'>= 1, got {boxes.dtype} {boxes.shape}')
  finite = np.isfinite(boxes).reshape(len(boxes), -1).all(axis=1)
  if not finite.all():
    raise EvaluationError(f'{path}: boxes: non-finite values in window {np.argmin(finite)}')
  for name, kinds, what in (('video', 'US', 'str'), ('ped', 'US', 'str'),
                            ('frame', 'iu', 'integer')):
    value = fields[name]
    if value.ndim != 1 or value.dtype.kind not in kinds:
      raise EvaluationError(f'{path}: {name}: expected a 1-D {what} array, got {value.dtype} '
                            f'{value.shape}')
    if len(value) != len(boxes):
      raise EvaluationError(f'{path}: {name}: {len(value)} entries, boxes has {len(boxes)} '
                            'windows')
  return Predictions(boxes=boxes, video=fields['video'].astype(str),
                     ped=fields['ped'].astype(str), frame=fields['frame'].astype(np.int64))


def check_window_ids(path: str | pathlib.Path, predictions: Predictions, windows,
                     records: np.ndarray, what: str) -> None:
  """The file holds exactly the windows ``records`` of ``windows``, in that order.

  Raises:
    EvaluationError: naming the first window that differs, is missing or is extra.
  """
  expected = (windows.video_ids[records], windows.ped_ids[records],
              windows.scene_frames[records])
  got = (predictions.video, predictions.ped, predictions.frame)
  describe = lambda ids, i: f'video {ids[0][i]} ped {ids[1][i]} frame {ids[2][i]}'
  common = min(len(records), len(predictions.video))
  differs = np.zeros(common, bool)
  for want, have in zip(expected, got):
    differs |= want[:common] != have[:common]
  if differs.any():
    i = int(np.argmax(differs))
    raise EvaluationError(f'{path}: window {i}: expected {describe(expected, i)}, got '
                          f'{describe(got, i)} (windows must follow the order of {what}, '
                          'SPEC §2)')
  if len(predictions.video) < len(records):
    raise EvaluationError(f'{path}: {len(predictions.video)} windows, {what} has '
                          f'{len(records)}: window {common} ({describe(expected, common)}) '
                          'is missing')
  if len(predictions.video) > len(records):
    raise EvaluationError(f'{path}: {len(predictions.video)} windows, {what} has '
                          f'{len(records)}: window {common} ({describe(got, common)}) is extra')


# --- Predictors ----------------------------------------------------------------------------


def constant_velocity_batch(batch: Batch, num_samples: int, ttst: bool, salt: int
                            ) -> np.ndarray:
  """(B, 1, 45, 4): the deterministic constant-velocity prediction (K = 1)."""
  del num_samples, ttst, salt
  obs = jnp.asarray(batch['boxes'][:, :OBSERVED_STEPS], jnp.float32)
  return baselines.constant_velocity(obs)[:, None]


def predictions_batch_fn(boxes: np.ndarray) -> PredictBatch:
  """``PredictBatch`` reading (N, K, 45, 4) predicted boxes by the batches' ``index``, which
  must be rows of ``boxes`` (the same K futures for every draw)."""

  def predict_batch(batch: Batch, num_samples: int, ttst: bool, salt: int) -> np.ndarray:
    del num_samples, ttst, salt
    return boxes[np.maximum(batch['index'], 0)]  # padding (index -1) is masked out

  return predict_batch


def window_keys(seed: int, salt: int, index: jax.Array) -> jax.Array:
  """(N,) sampling keys fold_in(fold_in(key(seed), salt), record index) of (N,) indices."""
  base = jax.random.fold_in(jax.random.key(seed), salt)
  return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(index, jnp.int32))


def model_batch_fn(predictor, seed: int, decode_chunk: int = 20) -> PredictBatch:
  """``PredictBatch`` of a ``predict.Predictor`` with ``window_keys`` (salt 0: best-of-K draws,
  1: NLL draws). Draws of more than ``decode_chunk`` futures are decoded
  ``gcd(K, decode_chunk)`` goals per call.
  """
  keys_of = jax.jit(window_keys, static_argnums=(0, 1))

  def predict_batch(batch: Batch, num_samples: int, ttst: bool, salt: int) -> np.ndarray:
    keys = keys_of(seed, salt, batch['index'])
    scenes = batch.get('scene') if predictor.uses_scene else None
    if predictor.uses_scene and scenes is None:
      raise EvaluationError('the model uses the scene but the batches have none '
                            '(records built without clips?)')
    chunk = math.gcd(num_samples, decode_chunk) if num_samples > decode_chunk else None
    return predictor(batch['boxes'][:, :OBSERVED_STEPS], scenes, rng=keys,
                     num_samples=num_samples, ttst=ttst, decode_chunk=chunk)['boxes']

  return predict_batch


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
  header = '| method | ' + ' | '.join(title for _, title in COLUMNS) + ' |'
  rule = '|---|' + '---:|' * len(COLUMNS)
  return '\n'.join([header, rule, format_row(name, result)]) + '\n'


def write_results(prefix: str | pathlib.Path, name: str, result: dict[str, Any],
                  settings: dict[str, Any]) -> tuple[pathlib.Path, pathlib.Path]:
  prefix = pathlib.Path(prefix)
  prefix.parent.mkdir(parents=True, exist_ok=True)
  json_path, md_path = prefix.with_name(prefix.name + '.json'), prefix.with_name(
      prefix.name + '.md')
  # Where the numbers were computed, e.g. which XLA:CPU flags the process ran with.
  environment = {'jax': jax.__version__, 'device': jax.devices()[0].device_kind,
                 'xla_flags': os.environ.get('XLA_FLAGS', '')}
  json_path.write_text(json.dumps({'method': name, 'metrics': result, 'settings': settings,
                                   'environment': environment}, indent=2) + '\n')
  md_path.write_text(markdown_table(name, result))
  return json_path, md_path


# --- Command line --------------------------------------------------------------------------


def load_config_file(path: str) -> ml_collections.ConfigDict:
  """``get_config()`` of a config file such as ``configs/jaad.py``."""
  file = pathlib.Path(path)
  if not file.is_file():
    raise EvaluationError(f'--config: no such file {file}')
  spec = importlib.util.spec_from_file_location(f'_config_{file.stem}', file)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  if not hasattr(module, 'get_config'):
    raise EvaluationError(f'--config: {file} has no get_config()')
  return module.get_config()


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
  from goalnet_jax import predict
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--checkpoint', help='training workdir or checkpoint folder')
  parser.add_argument('--config', help='config file (default: the checkpoint\'s config.json)')
  parser.add_argument('--baseline', choices=['cv'], help='score constant velocity instead')
  parser.add_argument('--predictions', help='score this predictions file (.npz, any method; '
                      'see the module docstring) instead')
  parser.add_argument('--split', default='test', choices=['train', 'val', 'test'])
  parser.add_argument('--dataset', help='override config.data.name (jaad, pie, synthetic)')
  parser.add_argument('--data-dir', help='override config.data.data_dir (TFDS records)')
  parser.add_argument('--data-root', help='parse these annotations instead of reading records '
                      '(baseline or trajectory-only models)')
  parser.add_argument('--num-samples', type=int, default=20, help='K of best-of-K')
  parser.add_argument('--no-ttst', action='store_true', help='goals without TTST')
  parser.add_argument('--ttst-threshold', type=float, help=predict.TTST_THRESHOLD_HELP)
  parser.add_argument('--nll-samples', type=int, default=2000,
                      help='futures per window for the KDE-NLL (0: skip)')
  parser.add_argument('--decode-chunk', type=int, default=20,
                      help='most goals per trajectory-decoder call (bounds memory for the '
                      'NLL draws)')
  parser.add_argument('--batch-size', type=int, default=8)
  parser.add_argument('--max-windows', type=int, help='only the first N windows of the split')
  parser.add_argument('--subset', type=int,
                      help='N windows drawn at random from the split (see --subset-seed)')
  parser.add_argument('--subset-seed', type=int, default=0, help='seed of --subset')
  parser.add_argument('--seed', type=int, default=0)
  parser.add_argument('--output', help='output prefix for .json and .md')
  return parser.parse_args(argv)


def score_predictions(args: argparse.Namespace, config: ml_collections.ConfigDict | None
                      ) -> tuple[str, dict[str, Any], pathlib.Path]:
  """Scores ``--predictions`` against the windows of the split; returns like ``run``."""
  path = pathlib.Path(args.predictions)
  name = args.dataset or (config.data.name if config else None)
  if name is None:
    raise EvaluationError('--dataset: needed with --predictions (jaad, pie or synthetic)')
  predictions = load_predictions(path)
  data_dir = args.data_dir or (config.data.get('data_dir') if config else None)
  windows = split_windows(name, args.split, data_root=args.data_root, data_dir=data_dir)
  records = selected_records(len(windows), args)
  what = f'the {name} {args.split} split'
  if args.subset is not None:
    what = f'--subset {args.subset} (seed {args.subset_seed}) of {what}'
  elif len(records) < len(windows):
    what = f'the first {len(records)} windows (--max-windows) of {what}'
  check_window_ids(path, predictions, windows, records, what)
  num_samples = predictions.boxes.shape[1]
  # The KDE-NLL is fitted to all K futures of the file, when there are enough of them.
  nll_samples = num_samples if args.nll_samples and num_samples >= args.nll_samples else 0
  positions = np.arange(len(records))  # batch 'index' = row of the file
  result = evaluate_batches(window_batches(windows.boxes[records], args.batch_size, positions),
                            predictions_batch_fn(predictions.boxes), num_samples=num_samples,
                            nll_samples=nll_samples,
                            total=math.ceil(len(records) / args.batch_size))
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
  from goalnet_jax import predict
  if sum(flag is not None for flag in (args.checkpoint, args.baseline, args.predictions)) != 1:
    raise EvaluationError('pass exactly one of --checkpoint, --baseline and --predictions')
  for flag in ('num_samples', 'batch_size'):
    if getattr(args, flag) < 1:
      raise EvaluationError(f'--{flag.replace("_", "-")} must be positive')
  if args.nll_samples < 0 or 0 < args.nll_samples < 5:
    raise EvaluationError('--nll-samples must be 0 (skip) or at least 5 (a 4-D KDE)')
  if args.subset is not None and args.max_windows is not None:
    raise EvaluationError('pass at most one of --subset and --max-windows')
  predict.check_ttst_threshold(args.ttst_threshold, EvaluationError)
  config = load_config_file(args.config) if args.config else None
  if args.predictions is not None:
    return score_predictions(args, config)
  predictor = None
  if args.checkpoint:
    predictor = predict.Predictor(args.checkpoint, num_samples=args.num_samples,
                                  ttst=not args.no_ttst, seed=args.seed,
                                  ttst_threshold=args.ttst_threshold)
    config = config or predictor.config
  name = args.dataset or (config.data.name if config else None)
  if name is None:
    raise EvaluationError('--dataset: needed without --config or --checkpoint')
  settings = {'dataset': name, 'split': args.split, 'max_windows': args.max_windows,
              'batch_size': args.batch_size}

  if predictor is None:
    method, predict_batch, num_samples, nll_samples = 'Constant velocity', \
        constant_velocity_batch, 1, 0
    prefix = args.output or f'results/eval_cv_{args.split}'
  else:
    method = f'GoalNet ({predictor.model.scene}, {"TTST" if predictor.ttst else "no TTST"})'
    predict_batch = model_batch_fn(predictor, args.seed, args.decode_chunk)
    num_samples = args.num_samples
    nll_samples = args.nll_samples
    if nll_samples and predictor.bbox_variables is None:
      tqdm.tqdm.write('no bbox module in the checkpoint: the KDE-NLL is skipped (constant box '
                      'sizes make the 4-D KDE degenerate)')
      nll_samples = 0
    prefix = args.output or str(pathlib.Path(args.checkpoint) / f'eval_{args.split}')
    settings.update(checkpoint=str(args.checkpoint), num_samples=num_samples,
                    ttst=predictor.ttst, ttst_threshold=predictor.rel_threshold,
                    nll_samples=nll_samples, seed=args.seed, scale=predictor.scale)

  data_dir = args.data_dir or (config.data.get('data_dir') if config else None)
  if args.data_root or (name == 'synthetic' and not args.data_dir):
    if predictor is not None and predictor.uses_scene:
      raise EvaluationError('--data-root: annotations have no scenes; this model needs the '
                            'TFDS records built with clips')
    boxes = annotation_windows(name, args.data_root, args.split)
    records = selected_records(len(boxes), args)
    total_windows = len(records)
    batches = window_batches(boxes[records], args.batch_size, records)
    settings['source'] = args.data_root or 'synthetic generator'
  else:
    from goalnet_jax import input_pipeline
    if data_dir is None:
      raise EvaluationError(f'--data-root or --data-dir: needed to find the {name} windows')
    # The baseline reads only the boxes, which do not depend on the scale.
    scale = predictor.scale if predictor else float(config.data.scale if config else 1.0)
    try:
      records = None
      source, _ = input_pipeline.open_split(data_dir, name, args.split)
      if args.subset is not None:
        records = random_subset(len(source), args.subset, args.subset_seed)
      dataset = input_pipeline.create_dataset(
          data_dir, name, args.split, batch_size=args.batch_size, scale=scale, train=False,
          with_scene=bool(predictor and predictor.uses_scene), records=records)
    except (input_pipeline.DatasetNotFoundError, ValueError) as e:
      raise EvaluationError(f'--data-dir: {e}') from None
    batches = limit_windows(dataset, args.max_windows)
    total_windows = len(source) if records is None else len(records)
    if args.max_windows is not None:
      total_windows = min(total_windows, args.max_windows)
    settings['source'] = str(data_dir)
  if records is not None and args.subset is not None:
    settings.update(subset=args.subset, subset_seed=args.subset_seed,
                    subset_records=[int(i) for i in records])
  total = math.ceil(total_windows / args.batch_size)
  result = evaluate_batches(batches, predict_batch, num_samples=num_samples,
                            ttst=not args.no_ttst, nll_samples=nll_samples, total=total)
  write_results(prefix, method, result, settings)
  return method, result, pathlib.Path(prefix)


def main(argv: Sequence[str] | None = None) -> int:
  from data_prep import common as data_common
  from goalnet_jax import checkpoints
  args = parse_args(argv)
  try:
    method, result, prefix = run(args)
  except (EvaluationError, checkpoints.CheckpointError, data_common.DatasetError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  print(markdown_table(method, result), end='')
  print(f'{result["num_windows"]} windows; wrote {prefix}.json and {prefix}.md')
  return 0


if __name__ == '__main__':
  sys.exit(main())
