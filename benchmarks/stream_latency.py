"""Per-frame latency of ``goalnet_jax.stream.StreamingPredictor`` with a trained model.

For each mode (``deterministic``: GoalNet's one future, the soft-argmax goal decoded through
its trajectory decoder; ``k20``: GoalNet's 20 futures with TTST; ``det``: GoalNet-Det's one
future, one U-Net pass, from ``--det-checkpoint``) and each number of active tracks, a fresh
stream is fed walking pedestrians (straight lines across a 1920x1080 frame at 30 fps) frame by
frame. The frames before the tracks cover
the 15 observed steps are not timed, nor is the first predicting frame (it compiles the padded
batch size: reported as ``first_frame_s``); then ``frames`` frames are timed, each a whole
``update`` call (bookkeeping, resampling, the jitted prediction, the conversion back), by wall
clock and by the process's CPU time. All cases run in one process, one after the other, so
their ratios are comparable; how busy the machine was (the load average, and the cores that
other processes kept busy, from /proc/stat) is recorded with them::

  python -m benchmarks.stream_latency [--checkpoint checkpoints/jaad_trajectory_only] \\
      [--det-checkpoint checkpoints/jaad_det] [--tracks 1,8,32] \\
      [--modes deterministic,k20,det] [--frames 5] [--out DIR]

Results: ``DIR/results.json`` and ``DIR/results.md`` (default benchmarks/results/stream_latency).
"""

from __future__ import annotations

import argparse
import datetime
import os
import pathlib
import platform
import shlex
import statistics
import sys
import time
from typing import Any, Sequence

import numpy as np

from benchmarks import report

ROOT = pathlib.Path(__file__).resolve().parents[1]
DEFAULT_CHECKPOINT = ROOT / 'checkpoints' / 'jaad_trajectory_only'
DEFAULT_DET_CHECKPOINT = ROOT / 'checkpoints' / 'jaad_det'
DEFAULT_OUT = pathlib.Path(__file__).resolve().parent / 'results' / 'stream_latency'
# mode -> (whose checkpoint: GoalNet's or GoalNet-Det's, StreamingPredictor options)
MODES = {'deterministic': ('goalnet', {'deterministic': True}),
         'k20': ('goalnet', {'num_samples': 20}),
         'det': ('det', {})}


def walking_boxes(count: int, frame: int) -> dict[int, tuple[float, ...]]:
  """``count`` pedestrians at ``frame`` (30 fps), spread over a 1920x1080 frame, walking."""
  i = np.arange(count)
  x = 100 + (i * 457) % 1600 + (1.0 + i % 5) * frame
  y = 350 + (i * 131) % 450 + 0.2 * frame
  height = 120 + (i * 37) % 150
  return {int(n): (x[n], y[n], x[n] + 0.4 * height[n], y[n] + height[n]) for n in i}


def _busy_jiffies() -> int | None:
  """Busy CPU time of the whole machine in clock ticks (None where /proc/stat is missing)."""
  try:
    fields = [int(v) for v in pathlib.Path('/proc/stat').read_text().split('\n')[0].split()[1:]]
  except OSError:
    return None
  idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
  return sum(fields[:8]) - idle


def time_case(predictor, mode: str, count: int, frames: int) -> dict[str, Any]:
  """One stream of ``count`` tracks: the first predicting frame, then ``frames`` timed."""
  from goalnet_jax import stream, tracks
  s = stream.StreamingPredictor(predictor, **MODES[mode][1])
  wall, cpu = [], []
  for frame in range(tracks.OBSERVED_STEPS + frames):
    start, start_cpu = time.perf_counter(), time.process_time()
    out = s.update(frame, walking_boxes(count, frame))
    wall.append(time.perf_counter() - start)
    cpu.append(time.process_time() - start_cpu)
    assert len(out) == (count if frame >= tracks.OBSERVED_STEPS - 1 else 0)
  # Frame 14 is the first with 15 boxes: it compiles the padded batch size (fresh process).
  first_frame_s = wall[tracks.OBSERVED_STEPS - 1]
  wall, cpu = wall[tracks.OBSERVED_STEPS:], cpu[tracks.OBSERVED_STEPS:]
  return {'mode': mode, 'tracks': count, 'num_samples': s.num_samples,
          'batch': stream.padded_batch_size(count, s.batch_sizes),
          'first_frame_s': first_frame_s, 'frame_ms': 1e3 * statistics.median(wall),
          'frame_ms_min': 1e3 * min(wall), 'frame_cpu_ms': 1e3 * statistics.median(cpu),
          'frames_timed': len(wall), 'times_ms': [1e3 * t for t in wall]}


