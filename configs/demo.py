"""Demo: synthetic tracks, the smallest trajectory-only GoalNet at scale 1/34; 2–4 minutes on
2 CPU cores.

The smallest GoalNet leaves out the decoders' ASPP, attention gates and normalisation layers:
one epoch of the full trajectory module took 1.4x and 1.6x as long, for a validation C_MSE of
4,279 against this model's 4,719 (constant velocity 8,053; ``python -m goalnet_jax.train
--config.stage=goalnet`` of this config with and without the three fields, one after the other
on the 2 cores, twice: 130 against 92 s and 180 against 113 s).
Scale 1/34 puts the 56x31 frame on a 32x64 canvas. At 1/32 the 60x34 frame needs 64x64, half of
it padding: one epoch there took 1.43x as long for the same validation C_MSE (4,487 at 1/32,
4,546 at 1/34, constant velocity 8,053; ``train.run`` of this config with the full trajectory
module and stage 'goalnet', only ``data.scale`` changed, both runs beside one other job on the
2 cores).
The final 1x1 biases start near the prior-probability value (SPEC §5): a Gaussian target sums to
about 1 over the canvas, so its mean is 1 / (H * W) and log(1 / (32 * 64)) = -7.6 (-16 leaves
the logits flat for the whole epoch: the network first spends its steps raising the bias).
Adam 1e-3 with a short warm-up on batches of 2: at a fixed budget of about 750 windows, more
and smaller updates localise much sooner (one epoch of the earlier synthetic tracks: C_MSE
3,900 with batches of 4 at 2e-3 against 110,000 with batches of 8 at 1e-3). On the synthetic
validation split, whose motion brakes to a stop more often than not, the epoch beats constant
velocity (``tests/test_train_demo.py``).
"""

from __future__ import annotations

import ml_collections

from configs import base


def get_config() -> ml_collections.ConfigDict:
  config = base.get_config()
  config.data.name = 'synthetic'
  config.data.scale = 1 / 34
  config.data.hflip = True
  config.data.rotate90 = False
  config.data.build_if_missing = True
  config.model.scene = 'none'
  config.model.aspp = False
  config.model.attention = False
  config.model.norm = 'none'
  config.model.final_bias_init = -8.0
  config.train.batch_size = 2
  config.train.grad_accum_steps = 1
  config.train.learning_rate = 1e-3
  config.train.warmup_steps = 10
  config.train.grad_clip_norm = 1.0
  config.train.num_epochs = 1
  config.train.log_every = 20
  config.train.checkpoint_every = 100
  config.train.eval_batch_size = 32
  config.bbox.num_epochs = 50
  config.bbox.dropout_epochs = 10
  # Our bbox loop: shuffled full batches, the best SmoothL1 of every 10th epoch.
  config.bbox.shuffle = True
  config.bbox.drop_remainder = True
  config.bbox.select_by = 'val_loss'
  config.bbox.eval_every = 10
  config.lock()
  return config
