"""Loads an exported GoalNet predictor with jax alone (no flax, no model code).

``python -m goalnet_jax.export`` serialises the whole jitted prediction of a checkpoint
(distance maps, the scene module when the model has one, encoder, goal decoder, TTST or top-k
goal sampling, the K trajectory decodes, the bbox module) with ``jax.export``, weights included
and the batch size symbolic::

  import numpy as np
  from goalnet_jax import exported

  predictor = exported.load('goalnet_jaad.jaxexport')
  out = predictor(obs_boxes, seeds)  # (N, 15, 4) float32 original pixels, (N,) uint32
  out['probabilities']  # (N, K)   each future's probability; the K futures most probable first
  out['goals']    # (N, K, 2)      original pixels
  out['centers']  # (N, K, 45, 2)
  out['boxes']    # (N, K, 45, 4)  [x1, y1, x2, y2]

Files exported before the futures were ranked return no ``probabilities``; their futures come
in sampling order (``goals[:, 0]`` the soft-argmax goal under TTST).

A model with the scene module (``uses_scene`` in the metadata) also takes the RGB frame at each
track's last observed step, on the padded canvas (``predictor.scene_canvas`` of the frame)::

  out = predictor(obs_boxes, seeds, scenes=scenes)  # scenes (N, H, W, 3) uint8, (H, W) = canvas

The serialised function takes ``(obs_boxes f32[N, 15, 4], seeds u32[N])``, or
``(obs_boxes f32[N, 15, 4], scenes u8[N, H, W, 3], seeds u32[N])`` with the scene.

Track n's futures depend only on its boxes (and scene) and ``seeds[n]`` (the key is
``jax.random.key(seed, impl='threefry2x32')``), not on the other tracks of the batch.

File format: one line of JSON metadata (UTF-8, ending in ``\\n``; ``head -1 FILE`` shows it)
followed by the bytes of ``jax.export.Exported.serialize()``. The metadata::

  format          "goalnet-jax-exported"
  format_version  1
  model           "goalnet", or "det" for GoalNet-Det (one future, K = 1, nothing drawn: the
                  seeds do not change it); files written before this field are GoalNet's
  num_samples     K
  ttst            whether goals come from the test-time sampling trick (else top-k sampling)
  ttst_threshold  TTST's threshold relative to the goal map's maximum (the dataset setting);
                  files written before this field sampled at 0.002, and read as such
  readout         how K = 1 reads its one future out of the goal map (``readouts``); files
                  written before this field read the soft-argmax goal, and read as such
  scale           resize factor s of the checkpoint
  image_size      [height, width] of the frames the model was trained on
  canvas          [H, W] heatmap canvas (``geometry.padded_size(*image_size, scale)``); any
                  frame size with this canvas gives the same predictions
  bbox_module     whether box sizes come from the bbox module (else the last observed size)
  uses_scene      whether the function takes scenes (the model's scene module is 'features' or
                  'rgb'); files written before this field are trajectory-only, and read as such
  platforms       the ``jax.export`` platforms it was lowered for, e.g. ["cpu", "cuda"]
  dataset         the dataset the model was trained on
  jax_version     the jax that exported it

Deserialising needs jax and flatbuffers (the format of ``jax.export`` serialisation) and
nothing else from this project; like any ``jax.export`` file it must come from a trusted source.
"""

from __future__ import annotations

import json
import pathlib
from typing import Any

import jax
import numpy as np
from jax import export as jax_export

from goalnet_jax import xla_defaults

FORMAT = 'goalnet-jax-exported'
FORMAT_VERSION = 1
OBSERVED_STEPS = 15
OUTPUTS = ('boxes', 'centers', 'goals', 'probabilities')
# The outputs of files exported before the futures were ranked.
UNRANKED_OUTPUTS = ('boxes', 'centers', 'goals')
# name -> type of every metadata field
METADATA_FIELDS = {'format': str, 'format_version': int, 'num_samples': int, 'ttst': bool,
                   'scale': float, 'image_size': list, 'canvas': list, 'bbox_module': bool,
                   'platforms': list, 'dataset': str, 'jax_version': str}
# name -> (type, value in files written before the field existed)
OPTIONAL_METADATA_FIELDS = {'ttst_threshold': (float, 2e-3), 'uses_scene': (bool, False),
                            'readout': (str, 'soft_argmax'), 'model': (str, 'goalnet')}
MODELS = ('goalnet', 'det')  # models.KINDS, which this module does not import


class ExportedFileError(Exception):
  """An exported predictor file that cannot be used; the message is one line naming the file."""


def write(path: str | pathlib.Path, metadata: dict[str, Any], serialized: bytes) -> int:
  """Writes the metadata line and the serialised function; returns the file size in bytes."""
  header = json.dumps({'format': FORMAT, 'format_version': FORMAT_VERSION, **metadata})
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  data = header.encode() + b'\n' + bytes(serialized)
  path.write_bytes(data)
  return len(data)


