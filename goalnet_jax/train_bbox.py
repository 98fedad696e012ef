"""Training of the bbox width/height module on ground-truth tracks (SPEC §5).

Input: ``models.bbox_input`` of the observed boxes and the ground-truth centres of all 60
steps; target: the 45 future widths and heights; SmoothL1 (``bbox.smooth_l1_beta``), Adam
(``bbox.learning_rate``), batches of ``bbox.batch_size``; early dropout: the rate falls
linearly from ``bbox.dropout_p0`` to 0 over the first ``bbox.dropout_epochs`` epochs as in the
authors' ``train_bbox-wh.py`` (``dropout_rate``; a traced argument, so the schedule never
recompiles). The windows go in record order or shuffled (``bbox.shuffle``), with or without a
last partial batch (``bbox.drop_remainder``). The module is tiny and the windows fit in memory:
one jitted ``lax.scan`` runs a whole epoch. Every process computes the same thing (the data
are not sharded). Every ``bbox.eval_every`` epochs the module is validated; the variables of
the validated epoch with the lowest ``bbox.select_by`` (``wh_mse`` or ``val_loss``) go to
``workdir/bbox/`` when training ends (or stops on an error).
"""

from __future__ import annotations

import os
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from tqdm import tqdm

from goalnet_jax import checkpoints
from goalnet_jax import losses
from goalnet_jax import metrics as metrics_lib
from goalnet_jax import models
from goalnet_jax import training_common

NUM_OBSERVED = 15


def load_boxes(config: ml_collections.ConfigDict, split: str) -> np.ndarray:
  """All (N, 60, 4) float32 ground-truth boxes (original pixels) of a split, in record order."""
  from goalnet_jax import input_pipeline
  dataset = input_pipeline.create_dataset(
      config.data.data_dir, config.data.name, split, batch_size=1024, scale=config.data.scale,
      train=False, with_scene=False)
  return np.concatenate([b['boxes'][b['mask']] for b in dataset]).astype(np.float32)


def inputs_and_targets(boxes: jax.Array) -> tuple[jax.Array, jax.Array]:
  """(N, 150) module inputs and (N, 90) targets (45 future widths, 45 heights) of GT tracks."""
  x = models.bbox_input(boxes[:, :NUM_OBSERVED], metrics_lib.box_centers(boxes))
  future = boxes[:, NUM_OBSERVED:]
  targets = jnp.concatenate([future[..., 2] - future[..., 0], future[..., 3] - future[..., 1]],
                            axis=-1)
  return x, targets


def dropout_rate(config: ml_collections.ConfigDict, epoch: int) -> float:
  """Early dropout of (0-based) ``epoch``, as the authors schedule it.

  Their module starts at ``p0`` and, after each epoch e < E (``dropout_epochs``), takes the
  rate ``linspace(p0, 0, E)[e]``: epoch 0 and epoch 1 train at ``p0``, epoch e in 1..E at
  ``p0 * (1 - (e - 1) / (E - 1))``, reaching 0 at epoch E and staying there.
  """
  p0, last = config.bbox.dropout_p0, config.bbox.dropout_epochs
  if last <= 0:
    return 0.0
  if epoch == 0 or last == 1:  # linspace(p0, 0, 1) is [p0]
    return p0
  return p0 * (1.0 - min(epoch - 1, last - 1) / (last - 1))


