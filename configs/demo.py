"""Demo: synthetic tracks, trajectory-only model at scale 1/32; about 3 minutes on 2 CPU cores.

The negative final bias (prior-probability init, SPEC §5) and a larger learning rate with
warm-up make the heatmaps localise within a few hundred steps instead of epochs.
"""

from __future__ import annotations

import ml_collections

from configs import base


def get_config() -> ml_collections.ConfigDict:
  config = base.get_config()
  config.data.name = 'synthetic'
  config.data.scale = 1 / 32
  config.data.hflip = True
  config.data.rotate90 = False
  config.data.build_if_missing = True
  config.model.scene = 'none'
  config.model.final_bias_init = -16.0
  config.train.batch_size = 8
  config.train.grad_accum_steps = 1
  config.train.learning_rate = 1e-3
  config.train.warmup_steps = 20
  config.train.grad_clip_norm = 1.0
  config.train.num_epochs = 1
  config.train.log_every = 10
  config.train.checkpoint_every = 50
  config.train.eval_batch_size = 32
  config.bbox.num_epochs = 50
  config.bbox.dropout_epochs = 10
  config.bbox.eval_every = 10
  config.lock()
  return config
