"""Goal sampling from the step-45 goal heatmap (SPEC §6).

Test-time sampling trick (TTST, from Y-net, used by GoalNet):

1. sigmoid of the step-45 goal logits (temperature 1);
2. pixels below ``rel_threshold`` times the map's maximum are zeroed, and
   ``num_pixel_samples`` (10,000) pixel positions are drawn with replacement in proportion to
   the remaining values. ``rel_threshold`` is a dataset setting (``config.data.ttst_threshold``;
   the authors' JAAD and PIE configs: 1e-4), so every function here takes it as an argument;
   a zeroed pixel is never drawn (``sample_pixels``);
3. k-means with ``num_goals - 1`` (19) clusters on those positions (Euclidean, random initial
   centres drawn from the samples, stop when the squared sum of the centre shifts is below
   ``tol`` = 1e-3 or after ``max_iter`` = 1000 iterations, like ``kmeans_pytorch``);
4. goals = [spatial soft-argmax of the step-45 logits] + the cluster centres. With K = 1 the
   goal is the soft-argmax alone: one deterministic future.

Without TTST the goals are ``num_goals`` distinct pixels drawn from the sigmoid map without
replacement (Gumbel top-k).

Every goal also gets a probability (``goal_probabilities``), so that the K futures can be ranked
and the most probable one shown or used first:

* with TTST, the share of the thresholded map's mass (step 2) that lies nearer to that goal than
  to any other of the K goals. For the k-means centres this is the mass of their cluster, taken
  over the map's pixels instead of counted among the 10,000 samples (no sampling noise); the
  soft-argmax goal gets the cell it takes from them;
* without TTST, the goals' sigmoid values divided by their sum.

Either way the K probabilities of a map are non-negative, sum to 1 and depend only on the map
and the goals.

Goals are (x, y) = (column, row) in heatmap pixels. Everything is a pure function of arrays and
keys; one call handles a whole batch (vmap over samples, ``lax.while_loop`` for k-means).
Every map has its own key, so a sample's goals do not depend on the batch it is in;
``seed_keys`` makes those keys from plain integer seeds, one per track, and
``prediction_seeds`` those seeds from the user's seed and what names the prediction.

Differences from ``kmeans_pytorch``: an empty cluster keeps its previous centre (instead of
jumping to a random sample every iteration, which can keep the loop from ever converging when
the map has fewer distinct pixels than clusters), so duplicated goals are possible on very peaked
maps; they are harmless for best-of-K.
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from goalnet_jax import heatmaps

NUM_PIXEL_SAMPLES = 10_000
KMEANS_TOL = 1e-3
KMEANS_MAX_ITER = 1000
# Named, not the process default (``jax_default_prng_impl``): an exported predictor and a
# checkpoint must turn the same seed into the same key wherever they run.
SEED_KEY_IMPL = 'threefry2x32'


def prediction_seeds(seed: int, *ids: Sequence[int] | np.ndarray) -> np.ndarray:
  """(N,) uint32 seeds, one per row of the (N,) ``ids``: ``numpy.random.SeedSequence([seed,
  ids[0][n], ids[1][n], ...]).generate_state(1)[0]``.

  The one rule from a user's ``--seed`` to every prediction's sampling key (``seed_keys``):
  ``predict`` gives track i of an input file the ids (i,) and the window of record r of a split
  (r,), ``evaluate`` and training's score give window r the same (``window_seeds``), and the
  stream gives track t at frame f (t, f). So a prediction's futures depend on its seed and its
  ids only, never on the batch or selection it is in, and every path draws the same futures for
  the same window.
  """
  columns = np.broadcast_arrays(*[np.asarray(i, np.int64) for i in ids])
  return np.array([np.random.SeedSequence([seed, *map(int, row)]).generate_state(1, np.uint32)[0]
                   for row in zip(*columns)], np.uint32).reshape(-1)


# A window's draws: its best-of-K futures, or the KDE-NLL's many futures (another stream).
BEST_OF_K, NLL_DRAWS = 0, 1


def window_seeds(seed: int, index: Sequence[int] | np.ndarray, draws: int = BEST_OF_K
                 ) -> np.ndarray:
  """(N,) seeds of windows of record indices ``index``: ``prediction_seeds(seed, r)`` for the
  best-of-K draws (those ``predict --split`` writes), ``prediction_seeds(seed, r, draws)`` for
  the others. A padding row of a batch (index < 0) borrows record 0's seed."""
  index = np.maximum(np.asarray(index, np.int64).reshape(-1), 0)
  if draws == BEST_OF_K:
    return prediction_seeds(seed, index)
  return prediction_seeds(seed, index, np.full_like(index, draws))


