"""Streaming prediction: tracked boxes in frame by frame, every track's futures out.

``StreamingPredictor`` takes the boxes of one frame at a time, as a tracker gives them::

  from goalnet_jax import stream

  predictor = stream.StreamingPredictor('checkpoints/jaad_trajectory_only', fps=25,
                                        image_size=(720, 1280))
  for frame, boxes in enumerate(my_tracker(video)):      # {track_id: (x1, y1, x2, y2)}
    for track_id, future in predictor.update(frame, boxes).items():
      future.boxes   # (K, M, 4) source pixels at the source frames future.frames (M,), the
      future.goals   # (K, 2)    next 1.5 s, the K futures most probable first
      future.probabilities  # (K,)

* A track is predicted at every frame it is seen once it covers the model's 15 observed steps
  (0.5 s: 15 frames at 30 fps). Its boxes are resampled at the model's 30 fps and fitted into
  its 1920x1080 frame, and the futures are converted back (``goalnet_jax.tracks``).
* A track missing for at most ``max_gap_s`` seconds (missed detections) is interpolated over
  the gap; one missing for longer starts again from its next box (so an id a tracker re-uses
  later is a new track). Tracks whose 15 observed boxes all lie outside the image get none.
* All tracks of a frame go through one jitted call whose batch is padded to the next of
  ``batch_sizes`` (then to multiples of the largest): a changing number of tracks reuses a few
  compiled shapes.
* Track ``i`` predicted at frame ``f`` gets the uint32 seed
  ``sampling.prediction_seeds(seed, [i], [f])`` (``numpy.random.SeedSequence([seed, i, f])``),
  so its futures do not depend on the other tracks or on when the stream started; ``Predictor`` gives the same futures for the same 15 boxes and
  seed.
* ``deterministic=True``: one future per track (``readouts.DEFAULT``'s, the soft-argmax goal
  decoded through GoalNet's trajectory decoder). A GoalNet-Det checkpoint
  (``checkpoints/jaad_det``) always gives one future, from one U-Net pass per track: the
  low-latency mode. ``predict_every=n``: predict only at frames divisible by n (boxes are
  still taken at every frame).

Command line (one JSON line per frame: ``{"frame", "predictions": [{"id", "frames",
"probabilities", "goals", "boxes"}]}``, the futures most probable first, source pixels rounded to
0.01, probabilities to 1e-4, written and flushed frame by frame)::

  python -m goalnet_jax.stream --checkpoint checkpoints/jaad_trajectory_only \\
      --tracks tracks.txt --predictions preds.jsonl [--fps 30] [--image-size 1920x1080] \\
      [--top N] [--decimals D]
  # With the video the tracks come from: also the annotated video (observed tracks in cyan,
  # predicted centre tracks in green with opacity by probability, the most probable boldest
  # with its final box and probability, goals as white dots)
  python -m goalnet_jax.stream --checkpoint checkpoints/jaad_trajectory_only \\
      --tracks tracks.txt --video in.mp4 --out out.mp4

``--tracks`` is a MOT-Challenge text file (``frame,id,x,y,w,h,...``, frames from 1, in frame
order; see ``goalnet_jax.tracks``). With ``--video``, MOT frame n is the video's n-th frame, and
the frame rate and size come from the video. A bad line, a video that cannot be read or that
ends before the tracks do is one error line (exit code 2) naming the file, line or frame;
everything written before it stays in the outputs.

For long videos: ``--top N`` writes only the N most probable futures of each track (their
probabilities as they are, so they sum to less than 1; it needs a model that ranks its futures,
and N at most K), ``--decimals D`` rounds the pixels to D decimals (2: 0.01 px, the default; 1:
0.1 px; 0: whole pixels, written as integers). The 150 frames of ``goalnet_jax.stream_demo``
(K = 20, 744 track predictions): 23.1 MB in full, 20.6 MB with ``--decimals 1``, 3.3 MB with
``--top 3 --decimals 1``, 1.2 MB with ``--top 1 --decimals 1``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import pathlib
import sys
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from goalnet_jax import tracks

DEFAULT_BATCH_SIZES = (1, 4, 8, 16, 32)
DEFAULT_MAX_GAP_S = 0.2
DEFAULT_NUM_SAMPLES = 20
# Decimals of the source-pixel coordinates in the JSON lines: 0.01 px, 0.1 px or whole pixels.
DEFAULT_DECIMALS = 2
RECORD_DECIMALS = (0, 1, 2)


class StreamError(ValueError):
  """Unusable stream input; the message is one line naming the file, line, frame or track."""


def is_frame_rate(fps: float) -> bool:
  """Whether ``fps`` can be a source's frame rate: positive and finite."""
  return math.isfinite(fps) and fps > 0


