"""The jitted steps of GoalNet's training: one optimizer step and one validation step (SPEC §5).

Per step (one pure function, jitted with a replicated state and a data-sharded batch): heatmaps
rendered on device from the batch's centres (15 observed distance maps, the teacher-forced
goal's distance map, 45 Gaussian targets), loss = (BCE(goal) + BCE(trajectory)) *
``train.loss_scale``, the update of ``train_state.make_optimizer`` times the plateau scale, and
the moving average of the weights with ``train.ema_decay``. The validation step sums the loss,
C_MSE and CF_MSE of the deterministic prediction and of the constant-velocity baseline.

A ``models.GoalNetDet`` (``model.kind`` 'det', SPEC §4b) trains in the same steps with its own
loss, BCE(its 45 logit maps) * ``train.loss_scale`` (no goal map, no teacher forcing); its
deterministic prediction is its one future, the soft-argmax of each map.
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import flax
import jax
import jax.numpy as jnp
import ml_collections
import optax

from goalnet_jax import baselines
from goalnet_jax import checkpoints
from goalnet_jax import geometry
from goalnet_jax import heatmaps
from goalnet_jax import losses
from goalnet_jax import metrics as metrics_lib
from goalnet_jax import models
from goalnet_jax import parallel
from goalnet_jax.train_state import (FROZEN_MODULES, NUM_OBSERVED, TrainState, make_ema,
                                     make_optimizer, trainable)


# ---------------------------------------------------------------------------------- the batch


def render_inputs(centers: jax.Array, height: int, width: int, side: int, *,
                  sigma: float = 4.0, kernel_size: int = 31, target_mode: str = 'official'
                  ) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Observed maps, teacher-forced goal map and Gaussian targets of a batch.

  Args:
    centers: (N, 60, 2) centres in heatmap pixels (15 observed, 45 future).
    height, width: canvas size.
    side: template side ``geometry.template_side(scale)``.
    sigma, kernel_size, target_mode: the Gaussian targets (defaults: the authors').

  Returns:
    obs_maps (N, H, W, 15), goal_map (N, H, W, 1) (distance map of the step-45 centre) and
    targets (N, H, W, 45).
  """
  obs_maps = heatmaps.distance_maps(centers[:, :NUM_OBSERVED], height, width, side)
  goal_map = heatmaps.distance_maps(centers[:, -1:], height, width, side)
  targets = heatmaps.gaussian_maps(centers[:, NUM_OBSERVED:], height, width, sigma=sigma,
                                   kernel_size=kernel_size, mode=target_mode)
  return obs_maps, goal_map, targets


def target_options(config: ml_collections.ConfigDict) -> dict[str, Any]:
  """``render_inputs`` keyword arguments for the Gaussian targets of ``config.heatmap``."""
  sigma, kernel_size = heatmaps.target_size(
      config.heatmap.sigma, config.heatmap.window, config.data.scale,
      physical=config.heatmap.physical)
  return {'sigma': sigma, 'kernel_size': kernel_size, 'target_mode': config.heatmap.target_mode}


def render_batch(centers: jax.Array, config: ml_collections.ConfigDict
                 ) -> tuple[jax.Array, jax.Array, jax.Array]:
  """``render_inputs`` on the configured canvas, template and targets."""
  height, width = checkpoints.canvas_size(config)
  return render_inputs(centers, height, width, geometry.template_side(config.data.scale),
                       **target_options(config))


def scene_input(batch: dict[str, jax.Array], with_scene: bool) -> jax.Array | None:
  """(N, H, W, 3) float32 RGB in [0, 1] from the uint8 canvas, or None without scene."""
  return batch['scene'].astype(jnp.float32) / 255.0 if with_scene else None


def batch_keys(config: ml_collections.ConfigDict, train: bool) -> tuple[str, ...]:
  """The entries of a batch that the train (or eval) step reads: the only ones put on device."""
  keys = ('centers', 'mask') if train else ('centers', 'boxes', 'mask')
  return keys + (('scene',) if config.model.scene != 'none' else ())


# --------------------------------------------------------------------------------- the steps


def _frozen(params: Any) -> Any:
  """Stops gradients into the frozen modules (so XLA does not compute them at all)."""
  return {k: jax.lax.stop_gradient(v) if k in FROZEN_MODULES else v for k, v in params.items()}


