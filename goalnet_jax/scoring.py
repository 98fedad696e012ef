"""Scoring predictions with the paper's Table 2 metrics (SPEC §7), batch by batch: the core of
``python -m goalnet_jax.evaluate`` and of training's ``validation.score``.

``evaluate_batches`` sums the per-window metrics of a ``PredictBatch`` under the padding mask
and divides once at the end; the predict-batch functions here turn a model (``model_batch_fn``
of a ``predictor.Predictor``, either kind), constant velocity or a file of predictions into one.
"""

from __future__ import annotations

from typing import Callable, Iterable

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from goalnet_jax import baselines, metrics, sampling
from goalnet_jax.windows import OBSERVED_STEPS, Batch

PredictBatch = Callable[[Batch, int, bool, int], np.ndarray]
TOP1 = 'top1_'  # prefix of the metrics of the most probable future alone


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
                     ranked: bool = False, total: int | None = None, leave: bool = True
                     ) -> dict[str, float]:
  """Table 2 metrics over batches.

  Args:
    batches: dicts with ``boxes`` (B, 60, 4) original pixels, ``mask`` (B,) bool and ``index``
      (B,) record indices (fixed B, padding masked out).
    predict_batch: ``(batch, num_samples, ttst, salt) -> (B, K, 45, 4)`` predicted boxes;
      ``salt`` separates the random streams of the best-of-K and the NLL draws.
    num_samples: K of the best-of-K metrics.
    ttst: passed to ``predict_batch`` for the best-of-K draws.
    nll_samples: futures per window for the KDE-NLL (0: no NLL).
    ranked: ``predict_batch`` gives the K futures most probable first; with K > 1 the
      metrics of the first alone (the top-1 future) come too, as ``top1_<metric>``.
    total: number of batches, for the progress bar.
    leave: keep the progress bar on screen when done.

  Returns:
    Means over the valid windows of ``metrics.TRAJECTORY_METRICS`` (+ ``kde_nll``, + the
    ``top1_`` ones) and ``num_windows``.
  """
  sums: dict[str, float] = {}
  count = 0
  for batch in tqdm.tqdm(batches, total=total, desc='evaluate', unit='batch',
                         dynamic_ncols=True, leave=leave):
    mask = np.asarray(batch['mask'], bool)
    gt = np.asarray(batch['boxes'][:, OBSERVED_STEPS:])
    pred = jnp.asarray(predict_batch(batch, num_samples, ttst, 0))
    gt32 = jnp.asarray(gt, jnp.float32)
    parts = [_trajectory_sums(pred, gt32, mask)]
    if ranked and num_samples > 1:
      parts.append({f'{TOP1}{key}': value
                    for key, value in _trajectory_sums(pred[:, :1], gt32, mask).items()})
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


def model_batch_fn(predictor, seed: int, decode_chunk: int = 20) -> PredictBatch:
  """``PredictBatch`` of a ``predictor.Predictor`` with ``sampling.window_seeds`` (salt 0: the
  best-of-K draws, as ``predict --split`` draws them; 1: the NLL draws). Draws of more than
  ``decode_chunk`` futures are decoded ``gcd(K, decode_chunk)`` goals per call
  (``inference.decode_chunk_of``).
  """
  def predict_batch(batch: Batch, num_samples: int, ttst: bool, salt: int) -> np.ndarray:
    seeds = sampling.window_seeds(seed, batch['index'], salt)
    scenes = batch.get('scene') if predictor.uses_scene else None
    if predictor.uses_scene and scenes is None:
      raise EvaluationError('the model uses the scene but the batches have none '
                            '(records built without clips?)')
    return predictor(batch['boxes'][:, :OBSERVED_STEPS], scenes, seeds=seeds,
                     num_samples=num_samples, ttst=ttst, decode_chunk=decode_chunk)['boxes']

  return predict_batch
