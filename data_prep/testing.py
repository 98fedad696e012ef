"""Writers of tiny CVAT annotation folders and clips, for tests of the data code."""

from __future__ import annotations

import pathlib

import cv2
import numpy as np


def track_xml(track_id: str, frames, boxes, *, label: str = 'pedestrian', outside=()) -> str:
  """One ``<track>`` element; ``boxes`` (T, 4) as ``xtl, ytl, xbr, ybr`` strings or numbers."""
  parts = [f'<track label="{label}">']
  for i, (frame, (x1, y1, x2, y2)) in enumerate(zip(frames, boxes)):
    out = 1 if i in outside else 0
    parts.append(f'<box frame="{frame}" keyframe="1" occluded="0" outside="{out}" '
                 f'xtl="{x1}" ytl="{y1}" xbr="{x2}" ybr="{y2}">'
                 f'<attribute name="id">{track_id}</attribute></box>')
  parts.append('</track>')
  return ''.join(parts)


def annotation_xml(tracks: list[str], *, width: int, height: int) -> str:
  return ('<annotations><version>1.1</version><meta><task><size>1000</size><original_size>'
          f'<width>{width}</width><height>{height}</height></original_size></task></meta>\n'
          + '\n'.join(tracks) + '\n</annotations>')


def walking_boxes(length: int, *, x0: float, y0: float, dx: float, size=(8.0, 16.0)):
  x = x0 + dx * np.arange(length)
  return np.stack([x, np.full(length, y0), x + size[0], np.full(length, y0 + size[1])], -1)


def write_jaad_root(root: pathlib.Path, videos: dict[str, str],
                    splits: dict[str, list[str]]) -> pathlib.Path:
  """A JAAD-layout folder: ``videos`` maps video id -> XML text."""
  (root / 'annotations').mkdir(parents=True)
  (root / 'split_ids' / 'default').mkdir(parents=True)
  for video, text in videos.items():
    (root / 'annotations' / f'{video}.xml').write_text(text)
  for split, ids in splits.items():
    (root / 'split_ids' / 'default' / f'{split}.txt').write_text(''.join(f'{v}\n' for v in ids))
  return root


NUM_BITS = 8


def frame_image(index: int, *, width: int, height: int) -> np.ndarray:
  """A frame whose ``NUM_BITS`` vertical stripes are black/white by the bits of ``index``
  (robust to mp4 and JPEG compression and to area resizing)."""
  image = np.zeros((height, width, 3), np.uint8)
  stripe = width // NUM_BITS
  for bit in range(NUM_BITS):
    if index >> bit & 1:
      image[:, bit * stripe:(bit + 1) * stripe] = 255
  return image


def read_index(image: np.ndarray) -> int:
  """Inverse of ``frame_image`` (at any resolution)."""
  stripe = image.shape[1] / NUM_BITS
  grey = image.mean(axis=(0, 2))
  bits = [grey[int(bit * stripe + stripe / 4):int(bit * stripe + 3 * stripe / 4)].mean() > 128
          for bit in range(NUM_BITS)]
  return sum(int(b) << bit for bit, b in enumerate(bits))


def write_clip(path: pathlib.Path, num_frames: int, *, width: int, height: int) -> pathlib.Path:
  """An mp4v clip whose frame ``i`` is ``frame_image(i)``."""
  path.parent.mkdir(parents=True, exist_ok=True)
  writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*'mp4v'), 30.0, (width, height))
  assert writer.isOpened(), 'OpenCV cannot write mp4v here'
  for i in range(num_frames):
    writer.write(frame_image(i, width=width, height=height))
  writer.release()
  return path