def _has_type(value: Any, kind: type) -> bool:
  if isinstance(value, bool):  # a bool is an int to isinstance
    return kind is bool
  if kind is float:  # JSON has one number type: 1.0 may come back as 1
    return isinstance(value, (int, float))
  return isinstance(value, kind)


def _check_metadata(metadata: Any, path: pathlib.Path) -> dict[str, Any]:
  if not isinstance(metadata, dict) or metadata.get('format') != FORMAT:
    raise ExportedFileError(f'{path}: not an exported GoalNet predictor (no {FORMAT!r} header '
                            'line; write one with python -m goalnet_jax.export)')
  version = metadata.get('format_version')
  if version != FORMAT_VERSION:
    raise ExportedFileError(f'{path}: format_version {version!r}, this goalnet_jax reads '
                            f'version {FORMAT_VERSION}')
  for name, kind in METADATA_FIELDS.items():
    value = metadata.get(name)
    if not _has_type(value, kind):
      raise ExportedFileError(f'{path}: metadata {name}: expected {kind.__name__}, got '
                              f'{json.dumps(value)}')
  for name, (kind, legacy) in OPTIONAL_METADATA_FIELDS.items():
    value = metadata.setdefault(name, legacy)
    if not _has_type(value, kind):
      raise ExportedFileError(f'{path}: metadata {name}: expected {kind.__name__}, got '
                              f'{json.dumps(value)}')
  if metadata['model'] not in MODELS:
    raise ExportedFileError(f'{path}: metadata model: expected one of {list(MODELS)}, got '
                            f'{json.dumps(metadata["model"])}')
  for name in ('image_size', 'canvas'):
    value = metadata[name]
    if len(value) != 2 or not all(_has_type(v, int) and v > 0 for v in value):
      raise ExportedFileError(f'{path}: metadata {name}: expected [height, width] positive '
                              f'integers, got {json.dumps(value)}')
  return metadata


def _output_tree(names: tuple[str, ...]) -> Any:
  """The pytree structure of a dict of arrays under ``names``."""
  return jax.tree_util.tree_structure({name: 0 for name in names})


def _check_signature(exported: jax_export.Exported, metadata: dict[str, Any],
                     path: pathlib.Path) -> None:
  """The serialised function is (f32[N, 15, 4], u32[N]) -> {'boxes', 'centers', 'goals',
  'probabilities'} (or the first three, from before the ranking), with u8[N, H, W, 3] scenes on
  the metadata's canvas before the seeds when it uses the scene."""
  shapes = [(str(a.dtype), tuple(str(d) for d in a.shape)) for a in exported.in_avals]
  want = [('float32', ('N', str(OBSERVED_STEPS), '4')), ('uint32', ('N',))]
  expected = 'obs_boxes float32[N, 15, 4], seeds uint32[N]'
  if metadata['uses_scene']:
    height, width = metadata['canvas']
    want.insert(1, ('uint8', ('N', str(height), str(width), '3')))
    expected = (f'obs_boxes float32[N, 15, 4], scenes uint8[N, {height}, {width}, 3], '
                'seeds uint32[N]')
  if shapes != want or exported.out_tree not in (_output_tree(OUTPUTS),
                                                 _output_tree(UNRANKED_OUTPUTS)):
    raise ExportedFileError(f'{path}: the serialised function takes {shapes} and returns '
                            f'{exported.out_tree}, expected ({expected}) -> dict of '
                            f'{", ".join(OUTPUTS)}')


def _device(platforms: list[str], path: pathlib.Path) -> jax.Device | None:
  """Where to run: the default backend when it was exported for it, else the CPU (None: the
  default device)."""
  if jax_export.default_export_platform() in platforms:
    return None
  if 'cpu' in platforms:
    return jax.devices('cpu')[0]
  raise ExportedFileError(f'{path}: exported for {platforms}, this process runs on '
                          f'{jax_export.default_export_platform()} (export again with '
                          '--platforms cpu)')


