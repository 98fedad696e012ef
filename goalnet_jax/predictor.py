"""A trained model behind one numpy interface: ``Predictor`` (a checkpoint of either kind,
GoalNet or GoalNet-Det) and ``ExportedPredictor`` (a file of ``goalnet_jax.export``).

Both run ``inference.predict_fn`` and return its ``goals``, ``centers``, ``boxes`` and
``probabilities`` as numpy arrays, the futures of each track most probable first::

  from goalnet_jax import predictor

  model = predictor.Predictor('checkpoints/jaad_trajectory_only')  # K = 20 futures, TTST
  out = model(obs_boxes, image_size=(1080, 1920), seeds=seeds)   # (N, 15, 4), (N,) uint32
  out['boxes']          # (N, K, 45, 4) original pixels
  predictor.Predictor('checkpoints/jaad_det')                    # one future, probability 1

``predict``, ``evaluate``, ``stream``, ``visualize`` and ``export`` take their models from here.
"""

from __future__ import annotations

import pathlib
from typing import Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from goalnet_jax import geometry, inference, readouts, sampling


class PredictInputError(Exception):
  """Unusable prediction input; the message is one line naming the file and field."""


def scene_canvas(image_rgb: np.ndarray, scale: float, canvas: tuple[int, int]) -> np.ndarray:
  """(h, w, 3) uint8 RGB original frame -> (H, W, 3) area-resized, zero-padded canvas."""
  from data_prep import frames
  resized = frames.resize(image_rgb, scale)
  out = np.zeros((*canvas, 3), np.uint8)
  h, w = min(resized.shape[0], canvas[0]), min(resized.shape[1], canvas[1])
  out[:h, :w] = resized[:h, :w]
  return out


def read_scene(path: pathlib.Path, image_size: tuple[int, int], field: str) -> np.ndarray:
  """RGB uint8 frame of ``image_size`` (height, width) from ``path``."""
  image = cv2.imread(str(path), cv2.IMREAD_COLOR)
  if image is None:
    raise PredictInputError(f'{field}: cannot read an image from {path}')
  if image.shape[:2] != tuple(image_size):
    raise PredictInputError(f'{field}: {path} is {image.shape[0]}x{image.shape[1]}, '
                            f'expected image_size {image_size[0]}x{image_size[1]}')
  return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


