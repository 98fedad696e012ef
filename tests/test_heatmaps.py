"""Heatmap renderers against the authors' maps, and their properties."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goalnet_jax import geometry, heatmaps

H, W = 64, 96
SIDE = geometry.template_side(0.25)


def test_template_side_of_official_scale():
  assert SIDE == 1050


def test_distance_maps_match_official(official_reference):
  points = official_reference['io.heatmap_points_xy'][:, None, :]
  maps = heatmaps.distance_maps(points, H, W, SIDE, mode='official')
  assert maps.shape == (5, H, W, 1) and maps.dtype == jnp.float32
  np.testing.assert_allclose(maps[..., 0], official_reference['io.distance_maps'],
                             rtol=1e-5, atol=1e-6)


def test_gaussian_maps_match_official(official_reference):
  points = official_reference['io.heatmap_points_xy'][:, None, :]
  maps = heatmaps.gaussian_maps(points, H, W)
  assert maps.shape == (5, H, W, 1)
  np.testing.assert_allclose(maps[..., 0], official_reference['io.gaussian_maps'],
                             rtol=1e-5, atol=1e-8)


def test_official_centres_round_half_to_even():
  points = jnp.array([[[60.5, 20.5], [47.5, 31.5]]])
  maps = heatmaps.distance_maps(points, H, W, SIDE)
  rows, cols = np.unravel_index(np.argmin(maps[0].reshape(-1, 2), axis=0), (H, W))
  np.testing.assert_array_equal(cols, [60, 48])
  np.testing.assert_array_equal(rows, [20, 32])


def test_layout_is_points_by_time():
  points = jnp.array([[[10.0, 5.0], [30.0, 40.0], [80.0, 2.0]],
                      [[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]])
  maps = heatmaps.gaussian_maps(points, H, W)
  assert maps.shape == (2, H, W, 3)
  for n in range(2):
    for t in range(3):
      row, col = np.unravel_index(np.argmax(maps[n, :, :, t]), (H, W))
      assert (col, row) == tuple(points[n, t].astype(int))


def test_gaussian_interior_kernel_sums_to_one_and_border_is_clipped():
  maps = heatmaps.gaussian_maps(jnp.array([[[40.0, 30.0], [0.0, 0.0]]]), H, W)
  sums = np.asarray(maps.sum(axis=(1, 2)))[0]
  np.testing.assert_allclose(sums[0], 1.0, rtol=1e-5)
  assert 0.25 < sums[1] < 0.35  # a quarter of the kernel plus its centre row and column
  np.testing.assert_allclose(maps.max(axis=(1, 2))[0], 0.0099492, rtol=1e-4)
  window = np.abs(np.arange(W) - 40) <= 15
  assert np.all(np.asarray(maps[0, 30, :, 0])[~window] == 0)


@pytest.mark.parametrize('render', [
    functools.partial(heatmaps.distance_maps, height=H, width=W, side=SIDE),
    functools.partial(heatmaps.gaussian_maps, height=H, width=W),
])
def test_subpixel_equals_official_on_integer_points(render):
  points = jnp.array([[[12.0, 7.0], [50.0, 33.0]]])
  np.testing.assert_allclose(render(points, mode='subpixel'), render(points, mode='official'),
                             rtol=1e-6, atol=1e-9)


def test_subpixel_distance_is_exact_distance():
  point = jnp.array([[[20.3, 10.6]]])
  maps = heatmaps.distance_maps(point, H, W, SIDE, mode='subpixel')
  expected = np.hypot(25 - 20.3, 12 - 10.6) / (np.sqrt(2) * 525) * 2
  np.testing.assert_allclose(maps[0, 12, 25, 0], expected, rtol=1e-5)


def test_subpixel_gaussian_is_differentiable_in_the_point():
  def peak_value(points):
    return heatmaps.gaussian_maps(points, H, W, mode='subpixel')[0, 20, 30, 0]

  grad = jax.grad(peak_value)(jnp.array([[[30.3, 20.2]]]))
  # Moving the point towards pixel (30, 20) raises the value there.
  assert np.all(np.asarray(grad[0, 0]) < 0)


def test_renderers_jit_and_vmap():
  points = jnp.array([[[10.2, 5.7], [47.4, 31.6]], [[95.0, 63.0], [0.0, 0.0]]])
  eager = heatmaps.gaussian_maps(points, H, W)
  jitted = jax.jit(heatmaps.gaussian_maps, static_argnums=(1, 2))(points, H, W)
  mapped = jax.vmap(lambda p: heatmaps.gaussian_maps(p[None], H, W)[0])(points)
  np.testing.assert_allclose(jitted, eager, rtol=1e-6, atol=1e-10)
  np.testing.assert_allclose(mapped, eager, rtol=1e-6, atol=1e-10)


def test_bad_arguments_raise():
  with pytest.raises(ValueError, match='mode'):
    heatmaps.distance_maps(jnp.zeros((1, 1, 2)), H, W, SIDE, mode='nearest')
  with pytest.raises(ValueError, match='kernel_size'):
    heatmaps.gaussian_maps(jnp.zeros((1, 1, 2)), H, W, kernel_size=30)


def test_soft_argmax_finds_peaks_and_centre():
  logits = jnp.full((2, H, W, 2), -1e4).at[0, 7, 11, 0].set(0.0).at[1, 63, 95, 1].set(0.0)
  logits = logits.at[0, :, :, 1].set(0.0)  # uniform: the canvas centre
  xy = heatmaps.soft_argmax(logits)
  assert xy.shape == (2, 2, 2)
  np.testing.assert_allclose(xy[0, 0], [11, 7], atol=1e-4)
  np.testing.assert_allclose(xy[0, 1], [(W - 1) / 2, (H - 1) / 2], atol=1e-4)
  np.testing.assert_allclose(xy[1, 1], [95, 63], atol=1e-4)


def test_soft_argmax_inverts_gaussian_maps_of_interior_points():
  points = jnp.array([[[30.0, 20.0], [60.0, 40.0]]])
  logits = jnp.log(heatmaps.gaussian_maps(points, H, W) + 1e-30)
  np.testing.assert_allclose(heatmaps.soft_argmax(logits), points, atol=1e-3)


def test_pool_pyramid_shapes_and_means():
  goal = jax.random.uniform(jax.random.key(0), (2, H, W, 1))
  pyramid = heatmaps.pool_pyramid(goal)
  assert [p.shape for p in pyramid] == [(2, H >> i, W >> i, 1) for i in range(6)]
  np.testing.assert_array_equal(pyramid[0], goal)
  expected = np.asarray(goal).reshape(2, H // 8, 8, W // 8, 8, 1).mean(axis=(2, 4))
  np.testing.assert_allclose(pyramid[3], expected, rtol=1e-5)
