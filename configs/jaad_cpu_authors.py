"""The authors' optimisation recipe on the CPU-sized JAAD model of ``jaad_cpu``, for comparison.

Same data and model as ``jaad_cpu`` (trajectory only, scale 1/16, horizontal flips), but the
authors' optimiser settings (SPEC §5): Adam 1e-4 with no warm-up, clipping or step decay, the
official zero bias in the final 1x1 convolutions and the authors' Gaussian targets (sigma 4 and
a 31-cell window, centred on the rounded point, whatever the scale). A batch of 8 is the authors' 8
accumulated single samples (the loss is a mean and the network has no batch statistics). Run it
for a few thousand windows to see the plateau the faster recipe avoids:

  python -m goalnet_jax.train --config configs/jaad_cpu_authors.py --workdir runs/authors \\
      --config.stage goalnet --config.train.num_train_steps 250
"""

from __future__ import annotations

import ml_collections

from configs import jaad_cpu


def get_config() -> ml_collections.ConfigDict:
  config = jaad_cpu.get_config()
  config.unlock()
  config.heatmap.physical = False
  config.heatmap.target_mode = 'official'
  config.model.final_bias_init = 0.0
  config.train.learning_rate = 1e-4
  config.train.warmup_steps = 0
  config.train.grad_clip_norm = 0.0
  config.train.lr_decay_steps = ()
  config.train.eval_every = 125
  config.lock()
  return config
