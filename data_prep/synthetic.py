"""A seeded, download-free stand-in for JAAD: first-person driving scenes drawn with OpenCV.

Each synthetic "video" is a road seen from a camera 1.5 m above the ground, with
sidewalks on both sides and a zebra crossing. Pedestrians walk along the sidewalks or across
the crossing (never elsewhere), so the scene tells where a pedestrian can go.

Motion is not constant-velocity over the 1.5 s horizon, but its trend shows in the 0.5 s
observed. Most videos are an approach to the crossing: the ego vehicle (6-14 m/s) brakes to a
stop in front of it within 0.8-2 s, so image motion (the outward sweep of near pedestrians from
the vanishing point, growing boxes) is fast and visibly slowing in the observation and ends in
a stop that constant velocity overshoots; the others drive on at a slowly changing speed, where
perspective makes the sweep accelerate as pedestrians get nearer. The road may bend (the view
turns with the distance driven). Pedestrians walk up to the kerb and stop there, wait at it,
set off across the zebra from a standstill, or walk along a sidewalk at a slowly changing pace.

Boxes live in JAAD's 1920x1080 original-pixel frame and are cut into windows by the same 60/7
rule (``data_prep.common``); the scene of a window (its frame 14) is rendered directly at the
stored resolution ``geometry.scaled_size(1080, 1920, scale)``.

Splits draw disjoint videos from seeds derived from ``(seed, split)``.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from data_prep import common
from goalnet_jax import geometry

SPLITS = ('train', 'val', 'test')
IMAGE_SIZE = geometry.JAAD_IMAGE_SIZE
DEFAULT_SIZE = 48  # training videos (~750 windows); val and test get a fifth each (~100, ~170)
FPS = 30.0
FOCAL = 1400.0  # px, a ~69 degree horizontal field of view at 1920 px
CAMERA_HEIGHT = 1.5  # m
MIN_DEPTH = 4.0  # m, nearer pedestrians leave the bottom of the frame
FAR_DEPTH = 250.0  # m, where the drawn road ends
MAX_WALK_SPEED = 2.0  # m/s
MAX_EGO_SPEED = 14.0  # m/s
_SPLIT_OFFSET = {'train': 0, 'val': 1, 'test': 2}


@dataclasses.dataclass(frozen=True)
class Pedestrian:
  """A walker in world coordinates: X lateral (m, right positive), Z forward (m)."""
  ped_id: str
  x0: float
  z0: float
  dx: float  # unit walking direction (dx, dz)
  dz: float
  speed: float  # m/s at frame 0
  accel: float  # m/s^2 along the direction; the speed stays in [0, MAX_WALK_SPEED]
  height: float  # m
  color: tuple[int, int, int]  # BGR


@dataclasses.dataclass(frozen=True)
class Video:
  """Scene and ego-motion parameters of one synthetic video."""
  video_id: str
  num_frames: int
  horizon: float  # px, row of the horizon
  vanish_x: float  # px, column of the vanishing point at frame 0
  curvature: float  # rad/m, heading change per metre driven at frame 0 (a turn)
  curvature_rate: float  # rad/m^2, how the turn tightens
  ego_speed: float  # m/s at frame 0
  ego_accel: float  # m/s^2; the speed stays in [0, MAX_EGO_SPEED]
  road_half: float  # m
  sidewalk: float  # m
  crossing_z: float  # m, near edge of the crossing at frame 0
  ground_color: tuple[int, int, int]
  pedestrians: tuple[Pedestrian, ...]


def _video(rng: np.random.Generator, video_id: str) -> Video:
  road_half = rng.uniform(3.5, 7.0)
  sidewalk = rng.uniform(2.5, 4.5)
  ego_speed = rng.uniform(6.0, 14.0)
  if rng.uniform() < 0.7:  # brakes to a stop before the crossing within 0.8-2 s
    stop_time = rng.uniform(0.8, 2.0)
    ego_accel = -ego_speed / stop_time
    crossing_z = ego_speed * stop_time / 2.0 + rng.uniform(6.0, 15.0)
  else:  # drives on, slowly speeding up or slowing down
    ego_accel = rng.uniform(-1.0, 1.0)
    crossing_z = rng.uniform(40.0, 70.0)
  num_frames = int(rng.integers(61, 100))
  pedestrians = []
  for k in range(int(rng.integers(4, 9))):
    side = rng.choice([-1.0, 1.0])
    kind = rng.choice(['kerb', 'wait', 'cross', 'sidewalk'], p=[0.4, 0.1, 0.15, 0.35])
    kerb_x = side * (road_half + 0.3)
    z0 = crossing_z + rng.uniform(0.5, 2.5)
    if kind == 'kerb':  # walks up to the kerb at the crossing and stops there
      stop = rng.uniform(1.0, 3.0)  # m to the kerb
      x0, dx, dz = kerb_x + side * stop, -side, 0.0
      speed = rng.uniform(1.0, 1.8)
      accel = -speed ** 2 / (2.0 * stop)
    elif kind == 'wait':  # stands at the kerb
      x0, dx, dz, speed, accel = kerb_x + side * rng.uniform(0.0, 0.5), -side, 0.0, 0.0, 0.0
    elif kind == 'cross':  # sets off from the kerb across the zebra
      x0, dx, dz = kerb_x, -side, 0.0
      speed, accel = 0.0, rng.uniform(0.6, 1.5)
    else:  # walks along a sidewalk, towards or away from the camera, at a changing pace
      x0 = side * (road_half + rng.uniform(0.5, sidewalk - 0.5))
      z0 = rng.uniform(10.0, 50.0)
      dx, dz = 0.0, rng.choice([-1.0, 1.0])
      speed = rng.uniform(0.9, 1.7)
      accel = rng.uniform(-0.6, 0.4)
    pedestrians.append(Pedestrian(
        ped_id=f'{video_id}_{k}', x0=x0, z0=z0, dx=dx, dz=dz, speed=speed, accel=accel,
        height=rng.uniform(1.5, 1.9),
        color=tuple(int(c) for c in rng.integers(30, 230, size=3))))
  return Video(
      video_id=video_id, num_frames=num_frames,
      horizon=rng.uniform(0.40, 0.50) * IMAGE_SIZE[0],
      vanish_x=rng.uniform(0.40, 0.60) * IMAGE_SIZE[1],
      curvature=rng.uniform(-0.005, 0.005), curvature_rate=rng.uniform(-0.001, 0.001),
      ego_speed=ego_speed, ego_accel=ego_accel,
      road_half=road_half, sidewalk=sidewalk, crossing_z=crossing_z,
      ground_color=tuple(int(c) for c in rng.integers((40, 90, 50), (90, 150, 110))),  # grass
      pedestrians=tuple(pedestrians))


def travel(speed: float, accel: float, max_speed: float, t: np.ndarray | float) -> np.ndarray:
  """Distance covered after t seconds from ``speed`` at constant ``accel``, the speed clipped
  to [0, max_speed] (a walker or car that stops stays stopped)."""
  if accel > 0:
    limit = (max_speed - speed) / accel
  elif accel < 0:
    limit = speed / -accel
  else:
    limit = np.inf
  t = np.asarray(t, np.float64)
  moving = np.minimum(t, max(limit, 0.0))
  end_speed = np.clip(speed + accel * moving, 0.0, max_speed)
  return speed * moving + 0.5 * accel * moving ** 2 + end_speed * (t - moving)


def ego_travel(video: Video, t: np.ndarray | float) -> np.ndarray:
  """Metres the camera has driven forward by frame t."""
  return travel(video.ego_speed, video.ego_accel, MAX_EGO_SPEED, np.asarray(t) / FPS)


def pedestrian_position(ped: Pedestrian, t: np.ndarray | float
                        ) -> tuple[np.ndarray, np.ndarray]:
  """World ground position (x, z) of a walker at frame t."""
  walked = travel(ped.speed, ped.accel, MAX_WALK_SPEED, np.asarray(t) / FPS)
  return ped.x0 + ped.dx * walked, ped.z0 + ped.dz * walked


def _project(video: Video, x: np.ndarray, z: np.ndarray, t: np.ndarray | float):
  """Image (u, v) in original pixels of ground points (x, z) seen at frame t."""
  driven = ego_travel(video, t)
  depth = z - driven
  # Small-angle yaw: turning shifts the whole view sideways by FOCAL * yaw.
  yaw = video.curvature * driven + 0.5 * video.curvature_rate * driven ** 2
  u = video.vanish_x + FOCAL * yaw + FOCAL * x / depth
  v = video.horizon + FOCAL * CAMERA_HEIGHT / depth
  return u, v, depth


def pedestrian_boxes(video: Video, ped: Pedestrian) -> tuple[np.ndarray, np.ndarray]:
  """Frames (T,) and boxes (T, 4) of the longest run in which the walker is fully in view."""
  t = np.arange(video.num_frames, dtype=np.float64)
  u, v, depth = _project(video, *pedestrian_position(ped, t), t)
  height = FOCAL * ped.height / np.maximum(depth, 1e-6)
  boxes = np.stack([u - 0.19 * height, v - height, u + 0.19 * height, v], axis=-1)
  visible = ((depth > MIN_DEPTH) & (boxes[:, 0] >= 0) & (boxes[:, 1] >= 0)
             & (boxes[:, 2] <= IMAGE_SIZE[1]) & (boxes[:, 3] <= IMAGE_SIZE[0]))
  best, start = (0, 0), None
  for i, ok in enumerate(np.append(visible, False)):  # longest run of True
    if ok and start is None:
      start = i
    elif not ok and start is not None:
      best, start = max(best, (i - start, start)), None
  length, first = best
  return np.arange(first, first + length), np.round(boxes[first:first + length], 2)


def generate(split: str, *, size: int = DEFAULT_SIZE, seed: int = 0
             ) -> tuple[common.Windows, dict[str, Video]]:
  """Windows of a split and the videos they come from (keyed by video id)."""
  if split not in SPLITS:
    raise common.DatasetError(f'unknown synthetic split {split!r} (expected one of {SPLITS})')
  if size < 1:
    raise common.DatasetError(f'synthetic size must be at least 1, got {size}')
  num_videos = size if split == 'train' else max(1, size // 5)
  rng = np.random.default_rng([seed, _SPLIT_OFFSET[split]])
  videos, tracks = {}, []
  for i in range(num_videos):
    video = _video(rng, f'{split}_{i:04d}')
    videos[video.video_id] = video
    for ped in video.pedestrians:
      frames, boxes = pedestrian_boxes(video, ped)
      tracks.append(common.Track(video_id=video.video_id, set_id='', ped_id=ped.ped_id,
                                 frames=frames, boxes=boxes, image_size=IMAGE_SIZE))
  windows = common.make_windows(tracks)
  return common.check_not_empty(windows, f'synthetic split {split!r} (size {size})'), videos


def load_windows(split: str, *, size: int = DEFAULT_SIZE, seed: int = 0) -> common.Windows:
  """The windows of a synthetic split (see ``data_prep.common.Windows``)."""
  return generate(split, size=size, seed=seed)[0]


def _fill_ground(image, video: Video, t: float, x_range, z_range, color, scale: float) -> None:
  xs = np.array([x_range[0], x_range[1], x_range[1], x_range[0]])
  zs = np.array([z_range[0], z_range[0], z_range[1], z_range[1]]) + ego_travel(video, t)
  u, v, _ = _project(video, xs, zs, t)
  points = np.round(np.stack([u, v], -1) * scale * 16).astype(np.int32)
  cv2.fillPoly(image, [points], color, lineType=cv2.LINE_AA, shift=4)


def render(video: Video, frame: int, scale: float) -> np.ndarray:
  """BGR uint8 scene at ``frame``, of size ``geometry.scaled_size(1080, 1920, scale)``."""
  height, width = geometry.scaled_size(*IMAGE_SIZE, scale)
  image = np.empty((height, width, 3), np.uint8)
  horizon = int(round(video.horizon * scale))
  image[:horizon] = (215, 180, 140)  # sky
  image[horizon:] = video.ground_color
  near = MIN_DEPTH / 2  # depths relative to the camera
  half, walk = video.road_half, video.sidewalk
  _fill_ground(image, video, frame, (-half, half), (near, FAR_DEPTH), (70, 70, 70), scale)
  for side in (-1.0, 1.0):
    xs = sorted((side * half, side * (half + walk)))
    _fill_ground(image, video, frame, xs, (near, FAR_DEPTH), (160, 165, 170), scale)
  driven = float(ego_travel(video, frame))
  dashes = np.arange(0.0, FAR_DEPTH, 6.0) - driven % 6.0
  for z in dashes[dashes > near]:
    _fill_ground(image, video, frame, (-0.08, 0.08), (z, z + 3.0), (230, 230, 230), scale)
  zc = video.crossing_z - driven
  if zc + 3.0 > near:
    for x in np.arange(-half, half, 1.0):
      _fill_ground(image, video, frame, (x + 0.1, x + 0.6), (max(zc, near), zc + 3.0),
                   (245, 245, 245), scale)
  walkers = []
  for ped in video.pedestrians:
    u, v, depth = _project(video, *pedestrian_position(ped, frame), frame)
    if depth > MIN_DEPTH / 2:
      walkers.append((depth, u, v, FOCAL * ped.height / depth, ped.color))
  for depth, u, v, h, color in sorted(walkers, reverse=True):  # far ones first
    u, v, h = u * scale, v * scale, h * scale
    body = np.round(np.array([[u - 0.15 * h, v - 0.82 * h], [u + 0.15 * h, v]]) * 16)
    cv2.rectangle(image, tuple(body[0].astype(int)), tuple(body[1].astype(int)), color, -1,
                  lineType=cv2.LINE_AA, shift=4)
    head = np.round(np.array([u, v - 0.9 * h]) * 16).astype(int)
    cv2.circle(image, tuple(head), int(round(0.09 * h * 16)), (60, 90, 180), -1,
               lineType=cv2.LINE_AA, shift=4)
  return image