class Predictor:
  """A trained GoalNet or GoalNet-Det (and bbox module) ready to predict; numpy in, numpy out.

  Attributes:
    config: the training config.
    model: the ``GoalNet`` or ``GoalNetDet`` module.
    num_samples: K futures per track (default: the kind's, ``inference.num_samples_of``: 20
      for GoalNet, 1 for GoalNet-Det).
    scale: resize factor s of the checkpoint.
    image_size: (height, width) of the frames the model was trained on.
    rel_threshold: TTST's threshold (``ttst_threshold``, else the dataset's setting in the
      checkpoint's config, ``config.data.ttst_threshold``).
    readout, temperature: the single future of K = 1 (``readouts``; default the one measured
      best).
    ranked: True: calls return ``probabilities``, the futures most probable first (as an
      ``ExportedPredictor`` of a file exported since).
  """

  ranked = True

  def __init__(self, checkpoint: str | pathlib.Path, *, num_samples: int | None = None,
               ttst: bool = True, seed: int = 0, decode_chunk: int | None = None,
               ttst_threshold: float | None = None, readout: str = readouts.DEFAULT,
               temperature: float = readouts.DEFAULT_TEMPERATURE):
    from goalnet_jax import checkpoints
    self.config, self.variables, self.bbox_variables = checkpoints.load_for_inference(
        checkpoint)
    self.model = checkpoints.model_from_config(self.config)
    self.checkpoint = str(checkpoint)
    self.scale = float(self.config.data.scale)
    self.image_size = tuple(int(v) for v in self.config.data.image_size)
    self.num_samples = self._num_samples(num_samples)
    if self.is_det and (readout != readouts.DEFAULT or not ttst):
      flag = '--no-ttst' if not ttst else f'--readout {readout}'
      raise inference.ModelKindError(f'{flag}: {checkpoint} is {self.name}, whose one future '
                                     'is read from no goal map (drop the flag)')
    self.ttst = ttst
    self.rel_threshold = float(self.config.data.ttst_threshold if ttst_threshold is None
                               else ttst_threshold)
    self.decode_chunk = decode_chunk
    readouts.check(readout, temperature)
    self.readout = readout
    self.temperature = float(temperature)
    self._rng = jax.random.key(seed)

  @property
  def uses_scene(self) -> bool:
    return self.model.scene != 'none'

  @property
  def name(self) -> str:
    """'GoalNet' or 'GoalNet-Det'."""
    return inference.model_name(self.model)

  @property
  def is_det(self) -> bool:
    return inference.is_det(self.model)

  def _num_samples(self, num_samples: int | None) -> int:
    """K of a call or of the predictor (inference.ModelKindError where the kind has no such K)."""
    return inference.num_samples_of(self.model, num_samples, where=self.checkpoint)

  def canvas(self, image_size: Sequence[int] | None = None) -> tuple[int, int]:
    height, width = self.image_size if image_size is None else image_size
    return geometry.padded_size(height, width, self.scale)

  def __call__(self, obs_boxes: np.ndarray, scenes: np.ndarray | None = None, *,
               image_size: Sequence[int] | None = None, rng: jax.Array | None = None,
               seeds: np.ndarray | None = None, num_samples: int | None = None,
               ttst: bool | None = None, decode_chunk: int | None = None
               ) -> dict[str, np.ndarray]:
    """Predictions for (N, 15, 4) observed boxes and (N, H, W, 3) uint8 canvases (or None).

    ``rng``: one key (split into one per track) or (N,) keys; ``seeds``: (N,) uint32, one per
    track, made into keys by ``sampling.seed_keys`` as an exported predictor does; without
    either, every call draws a fresh key from the predictor's own sequence. ``num_samples``,
    ``ttst`` and ``decode_chunk`` override the predictor's settings for this call
    (``decode_chunk``: at most this many goals per decoder call,
    ``inference.decode_chunk_of``).

    Returns ``inference.predict_fn``'s ``goals``, ``centers``, ``boxes`` and ``probabilities``
    as numpy arrays, the K futures of each track most probable first.
    """
    n = len(obs_boxes)
    if seeds is not None:
      if rng is not None:
        raise ValueError('pass rng or seeds, not both')
      rng = sampling.seed_keys(np.asarray(seeds, np.uint32))
    if rng is None:
      self._rng, rng = jax.random.split(self._rng)
    keys = rng if rng.shape == (n,) else jax.random.split(rng, n)
    self._check_inputs(obs_boxes, scenes, image_size)
    num_samples = self.num_samples if num_samples is None else self._num_samples(num_samples)
    chunk = inference.decode_chunk_of(inference.decoded_futures(num_samples, self.readout),
                                      decode_chunk or self.decode_chunk)
    out = inference.predict_fn(
        self.model, self.variables, self.bbox_variables, jnp.asarray(obs_boxes),
        None if not self.uses_scene else jnp.asarray(scenes), keys, num_samples=num_samples,
        ttst=self.ttst if ttst is None else ttst, rel_threshold=self.rel_threshold,
        scale=self.scale, canvas=self.canvas(image_size), decode_chunk=chunk,
        readout=self.readout, temperature=self.temperature)
    return jax.tree_util.tree_map(np.asarray, out)

  def goal_heatmap(self, obs_boxes: np.ndarray, scenes: np.ndarray | None = None, *,
                   image_size: Sequence[int] | None = None) -> np.ndarray:
    """(N, H, W) float32 step-45 goal probabilities on the heatmap canvas: the sigmoid of the
    last map of the goal decoder (which GoalNet samples its goals from) or of GoalNet-Det's
    decoder (arguments as ``__call__``)."""
    self._check_inputs(obs_boxes, scenes, image_size)
    logits = inference.goal_logits_fn(self.model, self.variables, jnp.asarray(obs_boxes),
                            None if not self.uses_scene else jnp.asarray(scenes),
                            scale=self.scale, canvas=self.canvas(image_size))
    return np.asarray(jax.nn.sigmoid(logits[..., -1]))

  def _check_inputs(self, obs_boxes: np.ndarray, scenes: np.ndarray | None,
                    image_size: Sequence[int] | None) -> None:
    """ValueError naming what the model cannot predict from."""
    if self.uses_scene and scenes is None:
      raise ValueError(f'this model uses the scene (scene={self.model.scene!r}): pass scenes')
    size = self.image_size if image_size is None else image_size
    outside = np.flatnonzero(inference.tracks_outside_image(obs_boxes, size))
    if outside.size:
      raise ValueError(f'obs_boxes[{outside[0]}]: {inference.outside_image_message(size)}')


class ExportedPredictor:
  """A file of ``goalnet_jax.export`` behind the interface of ``Predictor`` that
  ``predict.predict_file`` and ``predict.predict_split`` use (seeded calls only; K and TTST
  fixed at export).

  Attributes:
    function: the ``exported.ExportedPredictor``.
    scale, image_size, num_samples, ttst, rel_threshold, uses_scene, ranked, is_det: as stored
      in the file.
  """

  def __init__(self, path: str | pathlib.Path):
    from goalnet_jax import exported
    try:
      self.function = exported.load(path)
    except exported.ExportedFileError as e:
      raise PredictInputError(str(e)) from None
    self.scale = self.function.scale
    self.image_size = self.function.image_size
    self.num_samples = self.function.num_samples
    self.ttst = self.function.ttst
    self.rel_threshold = self.function.rel_threshold
    self.uses_scene = self.function.uses_scene
    self.ranked = self.function.ranked
    self.is_det = self.function.is_det

  def canvas(self, image_size: Sequence[int] | None = None) -> tuple[int, int]:
    """The exported canvas; frames of ``image_size`` must resize onto it."""
    height, width = self.image_size if image_size is None else image_size
    canvas = geometry.padded_size(height, width, self.scale)
    if canvas != self.function.canvas:
      raise PredictInputError(
          f'image_size: {height}x{width} frames make a {canvas[0]}x{canvas[1]} canvas at '
          f'scale {self.scale}; the exported predictor has {self.function.canvas[0]}x'
          f'{self.function.canvas[1]} (frames of {self.image_size[0]}x{self.image_size[1]})')
    return canvas

  def __call__(self, obs_boxes: np.ndarray, scenes: np.ndarray | None = None, *,
               image_size: Sequence[int] | None = None, seeds: np.ndarray
               ) -> dict[str, np.ndarray]:
    """Predictions for (N, 15, 4) observed boxes, (N, H, W, 3) uint8 canvases (used when the
    file takes scenes) and (N,) uint32 ``seeds`` (see ``Predictor``)."""
    self.canvas(image_size)
    return self.function(obs_boxes, seeds, scenes if self.uses_scene else None)
