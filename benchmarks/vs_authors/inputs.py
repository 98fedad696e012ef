"""What both sides share: the cases, the variants, the authors' TTST constants, the canvases and
the tracks (written as .npy files for the torch side). Standard library only at import: the
torch side imports this package too."""

from __future__ import annotations

import pathlib
from typing import NamedTuple

REPO_ROOT = pathlib.Path(__file__).resolve().parents[2]
DEFAULT_OUT = REPO_ROOT / 'benchmarks' / 'results' / 'vs_authors'
SIDES = ('ours', 'theirs')
CASES = ('train', 'ttst')
# The models both sides have: GoalNet's trajectory module (their model/) and GoalNet-Det (their
# model_det/, SPEC §4b), with the cases each has (GoalNet-Det predicts one future: no TTST).
MODULES = {'trajectory': CASES, 'det': ('train',)}
AUTHORS_PACKAGES = {'trajectory': 'model', 'det': 'model_det'}
# The variants of each side: our model dtype (config model.dtype) and their float32 or their
# code under torch.autocast('cpu', dtype=torch.bfloat16); our convolution paths ($GOALNET_CONV,
# goalnet_jax.onednn_conv.ROUTES, not imported here: the torch side has no JAX).
OUR_DTYPES = ('float32', 'bfloat16')
THEIR_DTYPES = ('float32', 'autocast')
CONV_ROUTES = ('auto', 'onednn', 'xla')
OBS_LEN, PRED_LEN = 15, 45
# Their TTST constants (model/test.py): pixel samples, k-means tolerance and iteration limit.
AUTHORS_TTST_SAMPLES, AUTHORS_KMEANS_TOL, AUTHORS_KMEANS_ITERS = 10_000, 0.001, 1000
# A 1-minute load average of at least this fraction of the cores before the run is warned about.
BUSY_LOAD_FRACTION = 0.5


class BenchmarkError(Exception):
  """Bad arguments or a failed worker; the message says which."""


class Variant(NamedTuple):
  """One worker configuration, one fresh process per round: ``side`` ours or theirs, ``dtype``
  one of ``OUR_DTYPES`` or ``THEIR_DTYPES``, ``convs`` our ``$GOALNET_CONV`` (None: theirs)."""
  name: str
  side: str
  dtype: str
  convs: str | None = None

  @property
  def label(self) -> str:
    if self.side == 'ours':
      return f'ours {self.dtype}, convs {self.convs}'
    return 'theirs float32' if self.dtype == 'float32' else 'theirs autocast bf16'


def variants(ours: tuple[str, ...], theirs: tuple[str, ...], convs: tuple[str, ...]
             ) -> list[Variant]:
  """The variants of a run in the order of its even rounds (odd rounds run them reversed):
  ours and theirs interleaved. Names: ``ours`` (float32 on the first of ``convs``), ``ours_bf16``,
  ``ours_xla`` / ``ours_bf16_xla`` (a later route of ``convs``), ``theirs``,
  ``theirs_autocast``."""
  our_variants = [
      Variant('ours' + ('' if dtype == 'float32' else '_bf16')
              + ('' if route == convs[0] else f'_{route}'), 'ours', dtype, route)
      for route in convs for dtype in ours]
  their_variants = [Variant('theirs' if dtype == 'float32' else 'theirs_autocast', 'theirs', dtype)
                    for dtype in theirs]
  order = []
  for i in range(max(len(our_variants), len(their_variants))):
    order += [v[i] for v in (our_variants, their_variants) if i < len(v)]
  return order


def ratio_pairs(names: list[str] | tuple[str, ...]) -> list[tuple[str, str]]:
  """(ours, theirs) variant names (of ``variants``) whose speed ratio the report gives: every
  float32 variant of ours over their float32, every bf16 variant over their autocast and over
  their float32."""
  pairs = []
  for name in (n for n in names if n.startswith('ours')):
    bf16 = name.startswith('ours_bf16')
    pairs += [(name, t) for t in (('theirs_autocast', 'theirs') if bf16 else ('theirs',))
              if t in names]
  return pairs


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
