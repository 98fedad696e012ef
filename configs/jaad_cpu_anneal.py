"""The last stage of the shipped JAAD model: a ``jaad_cpu`` model's weights, annealed to lr 0.

Starts from the weights of a trained run (``init.checkpoint``; by default
``checkpoints/jaad_trajectory_only_56k``, the first stage below continued at lr 2e-4) with a
fresh Adam, warms up over 100 updates to 2e-4 and decays it on a half cosine to 0 over 1,000
updates (8,000 windows, half an epoch), then validates and scores once. The shipped model was
made in three runs:

1. ``configs/jaad_cpu.py``, 5,000 updates (40,000 windows, the step schedule holding 2e-4 at
   the end): ``checkpoints/jaad_trajectory_only_40k``.
2. This config with the rate held flat, from that model, kept at update 2,000 (16,000 windows
   more): ``checkpoints/jaad_trajectory_only_56k``. Its ``config.json`` records a run set to
   5,000 updates; the weights are its update 2,000, which this command ends on:

     python -m goalnet_jax.train --config configs/jaad_cpu_anneal.py --workdir workdir/longer \\
         --config.data.data_dir=data/tfds --config.stage=goalnet \\
         --config.init.checkpoint=checkpoints/jaad_trajectory_only_40k \\
         --config.train.cosine_end_factor=1.0 --config.train.cosine_decay_steps=100000 \\
         --config.train.num_train_steps=2000

3. This config as it is, from that model:

     python -m goalnet_jax.train --config configs/jaad_cpu_anneal.py --workdir workdir/anneal \\
         --config.data.data_dir=data/tfds --config.stage=goalnet

On the 300 seeded validation windows (best of 20 + TTST at 1e-4) the anneal took C_MSE /
CF_MSE from 143 / 224 to 128 / 255; the same anneal straight after stage 1 took them from
192 / 326 to 139 / 248 (the model shipped before; at TTST 0.002 from 201 / 558 to 151 / 307,
where the run held at 2e-4 went to 216 / 641 over the same 8,000 windows: docs/results.md). A
moving average of the weights (``train.ema_decay`` 0.999) scored 150 / 261 at 1e-4, so it is off.
Annealing twice as long (``train.cosine_decay_steps`` and ``train.num_train_steps`` 2000) scored
141 / 241: no gain for 0.8 h more, so the anneal stays 1,000 updates.

The bbox module learns from ground-truth boxes only, so the first stage's is reused as it is
(or train it here with ``--config.stage=bbox``).
"""

from __future__ import annotations

import ml_collections

from configs import jaad_cpu


def get_config() -> ml_collections.ConfigDict:
  config = jaad_cpu.get_config()
  config.init.checkpoint = 'checkpoints/jaad_trajectory_only_56k'
  config.model.dtype = 'float32'  # the shipped model's stages all ran in float32
  config.train.learning_rate = 2e-4
  config.train.warmup_steps = 100
  config.train.lr_schedule = 'cosine'
  config.train.cosine_decay_steps = 1000
  config.train.cosine_end_factor = 0.0
  config.train.num_train_steps = 1000
  config.train.eval_every = 1000
  config.train.score_every = 1000
  return config
