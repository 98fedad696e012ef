"""Helpers shared by several test modules (plain functions; fixtures live in conftest.py)."""

from __future__ import annotations

import pathlib

import jax.numpy as jnp
import ml_collections

from goalnet_jax import checkpoints, geometry, models

TINY_IMAGE_SIZE = (1080, 1920)
TINY_SCALE = 0.05  # 54x96 -> canvas 64x96
TINY_CANVAS = geometry.padded_size(*TINY_IMAGE_SIZE, TINY_SCALE)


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
  variables = models.random_variables(checkpoints.model_from_config(config),
                                      jnp.zeros((1, h, w, 15)), jnp.zeros((1, h, w, 1)), image,
                                      kernel_std=None)
  items = [(checkpoints.BEST_DIR, variables)]
  if with_bbox:
    bbox_variables = models.random_variables(models.BBoxWH(), jnp.zeros((1, models.BBOX_IN)))
    items.append((checkpoints.BBOX_DIR, bbox_variables))
  for name, item in items:
    mngr = checkpoints.manager(path / name, max_to_keep=1, best_metric='cmse', async_save=False)
    checkpoints.save(mngr, 1, 'variables', item, {}, metrics={'cmse': 1.0})
    mngr.wait_until_finished()
    mngr.close()
  return path