def train_loss(params: Any, state: TrainState, batch: dict[str, jax.Array], dropout_rng: jax.Array,
               *, model, config: ml_collections.ConfigDict) -> tuple[jax.Array, Any]:
  """The training loss of a batch (SPEC §5) and the model's updated collections.

  Heatmaps are rendered from ``batch['centers']`` (``render_batch``), the trajectory decoder is
  teacher-forced with the ground-truth goal, and the loss is (BCE(goal) + BCE(trajectory)) *
  ``train.loss_scale``, averaged over the valid samples of ``batch['mask']``; a GoalNet-Det's is
  BCE(its logits) * ``train.loss_scale`` (SPEC §4b). A non-zero ``train.goal_mean_loss_weight``
  adds that weight times the squared distance (heatmap pixels) from each goal-decoder step's
  (GoalNet-Det: each step's) soft-argmax to its future centre, mean over the 45 steps: the
  soft-argmax is the mean of the map's softmax, which the one deterministic future reads, and
  the squared error is what C_MSE scores (off by default: the authors' loss).
  """
  obs_maps, goal_map, targets = render_batch(batch['centers'], config)
  scene = scene_input(batch, config.model.scene != 'none')
  variables = {'params': _frozen(params), **state.model_state}
  apply = functools.partial(model.apply, variables, train=True, rngs={'dropout': dropout_rng},
                            mutable=list(state.model_state))
  # step_logits: one map per future step, whose soft-argmax centres the goal-mean term scores.
  if isinstance(model, models.GoalNetDet):
    step_logits, new_model_state = apply(obs_maps, scene)
    per_sample = losses.det_loss_per_sample(step_logits, targets,
                                            loss_scale=config.train.loss_scale)
  else:
    (step_logits, traj_logits), new_model_state = apply(obs_maps, goal_map, scene)
    per_sample = losses.goalnet_loss_per_sample(step_logits, traj_logits, targets,
                                                loss_scale=config.train.loss_scale)
  if config.train.goal_mean_loss_weight:
    per_sample += config.train.goal_mean_loss_weight * losses.soft_argmax_mse_per_sample(
        step_logits, batch['centers'][:, NUM_OBSERVED:])
  return losses.masked_mean(per_sample, batch['mask']), new_model_state


def train_step(state: TrainState, batch: dict[str, jax.Array], *, model,
               config: ml_collections.ConfigDict) -> tuple[TrainState, dict[str, jax.Array]]:
  """One optimizer step on a global batch; pure (jit it with ``make_train_step``).

  Args:
    state: the training state.
    batch: ``centers`` (B, 60, 2) heatmap pixels, ``mask`` (B,), ``scene`` (B, H, W, 3) uint8
      when the model uses the scene.

  Returns:
    The new state and {'loss': scalar, 'grad_norm': scalar}.
  """
  rng, dropout_rng = jax.random.split(state.rng)
  (loss, new_model_state), grads = jax.value_and_grad(train_loss, has_aux=True)(
      state.params, state, batch, dropout_rng, model=model, config=config)
  tx = make_optimizer(config)
  updates, opt_state = tx.update(grads, state.opt_state, state.params)
  updates = jax.tree.map(lambda u: u * state.plateau_state.scale.astype(u.dtype), updates)
  params = optax.apply_updates(state.params, updates)
  ema_state = state.ema
  if ema_state is not None:
    _, ema_state = make_ema(config).update(trainable(params), ema_state)
  new_state = state.replace(step=state.step + 1, params=params,
                            model_state=flax.core.unfreeze(new_model_state),
                            opt_state=opt_state, rng=rng, ema=ema_state)
  return new_state, {'loss': loss, 'grad_norm': optax.tree.norm(grads)}


def _deterministic_decode(module, obs_maps, goal_map, scene, *, height: int, width: int,
                          side: int):
  """Goal logits, teacher-forced trajectory logits and the soft-argmax trajectory.

  The deterministic prediction: soft-argmax of goal step 45 -> its distance map -> trajectory
  decoder -> soft-argmax of each step (heatmap pixels, (N, 45, 2)).
  """
  features = module.encode(module.encoder_input(obs_maps, scene))
  goal_logits = module.decode_goal(features)
  traj_logits = module.decode_traj(features, goal_map)
  goal_xy = heatmaps.soft_argmax(goal_logits[..., -1:])
  pred_logits = module.decode_traj(
      features, heatmaps.distance_maps(goal_xy, height, width, side))
  return goal_logits, traj_logits, heatmaps.soft_argmax(pred_logits)


