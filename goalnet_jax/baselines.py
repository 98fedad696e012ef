"""Deterministic reference predictors (SPEC §8).

Constant velocity: every box coordinate moves on with the mean of its last ``num_displacements``
(4) observed per-frame displacements, i.e. ``(b[14] - b[10]) / 4``. Extrapolating the four
coordinates (rather than the centre with a frozen box size) is what reproduces the reference
numbers on the JAAD test split (MSE 221/841/2270, C_MSE 1569, CF_MSE 6149); the centre moves the
same either way, so C_MSE and CF_MSE do not depend on that choice, but with a frozen size the
box MSEs come out at 135/563/1695.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

PREDICT_LENGTH = 45


def constant_velocity(obs_boxes: jax.Array, horizon: int = PREDICT_LENGTH,
                      num_displacements: int = 4) -> jax.Array:
  """Constant-velocity extrapolation of observed boxes.

  Args:
    obs_boxes: (N, T_obs, 4) observed boxes ``[x1, y1, x2, y2]``, T_obs > num_displacements.
    horizon: number of future steps.
    num_displacements: how many of the last per-frame displacements are averaged.

  Returns:
    (N, horizon, 4) future boxes, step t (1-based) = last box + t * velocity.
  """
  last = obs_boxes[:, -1]
  velocity = (last - obs_boxes[:, -1 - num_displacements]) / num_displacements
  steps = jnp.arange(1, horizon + 1, dtype=obs_boxes.dtype)
  return last[:, None] + steps[None, :, None] * velocity[:, None]
