"""Helpers shared by several test modules (plain functions; fixtures live in conftest.py)."""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from goalnet_jax import checkpoints, geometry, models

TINY_IMAGE_SIZE = (1080, 1920)
TINY_SCALE = 0.05  # 54x96 -> canvas 64x96
TINY_CANVAS = geometry.padded_size(*TINY_IMAGE_SIZE, TINY_SCALE)


def random_variables(module, *args, seed: int = 0, kernel_std: float | None = 0.02) -> dict:
  """Variables of ``module.init(key, *args)`` filled with random values, without compiling init.

  Compiling the initialisers costs tens of seconds per model on a small CPU, while
  ``jax.eval_shape`` only traces. Kernels ~ N(0, kernel_std), or with ``kernel_std=None``
  N(0, 1 / fan-in) (LeCun, flax's default for dense kernels: without normalisation layers the
  activations then keep enough of their scale that the outputs depend on the inputs and on
  the sampling seeds); other weights N(0, 0.02), norm scales 1, biases 0, batch statistics
  mean 0 / variance 1.
  """
  rng = np.random.default_rng(seed)

  def fill(path, leaf):
    name = str(path[-1].key)
    if path[0].key != 'params':
      return np.full(leaf.shape, 1.0 if name == 'var' else 0.0, leaf.dtype)
    if name in ('scale', 'bias'):
      return np.full(leaf.shape, 1.0 if name == 'scale' else 0.0, leaf.dtype)
    if kernel_std is None and leaf.ndim >= 2:  # a kernel: fan-in is every axis but the last
      std = 1 / np.sqrt(np.prod(leaf.shape[:-1]))
    else:
      std = 0.02 if kernel_std is None else kernel_std
    return (std * rng.standard_normal(leaf.shape)).astype(leaf.dtype)

  shapes = jax.eval_shape(module.init, jax.random.key(0), *args)
  return jax.tree_util.tree_map_with_path(fill, shapes)


def make_workdir(path: pathlib.Path, *, with_bbox: bool = True, scene: str = 'none'
                 ) -> pathlib.Path:
  """A training workdir holding a random smallest GoalNet (no ASPP, attention gates or
  normalisation layers: its programs compile fastest) and bbox module; ``scene`` is its
  ``model.scene``: 'none' (trajectory-only), 'rgb' or 'features' (ConvNeXt-T trunk + head).
  The released model's tests cover the full trajectory module."""
  config = ml_collections.ConfigDict({
      'data': {'name': 'jaad', 'scale': TINY_SCALE, 'image_size': list(TINY_IMAGE_SIZE)},
      'model': {'scene': scene, 'aspp': False, 'attention': False, 'norm': 'none',
                'dtype': 'float32'}})
  checkpoints.save_config(config, path)
  h, w = TINY_CANVAS
  image = None if scene == 'none' else jnp.zeros((1, h, w, 3))
  variables = random_variables(checkpoints.model_from_config(config), jnp.zeros((1, h, w, 15)),
                               jnp.zeros((1, h, w, 1)), image, kernel_std=None)
  items = [(checkpoints.BEST_DIR, variables)]
  if with_bbox:
    items.append((checkpoints.BBOX_DIR, random_variables(models.BBoxWH(), jnp.zeros((1, 150)))))
  for name, item in items:
    mngr = checkpoints.manager(path / name, max_to_keep=1, best_metric='cmse', async_save=False)
    checkpoints.save(mngr, 1, 'variables', item, {}, metrics={'cmse': 1.0})
    mngr.wait_until_finished()
    mngr.close()
  return path
