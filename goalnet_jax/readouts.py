"""One future from GoalNet's goal map: the candidate readouts of a single prediction.

GoalNet predicts a distribution over goals (the step-45 goal map) and decodes one trajectory per
goal. A caller who wants a single future needs one goal, or one combination of futures. The
readouts, all pure functions of the step-45 logits (N, H, W) and, for the last three, of K ranked
futures (``sampling.goal_probabilities``, most probable first):

``soft_argmax``  the soft-argmax goal: the mean (x, y) under the softmax of the logits (SPEC §6,
                 goal 0 of TTST; the single future of earlier releases).
``tempered``     the soft-argmax of the logits divided by a temperature T: T < 1 peaks the
                 softmax towards the map's mode (T -> 0: ``mode``), T > 1 spreads it.
``mode``         the pixel of the highest logit.
``map_mean``     the mean (x, y) under the thresholded sigmoid map that TTST samples from.
``top1``         the most probable of K futures (TTST: the largest cluster's).
``mean``         the probability-weighted mean of the K decoded futures (centres and boxes;
                 the goal is the weighted mean goal).
``mean_goal``    the future decoded towards the probability-weighted mean of the K goals.

Goals are (x, y) = (column, row) heatmap pixels. ``inference.predict_fn(num_samples=1,
readout=...)`` turns a readout into a future. ``DEFAULT`` is the one measured best on 300 seeded
JAAD validation windows (docs/results.md, "One future, and the ranked futures"): the
soft-argmax goal, 0.1-0.6% below the weighted mean of the futures, their mean goal and the map
mean, and well below the top-1 future, the mode and every other temperature. The squared errors
of SPEC §7 are lowest at the mean of a distribution, which the soft-argmax is for the map's
softmax; a mode (the top-1 cluster, the mode, a low temperature) is further from the truth on
average.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from goalnet_jax import heatmaps, sampling

FROM_MAP = ('soft_argmax', 'tempered', 'mode', 'map_mean')
FROM_FUTURES = ('top1', 'mean', 'mean_goal')
READOUTS = FROM_MAP + FROM_FUTURES
DEFAULT = 'soft_argmax'
DEFAULT_TEMPERATURE = 1.0  # the soft-argmax's
# K of the readouts over futures: the K of best of 20, whose top-1 row evaluate reports.
NUM_FUTURES = 20


def check(readout: str, temperature: float = DEFAULT_TEMPERATURE) -> None:
  """ValueError unless ``readout`` is one of ``READOUTS`` and ``temperature`` positive."""
  if readout not in READOUTS:
    raise ValueError(f'readout {readout!r}: expected one of {", ".join(READOUTS)}')
  if not temperature > 0:
    raise ValueError(f'readout temperature must be positive, got {temperature:g}')


def _pixel_grid(height: int, width: int) -> tuple[jax.Array, jax.Array]:
  return (jnp.arange(width, dtype=jnp.float32)[None, None, :],
          jnp.arange(height, dtype=jnp.float32)[None, :, None])


def map_goal(goal_logits: jax.Array, readout: str, *, temperature: float,
             rel_threshold: float) -> jax.Array:
  """(N, 2) goals of a ``FROM_MAP`` readout from (N, H, W) step-45 logits.

  ``temperature`` is used by ``tempered``, ``rel_threshold`` (TTST's) by ``map_mean``.
  """
  logits = goal_logits.astype(jnp.float32)
  n, h, w = logits.shape
  if readout == 'soft_argmax':
    return heatmaps.soft_argmax(logits[..., None])[:, 0]
  if readout == 'tempered':
    return heatmaps.soft_argmax(logits[..., None] / temperature)[:, 0]
  if readout == 'mode':
    flat = jnp.argmax(logits.reshape(n, h * w), axis=1)
    return jnp.stack([flat % w, flat // w], axis=-1).astype(jnp.float32)
  if readout == 'map_mean':
    mass = jax.vmap(lambda p: sampling.thresholded_mass(p, rel_threshold))(
        jax.nn.sigmoid(logits))
    mass = mass / mass.sum(axis=(1, 2), keepdims=True)
    x, y = _pixel_grid(h, w)
    return jnp.stack([(mass * x).sum(axis=(1, 2)), (mass * y).sum(axis=(1, 2))], axis=-1)
  raise ValueError(f'readout {readout!r} is not one of {FROM_MAP}')


def weighted_mean(values: jax.Array, probabilities: jax.Array) -> jax.Array:
  """(N, ...) the mean of (N, K, ...) ``values`` over K under (N, K) probabilities summing
  to 1."""
  weights = probabilities.reshape(*probabilities.shape, *(1,) * (values.ndim - 2))
  return (values * weights).sum(axis=1)
