"""The losses' own formulas against the definitions they replace."""

import jax
import jax.numpy as jnp
import numpy as np
import optax

from goalnet_jax import heatmaps, losses


def _logits_and_targets():
  logits = jnp.concatenate([jnp.linspace(-60.0, 60.0, 241),
                            jax.random.normal(jax.random.key(0), (500,)) * 8.0])
  targets = jax.random.uniform(jax.random.key(1), logits.shape) * 0.02
  return logits, targets.at[::7].set(0.0).at[::11].set(1.0)


def test_bce_equals_optax_in_value_and_gradient():
  logits, targets = _logits_and_targets()
  np.testing.assert_allclose(losses.sigmoid_bce(logits, targets),
                             optax.sigmoid_binary_cross_entropy(logits, targets),
                             rtol=1e-6, atol=1e-6)
  ours = jax.grad(lambda x: losses.sigmoid_bce(x, targets).sum())(logits)
  theirs = jax.grad(lambda x: optax.sigmoid_binary_cross_entropy(x, targets).sum())(logits)
  np.testing.assert_allclose(ours, theirs, rtol=1e-6, atol=1e-7)


def test_bce_gradient_with_respect_to_the_targets():
  logits, targets = _logits_and_targets()
  grad = jax.grad(lambda t: (losses.sigmoid_bce(logits, t) * 3.0).sum())(targets)
  np.testing.assert_allclose(grad, -3.0 * logits, rtol=1e-6)


def test_soft_argmax_error_is_zero_on_a_peak_and_the_mean_between_two():
  height, width = 12, 16
  logits = jnp.full((1, height, width, 2), -1e4)
  logits = logits.at[0, 4, 5, 0].set(0.0)  # one peak at (x, y) = (5, 4)
  logits = logits.at[0, 2, 3, 1].set(0.0).at[0, 2, 9, 1].set(0.0)  # two: mean (6, 2)
  points = jnp.array([[[5.0, 4.0], [6.0, 2.0]]])
  np.testing.assert_allclose(losses.soft_argmax_mse_per_sample(logits, points), [0.0],
                             atol=1e-6)
  # Off by (3, 4) at the first step and by (0, 1) at the second: (25 + 1) / 2.
  moved = points + jnp.array([[[3.0, 4.0], [0.0, 1.0]]])
  np.testing.assert_allclose(losses.soft_argmax_mse_per_sample(logits, moved), [13.0],
                             rtol=1e-6)
  assert losses.soft_argmax_mse_per_sample(logits, moved).shape == (1,)
  np.testing.assert_allclose(heatmaps.soft_argmax(logits)[0], points[0], atol=1e-6)
