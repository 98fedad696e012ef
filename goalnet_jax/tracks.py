"""Tracked boxes from any tracker, and the conversions between a source and the model's frame.

A tracker's output in the MOT-Challenge text format (``frame,id,x,y,w,h,conf,...``: one box a
line, 1-based frames, top-left corner and size in pixels, fields after the sixth ignored) is
read frame by frame with ``read_mot``; a bad line is an error naming the file and the line.

The model sees 15 boxes 1/30 s apart in a 1920x1080 frame and predicts 45 more. A source of
another frame rate or image size is converted by pure, vectorised functions:

* time: a track's boxes at source frames are linearly interpolated at the model's steps
  (``observed_window``), and the 45 predicted steps back at the source frames of the next 1.5 s
  (``future_at_source_frames``). Times are measured in model steps (1/30 s), so at 30 fps every
  query falls on a box and the conversion returns the boxes themselves, bit for bit;
* space: a source image is fitted into the model's frame at one scale, centred (letterboxed),
  so boxes keep their shape (``to_model_frame`` / ``from_model_frame``); an image of the
  model's size is left as it is.
"""

from __future__ import annotations

import math
import pathlib
from typing import Iterator, Sequence

import numpy as np

MODEL_FPS = 30.0
OBSERVED_STEPS = 15
FUTURE_STEPS = 45
MOT_FIELDS = 6  # frame, id, x, y, w, h; the rest (conf, world x/y/z) is ignored


class MotFormatError(Exception):
  """A MOT text file that cannot be used; the message is one line naming the file and line."""


# --- MOT-Challenge text ------------------------------------------------------------------


def _integer(text: str, name: str, where: str) -> int:
  try:
    value = float(text)
  except ValueError:
    raise MotFormatError(f'{where}: {name} {text!r} is not a number') from None
  if not value.is_integer():
    raise MotFormatError(f'{where}: {name} {text!r} is not an integer')
  return int(value)


def _frame_field(line: str, where: str) -> int:
  frame = _integer(line.split(',', 1)[0].strip(), 'frame', where)
  if frame < 1:
    raise MotFormatError(f'{where}: frame {frame}: MOT frames count from 1')
  return frame


def parse_mot_line(line: str, where: str) -> tuple[int, int, tuple[float, float, float, float]]:
  """``(frame, track id, (x1, y1, x2, y2))`` of one MOT line; ``where`` names it in errors."""
  fields = [f.strip() for f in line.split(',')]
  if len(fields) < MOT_FIELDS:
    raise MotFormatError(f'{where}: expected at least {MOT_FIELDS} comma-separated fields '
                         f'(frame,id,x,y,w,h), got {len(fields)}: {line.strip()!r}')
  frame = _frame_field(line, where)
  track_id = _integer(fields[1], 'id', where)
  if track_id < 0:
    raise MotFormatError(f'{where}: id {track_id}: a detection without a track id (run a '
                         'tracker on the detections first)')
  values = []
  for name, text in zip(('x', 'y', 'width', 'height'), fields[2:MOT_FIELDS]):
    try:
      value = float(text)
    except ValueError:
      raise MotFormatError(f'{where}: {name} {text!r} is not a number') from None
    if not math.isfinite(value):
      raise MotFormatError(f'{where}: {name} {text!r} is not finite')
    values.append(value)
  x, y, w, h = values
  if w <= 0 or h <= 0:
    raise MotFormatError(f'{where}: width {w:g} and height {h:g} must be positive')
  return frame, track_id, (x, y, x + w, y + h)


def read_mot(path: str | pathlib.Path
             ) -> Iterator[tuple[int, dict[int, tuple[float, float, float, float]]]]:
  """``(frame, {track id: (x1, y1, x2, y2)})`` for every frame from 1 to the file's last.

  Frames without boxes come as empty dicts. The file is read lazily and must be in frame
  order (as a tracker writes it while it runs). A frame is yielded when the first line of a
  later frame is read, before the rest of that line is checked: an error in frame F's lines
  comes after every frame before F (a line whose frame field itself is unreadable, after the
  frames before the previous line's).

  Raises:
    MotFormatError: ``FILE:LINE: ...`` for a malformed line, a zero or negative size, a frame
      out of order or a track id twice in one frame; ``FILE: ...`` for an unreadable file.
  """
  path = pathlib.Path(path)
  try:
    lines = path.open(errors='replace')  # undecodable bytes fail as a malformed line
  except OSError as e:
    raise MotFormatError(f'{path}: cannot read ({e.strerror})') from None
  current, boxes = None, {}
  with lines:
    for number, line in enumerate(lines, 1):
      if not line.strip():
        continue
      where = f'{path}:{number}'
      frame = _frame_field(line, where)
      if current is not None and frame < current:
        raise MotFormatError(f'{where}: frame {frame} after frame {current} (the lines must be '
                             'in frame order: sort -t, -k1,1n -s)')
      if frame != current:
        first_empty = 1 if current is None else current + 1
        if current is not None:
          yield current, boxes
        for empty in range(first_empty, frame):
          yield empty, {}
        current, boxes = frame, {}
      _, track_id, box = parse_mot_line(line, where)
      if track_id in boxes:
        raise MotFormatError(f'{where}: id {track_id} twice in frame {frame}')
      boxes[track_id] = box
  if current is not None:
    yield current, boxes


def format_mot_line(frame: int, track_id: int, box: Sequence[float]) -> str:
  """The MOT line of one box ``(x1, y1, x2, y2)`` (confidence 1, no world coordinates)."""
  x1, y1, x2, y2 = box
  return f'{frame},{track_id},{x1:.2f},{y1:.2f},{x2 - x1:.2f},{y2 - y1:.2f},1,-1,-1,-1'


