"""The authors' PIE recipe: as JAAD, bbox module with early dropout 0.08 over 900 of 8000 epochs."""

from __future__ import annotations

import ml_collections

from configs import base


def get_config() -> ml_collections.ConfigDict:
  config = base.get_config()
  config.data.name = 'pie'
  config.data.ttst_threshold = 1e-4  # rel_threshold of the authors' config/pie.yaml
  config.bbox.num_epochs = 8000
  config.bbox.dropout_p0 = 0.08
  config.bbox.dropout_epochs = 900
  config.lock()
  return config
