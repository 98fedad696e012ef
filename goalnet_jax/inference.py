"""The jitted prediction core of both model kinds: observed boxes (and the scene) in, ranked
futures out, in original pixels (SPEC §6; GoalNet-Det: SPEC §4b).

``predict_fn`` is the pure function every caller runs (``predictor.Predictor``, ``export``,
``validation.score``, the benchmarks); the model kind plugs in here once:

* ``models.GoalNet``: K goals, K centre trajectories and K box trajectories with the K
  probabilities, most probable first (or, for K = 1, the one future of a ``goalnet_jax.readouts``
  readout). The encoder and the goal decoder run once per batch; the K trajectory decodes are one
  batched call over N * K goal maps (the N tracks' features read once, not repeated K times:
  ``GoalNet.decode_traj``), or ``K / decode_chunk`` such calls under ``lax.map`` to bound
  memory for large K (e.g. the 2,000 samples of the KDE-NLL).
* ``models.GoalNetDet``: one U-Net pass; the soft-argmax of each of its 45 maps is the one
  future (K = 1, probability 1), its step-45 centre the goal. It draws nothing: the keys, TTST
  and the readout do not apply.

``goal_logits_fn`` runs the encoder and the decoder whose last map is the step-45 goal map (for
pictures): GoalNet's goal decoder, or GoalNet-Det's decoder.

Boxes come from the bbox module when there is one; otherwise every predicted box keeps the last
observed width and height around the predicted centre.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from goalnet_jax import geometry, heatmaps, metrics, models, readouts, sampling
from goalnet_jax.windows import FUTURE_STEPS, OBSERVED_STEPS

DEFAULT_NUM_SAMPLES = 20  # GoalNet's K: best of 20, as the benchmarks score
DET_NAME = 'GoalNet-Det'


class ModelKindError(ValueError):
  """A setting the model's kind cannot give (e.g. K futures of GoalNet-Det); one line."""


def is_det(model: Any) -> bool:
  """Whether ``model`` is GoalNet-Det, whose one future is its decoder's soft-argmax."""
  return isinstance(model, models.GoalNetDet)


def model_name(model: Any) -> str:
  return DET_NAME if is_det(model) else 'GoalNet'


def num_samples_of(model: Any, num_samples: int | None, where: str = 'the model') -> int:
  """K for ``model``: ``num_samples``, or the kind's default (GoalNet 20, GoalNet-Det 1).

  Raises:
    ModelKindError: K other than 1 for GoalNet-Det, or K < 1.
  """
  if num_samples is None:
    return 1 if is_det(model) else DEFAULT_NUM_SAMPLES
  if num_samples < 1:
    raise ModelKindError(f'--num-samples must be >= 1, got {num_samples}')
  if is_det(model) and num_samples != 1:
    raise ModelKindError(
        f'--num-samples {num_samples}: {where} is {DET_NAME}, which predicts one future; '
        'leave --num-samples out or pass 1 (best of K needs a GoalNet checkpoint, e.g. '
        'checkpoints/jaad_trajectory_only)')
  return num_samples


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


def tracks_outside_image(obs_boxes: np.ndarray, image_size: Sequence[int]) -> np.ndarray:
  """(N,) bool: the tracks of (N, 15, 4) observed boxes that all lie wholly outside the image.

  ``image_size`` is (height, width); the image is ``[0, width] x [0, height]``. The distance
  maps of such a track hold no position inside the canvas, so its futures would mean nothing.
  """
  height, width = image_size
  x1, y1, x2, y2 = np.moveaxis(np.asarray(obs_boxes, np.float64), -1, 0)
  return ((x2 < 0) | (x1 > width) | (y2 < 0) | (y1 > height)).all(axis=-1)


def outside_image_message(image_size: Sequence[int]) -> str:
  height, width = image_size
  return f'all {OBSERVED_STEPS} observed boxes lie outside the {width}x{height} image'


def _repeat(x: jax.Array, k: int) -> jax.Array:
  """(N, ...) -> (N * k, ...), each sample repeated k times in a row."""
  return jnp.repeat(x, k, axis=0)


def _encode(model: models.GoalNetBase, variables: Any, obs_boxes: jax.Array,
            scene: jax.Array | None, *, scale: float, canvas: tuple[int, int]
            ) -> tuple[list[jax.Array], jax.Array]:
  """Encoder features and the (N, H, W, 45) logits of the decoder that reads them alone (the
  goal decoder, or GoalNet-Det's) of (N, 15, 4) float32 observed boxes."""
  obs_maps = heatmaps.distance_maps(metrics.box_centers(obs_boxes) * scale, *canvas,
                                    geometry.template_side(scale))
  image = None if scene is None else scene.astype(jnp.float32) / 255.0
  apply = functools.partial(model.apply, variables)
  features = apply(apply(obs_maps, image, method=type(model).encoder_input),
                   method=type(model).encode)
  decode = models.GoalNetDet.decode if is_det(model) else models.GoalNet.decode_goal
  return features, apply(features, method=decode)


