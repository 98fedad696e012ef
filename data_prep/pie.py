"""PIE annotations -> trajectory windows (SPEC §2).

Expected layout under ``root``::

  root/annotations/setXX/video_XXXX_annt.xml    CVAT XML, one file per video

Splits are fixed by set: train set01, set02, set04; val set05, set06; test set03. Only
``label="pedestrian"`` tracks are kept and boxes marked ``outside="1"`` are dropped.
"""

from __future__ import annotations

import pathlib

from data_prep import common

SPLIT_SETS = {
    'train': ('set01', 'set02', 'set04'),
    'val': ('set05', 'set06'),
    'test': ('set03',),
}
SPLITS = tuple(SPLIT_SETS)
_SUFFIX = '_annt.xml'


def split_videos(root: str | pathlib.Path, split: str) -> list[tuple[str, str]]:
  """``(set_id, video_id)`` pairs of ``split``, sets in order, videos sorted within a set."""
  if split not in SPLIT_SETS:
    raise common.DatasetError(f'unknown PIE split {split!r} (expected one of {SPLITS})')
  annotations = common.require_dir(pathlib.Path(root), 'PIE root') / 'annotations'
  common.require_dir(annotations, 'PIE annotations folder')
  videos = []
  for set_id in SPLIT_SETS[split]:
    set_dir = common.require_dir(annotations / set_id, f'PIE {split} set folder')
    names = sorted(p.name[:-len(_SUFFIX)] for p in set_dir.glob(f'video_*{_SUFFIX}'))
    videos.extend((set_id, name) for name in names)
  return videos


def load_tracks(root: str | pathlib.Path, split: str) -> list[common.Track]:
  """Pedestrian tracks of ``split`` in reference order."""
  annotations = pathlib.Path(root) / 'annotations'
  tracks = []
  for set_id, video in split_videos(root, split):
    tracks.extend(common.parse_cvat_tracks(
        annotations / set_id / f'{video}{_SUFFIX}', video_id=video, set_id=set_id,
        keep_label=lambda label: label == 'pedestrian', drop_outside=True))
  return tracks


def load_windows(root: str | pathlib.Path, split: str) -> common.Windows:
  """The reference windows of a PIE split (see ``data_prep.common.Windows``)."""
  windows = common.make_windows(load_tracks(root, split))
  return common.check_not_empty(windows, f'PIE split {split!r} at {root}')
