"""oneDNN's convolutions against XLA's, per layer and direction, and in the training step.

``python -m benchmarks.conv_paths`` times the forward pass, the input gradient and the weight
gradient (with the bias gradient) of GoalNet's kinds of convolution at the trajectory module's
1/16 canvas, batch 8 (3x3 at 96x128, 48x64 and 24x32, a 1x1 head, a 2x2 stride-2 downsampling,
a dilated ASPP branch) and the issue's three benchmark shapes, on four paths: XLA float32, XLA
with bf16 operands and float32 accumulation, oneDNN float32 and oneDNN bf16
(``goalnet_jax.onednn_conv``). In the same run it measures the machine's dense peaks (a 2048^3
dot, float32 and bf16). Paths alternate order round by round so that a change of load hits all
alike; each figure is the median over rounds of the per-round median, with the range. GFLOP/s
count the nominal 2*N*OH*OW*KH*KW*(C/groups)*O per direction.

``--train-step`` adds the trajectory module's training step (``benchmarks.cases.train_case``,
batch 8 at ``--train-scales``) in float32 and bfloat16, each on XLA's convolutions
(``GOALNET_CONV=xla``) and on oneDNN's, one fresh process per measurement (the step is jitted
once per process), alternating round by round.

Results: ``results.json`` and ``results.md`` in ``--out`` (default
``benchmarks/results/conv_paths``), with the CPU's name and its amx_bf16 / avx512_bf16 /
avx512f / avx2 flags.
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
from goalnet_jax import onednn_conv

DEFAULT_OUT = pathlib.Path(__file__).resolve().parent / 'results' / 'conv_paths'
Spec = onednn_conv.Spec
SAME3 = Spec(padding=((1, 1), (1, 1)))
# name -> (x shape NHWC, kernel shape HWIO, spec).
CASES = {
    '96x128 3x3 32->32': ((8, 96, 128, 32), (3, 3, 32, 32), SAME3),
    '96x128 3x3 65->32': ((8, 96, 128, 65), (3, 3, 65, 32), SAME3),
    '96x128 1x1 32->45': ((8, 96, 128, 32), (1, 1, 32, 45), Spec()),
    '96x128 2x2/2 32->32': ((8, 96, 128, 32), (2, 2, 32, 32), Spec(strides=(2, 2))),
    '48x64 3x3 64->64': ((8, 48, 64, 64), (3, 3, 64, 64), SAME3),
    '6x8 3x3 dil 6 64->128': ((8, 6, 8, 64), (3, 3, 64, 128),
                              Spec(padding=((6, 6),) * 2, dilation=(6, 6))),
    '96x128 3x3 64->64': ((8, 96, 128, 64), (3, 3, 64, 64), SAME3),
    '48x64 3x3 128->128': ((8, 48, 64, 128), (3, 3, 128, 128), SAME3),
    '24x32 3x3 256->256': ((8, 24, 32, 256), (3, 3, 256, 256), SAME3),
}
DIRECTIONS = ('forward', 'input_grad', 'weight_grad')
PATHS = {  # name -> (convolution, compute dtype)
    'xla_f32': (onednn_conv.xla_conv2d, jnp.float32),
    'xla_bf16': (onednn_conv.xla_conv2d, jnp.bfloat16),
    'onednn_f32': (onednn_conv.conv2d, jnp.float32),
    'onednn_bf16': (onednn_conv.conv2d, jnp.bfloat16),
}
TRAIN_SETTINGS = (('float32', 'xla'), ('float32', 'onednn'), ('bfloat16', 'xla'),
                  ('bfloat16', 'onednn'))
CPU_FLAGS = ('amx_bf16', 'avx512_bf16', 'avx512f', 'avx2')


def cpu() -> dict[str, Any]:
  """The CPU's model name and which of ``CPU_FLAGS`` it has (from /proc/cpuinfo)."""
  name, flags = 'unknown', set()
  try:
    with open('/proc/cpuinfo') as cpuinfo:
      for line in cpuinfo:
        if line.startswith('model name'):
          name = line.split(':', 1)[1].strip()
        elif line.startswith('flags'):
          flags = set(line.split(':', 1)[1].split())
          break
  except OSError:
    pass
  return {'name': name, 'flags': [f for f in CPU_FLAGS if f in flags], 'cores': os.cpu_count()}


def direction_fn(conv: Callable[..., jax.Array], spec: Spec, dtype: Any, direction: str
                 ) -> Callable[..., Any]:
  apply = lambda x, k, b: conv(x, k, b, spec, compute_dtype=dtype)
  if direction == 'forward':
    return lambda x, k, b, ct: apply(x, k, b)
  if direction == 'input_grad':
    return lambda x, k, b, ct: jax.vjp(lambda x: apply(x, k, b), x)[1](ct)[0]
  return lambda x, k, b, ct: jax.vjp(lambda k, b: apply(x, k, b), k, b)[1](ct)


