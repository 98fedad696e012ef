"""The native (AMX-tile) convolution against XLA's, per direction, against this CPU's peaks.

``python -m benchmarks.native_conv`` times the forward pass, the input gradient and the weight
gradient of the trajectory module's 3x3 convolutions (batch 8 at the 1/16 canvas 96x128: 32->32,
65->32, 64->64; 32->32 at the paper's 480x288) on three paths: XLA float32, XLA with bf16
operands and float32 accumulation (``native_conv.xla_conv2d``), and ``native_conv.conv2d`` on
one and on two threads (its weight gradient also as XLA dots, ``weight_grad='dot'``). In the
same run it measures the machine's dense peaks: a 2048^3 float32 dot and the same dot with
bf16 operands and float32 accumulation. Paths alternate order round by round so that a change
of load hits all alike; each figure is the median over rounds of the per-round median, with the
rounds' range. GFLOP/s count the nominal 2*N*H*W*9*Cin*Cout, not the channel padding.

``--train-step`` adds the trajectory module's training step at 1/16 and batch 8
(``benchmarks.cases.train_case``) in float32, in bfloat16 on XLA's convolutions
(``GOALNET_NATIVE_CONV=xla``) and in bfloat16 with the model's stride-1 1x1/3x3 convolutions on
the native path (``goalnet_jax.layers.NativeConv``), alternating round by round.

Where the CPU has no AMX the native rows run the emulated tiles (``backend='emulated'``): they
check the kernel's logic and its thread split, and are no measure of the AMX path's speed.
Results: ``results.json`` and ``results.md`` in ``--out`` (default
``benchmarks/results/native_conv``).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import report, timing
from goalnet_jax import native_conv

DEFAULT_OUT = pathlib.Path(__file__).resolve().parent / 'results' / 'native_conv'
# name -> (N, H, W, in channels, out channels), all 3x3.
CASES = {
    '96x128 32->32': (8, 96, 128, 32, 32),
    '96x128 65->32': (8, 96, 128, 65, 32),
    '96x128 64->64': (8, 96, 128, 64, 64),
    '288x480 32->32': (8, 288, 480, 32, 32),
}
DIRECTIONS = ('forward', 'input_grad', 'weight_grad')
PEAK_N = 2048


def xla_f32_conv(x: jax.Array, kernel: jax.Array) -> jax.Array:
  return jax.lax.conv_general_dilated(x, kernel, (1, 1), 'SAME',
                                      dimension_numbers=('NHWC', 'HWIO', 'NHWC'))


def paths(backend: str) -> dict[str, tuple[Callable[..., jax.Array], Any]]:
  """Path name -> (convolution, operand dtype)."""
  native = lambda threads, weight_grad='native': (
      lambda x, k: native_conv.conv2d(x, k, backend=backend, threads=threads,
                                      weight_grad=weight_grad))
  return {
      'xla_f32': (xla_f32_conv, jnp.float32),
      'xla_bf16': (native_conv.xla_conv2d, jnp.bfloat16),
      f'{backend}_1thread': (native(1), jnp.bfloat16),
      f'{backend}_2threads': (native(2), jnp.bfloat16),
      f'{backend}_2threads_dot_wgrad': (native(2, 'dot'), jnp.bfloat16),
  }


def direction_fn(conv: Callable[..., jax.Array], direction: str) -> Callable[..., jax.Array]:
  if direction == 'forward':
    return lambda x, k, ct: conv(x, k)
  if direction == 'input_grad':
    return lambda x, k, ct: jax.vjp(lambda x: conv(x, k), x)[1](ct)[0]
  return lambda x, k, ct: jax.vjp(lambda k: conv(x, k), k)[1](ct)[0]


def operands(shape: tuple[int, ...], dtype: Any) -> tuple[jax.Array, ...]:
  n, h, w, c, o = shape
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=(n, h, w, c)), dtype)
  kernel = jnp.asarray(rng.normal(size=(3, 3, c, o)) * 0.05, dtype)
  cotangent = jnp.asarray(rng.normal(size=(n, h, w, o)), jnp.float32)
  return x, kernel, cotangent


def dot_peaks(iters: int) -> dict[str, float]:
  """GFLOP/s of a PEAK_N^3 dot: float32, and bf16 operands with float32 accumulation."""
  keys = jax.random.split(jax.random.key(0))
  peaks = {}
  for name, dtype in (('f32_dot', jnp.float32), ('bf16_dot_f32_acc', jnp.bfloat16)):
    a, b = (jax.random.normal(k, (PEAK_N, PEAK_N), dtype) for k in keys)
    dot = lambda a, b: jax.lax.dot(a, b, preferred_element_type=jnp.float32)
    result = timing.measure(dot, (a, b), iters=iters)
    peaks[name] = 2 * PEAK_N ** 3 / result.min_s / 1e9
  return peaks


def native_calls(fn: Callable[..., Any], args: tuple[Any, ...]) -> int:
  """How many native custom calls survive in the compiled executable (dead ones are removed)."""
  text = jax.jit(fn).lower(*args).compile().as_text()
  return text.count('custom_call_target="goalnet_tile_conv')


def benchmark(case_names: list[str], backend: str, rounds: int, iters: int) -> dict[str, Any]:
  load_before = list(os.getloadavg())
  started = time.time()
  peaks = [dot_peaks(iters=5)]
  all_paths = paths(backend)
  rows = []
  for case in case_names:
    shape = CASES[case]
    n, h, w, c, o = shape
    gflop = 2 * n * h * w * 9 * c * o / 1e9
    for direction in DIRECTIONS:
      names = [p for p in all_paths if direction == 'weight_grad' or not p.endswith('dot_wgrad')]
      times: dict[str, list[float]] = {p: [] for p in names}
      calls = {}
      for r in range(rounds):
        for path in (names if r % 2 == 0 else names[::-1]):
          conv, dtype = all_paths[path]
          fn = direction_fn(conv, direction)
          args = operands(shape, dtype)
          if r == 0:
            calls[path] = native_calls(fn, args)
          times[path].append(timing.measure(fn, args, iters=iters).median_s)
        print(f'{case} {direction} round {r + 1}/{rounds} done', file=sys.stderr, flush=True)
      for path in names:
        medians = times[path]
        rows.append({'case': case, 'shape': list(shape), 'direction': direction, 'path': path,
                     'gflop': gflop, 'median_s': statistics.median(medians),
                     'round_medians_s': medians, 'native_custom_calls': calls[path],
                     'gflops_per_s': gflop / statistics.median(medians),
                     'gflops_per_s_range': [gflop / max(medians), gflop / min(medians)]})
  peaks.append(dot_peaks(iters=5))
  return {
      'backend': backend, 'amx': native_conv.resolve_backend('amx') == 'amx',
      'cpu': _cpu_name(), 'jax': jax.__version__, 'rounds': rounds, 'iters': iters,
      'load_average_before': load_before, 'load_average_after': list(os.getloadavg()),
      'wall_s': time.time() - started,
      'peaks_gflops_per_s': {k: max(p[k] for p in peaks) for k in peaks[0]},
      'peaks_start_end': peaks, 'rows': rows,
  }


def train_worker(dtype: str, iters: int) -> dict[str, Any]:
  """One train-step measurement in this process (``GOALNET_NATIVE_CONV`` set by the parent)."""
  from benchmarks import cases
  from goalnet_jax import layers
  measured = cases.train_case('trajectory', 'reduced', 8, dtype=dtype, iters=iters)
  measured['native_convolutions'] = isinstance(layers.conv(8, 3, dtype=dtype),
                                               layers.NativeConv)
  return measured


def train_steps(backend: str, rounds: int, iters: int) -> list[dict[str, Any]]:
  """Samples/s of the 1/16 batch-8 trajectory train step: float32, bf16 on XLA, bf16 native.

  Each measurement runs in a fresh process: the train step is jitted and cached per model, so
  one process would reuse the first trace whatever the convolution backend.
  """
  settings = [('float32', 'xla'), ('bfloat16', 'xla'), ('bfloat16', backend)]
  runs: dict[tuple[str, str], list[dict[str, Any]]] = {s: [] for s in settings}
  for r in range(rounds):
    for dtype, convs in (settings if r % 2 == 0 else settings[::-1]):
      env = dict(os.environ, **{native_conv.BACKEND_ENV: convs})
      out = subprocess.run([sys.executable, '-m', 'benchmarks.native_conv', '--train-worker',
                            dtype, '--iters', str(iters)],
                           env=env, check=True, capture_output=True, text=True)
      runs[dtype, convs].append(json.loads(out.stdout.strip().splitlines()[-1]))
      print(f'train step {dtype} ({convs}) round {r + 1}/{rounds} done', file=sys.stderr,
            flush=True)
  rows = []
  for (dtype, convs), measured in runs.items():
    rates = [m['samples_per_s'] for m in measured]
    rows.append({'dtype': dtype, 'convolutions': convs,
                 'native_convolutions': measured[0]['native_convolutions'],
                 'samples_per_s': statistics.median(rates), 'round_samples_per_s': rates,
                 'compile_s': [m['compile_s'] for m in measured],
                 'gflops_per_s': statistics.median(m['gflops_per_s'] for m in measured)})
  return rows


def _cpu_name() -> str:
  try:
    with open('/proc/cpuinfo') as cpuinfo:
      for line in cpuinfo:
        if line.startswith('model name'):
          return line.split(':', 1)[1].strip()
  except OSError:
    pass
  return 'unknown'


def markdown(result: dict[str, Any]) -> str:
  peaks = result['peaks_gflops_per_s']
  path_names = list(dict.fromkeys(row['path'] for row in result['rows']))
  header = ['case (batch 8, 3x3)', 'direction', 'GFLOP'] + [f'{p} GFLOP/s' for p in path_names]
  table_rows = []
  for case in dict.fromkeys(row['case'] for row in result['rows']):
    for direction in DIRECTIONS:
      by_path = {row['path']: row for row in result['rows']
                 if row['case'] == case and row['direction'] == direction}
      cells = []
      for path in path_names:
        row = by_path.get(path)
        cells.append('–' if row is None else
                     '{:.3g} ({:.3g}–{:.3g})'.format(row['gflops_per_s'],
                                                    *row['gflops_per_s_range']))
      table_rows.append([case, direction, f'{next(iter(by_path.values()))["gflop"]:.3g}']
                        + cells)
  backend = result['backend']
  note = ('AMX tiles' if backend == 'amx' else
          'emulated tiles: this CPU has no AMX, so these rows check the kernel and its thread '
          'split, not the AMX speed')
  return (f'CPU: {result["cpu"]}; native backend: {backend} ({note}); jax {result["jax"]}; '
          f'{result["rounds"]} rounds x {result["iters"]} calls; load average '
          f'{result["load_average_before"][0]:.2f} before, '
          f'{result["load_average_after"][0]:.2f} after.\n\n'
          f'Peaks (2048^3 dot, best of start and end): float32 {peaks["f32_dot"]:.0f} GFLOP/s, '
          f'bf16 operands with float32 accumulation {peaks["bf16_dot_f32_acc"]:.0f} GFLOP/s.\n\n'
          'Median over rounds (range of the round medians):\n\n'
          + report.table(header, table_rows) + _train_markdown(result.get('train_step')))


def _train_markdown(rows: list[dict[str, Any]] | None) -> str:
  if not rows:
    return ''
  base = rows[0]['samples_per_s']
  table_rows = [[row['dtype'], row['convolutions'] + ('' if row['native_convolutions'] or
                                                     row['dtype'] == 'float32'
                                                     else ' (not routed)'),
                 '{:.3g} ({:.3g}–{:.3g})'.format(row['samples_per_s'],
                                                min(row['round_samples_per_s']),
                                                max(row['round_samples_per_s'])),
                 f'{row["samples_per_s"] / base:.2f}x', f'{row["gflops_per_s"]:.3g}']
                for row in rows]
  return ('\nTrajectory-module train step, 1/16 canvas (96x128), batch 8 '
          '(median over rounds, range):\n\n'
          + report.table(['dtype', 'convolutions', 'samples/s', 'vs float32',
                          'XLA-counted GFLOP/s'], table_rows))


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog='python -m benchmarks.native_conv',
                                   description=__doc__.split('\n\n')[0])
  parser.add_argument('--cases', default=','.join(CASES),
                      help=f'comma-separated subset of: {"; ".join(CASES)}')
  parser.add_argument('--backend', choices=('auto', 'amx', 'emulated'), default='auto',
                      help="native backend (auto: amx where the CPU has it, else emulated)")
  parser.add_argument('--rounds', type=int, default=3)
  parser.add_argument('--iters', type=int, default=3, help='timed calls per path and round')
  parser.add_argument('--train-step', action='store_true',
                      help='also time the 1/16 batch-8 trajectory train step (float32, bf16 XLA, '
                      'bf16 native)')
  parser.add_argument('--out', default=str(DEFAULT_OUT))
  parser.add_argument('--train-worker', choices=('float32', 'bfloat16'), help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  if args.train_worker:
    print(json.dumps(train_worker(args.train_worker, args.iters)))
    return 0
  cases = [c.strip() for c in args.cases.split(',') if c.strip()]
  bad = [c for c in cases if c not in CASES]
  if bad or args.rounds < 1 or args.iters < 1:
    print(f'error: --cases must be some of {list(CASES)} (got {bad}), --rounds and --iters '
          '>= 1', file=sys.stderr)
    return 2
  backend = args.backend
  if backend == 'auto':
    backend = 'amx' if native_conv.resolve_backend('amx') == 'amx' else 'emulated'
  if native_conv.resolve_backend(backend) != backend:
    print(f'error: the {backend!r} native convolution does not work here (see the log line '
          'above)', file=sys.stderr)
    return 2
  result = benchmark(cases, backend, args.rounds, args.iters)
  if args.train_step:
    result['train_step'] = train_steps(backend, args.rounds, args.iters)
    result['load_average_after'] = list(os.getloadavg())
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  (out / 'results.json').write_text(json.dumps(result, indent=1) + '\n')
  (out / 'results.md').write_text(markdown(result))
  print(markdown(result), end='')
  return 0


if __name__ == '__main__':
  sys.exit(main())
