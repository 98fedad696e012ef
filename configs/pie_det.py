"""The authors' GoalNet-Det recipe on PIE (SPEC §4b, their ``train_PIE-det.py``): ``pie``'s
settings (its bbox module's early dropout included) with the deterministic model."""

from __future__ import annotations

import ml_collections

from configs import pie


def get_config() -> ml_collections.ConfigDict:
  config = pie.get_config()
  config.unlock()
  config.model.kind = 'det'
  config.model.downsample = 'max'
  config.lock()
  return config
