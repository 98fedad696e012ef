"""A synthetic driving video and its tracks in the MOT-Challenge format, for trying the stream.

One seeded scene of ``data_prep.synthetic`` (the test-split video with the most pedestrians),
rendered frame by frame at ``--scale`` of 1920x1080 (960x540 by default, so the stream's image
size conversion is exercised) and written as ``video.mp4`` (30 fps, mp4v) with ``tracks.txt``:
every pedestrian's boxes while it is fully in view, in the video's pixels, with a seeded
fraction of detections dropped the way a real tracker misses some (the stream fills short
gaps)::

  python -m goalnet_jax.stream_demo --out demo [--frames 150] [--scale 0.5] [--seed 0]
  python -m goalnet_jax.stream --checkpoint checkpoints/jaad_trajectory_only \\
      --tracks demo/tracks.txt --video demo/video.mp4 --out demo/annotated.mp4
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
from typing import Sequence

import cv2
import numpy as np
import tqdm

from data_prep import synthetic
from goalnet_jax import tracks


def write_demo(out_dir: str | pathlib.Path, *, num_frames: int = 150, scale: float = 0.5,
               seed: int = 0, drop: float = 0.03) -> tuple[pathlib.Path, pathlib.Path]:
  """Writes ``video.mp4`` and ``tracks.txt`` under ``out_dir``; returns their paths."""
  videos = synthetic.generate('test', seed=seed)[1].values()
  video = max(videos, key=lambda v: len(v.pedestrians))
  video = dataclasses.replace(video, num_frames=num_frames)
  out_dir = pathlib.Path(out_dir)
  out_dir.mkdir(parents=True, exist_ok=True)
  rng = np.random.default_rng(seed)
  lines = []
  for track_id, ped in enumerate(video.pedestrians, 1):
    frames, boxes = synthetic.pedestrian_boxes(video, ped)
    kept = rng.uniform(size=len(frames)) >= drop
    lines += [(frame + 1, track_id, box * scale) for frame, box in
              zip(frames[kept], boxes[kept])]
  lines.sort(key=lambda line: line[:2])
  tracks_path = out_dir / 'tracks.txt'
  tracks_path.write_text(''.join(tracks.format_mot_line(*line) + '\n' for line in lines))
  first = synthetic.render(video, 0, scale)
  video_path = out_dir / 'video.mp4'
  writer = cv2.VideoWriter(str(video_path), cv2.VideoWriter_fourcc(*'mp4v'), synthetic.FPS,
                           (first.shape[1], first.shape[0]))
  if not writer.isOpened():
    raise OSError(f'{video_path}: OpenCV cannot write an mp4v video')
  try:
    for frame in tqdm.trange(num_frames, desc='render', unit='frame'):
      writer.write(first if frame == 0 else synthetic.render(video, frame, scale))
  finally:
    writer.release()
  return video_path, tracks_path


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--out', required=True, help='folder for video.mp4 and tracks.txt')
  parser.add_argument('--frames', type=int, default=150, help='length of the video (30 fps)')
  parser.add_argument('--scale', type=float, default=0.5, help='of the 1920x1080 frame')
  parser.add_argument('--seed', type=int, default=0)
  parser.add_argument('--drop', type=float, default=0.03,
                      help='fraction of detections left out of the tracks')
  args = parser.parse_args(argv)
  if args.frames < 1 or not 0 < args.scale <= 1 or not 0 <= args.drop < 1:
    print('error: need --frames >= 1, 0 < --scale <= 1 and 0 <= --drop < 1', file=sys.stderr)
    return 2
  try:
    video_path, tracks_path = write_demo(args.out, num_frames=args.frames, scale=args.scale,
                                         seed=args.seed, drop=args.drop)
  except OSError as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  print(f'wrote {video_path} and {tracks_path}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
