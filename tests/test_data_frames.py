"""Scene frames from OpenCV-written clips and extracted-frame folders."""

from __future__ import annotations

import cv2
import pytest

from data_prep import common, frames
from data_prep import testing as h

WIDTH, HEIGHT = 96, 64


@pytest.fixture(scope='module')
def clip(tmp_path_factory):
  return h.write_clip(tmp_path_factory.mktemp('clips') / 'video_0001.mp4', 120,
                      width=WIDTH, height=HEIGHT)


def test_clip_frames_are_the_requested_ones(clip):
  got = list(frames.read_frames(clip, [77, 5, 3, 119, 3]))
  assert [f for f, _ in got] == [3, 5, 77, 119]
  assert [h.read_index(image) for _, image in got] == [3, 5, 77, 119]
  assert got[0][1].shape == (HEIGHT, WIDTH, 3)


def test_clip_too_short(clip):
  with pytest.raises(common.DatasetError, match=r'video_0001\.mp4: ends after 120 frames, '
                                                'frame 130 is needed'):
    list(frames.read_frames(clip, [2, 130]))


def test_frame_folder_layout(tmp_path):
  folder = tmp_path / 'images' / 'set02' / 'video_0004'
  folder.mkdir(parents=True)
  for i in (0, 9, 41):
    cv2.imwrite(str(folder / f'{i:05d}.png'), h.frame_image(i, width=WIDTH, height=HEIGHT))
  source = frames.find_source(tmp_path / 'images', 'video_0004', 'set02')
  assert source == folder
  assert [(f, h.read_index(im)) for f, im in frames.read_frames(source, [41, 9])] == [
      (9, 9), (41, 41)]
  with pytest.raises(common.DatasetError, match='no image for frame 10'):
    list(frames.read_frames(source, [10]))


def test_find_source_layouts(tmp_path, clip):
  assert frames.find_source(clip.parent, 'video_0001') == clip
  pie_clip = h.write_clip(tmp_path / 'set03' / 'video_0002.mp4', 2, width=WIDTH, height=HEIGHT)
  assert frames.find_source(tmp_path, 'video_0002', 'set03') == pie_clip
  with pytest.raises(common.DatasetError, match=r'video_0009\.mp4: clip not found'):
    frames.find_source(tmp_path, 'video_0009')


def test_scene_jpegs_resize_and_encode(clip):
  scenes = frames.scene_jpegs(clip.parent, 'video_0001', '', [14, 60, 14], 0.5, (HEIGHT, WIDTH))
  assert sorted(scenes) == [14, 60]
  for frame, data in scenes.items():
    image = frames.decode_jpeg(data)
    assert image.shape == (HEIGHT // 2, WIDTH // 2, 3)
    assert h.read_index(image) == frame
  with pytest.raises(common.DatasetError, match='the annotations say 1920x1080'):
    frames.scene_jpegs(clip.parent, 'video_0001', '', [1], 0.5, (1080, 1920))