# --- Image size --------------------------------------------------------------------------


def fit_transform(source_size: Sequence[int], model_size: Sequence[int]
                  ) -> tuple[float, np.ndarray]:
  """``(scale, offset (2,) x, y)`` fitting a (height, width) source image into the model's
  (height, width) frame at one scale, centred: model pixel = source pixel * scale + offset."""
  (h, w), (model_h, model_w) = source_size, model_size
  scale = min(model_w / w, model_h / h)
  return scale, np.array([(model_w - w * scale) / 2, (model_h - h * scale) / 2])


def to_model_frame(coords: np.ndarray, source_size: Sequence[int],
                   model_size: Sequence[int]) -> np.ndarray:
  """Source pixels -> model pixels of (..., 2 * n) interleaved x, y coordinates (points or
  ``[x1, y1, x2, y2]`` boxes)."""
  scale, offset = fit_transform(source_size, model_size)
  coords = np.asarray(coords)
  xy = coords.reshape(*coords.shape[:-1], -1, 2)
  return (xy * scale + offset.astype(coords.dtype)).astype(coords.dtype).reshape(coords.shape)


def from_model_frame(coords: np.ndarray, source_size: Sequence[int],
                     model_size: Sequence[int]) -> np.ndarray:
  """Model pixels -> source pixels (the inverse of ``to_model_frame``)."""
  scale, offset = fit_transform(source_size, model_size)
  coords = np.asarray(coords)
  xy = coords.reshape(*coords.shape[:-1], -1, 2)
  return ((xy - offset.astype(coords.dtype)) / scale).astype(coords.dtype).reshape(coords.shape)


# --- Frame rate --------------------------------------------------------------------------


def model_steps(frames: np.ndarray, current_frame: np.ndarray | int, fps: float) -> np.ndarray:
  """Times of source ``frames`` relative to ``current_frame``, in model steps (1/30 s)."""
  return (np.asarray(frames) - np.asarray(current_frame)) * (MODEL_FPS / fps)


def interpolate(times: np.ndarray, values: np.ndarray, at: np.ndarray) -> np.ndarray:
  """Piecewise-linear ``values`` of each row at the times ``at``, held constant beyond the ends.

  Args:
    times: (N, L) non-decreasing per row (repeated leading times pad short rows).
    values: (N, L, C).
    at: (N, M) query times.

  Returns:
    (N, M, C) in ``values``' dtype; a query equal to one of ``times`` returns its value exactly.
  """
  times, values, at = np.asarray(times), np.asarray(values), np.asarray(at)
  length = times.shape[1]
  right = np.clip((times[:, None, :] <= at[:, :, None]).sum(-1), 1, length - 1)  # (N, M)
  left = right - 1
  t0 = np.take_along_axis(times, left, 1)
  t1 = np.take_along_axis(times, right, 1)
  span = t1 - t0
  weight = np.clip(np.where(span > 0, (at - t0) / np.where(span > 0, span, 1), 0.0), 0.0, 1.0)
  weight = weight[..., None].astype(values.dtype)
  v0 = np.take_along_axis(values, left[..., None], 1)
  v1 = np.take_along_axis(values, right[..., None], 1)
  # (1 - w) v0 + w v1 (not v0 + w (v1 - v0)) is exact at w = 0 and w = 1.
  return (1 - weight) * v0 + weight * v1


def observed_window(frames: np.ndarray, boxes: np.ndarray, current_frame: np.ndarray,
                    fps: float) -> np.ndarray:
  """(N, 15, 4) boxes at the model's 15 observed steps ending at ``current_frame``.

  Args:
    frames: (N, L) source frames of each track's boxes, increasing (leading repeats pad).
    boxes: (N, L, 4).
    current_frame: (N,) the frame of the last observed step (a track's last box).
    fps: source frame rate.
  """
  times = model_steps(frames, np.asarray(current_frame)[:, None], fps)
  steps = np.arange(1 - OBSERVED_STEPS, 1, dtype=np.float64)
  return interpolate(times, boxes, np.broadcast_to(steps, (len(times), OBSERVED_STEPS)))


def has_window(first_frame: np.ndarray, current_frame: np.ndarray, fps: float) -> np.ndarray:
  """Whether tracks observed from ``first_frame`` cover the 15 observed steps at
  ``current_frame`` (at 30 fps: 15 frames)."""
  span = -model_steps(first_frame, current_frame, fps)
  return span >= OBSERVED_STEPS - 1 - 1e-9


def future_frames(fps: float) -> np.ndarray:
  """(M,) offsets 1..M of the source frames within the model's 1.5 s horizon (45 at 30 fps)."""
  count = math.floor(FUTURE_STEPS * fps / MODEL_FPS + 1e-9)
  return np.arange(1, count + 1)


def future_at_source_frames(future: np.ndarray, last_observed: np.ndarray, fps: float
                            ) -> np.ndarray:
  """(..., 45, C) values at the model's future steps 1..45 -> (..., M, C) at the source
  frames ``future_frames(fps)``, interpolated from the ``last_observed`` (..., C) value at
  step 0."""
  future = np.asarray(future)
  lead = future.shape[:-2]
  rows = np.concatenate([np.broadcast_to(np.asarray(last_observed, future.dtype)[..., None, :],
                                         (*lead, 1, future.shape[-1])), future], axis=-2)
  rows = rows.reshape(-1, FUTURE_STEPS + 1, future.shape[-1])
  times = np.broadcast_to(np.arange(FUTURE_STEPS + 1, dtype=np.float64), rows.shape[:2])
  at = model_steps(future_frames(fps), 0, fps)
  out = interpolate(times, rows, np.broadcast_to(at, (len(rows), len(at))))
  return out.reshape(*lead, len(at), future.shape[-1])
