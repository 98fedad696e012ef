"""Training losses (SPEC §5, §4b), pure functions of arrays.

Every loss returns one value per sample so that padded evaluation batches can be masked, plus
a scalar reduction for training.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from goalnet_jax import heatmaps


@jax.custom_vjp
def sigmoid_bce(logits: jax.Array, targets: jax.Array) -> jax.Array:
  """Elementwise BCE-with-logits, ``max(x, 0) - x t + log1p(exp(-|x|))`` (torch's formula).

  Equal to ``optax.sigmoid_binary_cross_entropy``; its own gradient, ``sigmoid(x) - t``, is one
  pass over the maps where autodiff of the two log-sigmoids takes several (the loss's maps are
  the largest arrays of a training step).
  """
  return (jnp.maximum(logits, 0.0) - logits * targets
          + jnp.log1p(jnp.exp(-jnp.abs(logits))))


def _sigmoid_bce_forward(logits, targets):
  return sigmoid_bce(logits, targets), (logits, targets)


def _sigmoid_bce_backward(residuals, cotangent):
  logits, targets = residuals
  return cotangent * (jax.nn.sigmoid(logits) - targets), -cotangent * logits


sigmoid_bce.defvjp(_sigmoid_bce_forward, _sigmoid_bce_backward)


def heatmap_bce_per_sample(logits: jax.Array, targets: jax.Array) -> jax.Array:
  """BCE-with-logits, mean over pixels and channels.

  Args:
    logits: (N, H, W, C) logits.
    targets: (N, H, W, C) target maps (the normalised Gaussians of SPEC §3).

  Returns:
    (N,) float32 mean loss of each sample.
  """
  loss = sigmoid_bce(logits.astype(jnp.float32), targets.astype(jnp.float32))
  return loss.mean(axis=(1, 2, 3))


def goalnet_loss_per_sample(goal_logits: jax.Array, traj_logits: jax.Array,
                            targets: jax.Array, *, loss_scale: float = 1000.0) -> jax.Array:
  """(BCE(goal) + BCE(trajectory)) * loss_scale of each sample.

  Args:
    goal_logits: (N, H, W, 45) goal-decoder logits.
    traj_logits: (N, H, W, 45) trajectory-decoder logits (teacher-forced goal).
    targets: (N, H, W, 45) Gaussian maps of the 45 future centres.
    loss_scale: the authors multiply by 1000 (keeps Adam's epsilon negligible).

  Returns:
    (N,) per-sample loss.
  """
  return (heatmap_bce_per_sample(goal_logits, targets)
          + heatmap_bce_per_sample(traj_logits, targets)) * loss_scale


def det_loss_per_sample(logits: jax.Array, targets: jax.Array, *,
                        loss_scale: float = 1000.0) -> jax.Array:
  """GoalNet-Det's loss (SPEC §4b): BCE(its 45 logit maps) * loss_scale of each sample.

  Args:
    logits: (N, H, W, 45) logits of the one decoder.
    targets: (N, H, W, 45) Gaussian maps of the 45 future centres.
    loss_scale: the authors multiply by 1000, as for GoalNet.

  Returns:
    (N,) per-sample loss.
  """
  return heatmap_bce_per_sample(logits, targets) * loss_scale


def soft_argmax_mse_per_sample(logits: jax.Array, points: jax.Array) -> jax.Array:
  """Squared distance from each channel's soft-argmax to its point, mean over the channels.

  Args:
    logits: (N, H, W, T) heatmap logits, one channel per step.
    points: (N, T, 2) target points ``(x, y)`` in heatmap pixels.

  Returns:
    (N,) mean over the T steps of the squared Euclidean distance, in heatmap pixels squared.
  """
  error = heatmaps.soft_argmax(logits) - points.astype(jnp.float32)
  return jnp.sum(error * error, axis=-1).mean(axis=-1)


def smooth_l1_per_sample(pred: jax.Array, target: jax.Array, *, beta: float = 1.0) -> jax.Array:
  """SmoothL1 (Huber with ``beta`` as in PyTorch), mean over the last axis.

  Args:
    pred, target: (N, D).
    beta: quadratic below |error| < beta, linear above.

  Returns:
    (N,) per-sample loss; equals torch's SmoothL1Loss(beta) per sample.
  """
  # optax.huber_loss(delta) = 0.5 x^2 below delta, delta (|x| - delta / 2) above; dividing by
  # beta gives torch's SmoothL1 (0.5 x^2 / beta, |x| - beta / 2).
  return (optax.huber_loss(pred, target, delta=beta) / beta).mean(axis=-1)


def masked_mean(per_sample: jax.Array, mask: jax.Array | None) -> jax.Array:
  """Mean of ``per_sample`` (N,) over the samples where ``mask`` (N,) is true (all if None)."""
  if mask is None:
    return per_sample.mean()
  weights = mask.astype(per_sample.dtype)
  return jnp.sum(jnp.where(mask, per_sample, 0.0)) / jnp.maximum(weights.sum(), 1.0)
