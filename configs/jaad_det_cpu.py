"""GoalNet-Det (SPEC §4b) on JAAD, trajectory only at scale 1/16 on a CPU: ``jaad_cpu``'s recipe
with the deterministic model.

The same data, targets and optimiser as ``jaad_cpu`` (see there why: physical-size subpixel
Gaussians, Adam 1e-3 with warm-up and clipping, divided by 5 after the first epoch, horizontal
flips only, validation on 1,000 windows), and the same prior-probability init of the final 1x1
biases, -16: the one future is the soft-argmax of each of the 45 maps, which a flat map swamps
with background just as it does GoalNet's goal. Its one future is what validation scores, so
its C_MSE ranks best/ and there is no best-of-20 score.
"""

from __future__ import annotations

import ml_collections

from configs import base, jaad_cpu


def get_config() -> ml_collections.ConfigDict:
  return base.with_det_model(jaad_cpu.get_config())