def operands(case: str) -> tuple[jax.Array, ...]:
  x_shape, kernel_shape, spec = CASES[case]
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=x_shape), jnp.float32)
  kernel = jnp.asarray(rng.normal(size=kernel_shape) * 0.05, jnp.float32)
  bias = jnp.zeros(kernel_shape[-1], jnp.float32)
  out = jax.eval_shape(lambda a, b: onednn_conv.xla_conv2d(a, b, None, spec), x, kernel)
  return x, kernel, bias, jnp.asarray(rng.normal(size=out.shape), jnp.float32)


def gflop(case: str) -> float:
  x, kernel, _, cotangent = operands(case)
  kh, kw, cin, cout = kernel.shape
  return 2 * np.prod(cotangent.shape[:3]) * kh * kw * cin * cout / 1e9


def dot_peaks(iters: int) -> dict[str, float]:
  return {name: timing.matmul_peak(dtype=dtype, iters=iters)['gflops_per_s']
          for name, dtype in (('f32_dot', jnp.float32), ('bf16_dot', jnp.bfloat16))}


def runnable_paths() -> tuple[dict[str, tuple[Callable[..., jax.Array], Any]], dict[str, str]]:
  """The ``PATHS`` this machine runs, and why each other one is skipped."""
  paths, skipped = {}, {}
  for name, (conv, dtype) in PATHS.items():
    if name.startswith('onednn') and not onednn_conv.active():
      skipped[name] = 'oneDNN convolutions do not load here (see the log)'
    elif name.startswith('onednn') and not onednn_conv.dtype_supported(dtype == jnp.bfloat16):
      skipped[name] = f'oneDNN has no {np.dtype(dtype).name} convolutions on this CPU'
    else:
      paths[name] = conv, dtype
  return paths, skipped


def benchmark(case_names: list[str], rounds: int, iters: int) -> dict[str, Any]:
  started, load_before = time.time(), list(os.getloadavg())
  paths, skipped = runnable_paths()
  for name, why in skipped.items():
    print(f'skipped: {name} ({why})', file=sys.stderr, flush=True)
  peaks = [dot_peaks(iters=3)]
  rows, kernels = [], {}
  for case in case_names:
    x_shape, kernel_shape, spec = CASES[case]
    for name, (_, dtype) in paths.items():
      if name.startswith('onednn'):
        problem = onednn_conv._problem(x_shape, kernel_shape, spec, dtype == jnp.bfloat16)
        kernels[f'{case} {name}'] = onednn_conv.prepare(problem)[1]
    args = operands(case)
    for direction in DIRECTIONS:
      times: dict[str, list[float]] = {p: [] for p in paths}
      for r in range(rounds):
        for name in (list(paths) if r % 2 == 0 else list(paths)[::-1]):
          conv, dtype = paths[name]
          fn = direction_fn(conv, spec, dtype, direction)
          times[name].append(timing.measure(fn, args, iters=iters).median_s)
      print(f'{case} {direction} done', file=sys.stderr, flush=True)
      for name, medians in times.items():
        rows.append({'case': case, 'direction': direction, 'path': name, 'gflop': gflop(case),
                     'median_s': statistics.median(medians), 'round_medians_s': medians,
                     'gflops_per_s': gflop(case) / statistics.median(medians),
                     'gflops_per_s_range': [gflop(case) / max(medians),
                                            gflop(case) / min(medians)]})
  peaks.append(dot_peaks(iters=3))
  return {'cpu': cpu(), 'jax': jax.__version__,
          'onednn': onednn_conv.version() if onednn_conv.active() else None,
          'rounds': rounds, 'iters': iters, 'load_average_before': load_before,
          'load_average_after': list(os.getloadavg()), 'wall_s': time.time() - started,
          'peaks_gflops_per_s': {k: max(p[k] for p in peaks) for k in peaks[0]},
          'onednn_kernels': kernels, 'skipped': skipped, 'rows': rows}


def train_worker(dtype: str, scale: str, iters: int) -> dict[str, Any]:
  """One train-step measurement in this process (``GOALNET_CONV`` set by the parent)."""
  from benchmarks import cases
  measured = cases.train_case('trajectory', scale, 8, dtype=dtype, iters=iters)
  measured['onednn'] = onednn_conv.active() and onednn_conv.dtype_supported(dtype == 'bfloat16')
  return measured


def train_steps(scales: list[str], rounds: int, iters: int) -> list[dict[str, Any]]:
  """Samples/s of the batch-8 trajectory train step per scale, dtype and convolution path."""
  rows = []
  for scale in scales:
    runs: dict[tuple[str, str], list[dict[str, Any]]] = {s: [] for s in TRAIN_SETTINGS}
    for r in range(rounds):
      for dtype, convs in (TRAIN_SETTINGS if r % 2 == 0 else TRAIN_SETTINGS[::-1]):
        env = dict(os.environ, **{onednn_conv.ROUTE_ENV: convs})
        out = subprocess.run([sys.executable, '-m', 'benchmarks.conv_paths', '--train-worker',
                              dtype, '--train-scales', scale, '--iters', str(iters)],
                             env=env, check=True, capture_output=True, text=True)
        runs[dtype, convs].append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(f'train step {scale} {dtype} ({convs}) round {r + 1}/{rounds} done',
              file=sys.stderr, flush=True)
    for (dtype, convs), measured in runs.items():
      rates = [m['samples_per_s'] for m in measured]
      rows.append({'scale': scale, 'dtype': dtype, 'convolutions': convs,
                   'onednn': measured[0]['onednn'],
                   'samples_per_s': statistics.median(rates), 'round_samples_per_s': rates,
                   'compile_s': [m['compile_s'] for m in measured]})
  return rows


