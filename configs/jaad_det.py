"""The authors' GoalNet-Det recipe on JAAD (SPEC §4b, their ``train_JAAD-det.py``): ``jaad``'s
settings (scene features, scale 0.25, rotations and flips, Adam 1e-4, batch 8 by accumulation,
reduce-on-plateau 0.2/3, 50 epochs) with the deterministic model: max-pool encoder, one
decoder, one future. Its validation C_MSE picks the checkpoint (the authors picked it on the
test split)."""

from __future__ import annotations

import ml_collections

from configs import base, jaad


def get_config() -> ml_collections.ConfigDict:
  return base.with_det_model(jaad.get_config())
