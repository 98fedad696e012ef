"""What both sides share: the cases, the authors' TTST constants, the canvases and the tracks
(written as .npy files for the torch side). Standard library only at import: the torch side
imports this package too."""

from __future__ import annotations

import pathlib

REPO_ROOT = pathlib.Path(__file__).resolve().parents[2]
DEFAULT_OUT = REPO_ROOT / 'benchmarks' / 'results' / 'vs_authors'
SIDES = ('ours', 'theirs')
CASES = ('train', 'ttst')
OBS_LEN, PRED_LEN = 15, 45
# Their TTST constants (model/test.py): pixel samples, k-means tolerance and iteration limit.
AUTHORS_TTST_SAMPLES, AUTHORS_KMEANS_TOL, AUTHORS_KMEANS_ITERS = 10_000, 0.001, 1000
# A 1-minute load average of at least this fraction of the cores before the run is warned about.
BUSY_LOAD_FRACTION = 0.5


class BenchmarkError(Exception):
  """Bad arguments or a failed worker; the message says which."""


def canvases() -> dict[str, tuple[str, float, tuple[int, int]]]:
  """``'WxH'`` -> (scale name, scale, (H, W)) for every scale ``benchmarks.cases`` defines."""
  from benchmarks import cases
  from goalnet_jax import geometry
  out = {}
  for name, scale in cases.SCALES.items():
    height, width = geometry.padded_size(*geometry.JAAD_IMAGE_SIZE, scale)
    out[f'{width}x{height}'] = (name, scale, (height, width))
  return out


def resolve_canvas(text: str) -> tuple[str, float, tuple[int, int]]:
  """(scale name, scale, (H, W)) of ``--canvas``: ``WxH`` (e.g. 480x288) or a scale name."""
  known = canvases()
  by_name = {name: key for key, (name, _, _) in known.items()}
  key = by_name.get(text, text.lower())
  if key not in known:
    choices = ', '.join(f'{k} ({v[0]})' for k, v in known.items())
    raise BenchmarkError(f'--canvas: {text!r} is not a canvas of benchmarks.cases; one of '
                         f'{choices}')
  return known[key]


def write_inputs(folder: pathlib.Path, scale: float, train_batch: int, infer_batch: int
                 ) -> dict[str, str]:
  """The tracks both sides get, as .npy files for the torch side: ``cases.synthetic_boxes``'
  centres in canvas pixels, (B, 60, 2) for training and (B, 15, 2) observed for TTST (our
  cases build the same tracks from the same seed)."""
  import numpy as np
  from benchmarks import cases
  from goalnet_jax import metrics
  paths = {}
  for name, batch in (('train', train_batch), ('ttst', infer_batch)):
    centers = metrics.box_centers(cases.synthetic_boxes(batch)) * scale
    if name == 'ttst':
      centers = centers[:, :OBS_LEN]
    paths[name] = str(folder / f'{name}_centers.npy')
    np.save(paths[name], np.asarray(centers, np.float32))
  return paths
