"""What training measures of its weights: the validation metrics over ``data.eval_split``
(every epoch, and every ``train.eval_every`` updates) and the benchmark score
(``train.score_every``).

``validation_metrics`` sums the eval step (``steps.eval_step``: loss, C_MSE and CF_MSE of the
deterministic prediction, and constant velocity's) over this process's validation batches.
``score`` predicts the ``train.score_windows`` windows (drawn with ``train.score_seed``) that
``score_batches`` holds, ``train.score_samples`` futures each with TTST, and keeps the centre
metrics of the best, next to constant velocity's on the same windows: the figures of
``python -m goalnet_jax.evaluate`` on those weights.
"""

from __future__ import annotations

import math
from typing import Any, Iterator

import jax
import jax.numpy as jnp
import ml_collections
from tqdm import tqdm

from goalnet_jax import checkpoints
from goalnet_jax import data_source
from goalnet_jax import inference
from goalnet_jax import input_pipeline
from goalnet_jax import parallel
from goalnet_jax import sampling
from goalnet_jax import scoring
from goalnet_jax import steps
from goalnet_jax import windows
from goalnet_jax.training_common import TrainingError


def eval_batches(config: ml_collections.ConfigDict) -> Iterator[dict]:
  """This process's validation batches, masked beyond ``data.max_eval_examples``."""
  dataset = input_pipeline.create_dataset(
      config.data.data_dir, config.data.name, config.data.eval_split,
      batch_size=parallel.local_batch_size(config.train.eval_batch_size),
      scale=config.data.scale, train=False, num_workers=config.data.num_workers,
      hflip=False, rotate90=False, with_scene=config.model.scene != 'none',
      shard_index=jax.process_index(), shard_count=jax.process_count())
  limit = config.data.max_eval_examples
  for batch in dataset:
    if limit >= 0:
      batch = {**batch, 'mask': batch['mask'] & (batch['index'] < limit)}
      if jax.process_count() == 1 and not batch['mask'].any():
        return
    yield batch


def validation_metrics(variables: dict[str, Any], eval_fn, config: ml_collections.ConfigDict,
                       mesh) -> dict[str, float]:
  """Validation loss, C_MSE, CF_MSE (and the constant-velocity baseline's) over eval_split."""
  totals = None
  for batch in tqdm(eval_batches(config), desc='validate', leave=False,
                    disable=jax.process_index() != 0):
    sums = eval_fn(variables,
                   parallel.global_batch(batch, mesh, steps.batch_keys(config, train=False)))
    totals = sums if totals is None else jax.tree.map(jnp.add, totals, sums)
  if totals is None:
    raise TrainingError(f'split {config.data.eval_split!r} of {config.data.name!r} is empty')
  totals = jax.device_get(totals)
  count = float(totals.pop('count'))
  return {('val_loss' if k == 'loss' else k): float(v) / count for k, v in totals.items()}


def score_batches(config: ml_collections.ConfigDict) -> list[dict]:
  """The fixed seeded subset of eval_split that ``score`` predicts, in memory (all of it on
  every process: scoring is a few hundred windows)."""
  source, _ = data_source.open_split(config.data.data_dir, config.data.name,
                                     config.data.eval_split)
  records = windows.random_subset(len(source), config.train.score_windows,
                                  config.train.score_seed)
  return list(input_pipeline.create_dataset(
      config.data.data_dir, config.data.name, config.data.eval_split,
      batch_size=config.train.eval_batch_size, scale=config.data.scale, train=False,
      with_scene=config.model.scene != 'none', records=records))


def score(variables: dict[str, Any], model, config: ml_collections.ConfigDict,
          batches: list[dict]) -> dict[str, float]:
  """Best of ``train.score_samples`` with TTST on the seeded subset, as the benchmark scores.

  The numbers equal ``python -m goalnet_jax.evaluate --checkpoint W --split <eval_split>
  --subset <score_windows> --subset-seed <score_seed> --num-samples <score_samples>`` on these
  weights (same sampling keys; the K decodes run ``train.score_decode_chunk`` goals at a time,
  which changes them only by float rounding); only the centre metrics are kept, since the bbox
  module is trained after GoalNet. Constant velocity's figures on the same windows come with them.
  """
  # Each process predicts the whole subset from ``variables`` as the training state holds them,
  # replicated (a copy to one device would be another input placement, so another compile).
  canvas = checkpoints.canvas_size(config)

  def predict_batch(batch, num_samples, ttst, salt):
    scene = jnp.asarray(batch['scene']) if config.model.scene != 'none' else None
    keys = sampling.seed_keys(sampling.window_seeds(0, batch['index'], salt))
    observed = jnp.asarray(batch['boxes'][:, :windows.OBSERVED_STEPS])
    return inference.predict_fn(model, variables, None, observed, scene, keys,
                                num_samples=num_samples, ttst=ttst,
                                rel_threshold=config.data.ttst_threshold,
                                scale=config.data.scale, canvas=canvas,
                                decode_chunk=math.gcd(num_samples,
                                                      config.train.score_decode_chunk))['boxes']

  result = scoring.evaluate_batches(batches, predict_batch,
                                    num_samples=config.train.score_samples, ttst=True,
                                    total=len(batches), leave=False)
  baseline = scoring.evaluate_batches(batches, scoring.constant_velocity_batch,
                                      num_samples=1, total=len(batches), leave=False)
  return {'score_cmse': result['cmse'], 'score_cfmse': result['cfmse'],
          'score_cv_cmse': baseline['cmse'], 'score_cv_cfmse': baseline['cfmse']}
