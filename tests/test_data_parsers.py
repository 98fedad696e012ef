"""JAAD/PIE parsing against the reference counts (SPEC §2) and the validation errors."""

from __future__ import annotations

import numpy as np
import pytest

from data_prep import common, jaad, pie
from data_prep import testing as h

# SPEC §2: tracks, windows, distinct (video, scene frame) pairs, sum of all box coordinates.
JAAD_EXPECTED = {
    'train': (980, 16991, 8206, 3316869081),
    'val': (153, 2815, 1510, 538864898),
    'test': (770, 13624, 6152, 2669791407),
}
PIE_EXPECTED = {
    'train': (11, 112, 20534896.69),
    'val': (7, 108, 20299579.63),
    'test': (5, 72, 17227637.90),
}


@pytest.fixture(scope='session')
def jaad_windows(jaad_root):
  """Every JAAD split, parsed once."""
  return {split: jaad.load_windows(jaad_root, split) for split in jaad.SPLITS}


def _num_tracks(w: common.Windows) -> int:
  return len(set(zip(w.set_ids, w.video_ids, w.ped_ids)))


@pytest.mark.parametrize('split', jaad.SPLITS)
def test_jaad_split_matches_reference(jaad_windows, split):
  w = jaad_windows[split]
  tracks, num_windows, pairs, box_sum = JAAD_EXPECTED[split]
  assert _num_tracks(w) == tracks
  assert len(w) == num_windows
  assert len(set(zip(w.video_ids, w.scene_frames))) == pairs
  assert w.boxes.sum() == box_sum
  assert w.boxes.shape == (num_windows, 60, 4) and w.boxes.dtype == np.float64
  assert w.scene_frames.dtype == np.int64
  assert w.image_size == (1080, 1920)
  assert set(w.set_ids) == {''}
  assert not any('p' in p for p in w.ped_ids)


def test_jaad_first_test_window_and_order(jaad_windows):
  w = jaad_windows['test']
  assert (w.video_ids[0], w.ped_ids[0], w.scene_frames[0]) == ('video_0005', '0_5_12b', 26)
  np.testing.assert_array_equal(w.boxes[0, 0], [1089, 685, 1135, 798])
  assert list(w.video_ids) == sorted(w.video_ids)  # videos in sorted order
  first = w.video_ids == w.video_ids[0]
  assert list(w.ped_ids[first]) == sorted(w.ped_ids[first])
  # Consecutive windows of one track start 7 boxes apart: box 7 of one is box 0 of the next.
  np.testing.assert_array_equal(w.boxes[1, 0], w.boxes[0, 7])


@pytest.mark.parametrize('split', pie.SPLITS)
def test_pie_fixture_matches_reference(pie_root, split):
  w = pie.load_windows(pie_root, split)
  tracks, num_windows, box_sum = PIE_EXPECTED[split]
  assert _num_tracks(w) == tracks
  assert len(w) == num_windows
  assert w.boxes.sum() == pytest.approx(box_sum, abs=0.005)
  assert set(w.set_ids) == set(pie.SPLIT_SETS[split])


def test_windowing_rule():
  assert list(common.window_starts(60)) == []
  assert list(common.window_starts(61)) == [0]
  assert list(common.window_starts(74)) == [0, 7, 14]


def _root(tmp_path, tracks, *, splits=None, width=96, height=64):
  xml = h.annotation_xml(tracks, width=width, height=height)
  return h.write_jaad_root(tmp_path / 'jaad', {'video_0001': xml},
                           splits or {'train': ['video_0001']})


def test_small_root_semantics(tmp_path):
  boxes = h.walking_boxes(70, x0=1, y0=2, dx=0.5)
  root = _root(tmp_path, [
      h.track_xml('0_1_2b', range(10, 80), boxes),
      h.track_xml('0_1_1', range(70), boxes + 1),
      h.track_xml('0_1_3p', range(70), boxes),  # a group: skipped
      h.track_xml('0_1_4', range(60), boxes[:60]),  # too short
  ])
  w = jaad.load_windows(root, 'train')
  assert list(w.ped_ids) == ['0_1_1', '0_1_1', '0_1_2b', '0_1_2b']
  assert list(w.scene_frames) == [14, 21, 24, 31]
  assert w.image_size == (64, 96)
  np.testing.assert_array_equal(w.boxes[2], boxes[:60])