def batch_order(key: jax.Array, num_windows: int, batch_size: int, *, shuffle: bool,
                drop_remainder: bool) -> tuple[jax.Array, jax.Array]:
  """(num_batches, batch_size) window indices of one epoch and their validity mask.

  Record order or a permutation; without ``drop_remainder`` the last batch holds the rest of
  the windows, padded with masked-out index-0 rows.
  """
  order = jax.random.permutation(key, num_windows) if shuffle else jnp.arange(num_windows)
  if drop_remainder:
    num_batches = num_windows // batch_size
    return (order[:num_batches * batch_size].reshape(num_batches, batch_size),
            jnp.ones((num_batches, batch_size), bool))
  num_batches = -(-num_windows // batch_size)
  padding = num_batches * batch_size - num_windows
  valid = jnp.arange(num_batches * batch_size) < num_windows
  order = jnp.concatenate([order, jnp.zeros((padding,), order.dtype)])
  return order.reshape(num_batches, batch_size), valid.reshape(num_batches, batch_size)


def make_epoch_fn(model: models.BBoxWH, tx: optax.GradientTransformation, batch_size: int,
                  beta: float, *, shuffle: bool, drop_remainder: bool):
  """Jitted (params, opt_state, key, rate, x, y) -> (params, opt_state, mean loss) for an epoch.

  Args of the returned function: x (N, 150) and y (N, 90) training data; one pass in batches
  of ``batch_size`` (``batch_order``); ``rate`` the dropout rate (traced). A partial batch's
  loss is the mean over its own windows, as a smaller batch's would be.
  """

  def loss_fn(params, x, y, valid, rate, key):
    pred = model.apply({'params': params}, x, dropout_rate=rate, deterministic=False,
                       rngs={'dropout': key})
    per_sample = losses.smooth_l1_per_sample(pred, y, beta=beta)
    return jnp.sum(jnp.where(valid, per_sample, 0.0)) / jnp.sum(valid)

  @jax.jit
  def epoch_fn(params, opt_state, key, rate, x, y):
    perm_key, step_key = jax.random.split(key)
    order, valid = batch_order(perm_key, x.shape[0], batch_size, shuffle=shuffle,
                               drop_remainder=drop_remainder)
    keys = jax.random.split(step_key, order.shape[0])

    def step(carry, inputs):
      params, opt_state = carry
      indices, valid, key = inputs
      loss, grads = jax.value_and_grad(loss_fn)(params, x[indices], y[indices], valid, rate,
                                                key)
      updates, opt_state = tx.update(grads, opt_state, params)
      return (optax.apply_updates(params, updates), opt_state), loss

    (params, opt_state), batch_losses = jax.lax.scan(step, (params, opt_state),
                                                     (order, valid, keys))
    return params, opt_state, batch_losses.mean()

  return epoch_fn


def make_eval_fn(model: models.BBoxWH, beta: float):
  """Jitted (params, x, boxes) -> {'val_loss', 'wh_mse'} over a whole split."""

  @jax.jit
  def eval_fn(params, x, y):
    pred = model.apply({'params': params}, x)
    return {'val_loss': losses.smooth_l1_per_sample(pred, y, beta=beta).mean(),
            'wh_mse': jnp.square(pred - y).mean()}

  return eval_fn


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | os.PathLike
                       ) -> dict[str, float]:
  """Trains the bbox module per ``config.bbox``; returns the best validation metrics."""
  workdir = pathlib.Path(workdir)
  select_by = config.bbox.select_by
  # config.json keeps recording the dtype the GoalNet stage ran in.
  training_common.resolve_dtype(config, workdir)
  if jax.process_index() == 0:
    checkpoints.save_config(config, workdir)
  training_common.ensure_dataset(config)
  batch_size = config.bbox.batch_size
  x, y = inputs_and_targets(jnp.asarray(load_boxes(config, config.data.train_split)))
  if x.shape[0] < batch_size:
    raise training_common.TrainingError(
        f'split {config.data.train_split!r} has {x.shape[0]} windows, fewer than one bbox batch '
        f'({batch_size})')
  val_x, val_y = inputs_and_targets(jnp.asarray(load_boxes(config, config.data.eval_split)))
  model = models.BBoxWH()
  beta = config.bbox.smooth_l1_beta
  init_key, key = jax.random.split(jax.random.PRNGKey(config.seed))
  params = model.init(init_key, x[:1])['params']
  tx = optax.adam(config.bbox.learning_rate)
  opt_state = tx.init(params)
  epoch_fn = make_epoch_fn(model, tx, batch_size, beta, shuffle=config.bbox.shuffle,
                           drop_remainder=config.bbox.drop_remainder)
  eval_fn = make_eval_fn(model, beta)
  writer = training_common.MetricsWriter(workdir)
  mngr = checkpoints.manager(workdir / checkpoints.BBOX_DIR, max_to_keep=1,
                             best_metric=select_by, async_save=config.train.async_checkpointing)
  best: dict[str, Any] = {}
  # The best epoch's weights stay in memory and are written once at the end: the authors'
  # selection validates every epoch, and thousands of checkpoint writes would dominate.
  best_state: tuple[int, Any, dict[str, float]] | None = None
  num_epochs = config.bbox.num_epochs
  bar = tqdm(range(num_epochs), desc='bbox', disable=jax.process_index() != 0,
             dynamic_ncols=True)
  try:
    for epoch in bar:
      rate = dropout_rate(config, epoch)
      params, opt_state, loss = epoch_fn(params, opt_state, jax.random.fold_in(key, epoch),
                                         jnp.float32(rate), x, y)
      if (epoch + 1) % config.bbox.eval_every and epoch + 1 != num_epochs:
        continue
      loss = float(loss)
      if not np.isfinite(loss):
        raise training_common.TrainingError(
            f'non-finite bbox loss ({loss}) in epoch {epoch + 1}; the best weights so far go '
            f'to {workdir / checkpoints.BBOX_DIR}')
      values = {k: float(v) for k, v in eval_fn(params, val_x, val_y).items()}
      bar.set_postfix(loss=f'{loss:.3f}', val_loss=f'{values["val_loss"]:.3f}')
      writer.write(epoch + 1, {'stage': 'bbox', 'epoch': epoch, 'train_loss': loss,
                               'dropout_rate': rate, **values})
      if best_state is None or values[select_by] < best_state[2][select_by]:
        best = {'bbox_val_loss': values['val_loss'], 'bbox_wh_mse': values['wh_mse'],
                'bbox_epoch': epoch}
        best_state = (epoch, params, values)
  finally:
    if best_state is not None:
      epoch, params, values = best_state
      checkpoints.save(mngr, epoch + 1, 'variables', {'params': params},
                       {'epoch': epoch, 'metrics': values}, metrics=values)
    mngr.wait_until_finished()
    mngr.close()
  return best