def run(checkpoint: str | pathlib.Path = DEFAULT_CHECKPOINT, *,
        det_checkpoint: str | pathlib.Path = DEFAULT_DET_CHECKPOINT,
        track_counts: Sequence[int] = (1, 8, 32),
        modes: Sequence[str] = ('deterministic', 'k20'), frames: int = 5) -> dict[str, Any]:
  """Times every (mode, track count) case in this process; returns the results as a dict."""
  import jax
  import tqdm
  from goalnet_jax import predictor as predictors
  unknown = sorted(set(modes) - set(MODES))
  if unknown:
    raise ValueError(f'modes: unknown {unknown} (known: {", ".join(MODES)})')
  paths = {'goalnet': checkpoint, 'det': det_checkpoint}
  loaded = {kind: predictors.Predictor(paths[kind]) for kind in {MODES[m][0] for m in modes}}
  load_before, busy_before = os.getloadavg(), _busy_jiffies()
  start, start_cpu = time.perf_counter(), time.process_time()
  cases = [time_case(loaded[MODES[mode][0]], mode, count, frames)
           for mode, count in tqdm.tqdm([(m, n) for m in modes for n in track_counts],
                                        desc='stream latency', unit='case')]
  wall, own_cpu = time.perf_counter() - start, time.process_time() - start_cpu
  busy_after = _busy_jiffies()
  others = None
  if busy_before is not None and busy_after is not None:
    ticks = os.sysconf('SC_CLK_TCK')
    others = max(0.0, ((busy_after - busy_before) / ticks - own_cpu) / wall)
  return {
      'date': datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds'),
      'command': 'python -m benchmarks.stream_latency ' + shlex.join(sys.argv[1:]),
      'checkpoint': str(checkpoint), 'device': str(jax.devices()[0]),
      'det_checkpoint': str(det_checkpoint) if 'det' in loaded else None,
      'cpu_count': os.cpu_count(), 'machine': platform.machine(),
      'jax_version': jax.__version__, 'frames_timed': frames,
      'load_average_before': list(load_before), 'load_average_after': list(os.getloadavg()),
      'other_processes_busy_cores': others, 'wall_s': wall, 'cases': cases}


def markdown(result: dict[str, Any]) -> str:
  """The latency table of a ``run`` result."""
  others = result['other_processes_busy_cores']
  lines = [
      f"Per-frame latency of `StreamingPredictor.update` ({result['device']}, "
      f"{result['cpu_count']} cores, {result['date']}; median of {result['frames_timed']} "
      'frames after the first; `first frame` includes compiling the padded batch size).',
      '',
      f"Machine: load average {result['load_average_before'][0]:.1f} before, "
      f"{result['load_average_after'][0]:.1f} after; other processes kept "
      + ('an unknown number of' if others is None else f'{others:.2f}')
      + ' cores busy on average during the run.',
      '', '']
  rows = [[case['mode'], case['tracks'], case['batch'], case['num_samples'],
           f"{case['frame_ms']:,.0f}", f"{case['frame_cpu_ms']:,.0f}",
           f"{case['frame_ms'] / case['tracks']:,.0f}", f"{case['first_frame_s']:.1f} s"]
          for case in result['cases']]
  return '\n'.join(lines) + report.table(
      ['mode', 'tracks', 'batch', 'K', 'ms / frame', 'CPU ms / frame', 'ms / track',
       'first frame'], rows)


def _ints(text: str) -> tuple[int, ...]:
  values = tuple(int(v) for v in text.split(','))
  if not values or min(values) < 1:
    raise argparse.ArgumentTypeError(f'expected positive integers, got {text!r}')
  return values


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--checkpoint', default=str(DEFAULT_CHECKPOINT),
                      help="GoalNet's, for the deterministic and k20 modes")
  parser.add_argument('--det-checkpoint', default=str(DEFAULT_DET_CHECKPOINT),
                      help="GoalNet-Det's, for the det mode")
  parser.add_argument('--tracks', type=_ints, default=(1, 8, 32), help='active track counts')
  parser.add_argument('--modes', default='deterministic,k20',
                      help=f'comma-separated, of {", ".join(MODES)}')
  parser.add_argument('--frames', type=int, default=5, help='timed frames per case')
  parser.add_argument('--out', default=str(DEFAULT_OUT))
  args = parser.parse_args(argv)
  if args.frames < 1:
    print('error: --frames must be >= 1', file=sys.stderr)
    return 2
  try:
    result = run(args.checkpoint, det_checkpoint=args.det_checkpoint, track_counts=args.tracks,
                 modes=args.modes.split(','), frames=args.frames)
  except ValueError as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  json_path, markdown_path = report.write_results(args.out, result, markdown(result))
  print(markdown(result))
  print(f'wrote {json_path} and {markdown_path}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
