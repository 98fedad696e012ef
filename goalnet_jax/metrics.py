"""Best-of-K trajectory metrics and KDE negative log-likelihood (SPEC §7).

The protocol is BiTraP's / SGNet's, in original image pixels:

- ``mse_15`` / ``mse_30`` / ``mse_45``: per sample, the minimum over the K predictions of the
  mean squared error of the 4 box coordinates over future steps 1-15 / 1-30 / 1-45.
- ``cmse``: the same on box centres over all future steps; ``cfmse`` on the centre of the
  last step only. Each metric takes its own minimum over K.
- ``kde_nll``: per sample and step, a Gaussian KDE with Scott's bandwidth (as
  ``scipy.stats.gaussian_kde``) fitted to the K predicted 4-D boxes, evaluated at the ground
  truth; log-density clipped below at -20; mean over steps and samples; negated.

The ``*_per_sample`` functions return one value per sample so that evaluation can sum them over
batches under a padding mask (``masked_sums``) and divide once at the end: the result does not
depend on the batch size. Everything runs in the dtype of the inputs; pass float64 arrays under
``jax.experimental.enable_x64()`` for scipy-level agreement of the KDE (float32 agrees with
the reference to about 1e-6 relative on the MSEs and 1e-4 on the KDE-NLL, see the tests).
"""

from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp

TRAJECTORY_METRICS = ('mse_15', 'mse_30', 'mse_45', 'cmse', 'cfmse')
LOG_PDF_LOWER_BOUND = -20.0


def box_centers(boxes: jax.Array) -> jax.Array:
  """Centres ``(..., 2)`` of boxes ``(..., 4)`` given as ``[x1, y1, x2, y2]``."""
  return (boxes[..., :2] + boxes[..., 2:]) / 2


def trajectory_metrics_per_sample(pred_bbox: jax.Array, gt_bbox: jax.Array
                                  ) -> dict[str, jax.Array]:
  """Best-of-K errors of every sample.

  Args:
    pred_bbox: (N, K, T, 4) predicted boxes, T >= 45 future steps.
    gt_bbox: (N, T, 4) ground-truth future boxes.

  Returns:
    Dict with keys ``TRAJECTORY_METRICS``, each (N,).
  """
  box_se = jnp.square(pred_bbox - gt_bbox[:, None])  # (N, K, T, 4)
  best = lambda x: jnp.min(x, axis=1)
  return {
      'mse_15': best(box_se[:, :, :15].mean(axis=(2, 3))),
      'mse_30': best(box_se[:, :, :30].mean(axis=(2, 3))),
      'mse_45': best(box_se[:, :, :45].mean(axis=(2, 3))),
      **center_metrics_per_sample(box_centers(pred_bbox), box_centers(gt_bbox)),
  }


def center_metrics_per_sample(pred_centers: jax.Array, gt_centers: jax.Array
                              ) -> dict[str, jax.Array]:
  """Best-of-K C_MSE and CF_MSE of every sample, from centres alone.

  Args:
    pred_centers: (N, K, T, 2) predicted centres.
    gt_centers: (N, T, 2) ground-truth future centres.

  Returns:
    ``{'cmse': (N,), 'cfmse': (N,)}``.
  """
  center_se = jnp.square(pred_centers - gt_centers[:, None])  # (N, K, T, 2)
  return {'cmse': jnp.min(center_se.mean(axis=(2, 3)), axis=1),
          'cfmse': jnp.min(center_se[:, :, -1].mean(axis=-1), axis=1)}


def trajectory_metrics(pred_bbox: jax.Array, gt_bbox: jax.Array) -> dict[str, jax.Array]:
  """Means over samples of ``trajectory_metrics_per_sample``; dict of scalars."""
  return {k: v.mean() for k, v in trajectory_metrics_per_sample(pred_bbox, gt_bbox).items()}


def kde_log_density(samples: jax.Array, point: jax.Array) -> jax.Array:
  """Log-density at ``point`` (d,) of scipy's Gaussian KDE of ``samples`` (K, d).

  Scott's rule: kernel covariance = unbiased sample covariance * K^(-2 / (d + 4)), equal
  weights. A degenerate (singular) covariance gives NaN, like scipy's LinAlgError.
  """
  k, d = samples.shape
  factor_sq = k ** (-2.0 / (d + 4))
  centred = samples - samples.mean(axis=0)
  cov = centred.T @ centred / (k - 1) * factor_sq
  chol = jnp.linalg.cholesky(cov)
  # Mahalanobis distances through the Cholesky factor: ||L^-1 (x - x_i)||^2.
  white = jax.scipy.linalg.solve_triangular(chol, (point - samples).T, lower=True)  # (d, K)
  log_kernel = -0.5 * jnp.sum(jnp.square(white), axis=0)
  log_norm = jnp.sum(jnp.log(jnp.diag(chol))) + 0.5 * d * jnp.log(2 * jnp.pi)
  return jax.nn.logsumexp(log_kernel) - jnp.log(k) - log_norm


def kde_nll_per_sample(pred_bbox: jax.Array, gt_bbox: jax.Array) -> jax.Array:
  """KDE negative log-likelihood of every sample, averaged over its steps.

  Args:
    pred_bbox: (N, K, T, 4) predicted boxes (K >= 2; the papers use K = 2000).
    gt_bbox: (N, T, 4) ground-truth boxes.

  Returns:
    (N,) mean over the T steps of the clipped negative log-density.
  """
  per_step = jax.vmap(jax.vmap(kde_log_density, in_axes=(1, 0)), in_axes=(0, 0))
  log_density = per_step(pred_bbox, gt_bbox)  # (N, T)
  return -jnp.maximum(log_density, LOG_PDF_LOWER_BOUND).mean(axis=-1)


def kde_nll(pred_bbox: jax.Array, gt_bbox: jax.Array) -> jax.Array:
  """Scalar KDE-NLL over a set of samples (mean of ``kde_nll_per_sample``)."""
  return kde_nll_per_sample(pred_bbox, gt_bbox).mean()


def masked_sums(per_sample: Mapping[str, jax.Array], mask: jax.Array) -> dict[str, jax.Array]:
  """Sums over valid samples of each (N,) value; ``mask`` (N,) bool marks real samples.

  Padded samples may hold NaN (e.g. a degenerate KDE): they are selected away, not multiplied.
  """
  return {k: jnp.sum(jnp.where(mask, v, 0.0)) for k, v in per_sample.items()}