def test_malformed_xml_names_file_and_line(tmp_path):
  root = _root(tmp_path, ['<track label="ped"><box frame="0"></track>'])
  with pytest.raises(common.DatasetError, match=r'video_0001\.xml:2:\d+: malformed XML'):
    jaad.load_windows(root, 'train')


@pytest.mark.parametrize('coords, problem', [
    (('nan', 1, 5, 9), 'non-finite'),
    ((5, 1, 'inf', 9), 'non-finite'),
    ((5, 1, 4, 9), 'inverted'),
    ((5, 9, 6, 1), 'inverted'),
])
def test_bad_box_names_file_track_and_frame(tmp_path, coords, problem):
  boxes = [(1, 1, 5, 9)] * 70
  boxes[33] = coords
  root = _root(tmp_path, [h.track_xml('0_1_7', range(100, 170), boxes)])
  with pytest.raises(common.DatasetError,
                     match=rf'video_0001\.xml: track 0_1_7 frame 133: {problem}'):
    jaad.load_windows(root, 'train')


def test_missing_root_split_file_and_empty_split(tmp_path):
  with pytest.raises(common.DatasetError, match='JAAD root not found'):
    jaad.load_windows(tmp_path / 'nowhere', 'train')
  root = _root(tmp_path, [h.track_xml('0_1_1', range(30), h.walking_boxes(30, x0=0, y0=0, dx=1))])
  with pytest.raises(common.DatasetError, match=r'val\.txt: split file not found'):
    jaad.load_windows(root, 'val')
  with pytest.raises(common.DatasetError, match='has no windows'):
    jaad.load_windows(root, 'train')
  with pytest.raises(common.DatasetError, match='unknown JAAD split'):
    jaad.load_windows(root, 'dev')


def test_pie_drops_outside_boxes_and_other_labels(tmp_path):
  boxes = h.walking_boxes(75, x0=3, y0=4, dx=1)
  xml = h.annotation_xml([
      h.track_xml('1_1_1', range(75), boxes, outside=range(10)),  # 65 boxes left
      h.track_xml('1_1_2', range(75), boxes, label='traffic_light'),
  ], width=1920, height=1080)
  for set_id in ('set01', 'set02', 'set04'):
    (tmp_path / 'annotations' / set_id).mkdir(parents=True)
  (tmp_path / 'annotations' / 'set02' / 'video_0003_annt.xml').write_text(xml)
  w = pie.load_windows(tmp_path, 'train')
  assert list(w.ped_ids) == ['1_1_1']
  assert list(w.set_ids) == ['set02'] and list(w.video_ids) == ['video_0003']
  assert w.scene_frames[0] == 24
  with pytest.raises(common.DatasetError, match='set05'):
    pie.load_windows(tmp_path, 'val')


def test_a_parsed_split_is_kept_until_an_annotation_changes(tmp_path, monkeypatch):
  from goalnet_jax import windows
  boxes = h.walking_boxes(70, x0=1, y0=2, dx=0.5)
  root = _root(tmp_path, [h.track_xml('0_1_1', range(70), boxes)])
  parses = []
  load = jaad.load_windows
  monkeypatch.setattr(jaad, 'load_windows', lambda *args: parses.append(args) or load(*args))
  first = windows.annotation_split('jaad', str(root), 'train')
  assert windows.annotation_split('jaad', str(root / '.'), 'train') is first
  assert len(parses) == 1
  with pytest.raises(ValueError, match='read-only'):
    first.boxes[0, 0, 0] = 0.0  # shared with every later caller
  xml = root / 'annotations' / 'video_0001.xml'
  xml.write_text(h.annotation_xml([h.track_xml('0_1_1', range(70), boxes + 1)], width=96,
                                  height=64))
  changed = windows.annotation_split('jaad', str(root), 'train')
  assert len(parses) == 2
  np.testing.assert_array_equal(changed.boxes[0], boxes[:60] + 1)
