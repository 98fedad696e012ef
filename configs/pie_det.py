"""The authors' GoalNet-Det recipe on PIE (SPEC §4b, their ``train_PIE-det.py``): ``pie``'s
settings (its bbox module's early dropout included) with the deterministic model."""

from __future__ import annotations

import ml_collections

from configs import base, pie


def get_config() -> ml_collections.ConfigDict:
  return base.with_det_model(pie.get_config())