@functools.partial(jax.jit, static_argnames=('model', 'scale', 'canvas'))
def goal_logits_fn(model: models.GoalNetBase, variables: Any, obs_boxes: jax.Array,
                   scene: jax.Array | None, *, scale: float, canvas: tuple[int, int]
                   ) -> jax.Array:
  """(N, H, W, 45) decoder logits on the heatmap canvas (arguments as ``predict_fn``).

  ``[..., -1]`` is the step-45 map: the one GoalNet samples its goals from, or GoalNet-Det's
  last step, whose soft-argmax is its goal.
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
    logits = apply(features, goal_maps, method=models.GoalNet.decode_traj)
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


def _ranked(out: dict[str, jax.Array], probabilities: jax.Array) -> dict[str, jax.Array]:
  """``out`` and ``probabilities`` with the K futures sorted most probable first."""
  order = sampling.most_probable_first(probabilities)
  return {name: jnp.take_along_axis(value, order.reshape(*order.shape, *(1,) * (value.ndim - 2)),
                                    axis=1)
          for name, value in (out | {'probabilities': probabilities}).items()}


def _goalnet_futures(model: models.GoalNet, variables: Any, obs_boxes: jax.Array,
                     scene: jax.Array | None, keys: jax.Array, *, num_samples: int, ttst: bool,
                     rel_threshold: float, scale: float, canvas: tuple[int, int],
                     decode_chunk: int | None, readout: str, temperature: float
                     ) -> tuple[dict[str, jax.Array], jax.Array | None]:
  """GoalNet's ``goals`` and ``centers`` (original pixels), and the probabilities of the K
  decoded futures (None when one goal was read out of the map)."""
  single = num_samples == 1
  if single:
    readouts.check(readout)  # the temperature is traced: Predictor checks it
  features, goal_logits = _encode(model, variables, obs_boxes, scene, scale=scale, canvas=canvas)
  step45 = goal_logits[..., -1]
  probabilities = None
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
  return {'goals': goals / scale, 'centers': centers}, probabilities


def _det_future(model: models.GoalNetDet, variables: Any, obs_boxes: jax.Array,
                scene: jax.Array | None, *, scale: float, canvas: tuple[int, int]
                ) -> dict[str, jax.Array]:
  """GoalNet-Det's one future: the soft-argmax of each of its 45 maps (original pixels), the
  step-45 centre as its goal."""
  _, logits = _encode(model, variables, obs_boxes, scene, scale=scale, canvas=canvas)
  centers = heatmaps.soft_argmax(logits)[:, None] / scale  # (N, 1, 45, 2)
  return {'goals': centers[:, :, -1], 'centers': centers}


@functools.partial(jax.jit, static_argnames=('model', 'num_samples', 'ttst', 'scale', 'canvas',
                                             'decode_chunk', 'readout'))
def predict_fn(model: models.GoalNetBase, variables: Any, bbox_variables: Any | None,
               obs_boxes: jax.Array, scene: jax.Array | None, keys: jax.Array, *,
               num_samples: int, ttst: bool, rel_threshold: float, scale: float,
               canvas: tuple[int, int], decode_chunk: int | None = None,
               readout: str = readouts.DEFAULT,
               temperature: float = readouts.DEFAULT_TEMPERATURE) -> dict[str, jax.Array]:
  """K predicted futures per observed track, most probable first.

  Args:
    model: the ``GoalNet`` or ``GoalNetDet`` module (static).
    variables: its variables.
    bbox_variables: ``BBoxWH`` variables, or None for constant last observed width/height.
    obs_boxes: (N, 15, 4) observed boxes ``[x1, y1, x2, y2]``, original pixels.
    scene: (N, H, W, 3) uint8 RGB padded canvas, or None when ``model.scene == 'none'``.
    keys: (N,) PRNG keys for goal sampling, one per track (a track's predictions do not
      depend on the other tracks of the batch); GoalNet-Det draws nothing.
    num_samples: K. K = 1 is one deterministic future: GoalNet's ``readout``, or GoalNet-Det's
      (which takes K = 1 only).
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
  obs_boxes = obs_boxes.astype(jnp.float32)
  one = {'probabilities': jnp.ones((obs_boxes.shape[0], 1), jnp.float32)}
  if is_det(model):
    num_samples_of(model, num_samples)
    out = _det_future(model, variables, obs_boxes, scene, scale=scale, canvas=canvas)
    return out | {'boxes': _future_boxes(bbox_variables, obs_boxes, out['centers'])} | one
  out, probabilities = _goalnet_futures(
      model, variables, obs_boxes, scene, keys, num_samples=num_samples, ttst=ttst,
      rel_threshold=rel_threshold, scale=scale, canvas=canvas, decode_chunk=decode_chunk,
      readout=readout, temperature=temperature)
  out['boxes'] = _future_boxes(bbox_variables, obs_boxes, out['centers'])
  if probabilities is None:
    return out | one
  # Decoded in sampling order, then sorted: the futures are those of the unsorted goals.
  out = _ranked(out, probabilities)
  if num_samples > 1:
    return out
  if readout == 'top1':
    return {name: value[:, :1] for name, value in out.items()} | one
  return {name: readouts.weighted_mean(value, out['probabilities'])[:, None]  # 'mean'
          for name, value in out.items()} | one