def markdown(result: dict[str, Any]) -> str:
  peaks, machine = result['peaks_gflops_per_s'], result['cpu']
  path_names = list(dict.fromkeys(row['path'] for row in result['rows']))
  header = ['case (batch 8)', 'direction', 'GFLOP'] + [f'{p} GFLOP/s' for p in path_names]
  table_rows = []
  for case in dict.fromkeys(row['case'] for row in result['rows']):
    for direction in DIRECTIONS:
      by_path = {row['path']: row for row in result['rows']
                 if row['case'] == case and row['direction'] == direction}
      cells = ['{:.3g} ({:.3g}–{:.3g})'.format(by_path[p]['gflops_per_s'],
                                              *by_path[p]['gflops_per_s_range'])
               for p in path_names]
      table_rows.append([case, direction, f'{by_path[path_names[0]]["gflop"]:.3g}'] + cells)
  return (f'CPU: {machine["name"]}, {machine["cores"]} cores, flags '
          f'{" ".join(machine["flags"]) or "none of " + " ".join(CPU_FLAGS)}; jax '
          f'{result["jax"]}, oneDNN {result["onednn"]}; {result["rounds"]} rounds x '
          f'{result["iters"]} calls; load average {result["load_average_before"][0]:.2f} '
          f'before, {result["load_average_after"][0]:.2f} after.\n\n'
          f'Peaks (2048^3 dot, best of start and end): float32 {peaks["f32_dot"]:.0f} GFLOP/s, '
          f'bf16 {peaks["bf16_dot"]:.0f} GFLOP/s.\n\n'
          + ''.join(f'Skipped {name}: {why}.\n\n'
                    for name, why in result.get('skipped', {}).items())
          + 'Median over rounds (range of the round medians):\n\n'
          + report.table(header, table_rows) + _train_markdown(result.get('train_step')))


def _train_markdown(rows: list[dict[str, Any]] | None) -> str:
  if not rows:
    return ''
  table_rows = []
  for row in rows:
    base = next(r for r in rows if r['scale'] == row['scale'] and r['dtype'] == 'float32'
                and r['convolutions'] == 'xla')['samples_per_s']
    table_rows.append([row['scale'], row['dtype'], row['convolutions'] + (
        '' if row['onednn'] or row['convolutions'] == 'xla' else ' (ran on XLA)'),
                       '{:.3g} ({:.3g}–{:.3g})'.format(row['samples_per_s'],
                                                      min(row['round_samples_per_s']),
                                                      max(row['round_samples_per_s'])),
                       f'{row["samples_per_s"] / base:.2f}x'])
  return ('\nTrajectory-module train step, batch 8 (median over rounds, range):\n\n'
          + report.table(['scale', 'dtype', 'convolutions', 'samples/s', 'vs XLA float32'],
                         table_rows))


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog='python -m benchmarks.conv_paths',
                                   description=__doc__.split('\n\n')[0])
  parser.add_argument('--cases', default=','.join(CASES),
                      help=f'comma-separated subset of: {"; ".join(CASES)} ("" for none)')
  parser.add_argument('--rounds', type=int, default=3)
  parser.add_argument('--iters', type=int, default=3, help='timed calls per path and round')
  parser.add_argument('--train-step', action='store_true',
                      help='also time the batch-8 trajectory train step, float32 and bf16, '
                      'on XLA and on oneDNN')
  parser.add_argument('--train-scales', default='reduced',
                      help='benchmarks.cases scales for --train-step (comma-separated)')
  parser.add_argument('--out', default=str(DEFAULT_OUT))
  parser.add_argument('--train-worker', choices=('float32', 'bfloat16'), help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  if args.train_worker:
    print(json.dumps(train_worker(args.train_worker, args.train_scales, args.iters)))
    return 0
  cases = [c.strip() for c in args.cases.split(',') if c.strip()]
  bad = [c for c in cases if c not in CASES]
  if bad or args.rounds < 1 or args.iters < 1:
    print(f'error: --cases must be some of {list(CASES)} (got {bad}), --rounds and --iters '
          '>= 1', file=sys.stderr)
    return 2
  result = benchmark(cases, args.rounds, args.iters)
  if args.train_step:
    result['train_step'] = train_steps(args.train_scales.split(','), args.rounds, args.iters)
    result['load_average_after'] = list(os.getloadavg())
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  (out / 'results.json').write_text(json.dumps(result, indent=1) + '\n')
  (out / 'results.md').write_text(markdown(result))
  print(markdown(result), end='')
  return 0


if __name__ == '__main__':
  sys.exit(main())
