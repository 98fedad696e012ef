"""Trajectory prediction with a trained GoalNet (SPEC §6).

``predict_fn`` is the pure, jitted core: observed boxes (and the scene) -> K goals, K centre
trajectories and K box trajectories, all in original pixels, with the K probabilities, most
probable first (or, for K = 1, the one future of a ``goalnet_jax.readouts`` readout). The
encoder and the goal decoder run once per batch; the K trajectory decodes are one batched call
over N * K (features repeated K times), or ``K / decode_chunk`` such calls under ``lax.map`` to
bound memory for large K (e.g. the 2,000 samples of the KDE-NLL). ``goal_logits_fn`` runs the encoder and the goal
decoder alone (``Predictor.goal_heatmap``: the step-45 goal probabilities, for pictures).

Tracks whose observed boxes all lie outside the image are an input error (``tracks_outside_image``).

Boxes come from the bbox module when the checkpoint has one; otherwise every predicted box keeps
the last observed width and height around the predicted centre.

Command line::

  python -m goalnet_jax.predict --checkpoint WORKDIR --input tracks.json --output preds.json
  # The same predictions from a file of python -m goalnet_jax.export (jax alone runs it):
  python -m goalnet_jax.predict --exported goalnet.jaxexport --input tracks.json \\
      --output preds.json
  # Every window of a split, as the predictions file that evaluate --predictions scores:
  python -m goalnet_jax.predict --checkpoint WORKDIR --split test --format npz \\
      --data-root data/JAAD --output preds.npz [--max-windows N | --subset N --subset-seed 0]

Input JSON::

  {"image_size": [1080, 1920],                  # (height, width) of the camera frames
   "tracks": [{"id": "ped_1",                    # any JSON value, copied to the output
               "boxes": [[x1, y1, x2, y2], ...], # 15 observed boxes, original pixels
               "scene": "frames/000123.png"}]}   # frame at the last observed step; required
                                                 # when the model uses the scene (relative
                                                 # paths are relative to the input file)

Other keys are ignored (``goalnet_jax.visualize`` reads an optional ``"future"``: 45 ground-truth
boxes per track).

Output JSON: ``{"image_size", "num_samples", "ttst", "predictions": [{"id", "probabilities" (K,),
"goals" (K, 2), "centers" (K, 45, 2), "boxes" (K, 45, 4)}]}`` in original pixels, the K futures
most probable first (``sampling.goal_probabilities``: under TTST each goal's share of the
thresholded goal map's mass). ``--num-samples 1`` is one deterministic future
(``readouts.DEFAULT``), of probability 1. Files of an exported predictor written before the
ranking give futures in sampling order and no ``probabilities``.

Track i of an input file (or the window of record i of a split) is predicted with the uint32
seed ``sampling.prediction_seeds(--seed, [i])`` and the key ``sampling.seed_keys`` of it, as an
exported predictor does: ``--checkpoint`` and ``--exported`` write the same futures, ``evaluate
--checkpoint`` draws the same for a split's windows, and the other tracks of a batch change
them only by float rounding.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import pathlib
import sys
from typing import Any, Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from goalnet_jax import geometry, heatmaps, metrics, models, readouts, sampling, windows
from goalnet_jax.windows import FUTURE_STEPS, OBSERVED_STEPS

DEFAULT_NUM_SAMPLES = 20


class PredictInputError(Exception):
  """Unusable prediction input; the message is one line naming the file and field."""


def _repeat(x: jax.Array, k: int) -> jax.Array:
  """(N, ...) -> (N * k, ...), each sample repeated k times in a row."""
  return jnp.repeat(x, k, axis=0)


def _encode(model: models.GoalNet, variables: Any, obs_boxes: jax.Array,
            scene: jax.Array | None, *, scale: float, canvas: tuple[int, int]
            ) -> tuple[list[jax.Array], jax.Array]:
  """Encoder features and (N, H, W, 45) goal logits of (N, 15, 4) float32 observed boxes."""
  obs_maps = heatmaps.distance_maps(metrics.box_centers(obs_boxes) * scale, *canvas,
                                    geometry.template_side(scale))
  image = None if scene is None else scene.astype(jnp.float32) / 255.0
  apply = functools.partial(model.apply, variables)
  features = apply(apply(obs_maps, image, method=models.GoalNet.encoder_input),
                   method=models.GoalNet.encode)
  return features, apply(features, method=models.GoalNet.decode_goal)


@functools.partial(jax.jit, static_argnames=('model', 'scale', 'canvas'))
def goal_logits_fn(model: models.GoalNet, variables: Any, obs_boxes: jax.Array,
                   scene: jax.Array | None, *, scale: float, canvas: tuple[int, int]
                   ) -> jax.Array:
  """(N, H, W, 45) goal-decoder logits on the heatmap canvas (arguments as ``predict_fn``).

  ``[..., -1]`` is the step-45 map that ``predict_fn`` samples the goals from.
  """
  return _encode(model, variables, obs_boxes.astype(jnp.float32), scene, scale=scale,
                 canvas=canvas)[1]


def _decode_centers(model: models.GoalNet, variables: Any, features: list[jax.Array],
                    goals: jax.Array, *, scale: float, canvas: tuple[int, int],
                    decode_chunk: int | None) -> jax.Array:
  """(N, K, 45, 2) centres in original pixels decoded towards (N, K, 2) heatmap-pixel goals,
  ``decode_chunk`` goals per trajectory-decoder call (None: all K)."""
  n, k, _ = goals.shape
  height, width = canvas
  side = geometry.template_side(scale)
  chunk = k if decode_chunk is None else decode_chunk
  if k % chunk:
    raise ValueError(f'decode_chunk={chunk} must divide num_samples={k}')
  apply = functools.partial(model.apply, variables)

  def decode(chunk_goals: jax.Array) -> jax.Array:
    """(N, c, 2) goals -> (N, c, 45, 2) centres in heatmap pixels."""
    c = chunk_goals.shape[1]
    goal_maps = heatmaps.distance_maps(chunk_goals.reshape(n * c, 1, 2), height, width, side)
    logits = apply([_repeat(f, c) for f in features], goal_maps,
                   method=models.GoalNet.decode_traj)
    return heatmaps.soft_argmax(logits).reshape(n, c, FUTURE_STEPS, 2)

  if chunk == k:
    centers = decode(goals)
  else:
    chunks = goals.reshape(n, k // chunk, chunk, 2).transpose(1, 0, 2, 3)
    centers = jax.lax.map(decode, chunks).transpose(1, 0, 2, 3, 4)
    centers = centers.reshape(n, k, FUTURE_STEPS, 2)
  return centers / scale


def _future_boxes(bbox_variables: Any | None, obs_boxes: jax.Array, centers: jax.Array
                  ) -> jax.Array:
  """(N, K, 45, 4) boxes around (N, K, 45, 2) centres: sizes from the bbox module, or the last
  observed width and height without one."""
  n, k = centers.shape[:2]
  flat_centers = centers.reshape(n * k, FUTURE_STEPS, 2)
  if bbox_variables is None:
    last = obs_boxes[:, -1]
    wh = jnp.concatenate([jnp.repeat((last[:, 2] - last[:, 0])[:, None], FUTURE_STEPS, 1),
                          jnp.repeat((last[:, 3] - last[:, 1])[:, None], FUTURE_STEPS, 1)], -1)
    wh = _repeat(wh, k)
  else:
    x150 = models.bbox_input(
        _repeat(obs_boxes, k),
        jnp.concatenate([_repeat(metrics.box_centers(obs_boxes), k), flat_centers], axis=1))
    wh = models.BBoxWH().apply(bbox_variables, x150)
  return models.boxes_from_wh(flat_centers, wh).reshape(n, k, FUTURE_STEPS, 4)


@functools.partial(jax.jit, static_argnames=('model', 'num_samples', 'ttst', 'scale', 'canvas',
                                             'decode_chunk', 'readout'))
def predict_fn(model: models.GoalNet, variables: Any, bbox_variables: Any | None,
               obs_boxes: jax.Array, scene: jax.Array | None, keys: jax.Array, *,
               num_samples: int, ttst: bool, rel_threshold: float, scale: float,
               canvas: tuple[int, int], decode_chunk: int | None = None,
               readout: str = readouts.DEFAULT,
               temperature: float = readouts.DEFAULT_TEMPERATURE) -> dict[str, jax.Array]:
  """K predicted futures per observed track, most probable first.

  Args:
    model: the GoalNet module (static).
    variables: its variables.
    bbox_variables: ``BBoxWH`` variables, or None for constant last observed width/height.
    obs_boxes: (N, 15, 4) observed boxes ``[x1, y1, x2, y2]``, original pixels.
    scene: (N, H, W, 3) uint8 RGB padded canvas, or None when ``model.scene == 'none'``.
    keys: (N,) PRNG keys for goal sampling, one per track (a track's predictions do not
      depend on the other tracks of the batch).
    num_samples: K. K = 1 is one deterministic future, the ``readout``'s.
    ttst: test-time sampling trick (else K goals without replacement); with K = 1, how the
      futures of a ``readouts.FROM_FUTURES`` readout are drawn.
    rel_threshold: TTST's threshold, relative to the map's maximum (the dataset's
      ``config.data.ttst_threshold``; traced, so changing it does not recompile).
    scale: resize factor s (original pixels -> heatmap pixels).
    canvas: (H, W) heatmap size, ``geometry.padded_size``.
    decode_chunk: goals per trajectory-decoder call; None = all K at once. Must divide K
      (``readouts.NUM_FUTURES`` for a K = 1 readout over futures).
    readout: with K = 1, one of ``readouts.READOUTS`` (static).
    temperature: the ``tempered`` readout's temperature (traced).

  Returns:
    ``goals`` (N, K, 2), ``centers`` (N, K, 45, 2), ``boxes`` (N, K, 45, 4), all float32
    original pixels, and ``probabilities`` (N, K) (``sampling.goal_probabilities``; 1 for
    K = 1), sorted by probability, most probable first.
  """
  single = num_samples == 1
  if single:
    readouts.check(readout)  # the temperature is traced: Predictor checks it
  obs_boxes = obs_boxes.astype(jnp.float32)
  features, goal_logits = _encode(model, variables, obs_boxes, scene, scale=scale, canvas=canvas)
  step45 = goal_logits[..., -1]
  probabilities = None  # of the decoded futures, when there is more than one
  if single and readout in readouts.FROM_MAP:
    goals = readouts.map_goal(step45, readout, temperature=temperature,
                              rel_threshold=rel_threshold)[:, None]
  else:
    k = readouts.NUM_FUTURES if single else num_samples
    goals = sampling.goals(keys, step45, k, ttst=ttst, rel_threshold=rel_threshold)  # (N, K, 2)
    probabilities = sampling.goal_probabilities(step45, goals, ttst=ttst,
                                                rel_threshold=rel_threshold)
    if single and readout == 'mean_goal':
      goals, probabilities = readouts.weighted_mean(goals, probabilities)[:, None], None
  centers = _decode_centers(model, variables, features, goals, scale=scale, canvas=canvas,
                            decode_chunk=decode_chunk if goals.shape[1] > 1 else None)
  out = {'goals': goals / scale, 'centers': centers,
         'boxes': _future_boxes(bbox_variables, obs_boxes, centers)}
  one = {'probabilities': jnp.ones((obs_boxes.shape[0], 1), jnp.float32)}
  if probabilities is None:
    return out | one
  # Decoded in sampling order, then sorted: the futures are those of the unsorted goals.
  order = sampling.most_probable_first(probabilities)
  out = {name: jnp.take_along_axis(value, order.reshape(*order.shape, *(1,) * (value.ndim - 2)),
                                   axis=1)
         for name, value in (out | {'probabilities': probabilities}).items()}
  if not single:
    return out
  if readout == 'top1':
    return {name: value[:, :1] for name, value in out.items()} | one
  return {name: readouts.weighted_mean(value, out['probabilities'])[:, None]  # 'mean'
          for name, value in out.items()} | one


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
  """A trained GoalNet (and bbox module) ready to predict; numpy in, numpy out.

  Attributes:
    config: the training config.
    model: the ``GoalNet`` module.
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

  def __init__(self, checkpoint: str | pathlib.Path, *, num_samples: int = 20,
               ttst: bool = True, seed: int = 0, decode_chunk: int | None = None,
               ttst_threshold: float | None = None, readout: str = readouts.DEFAULT,
               temperature: float = readouts.DEFAULT_TEMPERATURE):
    from goalnet_jax import checkpoints
    self.config, self.variables, self.bbox_variables = checkpoints.load_for_inference(
        checkpoint)
    self.model = checkpoints.model_from_config(self.config)
    self.scale = float(self.config.data.scale)
    self.image_size = tuple(int(v) for v in self.config.data.image_size)
    self.num_samples = num_samples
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
    (``decode_chunk``: at most this many goals per decoder call, ``decode_chunk_of``).

    Returns ``predict_fn``'s ``goals``, ``centers``, ``boxes`` and ``probabilities`` as numpy
    arrays, the K futures of each track most probable first.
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
    num_samples = num_samples or self.num_samples
    out = predict_fn(self.model, self.variables, self.bbox_variables, jnp.asarray(obs_boxes),
                     None if not self.uses_scene else jnp.asarray(scenes), keys,
                     num_samples=num_samples,
                     ttst=self.ttst if ttst is None else ttst,
                     rel_threshold=self.rel_threshold, scale=self.scale,
                     canvas=self.canvas(image_size),
                     decode_chunk=decode_chunk_of(decoded_futures(num_samples, self.readout),
                                                  decode_chunk or self.decode_chunk),
                     readout=self.readout, temperature=self.temperature)
    return jax.tree_util.tree_map(np.asarray, out)

  def goal_heatmap(self, obs_boxes: np.ndarray, scenes: np.ndarray | None = None, *,
                   image_size: Sequence[int] | None = None) -> np.ndarray:
    """(N, H, W) float32 step-45 goal probabilities on the heatmap canvas: the sigmoid of the
    goal decoder's last map, which the goals are sampled from (arguments as ``__call__``)."""
    self._check_inputs(obs_boxes, scenes, image_size)
    logits = goal_logits_fn(self.model, self.variables, jnp.asarray(obs_boxes),
                            None if not self.uses_scene else jnp.asarray(scenes),
                            scale=self.scale, canvas=self.canvas(image_size))
    return np.asarray(jax.nn.sigmoid(logits[..., -1]))

  def _check_inputs(self, obs_boxes: np.ndarray, scenes: np.ndarray | None,
                    image_size: Sequence[int] | None) -> None:
    """ValueError naming what the model cannot predict from."""
    if self.uses_scene and scenes is None:
      raise ValueError(f'this model uses the scene (scene={self.model.scene!r}): pass scenes')
    size = self.image_size if image_size is None else image_size
    outside = np.flatnonzero(tracks_outside_image(obs_boxes, size))
    if outside.size:
      raise ValueError(f'obs_boxes[{outside[0]}]: {_outside_image_message(size)}')