def padded_batch_size(count: int, batch_sizes: Sequence[int]) -> int:
  """The smallest of ``batch_sizes`` holding ``count`` rows, else the next multiple of the
  largest."""
  for size in batch_sizes:
    if count <= size:
      return size
  largest = batch_sizes[-1]
  return -(-count // largest) * largest


@dataclasses.dataclass(frozen=True)
class Future:
  """The predicted futures of one track, in source pixels.

  Attributes:
    frames: (M,) the source frames of the next 1.5 s (M = 45 at 30 fps).
    boxes: (K, M, 4) ``[x1, y1, x2, y2]`` at those frames.
    centers: (K, M, 2) box centres.
    goals: (K, 2) the goals the futures were decoded towards (1.5 s ahead).
    probabilities: (K,) the futures' probabilities, most probable first; None from a file
      exported before the ranking (futures in sampling order).
  """
  frames: np.ndarray
  boxes: np.ndarray
  centers: np.ndarray
  goals: np.ndarray
  probabilities: np.ndarray | None = None


@dataclasses.dataclass
class _Track:
  frames: list[int]
  boxes: list[tuple[float, float, float, float]]


def _load(model: Any, num_samples: int | None, deterministic: bool):
  """(predictor, per-call options) of a checkpoint folder, an exported file or a loaded
  ``Predictor`` / ``ExportedPredictor``."""
  from goalnet_jax import inference, predictor
  if isinstance(model, (str, pathlib.Path)):
    path = pathlib.Path(model)
    if not path.exists():
      raise StreamError(f'{path}: no such checkpoint folder or exported file')
    model = predictor.ExportedPredictor(path) if path.is_file() else predictor.Predictor(path)
  if isinstance(model, predictor.ExportedPredictor):
    if deterministic and model.num_samples != 1:
      raise StreamError(f'deterministic: the exported predictor draws {model.num_samples} '
                        'futures (export one with --num-samples 1)')
    if num_samples is not None and num_samples != model.num_samples:
      raise StreamError(f'num_samples {num_samples}: the exported predictor draws '
                        f'{model.num_samples} futures (set at export)')
    return model, {}
  if model.uses_scene:
    raise StreamError(f'this model uses the scene (scene={model.model.scene!r}); the stream '
                      'takes trajectory-only models')
  if model.is_det:
    # One U-Net pass per track: deterministic whether asked or not.
    try:
      inference.num_samples_of(model.model, num_samples, where=model.checkpoint)
    except inference.ModelKindError as e:
      raise StreamError(str(e)) from None
    return model, {'num_samples': 1}
  if deterministic:
    if num_samples not in (None, 1):
      raise StreamError(f'num_samples {num_samples}: deterministic mode draws one future')
    return model, {'num_samples': 1, 'ttst': True}
  num_samples = DEFAULT_NUM_SAMPLES if num_samples is None else num_samples
  if num_samples < 2:
    raise StreamError(f'num_samples {num_samples}: must be >= 2 (or deterministic=True)')
  return model, {'num_samples': num_samples, 'ttst': True}


def _checked_box(frame: int, track_id: Any, box: Sequence[float]) -> tuple[float, ...]:
  """``box`` as a tuple of 4 floats; StreamError for a bad track id or box."""
  if isinstance(track_id, (bool, np.bool_)) or not isinstance(track_id, (int, np.integer)) \
      or track_id < 0:
    raise StreamError(f'frame {frame}: track id {track_id!r} is not a non-negative integer')
  values = np.asarray(box, np.float64)
  if values.shape != (4,) or not np.isfinite(values).all() or not (
      values[2] > values[0] and values[3] > values[1]):
    raise StreamError(f'frame {frame}: track {track_id}: box {values.tolist()} is not a finite '
                      '(x1, y1, x2, y2) with x2 > x1 and y2 > y1')
  return tuple(float(v) for v in values)


class StreamingPredictor:
  """Futures of every tracked pedestrian, fed one frame at a time (see the module docstring).

  Attributes:
    predictor: the ``predictor.Predictor`` or ``predictor.ExportedPredictor`` it calls.
    num_samples: K futures per track.
    fps, image_size: the source's frame rate and (height, width).
  """

  def __init__(self, model: Any, *, fps: float = tracks.MODEL_FPS,
               image_size: Sequence[int] | None = None, num_samples: int | None = None,
               deterministic: bool = False, seed: int = 0, predict_every: int = 1,
               max_gap_s: float = DEFAULT_MAX_GAP_S,
               batch_sizes: Sequence[int] = DEFAULT_BATCH_SIZES):
    if not is_frame_rate(fps):
      raise StreamError(f'fps {fps}: must be a positive, finite frame rate')
    if predict_every < 1:
      raise StreamError(f'predict_every {predict_every}: must be >= 1')
    if max_gap_s < 0:
      raise StreamError(f'max_gap_s {max_gap_s}: must be >= 0')
    if seed < 0:
      raise StreamError(f'seed {seed}: must be >= 0')
    if not batch_sizes or list(batch_sizes) != sorted(set(batch_sizes)) or batch_sizes[0] < 1:
      raise StreamError(f'batch_sizes {tuple(batch_sizes)}: must be increasing positive sizes')
    self.predictor, self._call_options = _load(model, num_samples, deterministic)
    self.num_samples = self._call_options.get('num_samples', self.predictor.num_samples)
    self.model_size = tuple(self.predictor.image_size)
    self.image_size = self.model_size if image_size is None else tuple(image_size)
    if len(self.image_size) != 2 or min(self.image_size) < 1:
      raise StreamError(f'image_size {self.image_size}: expected (height, width) > 0')
    self.fps = float(fps)
    self.seed = seed
    self.predict_every = predict_every
    self.max_missing_frames = int(round(max_gap_s * fps))
    self.batch_sizes = tuple(batch_sizes)
    self._tracks: dict[int, _Track] = {}
    self._last_frame: int | None = None

  def observed(self, track_id: int) -> np.ndarray:
    """(T, 4) the boxes of a live track the next prediction will see (source pixels)."""
    return np.asarray(self._tracks[track_id].boxes, np.float64)

  def update(self, frame_index: int, boxes: Mapping[int, Sequence[float]]
             ) -> dict[int, Future]:
    """Adds the boxes ``{track_id: (x1, y1, x2, y2)}`` (source pixels) of frame
    ``frame_index`` and returns the futures of the tracks of this frame that can be predicted.

    Raises:
      StreamError: a frame not after the previous one, a track id that is not a non-negative
        integer, a non-finite or empty box; the stream is then as it was before the call.
    """
    frame_index = int(frame_index)
    if self._last_frame is not None and frame_index <= self._last_frame:
      raise StreamError(f'frame {frame_index}: after frame {self._last_frame} (frames must '
                        'increase)')
    checked = {track_id: _checked_box(frame_index, track_id, box)
               for track_id, box in boxes.items()}
    self._last_frame = frame_index
    for track_id, box in checked.items():
      self._add(frame_index, track_id, box)
    self._tracks = {i: t for i, t in self._tracks.items()
                    if frame_index - t.frames[-1] <= self.max_missing_frames}
    if frame_index % self.predict_every:
      return {}
    ready = [i for i in boxes
             if tracks.has_window(self._tracks[i].frames[0], frame_index, self.fps)]
    if not ready:
      return {}
    return self._predict(frame_index, ready)

  def _add(self, frame: int, track_id: int, box: tuple[float, ...]) -> None:
    track = self._tracks.get(track_id)
    if track is None or frame - track.frames[-1] - 1 > self.max_missing_frames:
      track = self._tracks[track_id] = _Track([], [])
    track.frames.append(frame)
    track.boxes.append(box)
    # Keep one box at or before the first observed step, for the interpolation.
    while len(track.frames) > 1 and tracks.has_window(track.frames[1], frame, self.fps):
      del track.frames[0], track.boxes[0]

  def _predict(self, frame: int, ready: list[int]) -> dict[int, Future]:
    from goalnet_jax import inference, sampling
    length = max(len(self._tracks[i].frames) for i in ready)
    # Short histories are padded in front with their first box (see tracks.interpolate).
    pad = lambda values: [values[0]] * (length - len(values)) + values
    frames = np.array([pad(self._tracks[i].frames) for i in ready], np.float64)
    boxes = np.array([pad(self._tracks[i].boxes) for i in ready], np.float64)
    obs = tracks.observed_window(frames, boxes.astype(np.float32), np.full(len(ready), frame),
                                 self.fps)
    obs = tracks.to_model_frame(obs, self.image_size, self.model_size)
    inside = ~inference.tracks_outside_image(obs, self.model_size)
    ready, obs = [i for i, ok in zip(ready, inside) if ok], obs[inside]
    if not ready:
      return {}
    seeds = sampling.prediction_seeds(self.seed, ready, [frame] * len(ready))
    rows = np.minimum(np.arange(padded_batch_size(len(ready), self.batch_sizes)),
                      len(ready) - 1)  # padding rows repeat the last track; dropped below
    out = self.predictor(obs[rows], seeds=seeds[rows], **self._call_options)
    last = obs[:, -1][:, None]  # (N, 1, 4), broadcast over the K futures
    future_boxes = tracks.future_at_source_frames(out['boxes'][:len(ready)], last, self.fps)
    future_boxes = tracks.from_model_frame(future_boxes, self.image_size, self.model_size)
    goals = tracks.from_model_frame(out['goals'][:len(ready)], self.image_size, self.model_size)
    centers = (future_boxes[..., :2] + future_boxes[..., 2:]) / 2
    probabilities = out.get('probabilities')
    future_frames = frame + tracks.future_frames(self.fps)
    return {i: Future(future_frames, future_boxes[n], centers[n], goals[n],
                      None if probabilities is None else probabilities[n])
            for n, i in enumerate(ready)}


# --- Command line --------------------------------------------------------------------------


def prediction_record(frame: int, futures: Mapping[int, Future], *, top: int | None = None,
                      decimals: int = DEFAULT_DECIMALS) -> dict[str, Any]:
  """The JSON line of one frame: source pixels rounded to ``decimals`` (0, 1 or 2: 1, 0.1 or
  0.01 px; integers at 0), probabilities to 1e-4; with ``top``, only each track's ``top`` most
  probable futures (their probabilities as they are, not renormalised).

  Raises:
    StreamError: ``top`` below 1 or a track without probabilities to rank by, or ``decimals``
      not 0, 1 or 2.
  """
  if top is not None and top < 1:
    raise StreamError(f'top {top}: must be >= 1')
  if decimals not in RECORD_DECIMALS:
    raise StreamError(f'decimals {decimals}: must be 0, 1 or 2')

  def rounded(values: np.ndarray, places: int) -> list:
    # In float64: a float32 rounded to 0.01 is written as the float64 nearest to it
    # (827.02001953125 for 827.02).
    values = np.round(np.asarray(values, np.float64), places)
    # Integers at 0 decimals: "123" where a float would be written "123.0".
    return (values.astype(np.int64) if places == 0 else values).tolist()

  def prediction(track_id: int, future: Future) -> dict[str, Any]:
    if top is not None and future.probabilities is None:
      raise StreamError(f'top {top}: track {track_id} has no probabilities to rank its '
                        'futures by')
    kept = slice(top)  # the futures come most probable first; top None keeps them all
    out = {'id': int(track_id), 'frames': future.frames.tolist()}
    if future.probabilities is not None:
      out['probabilities'] = rounded(future.probabilities[kept], 4)
    return out | {'goals': rounded(future.goals[kept], decimals),
                  'boxes': rounded(future.boxes[kept], decimals)}

  return {'frame': frame, 'predictions': [prediction(i, f) for i, f in futures.items()]}


def render(image: np.ndarray, stream: StreamingPredictor, boxes: Mapping[int, Any],
           futures: Mapping[int, Future]) -> np.ndarray:
  """``image`` (BGR, source size) with every track of the frame: its observed boxes and, when
  predicted, its futures and goals (``goalnet_jax.visualize``'s colours)."""
  from goalnet_jax import visualize
  image = image.copy()
  for track_id in boxes:
    observed = stream.observed(track_id)
    future = futures.get(track_id)
    if future is None:
      visualize.draw_observed(image, observed)
    else:
      visualize.draw_tracks(image, observed, future.centers, future.boxes, goals=future.goals,
                            probabilities=future.probabilities)
  visualize.draw_legend(image, visualize.legend_entries(stream.num_samples, goals=True,
                                                        ranked=stream.predictor.ranked))
  return image


class _Video:
  """Frames of a video file read in order; errors name the file."""

  def __init__(self, path: pathlib.Path):
    import cv2
    self.path = path
    if not path.is_file():
      raise StreamError(f'{path}: no such video file')
    self.capture = cv2.VideoCapture(str(path))
    ok, self.first = self.capture.read() if self.capture.isOpened() else (False, None)
    if not ok:
      self.capture.release()
      raise StreamError(f'{path}: OpenCV cannot read a video frame from it')
    self.fps = float(self.capture.get(cv2.CAP_PROP_FPS))
    self.frame_count = int(self.capture.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    self.image_size = self.first.shape[:2]

  def frames(self) -> Iterator[np.ndarray]:
    frame = self.first
    while frame is not None:
      yield frame
      ok, frame = self.capture.read()
      if not ok:
        frame = None

  def release(self) -> None:
    self.capture.release()


def _frames_with_video(mot: Iterator, video: _Video, tracks_path: pathlib.Path):
  """``(frame, boxes, image)`` for every frame of the video; MOT frame n is its n-th frame."""
  number = 0
  for number, image in enumerate(video.frames(), 1):
    item = next(mot, None)
    yield number, ({} if item is None else item[1]), image
  for frame, boxes in mot:
    if boxes:
      raise StreamError(f'{video.path}: the video ends after frame {number}, but {tracks_path} '
                        f'has boxes at frame {frame}')


def _image_size(text: str) -> tuple[int, int]:
  """``WIDTHxHEIGHT`` -> (height, width)."""
  try:
    width, height = (int(v) for v in text.lower().split('x'))
  except ValueError:
    raise argparse.ArgumentTypeError(f'expected WIDTHxHEIGHT, e.g. 1920x1080, got {text!r}')
  if width < 1 or height < 1:
    raise argparse.ArgumentTypeError(f'expected a positive WIDTHxHEIGHT, got {text!r}')
  return height, width


def _batch_sizes(text: str) -> tuple[int, ...]:
  try:
    return tuple(int(v) for v in text.split(','))
  except ValueError:
    raise argparse.ArgumentTypeError(f'expected comma-separated sizes, e.g. 1,4,8, got {text!r}')


def run(args: argparse.Namespace) -> int:
  """Streams the tracks file (and video) through the model; returns the number of frames."""
  import cv2
  import tqdm
  tracks_path = pathlib.Path(args.tracks)
  if not tracks_path.is_file():
    raise StreamError(f'{tracks_path}: no such tracks file')
  if (args.video is None) != (args.out is None):
    raise StreamError('--video and --out go together (the video to annotate and where to '
                      'write it)')
  if args.fps is not None and not is_frame_rate(args.fps):
    raise StreamError(f'--fps {args.fps:g}: must be a positive, finite frame rate')
  if args.top is not None and args.top < 1:
    raise StreamError(f'--top {args.top}: must be >= 1')
  if args.decimals not in RECORD_DECIMALS:
    raise StreamError(f'--decimals {args.decimals}: must be 0, 1 or 2 (1, 0.1 or 0.01 px)')
  with contextlib.ExitStack() as stack:
    video = fps = image_size = None
    if args.video is not None:
      video = _Video(pathlib.Path(args.video))
      stack.callback(video.release)
      if args.image_size is not None and tuple(args.image_size) != video.image_size:
        raise StreamError(f'--image-size {args.image_size[1]}x{args.image_size[0]}: '
                          f'{video.path} is {video.image_size[1]}x{video.image_size[0]}')
      image_size = video.image_size
      fps = args.fps or video.fps
      if not is_frame_rate(fps):
        raise StreamError(f'{video.path}: the video has no frame rate; pass --fps')
    fps = fps or args.fps or tracks.MODEL_FPS
    image_size = image_size or args.image_size
    model = args.checkpoint if args.checkpoint is not None else args.exported
    stream = StreamingPredictor(model, fps=fps, image_size=image_size,
                                num_samples=args.num_samples,
                                deterministic=args.deterministic, seed=args.seed,
                                predict_every=args.predict_every, max_gap_s=args.max_gap,
                                batch_sizes=args.batch_sizes)
    if args.top is not None and not stream.predictor.ranked:
      raise StreamError(f'--top {args.top}: {model} gives no probabilities to rank the futures '
                        'by (exported before the ranking: export it again)')
    if args.top is not None and args.top > stream.num_samples:
      raise StreamError(f'--top {args.top}: more than the {stream.num_samples} futures per '
                        'track')
    predictions_path = pathlib.Path(args.predictions)
    predictions_path.parent.mkdir(parents=True, exist_ok=True)
    lines = stack.enter_context(predictions_path.open('w'))
    writer = None
    mot = tracks.read_mot(tracks_path)
    if video is None:
      frames = ((frame, boxes, None) for frame, boxes in mot)
    else:
      out_path = pathlib.Path(args.out)
      out_path.parent.mkdir(parents=True, exist_ok=True)
      height, width = video.image_size
      writer = cv2.VideoWriter(str(out_path), cv2.VideoWriter_fourcc(*'mp4v'), fps,
                               (width, height))
      if not writer.isOpened():
        raise StreamError(f'{out_path}: OpenCV cannot write an mp4v video there')
      stack.callback(writer.release)
      frames = _frames_with_video(mot, video, tracks_path)
    count = 0
    progress = stack.enter_context(tqdm.tqdm(
        total=None if video is None else video.frame_count, desc='stream', unit='frame'))
    for frame, boxes, image in frames:
      try:
        futures = stream.update(frame, boxes)
      except StreamError as e:
        raise StreamError(f'{tracks_path}: {e}') from None
      record = prediction_record(frame, futures, top=args.top, decimals=args.decimals)
      lines.write(json.dumps(record) + '\n')
      lines.flush()
      if writer is not None:
        writer.write(render(image, stream, boxes, futures))
      count += 1
      progress.update()
  return count


def main(argv: Sequence[str] | None = None) -> int:
  from goalnet_jax import checkpoints, predict, predictor
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  predict.add_model_arguments(parser)
  parser.add_argument('--tracks', required=True, help='MOT-Challenge text file of tracked boxes')
  parser.add_argument('--predictions', help='JSON lines to write (default: next to --tracks, '
                      'TRACKS.predictions.jsonl)')
  parser.add_argument('--video', help='the video the tracks come from (MOT frame n = its n-th '
                      'frame); sets the frame rate and image size')
  parser.add_argument('--out', help='with --video: the annotated video to write (mp4)')
  parser.add_argument('--fps', type=float, help='frame rate of the tracks (default: the '
                      f"video's, else {tracks.MODEL_FPS:g})")
  parser.add_argument('--image-size', type=_image_size, metavar='WIDTHxHEIGHT',
                      help="image size of the tracks (default: the video's, else the model's "
                           '1920x1080)')
  parser.add_argument('--num-samples', type=int,
                      help=f'K futures per track (default {DEFAULT_NUM_SAMPLES}, with TTST)')
  parser.add_argument('--top', type=int, metavar='N',
                      help='write only the N most probable futures of each track (a smaller '
                      'file for long videos; needs a model that ranks its futures)')
  parser.add_argument('--decimals', type=int, default=DEFAULT_DECIMALS, metavar='D',
                      help='decimals of the pixel coordinates written: 2 (0.01 px, the '
                      'default), 1 or 0')
  parser.add_argument('--deterministic', action='store_true',
                      help='one future per track (the goal-map readout of predict '
                      '--num-samples 1); a GoalNet-Det checkpoint (checkpoints/jaad_det) always '
                      'gives one, from one U-Net pass: the lowest latency')
  parser.add_argument('--seed', type=int, default=0,
                      help='track i at frame f gets the seed '
                      'sampling.prediction_seeds(SEED, [i], [f])')
  parser.add_argument('--predict-every', type=int, default=1,
                      help='predict at frames divisible by N only')
  parser.add_argument('--max-gap', type=float, default=DEFAULT_MAX_GAP_S,
                      help='seconds a track may be missing and still go on (interpolated)')
  parser.add_argument('--batch-sizes', type=_batch_sizes,
                      default=','.join(map(str, DEFAULT_BATCH_SIZES)),
                      help='the batch sizes the tracks of a frame are padded to, one compiled '
                           'shape each (then multiples of the largest)')
  args = parser.parse_args(argv)
  if args.predictions is None:
    args.predictions = str(pathlib.Path(args.tracks).with_suffix('.predictions.jsonl'))
  try:
    count = run(args)
  except (StreamError, tracks.MotFormatError, predictor.PredictInputError,
          checkpoints.CheckpointError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  print(f'wrote {count} frames of predictions to {args.predictions}'
        + (f' and the annotated video to {args.out}' if args.out else ''))
  return 0


if __name__ == '__main__':
  sys.exit(main())