class ExportedPredictor:
  """A deserialised predictor: ``predictor(obs_boxes, seeds[, scenes=...])`` -> dict of numpy
  arrays.

  Attributes:
    metadata: the file's metadata (see the module docstring).
    exported: the ``jax.export.Exported``, to call inside one's own ``jax.jit``.
    is_det: a GoalNet-Det (one future; the seeds draw nothing).
    num_samples: K. ttst: goal sampling by TTST. rel_threshold: TTST's threshold.
    scale: resize factor s. uses_scene: whether calls take scenes.
    image_size: (height, width) of the training frames. canvas: (H, W) heatmap canvas.
    ranked: whether calls return ``probabilities`` and the futures most probable first (files
      exported before the ranking: no).
  """

  def __init__(self, metadata: dict[str, Any], exported: jax_export.Exported,
               device: jax.Device | None):
    self.metadata = metadata
    self.exported = exported
    self.is_det = metadata['model'] == 'det'
    self.num_samples = int(metadata['num_samples'])
    self.ttst = bool(metadata['ttst'])
    self.rel_threshold = float(metadata['ttst_threshold'])
    self.scale = float(metadata['scale'])
    self.uses_scene = bool(metadata['uses_scene'])
    self.image_size = tuple(int(v) for v in metadata['image_size'])
    self.canvas = tuple(int(v) for v in metadata['canvas'])
    self.ranked = exported.out_tree == _output_tree(OUTPUTS)
    self._device = device
    # One compilation per batch size, cached like any jitted function.
    self._call = jax.jit(exported.call)

  def __call__(self, obs_boxes: Any, seeds: Any, scenes: Any = None) -> dict[str, np.ndarray]:
    """K futures per track.

    Args:
      obs_boxes: (N, 15, 4) observed boxes ``[x1, y1, x2, y2]``, original pixels.
      seeds: (N,) integers in [0, 2**32), one per track.
      scenes: with ``uses_scene`` (else None): (N, H, W, 3) uint8 RGB frames at the last
        observed step, resized and zero-padded onto the (H, W) canvas (``predictor.scene_canvas``).

    Returns:
      ``goals`` (N, K, 2), ``centers`` (N, K, 45, 2), ``boxes`` (N, K, 45, 4), float32
      original pixels, and ``probabilities`` (N, K), the futures most probable first (no
      ``probabilities`` from a file exported before the ranking).

    Raises:
      ValueError: inputs of the wrong shape or type.
    """
    obs_boxes = np.asarray(obs_boxes, np.float32)
    seeds = np.asarray(seeds)
    if obs_boxes.ndim != 3 or obs_boxes.shape[1:] != (OBSERVED_STEPS, 4) or not len(obs_boxes):
      raise ValueError(f'obs_boxes: expected shape (N, {OBSERVED_STEPS}, 4) with N >= 1, got '
                       f'{obs_boxes.shape}')
    if seeds.shape != (len(obs_boxes),):
      raise ValueError(f'seeds: expected shape ({len(obs_boxes)},), got {seeds.shape}')
    if not np.issubdtype(seeds.dtype, np.integer) or seeds.min() < 0 or seeds.max() >= 2**32:
      raise ValueError(f'seeds: expected integers in [0, 2**32), got {seeds.dtype} in '
                       f'[{seeds.min()}, {seeds.max()}]')
    inputs = (obs_boxes, *self._scenes(scenes, len(obs_boxes)), seeds.astype(np.uint32))
    if self._device is not None:
      inputs = jax.device_put(inputs, self._device)
    return {k: np.asarray(v) for k, v in self._call(*inputs).items()}

  def _scenes(self, scenes: Any, n: int) -> tuple[np.ndarray, ...]:
    """The scenes argument of the serialised function: (scenes,) or () without the scene."""
    if not self.uses_scene:
      if scenes is not None:
        raise ValueError('scenes: this predictor is trajectory-only and takes none')
      return ()
    if scenes is None:
      raise ValueError('scenes: this predictor uses the scene; pass (N, H, W, 3) uint8 frames')
    scenes = np.asarray(scenes)
    if scenes.shape != (n, *self.canvas, 3) or scenes.dtype != np.uint8:
      raise ValueError(f'scenes: expected uint8 of shape ({n}, {self.canvas[0]}, '
                       f'{self.canvas[1]}, 3), got {scenes.dtype} of shape {scenes.shape}')
    return (scenes,)


def load(path: str | pathlib.Path) -> ExportedPredictor:
  """The predictor of a file written by ``python -m goalnet_jax.export``.

  Raises:
    ExportedFileError: a missing or malformed file, another format version, a serialisation
      this jax cannot read, or no platform of this process among the exported ones.
  """
  path = pathlib.Path(path)
  try:
    data = path.read_bytes()
  except FileNotFoundError:
    raise ExportedFileError(f'{path}: no such file') from None
  except OSError as e:
    raise ExportedFileError(f'{path}: cannot read ({e.strerror})') from None
  header, newline, serialized = data.partition(b'\n')
  try:
    metadata = json.loads(header) if newline else None
  except (UnicodeDecodeError, json.JSONDecodeError):
    metadata = None
  metadata = _check_metadata(metadata, path)
  xla_defaults.apply(metadata['canvas'])  # before the first call starts JAX's backend
  try:
    exported = jax_export.deserialize(bytearray(serialized))
  except Exception as e:  # flatbuffers and jax raise many kinds on damaged bytes
    message = str(e).splitlines()[0] if str(e) else type(e).__name__
    raise ExportedFileError(f'{path}: cannot deserialise the function (exported with jax '
                            f'{metadata["jax_version"]}, this is jax {jax.__version__}): '
                            f'{message}') from None
  _check_signature(exported, metadata, path)
  return ExportedPredictor(metadata, exported, _device(list(exported.platforms), path))