class ExportedPredictor:
  """A file of ``goalnet_jax.export`` behind the interface of ``Predictor`` that
  ``predict_file`` and ``predict_split`` use (seeded calls only; K and TTST fixed at export).

  Attributes:
    function: the ``exported.ExportedPredictor``.
    scale, image_size, num_samples, ttst, rel_threshold, uses_scene, ranked: as stored in the
      file.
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


# --- Input file ----------------------------------------------------------------------------


def _number(value: Any, field: str) -> float:
  if isinstance(value, bool) or not isinstance(value, (int, float)):
    raise PredictInputError(f'{field}: expected a number, got {json.dumps(value)}')
  if not math.isfinite(value):
    raise PredictInputError(f'{field}: expected a finite number, got {value}')
  return float(value)


def tracks_outside_image(obs_boxes: np.ndarray, image_size: Sequence[int]) -> np.ndarray:
  """(N,) bool: the tracks of (N, 15, 4) observed boxes that all lie wholly outside the image.

  ``image_size`` is (height, width); the image is ``[0, width] x [0, height]``. The distance
  maps of such a track hold no position inside the canvas, so its futures would mean nothing.
  """
  height, width = image_size
  x1, y1, x2, y2 = np.moveaxis(np.asarray(obs_boxes, np.float64), -1, 0)
  return ((x2 < 0) | (x1 > width) | (y2 < 0) | (y1 > height)).all(axis=-1)


def _outside_image_message(image_size: Sequence[int]) -> str:
  height, width = image_size
  return f'all {OBSERVED_STEPS} observed boxes lie outside the {width}x{height} image'


def _box(value: Any, field: str) -> list[float]:
  if not isinstance(value, list) or len(value) != 4:
    raise PredictInputError(f'{field}: expected [x1, y1, x2, y2], got {json.dumps(value)}')
  box = [_number(v, f'{field}[{i}]') for i, v in enumerate(value)]
  if not (box[2] > box[0] and box[3] > box[1]):
    raise PredictInputError(f'{field}: inverted or empty box {box} (need x2 > x1 and y2 > y1)')
  return box


def parse_tracks(data: Any, *, need_scene: bool, base_dir: pathlib.Path
                 ) -> tuple[tuple[int, int], list[Any], np.ndarray, list[pathlib.Path | None]]:
  """Validates the input JSON (see the module docstring).

  Returns:
    ``(image_size, ids, boxes (N, 15, 4) float32, scene paths or None)``.

  Raises:
    PredictInputError: naming the first bad field, e.g. ``tracks[3].boxes[7]``.
  """
  if not isinstance(data, dict):
    raise PredictInputError('input: expected a JSON object with "image_size" and "tracks"')
  for key in ('image_size', 'tracks'):
    if key not in data:
      raise PredictInputError(f'{key}: missing field')
  size = data['image_size']
  if (not isinstance(size, list) or len(size) != 2
      or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
    raise PredictInputError(f'image_size: expected [height, width] positive integers, '
                            f'got {json.dumps(size)}')
  tracks = data['tracks']
  if not isinstance(tracks, list) or not tracks:
    raise PredictInputError('tracks: expected a non-empty list')
  ids, boxes, scenes = [], [], []
  for n, track in enumerate(tracks):
    field = f'tracks[{n}]'
    if not isinstance(track, dict):
      raise PredictInputError(f'{field}: expected an object with "boxes"')
    if 'boxes' not in track:
      raise PredictInputError(f'{field}.boxes: missing field')
    track_boxes = track['boxes']
    if not isinstance(track_boxes, list) or len(track_boxes) != OBSERVED_STEPS:
      got = len(track_boxes) if isinstance(track_boxes, list) else json.dumps(track_boxes)
      raise PredictInputError(f'{field}.boxes: expected {OBSERVED_STEPS} boxes, got {got}')
    boxes.append([_box(b, f'{field}.boxes[{t}]') for t, b in enumerate(track_boxes)])
    if tracks_outside_image(np.asarray(boxes[-1])[None], size)[0]:
      raise PredictInputError(f'{field}.boxes: {_outside_image_message(size)}')
    ids.append(track.get('id', n))
    scene = track.get('scene')
    if scene is None:
      if need_scene:
        raise PredictInputError(f'{field}.scene: missing field (this model uses the scene)')
      scenes.append(None)
    elif not isinstance(scene, str):
      raise PredictInputError(f'{field}.scene: expected an image path, got {json.dumps(scene)}')
    else:
      path = base_dir / scene
      if need_scene and not path.is_file():
        raise PredictInputError(f'{field}.scene: no such file {path}')
      scenes.append(path)
  return tuple(size), ids, np.asarray(boxes, np.float32), scenes


def load_input(path: str | pathlib.Path, *, need_scene: bool):
  """``parse_tracks`` of a JSON file; errors name the file."""
  path = pathlib.Path(path)
  try:
    data = json.loads(path.read_text())
  except FileNotFoundError:
    raise PredictInputError(f'{path}: no such file') from None
  except json.JSONDecodeError as e:
    raise PredictInputError(f'{path}: not valid JSON ({e})') from None
  try:
    return parse_tracks(data, need_scene=need_scene, base_dir=path.parent)
  except PredictInputError as e:
    raise PredictInputError(f'{path}: {e}') from None


def predict_file(predictor: Predictor | ExportedPredictor, input_path: str | pathlib.Path,
                 output_path: str | pathlib.Path, *, batch_size: int = 8, seed: int = 0
                 ) -> dict[str, Any]:
  """Predicts every track of an input file and writes the output JSON; returns it.

  Track i is predicted with seed ``sampling.prediction_seeds(seed, [i])``, so a checkpoint and
  its export give the same futures.
  """
  image_size, ids, boxes, scene_paths = load_input(input_path, need_scene=predictor.uses_scene)
  try:
    canvas = predictor.canvas(image_size)
  except PredictInputError as e:
    raise PredictInputError(f'{input_path}: {e}') from None
  seeds = sampling.prediction_seeds(seed, np.arange(len(ids)))
  predictions = []
  for start in tqdm.trange(0, len(ids), batch_size, desc='predict', unit='batch'):
    stop = min(start + batch_size, len(ids))
    # Pad the last batch by repeating its last track: one compiled shape for every batch.
    take = np.minimum(np.arange(start, start + batch_size), stop - 1)
    scenes = None
    if predictor.uses_scene:
      scenes = np.stack([
          scene_canvas(read_scene(scene_paths[i], image_size, f'{input_path}: tracks[{i}].scene'),
                       predictor.scale, canvas) for i in take])
    out = predictor(boxes[take], scenes, image_size=image_size, seeds=seeds[take])
    for j, i in enumerate(range(start, stop)):
      prediction = {'id': ids[i]}
      # An exported file from before the ranking has no probabilities (and unsorted futures).
      for name in ('probabilities', 'goals', 'centers', 'boxes'):
        if name in out:
          prediction[name] = out[name][j].tolist()
      predictions.append(prediction)
  result = {'image_size': list(image_size), 'num_samples': predictor.num_samples,
            'ttst': predictor.ttst, 'predictions': predictions}
  output_path = pathlib.Path(output_path)
  output_path.parent.mkdir(parents=True, exist_ok=True)
  output_path.write_text(json.dumps(result))
  return result


def predict_split(predictor: Predictor | ExportedPredictor, output_path: str | pathlib.Path, *,
                  dataset: str, split: str, data_root: str | None = None,
                  data_dir: str | None = None, batch_size: int = 8, seed: int = 0,
                  max_windows: int | None = None, subset: int | None = None,
                  subset_seed: int = 0) -> int:
  """Predicts the windows of a split and writes the predictions file of ``evaluate
  --predictions`` (boxes, video, ped, frame); returns the number of windows.

  Windows come from the annotations under ``data_root`` or the records under ``data_dir``
  (``windows.split_windows``; scenes only from records), in SPEC §2 order: all of them, the
  first ``max_windows`` or the ``subset`` drawn with ``subset_seed``
  (``windows.selected_records``: the windows ``evaluate --subset`` scores). The window of
  record r is predicted with seed ``sampling.window_seeds(seed, [r])``, the seed of its best-of-K
  draws in ``evaluate``, so its futures do not depend on which others are selected and
  ``evaluate --predictions`` of the file scores what ``evaluate --checkpoint`` does.

  Raises:
    PredictInputError: a scene model without records.
    windows.SplitError: no such split, or a selection it cannot hold.
  """
  split_windows = windows.split_windows(dataset, split, data_root=data_root, data_dir=data_dir)
  records = windows.selected_records(len(split_windows), subset=subset, subset_seed=subset_seed,
                                     max_windows=max_windows)
  if predictor.uses_scene:
    from goalnet_jax import input_pipeline
    if data_root is not None or data_dir is None:
      raise PredictInputError('--data-dir: this model uses the scene, which only the TFDS '
                              'records built with clips hold')
    batches = windows.limit_windows(input_pipeline.create_dataset(
        data_dir, dataset, split, batch_size=batch_size, scale=predictor.scale, train=False,
        with_scene=True, records=records if subset is not None else None), max_windows)
  else:
    batches = windows.window_batches(split_windows.boxes[records].astype(np.float32),
                                     batch_size, records)
  boxes = np.zeros((len(records), predictor.num_samples, FUTURE_STEPS, 4), np.float32)
  for batch in tqdm.tqdm(batches, total=math.ceil(len(records) / batch_size), desc='predict',
                         unit='batch'):
    index = np.asarray(batch['index'])
    valid = np.asarray(batch['mask'], bool) & (index >= 0)
    # Padding rows borrow record 0's seed; their futures are dropped.
    out = predictor(np.asarray(batch['boxes'][:, :OBSERVED_STEPS]), batch.get('scene'),
                    seeds=sampling.window_seeds(seed, np.where(valid, index, -1)))
    boxes[np.searchsorted(records, index[valid])] = out['boxes'][valid]
  windows.write_predictions(output_path, boxes, split_windows.video_ids[records],
                            split_windows.ped_ids[records], split_windows.scene_frames[records])
  return len(records)


def load_predictor(args: argparse.Namespace) -> Predictor | ExportedPredictor:
  """The ``--checkpoint`` model, or the ``--exported`` file (K, TTST and decode chunks fixed
  at export: a flag asking for others is an error)."""
  if args.exported is not None:
    predictor = ExportedPredictor(args.exported)
    if args.num_samples is not None and args.num_samples != predictor.num_samples:
      raise PredictInputError(f'--num-samples {args.num_samples}: {args.exported} draws '
                              f'{predictor.num_samples} futures (set at export)')
    if args.no_ttst and predictor.ttst:
      raise PredictInputError(f'--no-ttst: {args.exported} was exported with TTST')
    if args.decode_chunk is not None:
      raise PredictInputError(f'--decode-chunk: fixed at export for {args.exported}')
    if args.ttst_threshold is not None and args.ttst_threshold != predictor.rel_threshold:
      raise PredictInputError(f'--ttst-threshold {args.ttst_threshold:g}: {args.exported} '
                              f'samples at {predictor.rel_threshold:g} (set at export)')
    return predictor
  num_samples = DEFAULT_NUM_SAMPLES if args.num_samples is None else args.num_samples
  if num_samples < 1:
    raise PredictInputError('--num-samples must be >= 1')
  check_ttst_threshold(args.ttst_threshold, PredictInputError)
  check_decode_chunk(args.decode_chunk, PredictInputError)
  return Predictor(args.checkpoint, num_samples=num_samples, ttst=not args.no_ttst,
                   seed=args.seed, decode_chunk=args.decode_chunk,
                   ttst_threshold=args.ttst_threshold)


TTST_THRESHOLD_HELP = ("TTST: never sample goal pixels below this times the map's maximum "
                       "(default: the model's dataset setting, config.data.ttst_threshold; "
                       'JAAD and PIE 1e-4)')


def check_ttst_threshold(value: float | None, error: type[Exception]) -> None:
  """``error`` unless ``value`` (a ``--ttst-threshold``) is None or in [0, 1)."""
  if value is not None and not 0 <= value < 1:
    raise error(f'--ttst-threshold must be in [0, 1), got {value:g}')


DECODE_CHUNK_HELP = ('at most this many goals per trajectory-decoder call, to bound memory: '
                     'gcd(K, CHUNK) goals per call when K > CHUNK (default: all K at once). At '
                     "the paper's 480x288, K=20 at batch 8 needs ~17 GiB at once, ~3.4 GiB in "
                     'chunks of 4')


def check_decode_chunk(value: int | None, error: type[Exception]) -> None:
  """``error`` unless ``value`` (a ``--decode-chunk``) is None or positive."""
  if value is not None and value < 1:
    raise error(f'--decode-chunk must be >= 1, got {value}')


def decoded_futures(num_samples: int, readout: str) -> int:
  """How many futures ``predict_fn`` decodes for K = ``num_samples``: K, or
  ``readouts.NUM_FUTURES`` for a single future read out of several."""
  if num_samples == 1 and readout in readouts.FROM_FUTURES:
    return readouts.NUM_FUTURES
  return num_samples


def decode_chunk_of(num_samples: int, decode_chunk: int | None) -> int | None:
  """The ``predict_fn`` chunk (a divisor of K, or None: all K in one call) of a
  ``--decode-chunk``: at most ``decode_chunk`` goals per call, gcd(K, decode_chunk) when
  K > decode_chunk, so any positive value works with any K."""
  if decode_chunk is None or decode_chunk >= num_samples:
    return None
  return math.gcd(num_samples, decode_chunk)


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
  """The model a command predicts with: ``--checkpoint`` or ``--exported``, one of them."""
  model = parser.add_mutually_exclusive_group(required=True)
  model.add_argument('--checkpoint', help='training workdir or checkpoint folder')
  model.add_argument('--exported', help='file of python -m goalnet_jax.export')


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  add_model_arguments(parser)
  source = parser.add_mutually_exclusive_group(required=True)
  source.add_argument('--input', help='tracks JSON (see module docstring)')
  source.add_argument('--split', choices=['train', 'val', 'test'],
                      help='predict every window of this split (see --dataset)')
  parser.add_argument('--output', required=True, help='predictions file to write')
  parser.add_argument('--format', choices=['json', 'npz'],
                      help='output format: json for --input, npz for --split (the default)')
  parser.add_argument('--dataset', help='with --split: jaad, pie or synthetic (default: the '
                      "model's training set)")
  parser.add_argument('--data-root', help='with --split: parse these annotations '
                      '(trajectory-only models)')
  parser.add_argument('--data-dir', help="with --split: the TFDS records (default: the "
                      "checkpoint config's data_dir)")
  parser.add_argument('--max-windows', type=int, help='with --split: the first N windows only')
  parser.add_argument('--subset', type=int, help='with --split: N windows drawn at random from '
                      'the split (see --subset-seed), the ones evaluate --subset scores')
  parser.add_argument('--subset-seed', type=int, default=0, help='seed of --subset')
  parser.add_argument('--num-samples', type=int,
                      help=f'K futures per track (default {DEFAULT_NUM_SAMPLES}; 1: the one '
                      f'future of the {readouts.DEFAULT} readout; an exported file has its own)')
  parser.add_argument('--no-ttst', action='store_true', help='sample goals without TTST')
  parser.add_argument('--ttst-threshold', type=float, help=TTST_THRESHOLD_HELP)
  parser.add_argument('--batch-size', type=int, default=8)
  parser.add_argument('--seed', type=int, default=0,
                      help='goal-sampling seeds: track (or record) i is sampled with the key '
                      'of seed sampling.prediction_seeds(SEED, [i]), as an exported file is '
                      'called and evaluate --checkpoint draws (default 0)')
  parser.add_argument('--decode-chunk', type=int, help=DECODE_CHUNK_HELP)
  args = parser.parse_args(argv)
  from data_prep import common as data_common
  from goalnet_jax import checkpoints
  try:
    output_format = args.format or ('json' if args.input else 'npz')
    if output_format != ('json' if args.input else 'npz'):
      raise PredictInputError(f'--format {output_format}: --input writes json, --split npz')
    if args.batch_size < 1:
      raise PredictInputError('--batch-size must be >= 1')
    if args.input and any(v is not None for v in (args.dataset, args.data_root, args.data_dir,
                                                  args.max_windows, args.subset)):
      raise PredictInputError('--dataset, --data-root, --data-dir, --max-windows and --subset '
                              'go with --split')
    if args.max_windows is not None and args.max_windows < 1:
      raise PredictInputError('--max-windows must be >= 1')
    predictor = load_predictor(args)
    if args.input:
      result = predict_file(predictor, args.input, args.output, batch_size=args.batch_size,
                            seed=args.seed)
      count = len(result['predictions'])
    else:
      if isinstance(predictor, Predictor):
        dataset = args.dataset or predictor.config.data.name
        data_dir = args.data_dir or predictor.config.data.get('data_dir')
      else:
        dataset = args.dataset or predictor.function.metadata['dataset']
        data_dir = args.data_dir
      count = predict_split(predictor, args.output, dataset=dataset, split=args.split,
                            data_root=args.data_root, data_dir=data_dir,
                            batch_size=args.batch_size, seed=args.seed,
                            max_windows=args.max_windows, subset=args.subset,
                            subset_seed=args.subset_seed)
  except (PredictInputError, checkpoints.CheckpointError, windows.SplitError,
          data_common.DatasetError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  print(f'wrote {count} predictions to {args.output}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
