"""JAAD, trajectory only at scale 1/16 on a CPU: ~50 min per epoch of 2,123 steps of 8 on 2 cores.

Compared with the authors' recipe: no scene (the ConvNeXt trunk dominates CPU cost), real
batches of 8 instead of accumulation, Adam 1e-3 with warm-up and clipping, divided by 5 after
the first epoch (validation C_MSE stops improving at 1e-3 after ~12k windows), final 1x1 biases
initialised to -16 (SPEC §5: without it the soft-argmax stays swamped by the background for
thousands of samples), horizontal flips only, and validation on 1,000 windows.

The Gaussian targets keep the authors' physical size (sigma 16 px, a 124 px window: sigma 1
cell and a 7-cell window at this scale, instead of 4 and 31 cells = 64 and 496 px) and are
centred on the exact point, not on its 16 px cell (docs/results.md compares both). Every 1,000
steps the model is also scored as the benchmark scores it (best of 20 with TTST) on 300 seeded
validation windows. Training resumes from the workdir and goes on while validation improves;
``train.num_train_steps`` stops a run early.
"""

from __future__ import annotations

import ml_collections

from configs import base


def get_config() -> ml_collections.ConfigDict:
  config = base.get_config()
  config.data.scale = 1 / 16
  config.data.rotate90 = False
  config.data.max_eval_examples = 1000
  config.heatmap.physical = True
  config.heatmap.target_mode = 'subpixel'
  config.model.scene = 'none'
  config.model.final_bias_init = -16.0
  # bf16 convolutions where the CPU has bf16 units (1.39x the float32 step on Zen 5, at float32's
  # accuracy: docs/performance.md, "bf16 parity"); float32 elsewhere. The shipped models were
  # trained in float32 (--config.model.dtype=float32 reproduces them).
  config.model.dtype = 'auto'
  config.train.batch_size = 8
  config.train.grad_accum_steps = 1
  config.train.learning_rate = 1e-3
  config.train.warmup_steps = 200
  config.train.lr_decay_steps = (2123,)  # one epoch of the 16,991 JAAD training windows
  config.train.grad_clip_norm = 1.0
  config.train.num_epochs = 30
  config.train.log_every = 20
  config.train.checkpoint_every = 250
  config.train.eval_every = 500
  config.train.score_every = 1000
  # The benchmark's own figure picks the shipped weights: after the learning-rate step the
  # deterministic C_MSE and the best of 20 disagree (update 2,123: 1,609 / 349; 3,000: 1,786 / 289).
  config.train.best_metric = 'score_cmse'
  config.train.eval_batch_size = 32
  config.bbox.num_epochs = 500
  config.bbox.dropout_epochs = 60
  # Our bbox loop: shuffled full batches, the best SmoothL1 of every 100th epoch.
  config.bbox.shuffle = True
  config.bbox.drop_remainder = True
  config.bbox.select_by = 'val_loss'
  config.bbox.eval_every = 100
  config.lock()
  return config
