"""Image-size arithmetic shared by the data pipeline, the heatmaps and the model.

A scene of ``(height, width)`` original pixels is resized by the factor ``scale`` (OpenCV area
interpolation, output size rounded half to even like ``cv2.resize(fx=scale)``) and zero-padded at
the bottom/right to a multiple of 32, because the U-Net halves the resolution five times.
Heatmaps live on that padded canvas.
"""

from __future__ import annotations

import math

UNET_MULTIPLE = 32
JAAD_IMAGE_SIZE = (1080, 1920)  # (height, width) of JAAD and PIE frames


def scaled_size(height: int, width: int, scale: float) -> tuple[int, int]:
  """Size of a ``(height, width)`` image after resizing by ``scale``."""
  if not scale > 0:
    raise ValueError(f'scale must be positive, got {scale}')
  return int(round(height * scale)), int(round(width * scale))


def padded_size(height: int, width: int, scale: float,
                multiple: int = UNET_MULTIPLE) -> tuple[int, int]:
  """Heatmap canvas ``(H, W)``: the scaled size rounded up to ``multiple``."""
  h, w = scaled_size(height, width, scale)
  return (math.ceil(h / multiple) * multiple, math.ceil(w / multiple) * multiple)


def template_side(scale: float) -> int:
  """Side ``S = int(4200 * scale)`` of the authors' distance-map template (SPEC §3)."""
  return int(4200 * scale)
