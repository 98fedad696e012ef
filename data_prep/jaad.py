"""JAAD 2.0 annotations -> trajectory windows (SPEC §2).

Expected layout under ``root`` (the JAAD repository with its annotations unpacked)::

  root/split_ids/default/{train,val,test}.txt   video ids, one per line
  root/annotations/video_XXXX.xml               CVAT XML, one file per video
"""

from __future__ import annotations

import itertools
import pathlib

from data_prep import common

SPLITS = ('train', 'val', 'test')


def _keep_id(track_id: str) -> bool:
  # Ids with a 'p' are groups of people, not single pedestrians.
  return 'p' not in track_id


def split_videos(root: str | pathlib.Path, split: str) -> list[str]:
  """Sorted video ids of ``split`` (``split_ids/default``)."""
  if split not in SPLITS:
    raise common.DatasetError(f'unknown JAAD split {split!r} (expected one of {SPLITS})')
  root = common.require_dir(pathlib.Path(root), 'JAAD root')
  return sorted(common.read_split_file(root / 'split_ids' / 'default' / f'{split}.txt'))


def load_tracks(root: str | pathlib.Path, split: str) -> list[common.Track]:
  """Pedestrian tracks of ``split``: videos sorted, ids sorted within a video."""
  videos = split_videos(root, split)
  annotations = pathlib.Path(root) / 'annotations'
  common.require_dir(annotations, 'JAAD annotations folder')
  return list(itertools.chain.from_iterable(
      common.parse_cvat_tracks(annotations / f'{video}.xml', video_id=video, keep_id=_keep_id)
      for video in videos))


def load_windows(root: str | pathlib.Path, split: str) -> common.Windows:
  """The reference windows of a JAAD split (see ``data_prep.common.Windows``)."""
  windows = common.make_windows(load_tracks(root, split))
  return common.check_not_empty(windows, f'JAAD split {split!r} at {root}')
