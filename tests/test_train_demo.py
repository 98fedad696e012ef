"""The demo (``python -m goalnet_jax.train`` without arguments) beats constant velocity.

The one long test: it trains the demo configuration unchanged (its synthetic dataset built in a
temporary folder, one epoch, 2–4 minutes on 2 CPU cores) and compares the validation C_MSE
of the deterministic prediction with the constant-velocity baseline (SPEC §8) on the same split.
"""

from __future__ import annotations

import pytest

from configs import demo
from goalnet_jax import train

pytestmark = pytest.mark.optimized_xla  # a whole epoch: 376 steps


@pytest.mark.slow
def test_demo_beats_constant_velocity_on_validation(tmp_path):
  config = demo.get_config()
  with config.unlocked():
    config.stage = 'goalnet'  # the bbox module does not move the centres C_MSE scores
    config.data.data_dir = str(tmp_path / 'tfds')
    config.train.async_checkpointing = False
  metrics = train.run(config, tmp_path / 'workdir')
  assert metrics['cmse'] < metrics['cv_cmse'], metrics
