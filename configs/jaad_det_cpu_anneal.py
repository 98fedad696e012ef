"""GoalNet-Det's last stage: a ``jaad_det_cpu`` run's weights annealed to lr 0, as
``jaad_cpu_anneal`` anneals GoalNet's (fresh Adam, 100 warm-up updates to 2e-4, a half cosine
to 0 over 1,000 updates, then one validation).

Starts from ``init.checkpoint``: by default the best/ of the ``jaad_det_cpu`` workdir that the
README trains (``workdir/jaad_det``); pass a step folder to start from other weights::

  python -m goalnet_jax.train --config configs/jaad_det_cpu_anneal.py \\
      --workdir workdir/jaad_det_anneal --config.data.data_dir=data/tfds \\
      --config.stage=goalnet --config.init.checkpoint=workdir/jaad_det/checkpoints/5500

``checkpoints/jaad_det`` was made this way (docs/results.md, "GoalNet-Det").
"""

from __future__ import annotations

import ml_collections

from configs import base, jaad_cpu_anneal


def get_config() -> ml_collections.ConfigDict:
  config = base.with_det_model(jaad_cpu_anneal.get_config())
  config.init.checkpoint = 'workdir/jaad_det'
  return config
