"""Training losses (SPEC §5), pure functions of arrays.

Every loss returns one value per sample so that padded evaluation batches can be masked, plus
a scalar reduction for training.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax


def heatmap_bce_per_sample(logits: jax.Array, targets: jax.Array) -> jax.Array:
  """BCE-with-logits, mean over pixels and channels.

  Args:
    logits: (N, H, W, C) logits.
    targets: (N, H, W, C) target maps (the normalised Gaussians of SPEC §3).

  Returns:
    (N,) float32 mean loss of each sample.
  """
  loss = optax.sigmoid_binary_cross_entropy(logits.astype(jnp.float32),
                                            targets.astype(jnp.float32))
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