@jax.jit
def seed_keys(seeds: jax.Array) -> jax.Array:
  """(N,) PRNG keys ``jax.random.key(seed, impl='threefry2x32')`` of (N,) uint32 seeds."""
  return jax.vmap(functools.partial(jax.random.key, impl=SEED_KEY_IMPL))(
      jnp.asarray(seeds, jnp.uint32))


def _pixel_xy(flat_index: jax.Array, width: int) -> jax.Array:
  """(x, y) = (column, row) float32 of flat row-major pixel indices; shape (..., 2)."""
  return jnp.stack([flat_index % width, flat_index // width], axis=-1).astype(jnp.float32)


def _flat_cdf(mass: jax.Array, axis: int) -> jax.Array:
  """Inclusive cumulative sums of non-negative ``mass`` along ``axis`` that stay flat across
  zero-mass entries and never decrease.

  A float32 ``cumsum`` is not exact: at a zero-mass entry it can still rise by an ulp (or step
  back), and an inverse-CDF search would then land there. Holding the running maximum of the
  sums at positive entries only makes the first entry whose sum exceeds any ``u >= 0`` always
  one with positive mass: a zero entry repeats the value before it.
  """
  cdf = jnp.where(mass > 0, jnp.cumsum(mass, axis=axis), 0.0)
  return jax.lax.cummax(cdf, axis=axis)


def _first_above(cdf: jax.Array, u: jax.Array, lo: jax.Array, width: int) -> jax.Array:
  """Per query, the first index i in ``[lo, lo + width)`` with ``cdf[i] > u`` (``lo + width``
  if none): a binary search over a non-decreasing stretch of the flat ``cdf``.

  Args:
    cdf: (M,) flat values, non-decreasing within each searched stretch.
    u: (S,) queries; lo: (S,) int32 stretch starts; width: the stretch length (static).
  """
  def halve(_, bounds):
    lo, hi = bounds
    mid = (lo + hi) // 2
    above = cdf[jnp.minimum(mid, cdf.shape[0] - 1)] > u
    searching = lo < hi
    return (jnp.where(searching & ~above, mid + 1, lo),
            jnp.where(searching & above, mid, hi))

  steps = max(1, int(width).bit_length())
  return jax.lax.fori_loop(0, steps, halve, (lo, lo + width))[0]


def thresholded_mass(probs: jax.Array, rel_threshold: float) -> jax.Array:
  """(H, W) float32 ``probs`` with the values below ``rel_threshold`` times their maximum
  zeroed: the mass TTST samples from (SPEC §6, step 2)."""
  probs = probs.astype(jnp.float32)
  return jnp.where(probs >= rel_threshold * probs.max(), probs, 0.0)


def sample_pixels(key: jax.Array, probs: jax.Array, num_samples: int,
                  rel_threshold: float) -> jax.Array:
  """Pixel positions drawn with replacement in proportion to one thresholded map.

  Two-level inverse-CDF sampling: a row in proportion to the row sums, then a pixel of that row
  in proportion to its values, with an independent uniform per level. Cost O(num_samples *
  log(H * W)) instead of the Gumbel-max trick's O(num_samples * H * W), which would not fit in
  memory at 288x480 for 10,000 samples; and each level's float32 sums run over a row or the H
  row sums, not all H * W values, so the tiny masses the threshold keeps are resolved to
  about 1e-7 of a row's sum. A pixel below the threshold is never returned (``_flat_cdf``; the
  one remaining case, a uniform that rounds up to the total, takes the last positive entry).

  Args:
    key: PRNG key.
    probs: (H, W) non-negative values (the sigmoid goal map).
    num_samples: number of draws.
    rel_threshold: values below ``rel_threshold * max`` are zeroed first.

  Returns:
    (num_samples, 2) float32 (x, y) heatmap pixels.
  """
  h, w = probs.shape
  mass = thresholded_mass(probs, rel_threshold)
  row_cdf = _flat_cdf(mass, axis=1)  # (H, W)
  row_sum = row_cdf[:, -1]
  cdf = _flat_cdf(row_sum, axis=0)  # (H,)
  row_key, col_key = jax.random.split(key)
  zeros = jnp.zeros((num_samples,), jnp.int32)
  u = jax.random.uniform(row_key, (num_samples,)) * cdf[-1]
  last_row = h - 1 - jnp.argmax(row_sum[::-1] > 0)
  row = jnp.minimum(_first_above(cdf, u, zeros, h), last_row)
  u = jax.random.uniform(col_key, (num_samples,)) * row_sum[row]
  last_col = w - 1 - jnp.argmax(mass[:, ::-1] > 0, axis=1)  # (H,)
  col = _first_above(row_cdf.reshape(h * w), u, row * w, w) - row * w
  col = jnp.minimum(col, last_col[row])
  return _pixel_xy(row * w + col, w)


def kmeans(key: jax.Array, points: jax.Array, num_clusters: int, *,
           max_iter: int = KMEANS_MAX_ITER, tol: float = KMEANS_TOL) -> jax.Array:
  """Lloyd's k-means of one point set.

  Args:
    key: PRNG key for the initial centres (``num_clusters`` distinct samples).
    points: (M, D) points, M >= num_clusters.
    num_clusters: C.
    max_iter: iteration budget.
    tol: stop once (sum over clusters of the centre shift) ** 2 < tol.

  Returns:
    (C, D) centres. Empty clusters keep their previous centre.
  """
  m = points.shape[0]
  centres = points[jax.random.choice(key, m, (num_clusters,), replace=False)]
  # Cluster-major: (C, M) distances and memberships, so that the arg-min runs over the C rows,
  # which XLA:CPU vectorises across the M points; reducing an (M, C) array over its minor axis
  # made each iteration ~6x slower (docs/performance.md). The distances are the same
  # element-wise operations either way, and on TTST's integer pixel positions the member sums
  # are exact in float32 whatever their order, so the centres do not change by a bit.
  coords = points.T[None]  # (1, D, M)
  cluster_ids = jnp.arange(num_clusters)[:, None]

  def step(state):
    iteration, centres, _ = state
    dist = jnp.sum(jnp.square(coords - centres[:, :, None]), axis=1)  # (C, M)
    members = (jnp.argmin(dist, axis=0)[None] == cluster_ids).astype(points.dtype)  # (C, M)
    counts = members.sum(axis=1, keepdims=True)
    means = (members @ points) / jnp.maximum(counts, 1)
    new = jnp.where(counts > 0, means, centres)
    shift = jnp.sum(jnp.sqrt(jnp.sum(jnp.square(new - centres), axis=-1)))
    return iteration + 1, new, shift

  def keep_going(state):
    iteration, _, shift = state
    return (iteration < max_iter) & (jnp.square(shift) >= tol)

  init = (jnp.int32(0), centres, jnp.array(jnp.inf, points.dtype))
  return jax.lax.while_loop(keep_going, step, init)[1]


@functools.partial(jax.jit, static_argnames=('num_goals', 'num_pixel_samples', 'max_iter'))
def ttst_goals(keys: jax.Array, goal_logits: jax.Array, num_goals: int, *,
               rel_threshold: float, num_pixel_samples: int = NUM_PIXEL_SAMPLES,
               max_iter: int = KMEANS_MAX_ITER, tol: float = KMEANS_TOL) -> jax.Array:
  """Goals by the test-time sampling trick.

  Args:
    keys: (N,) PRNG keys, one per map: a sample's goals do not depend on the rest of the batch.
    goal_logits: (N, H, W) logits of the last future step (45).
    num_goals: K; goal 0 is the soft-argmax, goals 1..K-1 are k-means centres (K = 1: the
      soft-argmax alone, no sampling).
    rel_threshold: the dataset's threshold relative to each map's maximum (see module doc).

  Returns:
    (N, K, 2) float32 (x, y) heatmap pixels.
  """
  first = heatmaps.soft_argmax(goal_logits[..., None]).astype(jnp.float32)  # (N, 1, 2)
  if num_goals == 1:
    return first

  def centres(key, logits):
    sample_key, init_key = jax.random.split(key)
    samples = sample_pixels(sample_key, jax.nn.sigmoid(logits), num_pixel_samples,
                            rel_threshold)
    return kmeans(init_key, samples, num_goals - 1, max_iter=max_iter, tol=tol)

  return jnp.concatenate([first, jax.vmap(centres)(keys, goal_logits)], axis=1)


@functools.partial(jax.jit, static_argnames=('num_goals',))
def sample_goals(keys: jax.Array, goal_logits: jax.Array, num_goals: int = 20) -> jax.Array:
  """``num_goals`` distinct pixels drawn from the sigmoid map without replacement.

  Gumbel top-k on log(sigmoid(logits)): equivalent to sequential draws without replacement in
  proportion to the sigmoid values.

  Args:
    keys: (N,) PRNG keys, one per map.
    goal_logits: (N, H, W) logits of the last future step.
    num_goals: K <= H * W.

  Returns:
    (N, K, 2) float32 (x, y) heatmap pixels.
  """
  _, h, w = goal_logits.shape

  def draw(key, logits):
    log_p = jax.nn.log_sigmoid(logits.reshape(h * w).astype(jnp.float32))
    _, index = jax.lax.top_k(log_p + jax.random.gumbel(key, log_p.shape), num_goals)
    return _pixel_xy(index, w)

  return jax.vmap(draw)(keys, goal_logits)


def goals(keys: jax.Array, goal_logits: jax.Array, num_goals: int, *, ttst: bool,
          rel_threshold: float) -> jax.Array:
  """(N, K, 2) goals from (N, H, W) step-45 logits and (N,) keys, with TTST (at the dataset's
  ``rel_threshold``) or without (then the threshold is unused)."""
  if ttst:
    return ttst_goals(keys, goal_logits, num_goals, rel_threshold=rel_threshold)
  return sample_goals(keys, goal_logits, num_goals)


def _nearest_goal_mass(mass: jax.Array, goals: jax.Array) -> jax.Array:
  """(K,) the sum of the (H, W) ``mass`` over the pixels whose nearest of the (K, 2) ``goals``
  is each goal (the lowest index on a tie)."""
  h, w = mass.shape
  pixels = _pixel_xy(jnp.arange(h * w), w).T[None]  # (1, 2, H * W)
  # Goal-major (K, H * W), like kmeans: the arg-min runs over the K rows.
  dist = jnp.sum(jnp.square(pixels - goals[:, :, None]), axis=1)
  nearest = jnp.argmin(dist, axis=0)
  return jax.ops.segment_sum(mass.reshape(h * w), nearest, num_segments=goals.shape[0])


@functools.partial(jax.jit, static_argnames=('ttst',))
def goal_probabilities(goal_logits: jax.Array, goals: jax.Array, *, ttst: bool,
                       rel_threshold: float) -> jax.Array:
  """The probability of each goal (see the module doc).

  Args:
    goal_logits: (N, H, W) logits of the last future step, the map the goals come from.
    goals: (N, K, 2) (x, y) heatmap pixels, by ``goals(..., ttst=ttst)``.
    ttst: goals by TTST (probabilities: the nearest-goal shares of the thresholded map's mass)
      or top-k sampling (the goals' sigmoid values, normalised).
    rel_threshold: TTST's threshold (unused without TTST).

  Returns:
    (N, K) float32, each row non-negative and summing to 1.
  """
  probs = jax.nn.sigmoid(goal_logits.astype(jnp.float32))
  if ttst:
    weights = jax.vmap(lambda p, g: _nearest_goal_mass(thresholded_mass(p, rel_threshold), g))(
        probs, goals)
  else:
    _, h, w = probs.shape
    pixel = jnp.round(goals).astype(jnp.int32)
    flat = jnp.clip(pixel[..., 1], 0, h - 1) * w + jnp.clip(pixel[..., 0], 0, w - 1)
    weights = jnp.take_along_axis(probs.reshape(-1, h * w), flat, axis=1)
  return weights / weights.sum(axis=1, keepdims=True)


def most_probable_first(probabilities: jax.Array) -> jax.Array:
  """(N, K) int32 order of (N, K) probabilities, most probable first; ties keep the sampling
  order, so the order is a function of the probabilities alone."""
  return jnp.argsort(-probabilities, axis=1, stable=True)