def eval_step(variables: dict[str, Any], batch: dict[str, jax.Array], *, model,
              config: ml_collections.ConfigDict) -> dict[str, jax.Array]:
  """Sums over the valid samples of a batch: loss, C_MSE, CF_MSE and the sample count.

  The metrics are those of the deterministic prediction (``_deterministic_decode``), or a
  GoalNet-Det's one future.

  Args:
    variables: the model's (``model_variables``): the trained weights or their average.
    batch: ``centers`` (B, 60, 2), ``boxes`` (B, 60, 4) original pixels, ``mask`` (B,)
      (False for padding and beyond ``data.max_eval_examples``), ``scene`` if used.
  """
  height, width = checkpoints.canvas_size(config)
  side = geometry.template_side(config.data.scale)
  obs_maps, goal_map, targets = render_batch(batch['centers'], config)
  scene = scene_input(batch, config.model.scene != 'none')
  if isinstance(model, models.GoalNetDet):
    logits = model.apply(variables, obs_maps, scene)
    loss = losses.det_loss_per_sample(logits, targets, loss_scale=config.train.loss_scale)
    pred = heatmaps.soft_argmax(logits)
  else:
    goal_logits, traj_logits, pred = model.apply(
        variables, obs_maps, goal_map, scene,
        method=functools.partial(_deterministic_decode, height=height, width=width, side=side))
    loss = losses.goalnet_loss_per_sample(goal_logits, traj_logits, targets,
                                          loss_scale=config.train.loss_scale)
  per_sample = {'loss': loss}
  gt_centers = metrics_lib.box_centers(batch['boxes'][:, NUM_OBSERVED:])
  per_sample.update(metrics_lib.center_metrics_per_sample((pred / config.data.scale)[:, None],
                                                          gt_centers))
  baseline_boxes = baselines.constant_velocity(batch['boxes'][:, :NUM_OBSERVED])
  baseline = metrics_lib.center_metrics_per_sample(
      metrics_lib.box_centers(baseline_boxes)[:, None], gt_centers)
  per_sample.update({f'cv_{k}': v for k, v in baseline.items()})
  sums = metrics_lib.masked_sums(per_sample, batch['mask'])
  sums['count'] = jnp.sum(batch['mask'].astype(jnp.float32))
  return sums


# The entries of a config that the steps read (the whole section for None). The steps get
# these alone: a run whose config differs elsewhere (logging, checkpoints, validation, its
# length) reuses the program traced and compiled for another, and a step that read any other
# entry would fail as it is traced.
STEP_CONFIG = {
    'data': ('image_size', 'scale'),
    'heatmap': None,
    'model': None,
    'train': ('learning_rate', 'warmup_steps', 'lr_schedule', 'lr_decay_steps',
              'lr_decay_factor', 'cosine_decay_steps', 'cosine_end_factor', 'grad_clip_norm',
              'grad_accum_steps', 'loss_scale', 'goal_mean_loss_weight', 'ema_decay'),
}


def step_config(config: ml_collections.ConfigDict) -> ml_collections.FrozenConfigDict:
  """The ``STEP_CONFIG`` entries of ``config`` (equal for equal entries, locked or not)."""
  return ml_collections.FrozenConfigDict({
      section: config[section].to_dict() if keys is None else
      {key: config[section][key] for key in keys if key in config[section]}
      for section, keys in STEP_CONFIG.items()})


def make_train_step(model, config: ml_collections.ConfigDict, mesh
                    ) -> Callable[[TrainState, dict], tuple[TrainState, dict]]:
  """``train_step`` jitted with a replicated state and a data-sharded batch.

  Cached on (model, ``step_config(config)``, mesh), so that training again in the same process
  (resuming, another run of the same model and optimizer, a notebook) traces and compiles
  nothing again.
  """
  return _jitted(train_step, model, step_config(config), mesh, True)


def make_eval_step(model, config: ml_collections.ConfigDict, mesh
                   ) -> Callable[[dict, dict], dict]:
  """``eval_step`` jitted like ``make_train_step``."""
  return _jitted(eval_step, model, step_config(config), mesh, False)


@functools.lru_cache(maxsize=16)
def _jitted(fn, model, config: ml_collections.FrozenConfigDict, mesh, returns_state: bool):
  replicated = parallel.replicated(mesh)
  return jax.jit(functools.partial(fn, model=model, config=config),
                 in_shardings=(replicated, parallel.batch_sharded(mesh)),
                 out_shardings=(replicated, replicated) if returns_state else replicated,
                 donate_argnums=0 if returns_state else ())
