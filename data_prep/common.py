"""Shared parsing, validation and windowing of CVAT-style trajectory annotations (JAAD, PIE).

The reference semantics are those of the JAAD/PIE interfaces with the options BiTraP, SGNet and
GoalNet use (SPEC §2): a track becomes windows of ``WINDOW_LENGTH`` consecutive boxes (15
observed + 45 future) starting every ``WINDOW_STRIDE`` boxes, provided it has at least
``MIN_TRACK_SIZE`` boxes. The scene frame of a window is the frame of its last observed box.

The XML is streamed with ``iterparse`` and every finished ``<track>`` is dropped from the tree,
so memory stays flat on the 135 MB of JAAD annotations.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterable

import numpy as np

OBSERVE_LENGTH = 15
PREDICT_LENGTH = 45
WINDOW_LENGTH = OBSERVE_LENGTH + PREDICT_LENGTH  # 60
MIN_TRACK_SIZE = 61
TRACK_OVERLAP = 0.5
WINDOW_STRIDE = int((1 - TRACK_OVERLAP) * OBSERVE_LENGTH)  # 7
SCENE_STEP = OBSERVE_LENGTH - 1  # index of the last observed box in a window


class DatasetError(Exception):
  """A problem with the input data; the message is one line naming the file and field."""


@dataclasses.dataclass(frozen=True)
class Track:
  """All kept boxes of one object, in file order.

  Attributes:
    video_id: e.g. ``'video_0005'``.
    set_id: PIE set (``'set01'``), ``''`` for JAAD.
    ped_id: the object id (``attribute[@name="id"]`` of its first box).
    frames: (T,) int64 frame indices.
    boxes: (T, 4) float64 ``[x1, y1, x2, y2]`` in original pixels.
    image_size: ``(height, width)`` of the video frames.
  """
  video_id: str
  set_id: str
  ped_id: str
  frames: np.ndarray
  boxes: np.ndarray
  image_size: tuple[int, int]


@dataclasses.dataclass(frozen=True)
class Windows:
  """Fixed-length trajectory windows of one split, in reference order.

  Attributes:
    boxes: (N, 60, 4) float64 ``[x1, y1, x2, y2]`` in original pixels.
    video_ids: (N,) str.
    set_ids: (N,) str, PIE set ids (``''`` for JAAD).
    ped_ids: (N,) str.
    scene_frames: (N,) int64, frame index of box 14 (the last observed step).
    image_size: ``(height, width)`` shared by the split's videos; where they differ, the
      elementwise maximum (a canvas that holds every frame).
    image_sizes: (N, 2) int64 ``(height, width)`` of each window's video.
  """
  boxes: np.ndarray
  video_ids: np.ndarray
  set_ids: np.ndarray
  ped_ids: np.ndarray
  scene_frames: np.ndarray
  image_size: tuple[int, int]
  image_sizes: np.ndarray

  def __len__(self) -> int:
    return len(self.boxes)


def window_starts(length: int) -> range:
  """Start indices of the windows of a track with ``length`` boxes (none below 61)."""
  if length < MIN_TRACK_SIZE:
    return range(0)
  return range(0, length - WINDOW_LENGTH + 1, WINDOW_STRIDE)


def make_windows(tracks: Iterable[Track]) -> Windows:
  """Cuts tracks (already in reference order) into windows."""
  boxes, videos, sets, peds, frames, sizes = [], [], [], [], [], []
  for track in tracks:
    for start in window_starts(len(track.frames)):
      boxes.append(track.boxes[start:start + WINDOW_LENGTH])
      videos.append(track.video_id)
      sets.append(track.set_id)
      peds.append(track.ped_id)
      frames.append(track.frames[start + SCENE_STEP])
      sizes.append(track.image_size)
  sizes_arr = np.asarray(sizes, np.int64).reshape(-1, 2)
  image_size = tuple(int(v) for v in sizes_arr.max(axis=0)) if len(sizes) else (0, 0)
  return Windows(
      boxes=np.asarray(boxes, np.float64).reshape(-1, WINDOW_LENGTH, 4),
      video_ids=np.asarray(videos, dtype=str),
      set_ids=np.asarray(sets, dtype=str),
      ped_ids=np.asarray(peds, dtype=str),
      scene_frames=np.asarray(frames, np.int64),
      image_size=image_size,
      image_sizes=sizes_arr)


def read_split_file(path: pathlib.Path) -> list[str]:
  """Non-empty lines of a split file (video ids)."""
  if not path.is_file():
    raise DatasetError(f'{path}: split file not found')
  return [line.strip() for line in path.read_text().splitlines() if line.strip()]


def require_dir(path: pathlib.Path, what: str) -> pathlib.Path:
  if not path.is_dir():
    raise DatasetError(f'{path}: {what} not found')
  return path


def _float_attr(box: ET.Element, name: str, path: pathlib.Path, track_id: str) -> float:
  text = box.get(name)
  frame = box.get('frame')
  if text is None:
    raise DatasetError(f'{path}: track {track_id} frame {frame}: box has no {name!r} attribute')
  try:
    return float(text)
  except ValueError:
    raise DatasetError(
        f'{path}: track {track_id} frame {frame}: {name}={text!r} is not a number') from None


def parse_cvat_tracks(
    path: pathlib.Path,
    *,
    video_id: str,
    set_id: str = '',
    keep_label: Callable[[str], bool] = lambda label: True,
    keep_id: Callable[[str], bool] = lambda track_id: True,
    drop_outside: bool = False,
) -> list[Track]:
  """Parses the tracks of one CVAT annotation file.

  Args:
    path: the XML file.
    video_id, set_id: stored on every track.
    keep_label: predicate on the track's ``label`` attribute.
    keep_id: predicate on the track id.
    drop_outside: skip boxes with ``outside="1"`` (PIE) instead of keeping every box (JAAD).

  Returns:
    The kept tracks sorted by id. Like the reference interfaces (a dict keyed by id), a later
    track with an id already seen replaces the earlier one.

  Raises:
    DatasetError: malformed XML (with line and column), a missing size, a box without a
      numeric coordinate or frame, or a box with non-finite or inverted coordinates.
  """
  if not path.is_file():
    raise DatasetError(f'{path}: annotation file not found')
  width = height = None
  tracks: dict[str, tuple[list[int], list[list[float]]]] = {}
  try:
    for _, elem in ET.iterparse(path, events=('end',)):
      if elem.tag == 'original_size':
        width, height = elem.findtext('width'), elem.findtext('height')
      elif elem.tag == 'track':
        _add_track(elem, path, tracks, keep_label, keep_id, drop_outside)
        elem.clear()  # keeps the in-memory tree to about one track
  except ET.ParseError as err:
    line, column = err.position
    raise DatasetError(f'{path}:{line}:{column}: malformed XML ({err.msg})') from None
  try:
    image_size = (int(height), int(width))
  except (TypeError, ValueError):
    raise DatasetError(f'{path}: meta/task/original_size width/height missing or not integers'
                       ) from None
  return [
      Track(video_id=video_id, set_id=set_id, ped_id=track_id,
            frames=np.asarray(frames, np.int64), boxes=np.asarray(boxes, np.float64).reshape(-1, 4),
            image_size=image_size)
      for track_id, (frames, boxes) in sorted(tracks.items())
  ]


def _add_track(track: ET.Element, path: pathlib.Path, tracks: dict,
               keep_label: Callable[[str], bool], keep_id: Callable[[str], bool],
               drop_outside: bool) -> None:
  boxes = track.findall('box')
  if not boxes or not keep_label(track.get('label', '')):
    return
  track_id = boxes[0].findtext("attribute[@name='id']")
  if track_id is None:
    raise DatasetError(f'{path}: a track (label {track.get("label")!r}) has no id attribute '
                       'on its first box')
  if not keep_id(track_id):
    return
  frames, coords = [], []
  for box in boxes:
    if drop_outside and box.get('outside') == '1':
      continue
    frame_text = box.get('frame')
    try:
      frame = int(frame_text)
    except (TypeError, ValueError):
      raise DatasetError(f'{path}: track {track_id}: frame={frame_text!r} is not an integer'
                         ) from None
    xyxy = [_float_attr(box, name, path, track_id) for name in ('xtl', 'ytl', 'xbr', 'ybr')]
    if not all(math.isfinite(v) for v in xyxy):
      raise DatasetError(f'{path}: track {track_id} frame {frame}: non-finite box {xyxy}')
    if xyxy[2] < xyxy[0] or xyxy[3] < xyxy[1]:
      raise DatasetError(f'{path}: track {track_id} frame {frame}: inverted box {xyxy} '
                         '(need xbr >= xtl and ybr >= ytl)')
    frames.append(frame)
    coords.append(xyxy)
  tracks[track_id] = (frames, coords)


def check_not_empty(windows: Windows, what: str) -> Windows:
  if len(windows) == 0:
    raise DatasetError(f'{what}: no track has {MIN_TRACK_SIZE} or more boxes, so the split '
                       'has no windows')
  return windows

