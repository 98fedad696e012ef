"""The authors' JAAD recipe (SPEC §5): scene features, scale 0.25, hflip + rot90, 50 epochs."""

from __future__ import annotations

import ml_collections

from configs import base


def get_config() -> ml_collections.ConfigDict:
  config = base.get_config()
  config.lock()
  return config
