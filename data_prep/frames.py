"""Scene frames from video clips or extracted images, resized and JPEG-encoded with OpenCV.

Accepted layouts under ``clips`` (``set`` is ``setXX`` for PIE and absent for JAAD):

  clips/[set/]video_XXXX.mp4            a clip; frame n = the n-th decoded frame (0-based)
  clips/[set/]video_XXXX/NNNNN.png      extracted frames (the JAAD/PIE interfaces' ``images``
                                        layout); the file name is the 0-based frame number,
                                        any zero padding, extension .png, .jpg or .jpeg

So both ``JAAD_clips/`` and the interfaces' ``images/`` folder can be passed as ``clips``.
A folder of frames is preferred over a clip of the same name. Clips are read sequentially from
the start (seeking in mp4 is not frame-exact), decoding only up to the last frame needed.
"""

from __future__ import annotations

import pathlib
from collections.abc import Iterable, Iterator

import cv2
import numpy as np

from data_prep.common import DatasetError
from goalnet_jax import geometry

IMAGE_EXTENSIONS = ('.png', '.jpg', '.jpeg')
JPEG_QUALITY = 95


def find_source(clips: str | pathlib.Path, video_id: str, set_id: str = '') -> pathlib.Path:
  """The frame folder or clip of a video (see the module docstring)."""
  base = pathlib.Path(clips) / set_id if set_id else pathlib.Path(clips)
  folder, clip = base / video_id, base / f'{video_id}.mp4'
  if folder.is_dir():
    return folder
  if clip.is_file():
    return clip
  raise DatasetError(f'{clip}: clip not found (nor a frame folder {folder})')


def _folder_frames(folder: pathlib.Path, wanted: list[int]) -> Iterator[tuple[int, np.ndarray]]:
  files = {}
  for path in folder.iterdir():
    if path.suffix.lower() in IMAGE_EXTENSIONS and path.stem.isdigit():
      files[int(path.stem)] = path
  for frame in wanted:
    if frame not in files:
      raise DatasetError(f'{folder}: no image for frame {frame}')
    image = cv2.imread(str(files[frame]), cv2.IMREAD_COLOR)
    if image is None:
      raise DatasetError(f'{files[frame]}: not a readable image')
    yield frame, image


def _clip_frames(clip: pathlib.Path, wanted: list[int]) -> Iterator[tuple[int, np.ndarray]]:
  capture = cv2.VideoCapture(str(clip))
  if not capture.isOpened():
    raise DatasetError(f'{clip}: cannot open the clip')
  try:
    index = 0
    for frame in wanted:
      while index < frame:  # grab() decodes without converting: the cheap way to skip
        if not capture.grab():
          raise DatasetError(f'{clip}: ends after {index} frames, frame {frame} is needed')
        index += 1
      ok, image = capture.read()
      if not ok:
        raise DatasetError(f'{clip}: ends after {index} frames, frame {frame} is needed')
      index += 1
      yield frame, image
  finally:
    capture.release()


def read_frames(source: pathlib.Path, frames: Iterable[int]) -> Iterator[tuple[int, np.ndarray]]:
  """Yields ``(frame, BGR uint8 image)`` for the distinct ``frames`` in increasing order."""
  wanted = sorted(set(int(f) for f in frames))
  if source.is_dir():
    return _folder_frames(source, wanted)
  return _clip_frames(source, wanted)


def resize(image: np.ndarray, scale: float) -> np.ndarray:
  """Area-resized image of size ``geometry.scaled_size`` (identity at scale 1)."""
  height, width = image.shape[:2]
  size = geometry.scaled_size(height, width, scale)
  if size == (height, width):
    return image
  return cv2.resize(image, (size[1], size[0]), interpolation=cv2.INTER_AREA)


def encode_jpeg(image: np.ndarray) -> bytes:
  """JPEG bytes of a BGR uint8 image."""
  ok, buffer = cv2.imencode('.jpg', image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
  if not ok:
    raise DatasetError('OpenCV failed to encode a JPEG')
  return buffer.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
  """RGB uint8 image (H, W, 3) from JPEG bytes."""
  image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
  if image is None:
    raise DatasetError('scene_jpeg is not a decodable image')
  return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def scene_jpegs(clips: str | pathlib.Path, video_id: str, set_id: str, frames: Iterable[int],
                scale: float, image_size: tuple[int, int]) -> dict[int, bytes]:
  """JPEG bytes of the resized scene frames of one video, keyed by frame index.

  Raises:
    DatasetError: missing clip/folder/frame, or a frame whose size is not ``image_size``.
  """
  source = find_source(clips, video_id, set_id)
  out = {}
  for frame, image in read_frames(source, frames):
    if image.shape[:2] != tuple(image_size):
      raise DatasetError(f'{source}: frame {frame} is {image.shape[1]}x{image.shape[0]}, the '
                         f'annotations say {image_size[1]}x{image_size[0]}')
    out[frame] = encode_jpeg(resize(image, scale))
  return out
