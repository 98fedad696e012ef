"""Benchmarks of GoalNet in JAX: training and TTST inference speed, op costs, FLOPs, roofline.

``python -m benchmarks.run`` measures, on whatever device JAX sees (CPU, GPU or TPU):

* train-step throughput (samples/s) of the trajectory module, the full model (frozen trunk) and
  the full model from cached trunk output, at the paper's 480x288 and at 128x96, batch 1 and 8;
* TTST inference (K=20) latency and throughput, batch 1 and 8, and the same prediction with
  K goals drawn without replacement (no k-means: the network alone);
* heatmap rendering, soft-argmax, TTST goal sampling and k-means alone;
* compile time apart from the steady state, XLA's peak buffer memory, the device's peak memory
  where the runtime reports it;
* parameters and XLA cost-analysis FLOPs per module next to the paper's Table 1;
* the achieved FLOP/s of every case as a fraction of a dense matmul measured in the same run.

``--quick`` runs every section once at 96x64, batch 1, trajectory module only, its training
and inference cases on the smallest GoalNet (no ASPP, attention gates or normalisation layers;
the FLOPs section keeps the real modules): the CI smoke test, about a minute on 2 cores,
compiling the steps most of it.
Results go to ``--out`` (default benchmarks/results/) as ``results.json`` and ``results.md``.
"""

from __future__ import annotations

import argparse
import datetime
import os
import pathlib
import platform
import shlex
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp

from benchmarks import cases, report, timing
from goalnet_jax import geometry, host_memory, xla_defaults

DEFAULT_OUT = pathlib.Path(__file__).resolve().parent / 'results'
SECTIONS = ('flops', 'train', 'inference', 'ops')
# XLA:CPU convolution libraries: by default goalnet_jax.xla_defaults picks the faster one for
# the largest canvas of the run (unless XLA_FLAGS says otherwise); --cpu-convs sets it for this
# run. No effect on other platforms.
CPU_CONVS_FLAGS = {'eigen': xla_defaults.EIGEN_CONVOLUTIONS,
                   'ynnpack': xla_defaults.YNNPACK_CONVOLUTIONS}


class BenchmarkError(Exception):
  """Bad arguments; the message names the option."""


def plan(quick: bool, sections: tuple[str, ...], modules: tuple[str, ...],
         scales: tuple[str, ...] | None, batches: tuple[int, ...] | None) -> dict[str, Any]:
  """Which cases to run: canvases, batch sizes, iteration counts."""
  if quick:
    scales = scales or ('tiny',)
    batches = batches or (1,)
    return {'sections': sections, 'modules': modules or ('trajectory',), 'train_scales': scales,
            'infer_scales': scales, 'batches': batches, 'train_iters': 1, 'infer_iters': 1,
            'ops_iters': 2, 'matmul_n': 512, 'flops_scale': scales[0], 'goals': ('ttst',),
            'model_overrides': cases.SMALLEST_GOALNET}
  return {'sections': sections, 'modules': modules or tuple(cases.SCENE_MODULES),
          'train_scales': scales or ('paper', 'reduced'), 'infer_scales': scales or ('paper',),
          'batches': batches or (1, 8), 'train_iters': 3, 'infer_iters': 2, 'ops_iters': 5,
          'matmul_n': 2048, 'flops_scale': 'paper', 'goals': ('ttst', 'top-k'),
          'model_overrides': ()}


def metadata(argv: list[str], dtype: str, quick: bool) -> dict[str, Any]:
  device = jax.devices()[0]
  import flax
  return {
      'command': 'python -m benchmarks.run ' + ' '.join(shlex.quote(a) for a in argv),
      'date_utc': datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds'),
      'quick': quick, 'dtype': dtype,
      'jax': jax.__version__, 'flax': flax.__version__, 'python': platform.python_version(),
      'platform': device.platform, 'device_kind': device.device_kind,
      'device_count': jax.device_count(), 'cpu_count': os.cpu_count(),
      'processor': platform.processor() or platform.machine(),
      'xla_flags': os.environ.get('XLA_FLAGS', ''), 'host_memory': host_memory.state(),
      'load_average': list(os.getloadavg()) if hasattr(os, 'getloadavg') else None,
  }


def add_roofline(entries: list[dict[str, Any]], peak_gflops: float) -> None:
  for entry in entries:
    entry['peak_fraction'] = entry['gflops_per_s'] / peak_gflops


def run(args: argparse.Namespace, argv: list[str]) -> dict[str, Any]:
  p = plan(args.quick, args.sections, args.modules, args.scales, args.batches)
  dtype = args.dtype
  results: dict[str, Any] = {'meta': metadata(argv, dtype, args.quick), 'plan': p}
  start = time.perf_counter()
  log = lambda msg: print(f'[{time.perf_counter() - start:7.1f}s] {msg}', flush=True)
  peak = timing.matmul_peak(p['matmul_n'],
                            dtype=jnp.bfloat16 if dtype == 'bfloat16' else jnp.float32)
  results['machine'] = {'matmul_peak': peak}
  log(f"matmul peak {peak['gflops_per_s']:.1f} GFLOP/s ({peak['n']}^2 {peak['dtype']})")
  if 'flops' in p['sections']:
    results['flops'] = cases.module_costs(p['flops_scale'], dtype)
    log('module costs done')
  if 'train' in p['sections']:
    results['train'] = []
    for module in p['modules']:
      for scale in p['train_scales']:
        for batch in p['batches']:
          entry = cases.train_case(module, scale, batch, dtype=dtype, iters=p['train_iters'],
                                   model_overrides=p['model_overrides'])
          results['train'].append(entry)
          log(f"train {module} {scale} b{batch}: {entry['samples_per_s']:.3f} samples/s "
              f"(step {entry['median_s']:.3f} s, compile {entry['compile_s']:.1f} s)")
    add_roofline(results['train'], peak['gflops_per_s'])
  if 'inference' in p['sections']:
    results['inference'] = []
    for module in p['modules']:
      if module == 'cached':
        continue  # inference has no frozen-trunk shortcut: every scene is new
      for scale in p['infer_scales']:
        for batch in p['batches']:
          # GoalNet-Det samples no goals: one case.
          for goals in p['goals'][:1] if module == 'det' else p['goals']:
            entry = cases.inference_case(module, scale, batch, dtype=dtype, ttst=goals == 'ttst',
                                         iters=p['infer_iters'],
                                         model_overrides=p['model_overrides'])
            results['inference'].append(entry)
            log(f"predict {module} {scale} b{batch} {entry['goals']}: "
                f"{entry['s_per_trajectory']:.3f} s/trajectory (batch {entry['median_s']:.3f} s, "
                f"compile {entry['compile_s']:.1f} s)")
    add_roofline(results['inference'], peak['gflops_per_s'])
  if 'ops' in p['sections']:
    results['ops'] = []
    for scale in p['infer_scales']:
      for batch in p['batches']:
        results['ops'] += cases.ops_cases(scale, batch, iters=p['ops_iters'])
    log('ops done')
  results['cache'] = report.cache_summary(results)
  results['meta']['wall_s'] = time.perf_counter() - start
  return results


def parse_args(argv: list[str]) -> argparse.Namespace:
  parser = argparse.ArgumentParser(prog='python -m benchmarks.run',
                                   description=__doc__.split('\n\n')[0])
  parser.add_argument('--quick', action='store_true', help='smoke test: tiny canvas, 1 iteration')
  parser.add_argument('--out', default=str(DEFAULT_OUT), help='folder for results.json/.md')
  parser.add_argument('--dtype', default='float32', choices=('float32', 'bfloat16'),
                      help='model computation dtype (parameters stay float32)')
  parser.add_argument('--sections', default=','.join(SECTIONS),
                      help=f'comma-separated subset of {",".join(SECTIONS)}')
  parser.add_argument('--modules', default='',
                      help='comma-separated subset of trajectory,full,cached (default: all; '
                           'trajectory with --quick)')
  parser.add_argument('--scales', default=None,
                      help=f'comma-separated subset of {",".join(cases.SCALES)} '
                           '(default: paper,reduced for training, paper for inference)')
  parser.add_argument('--batches', default=None, help='comma-separated batch sizes (default 1,8)')
  parser.add_argument('--cpu-convs', choices=tuple(CPU_CONVS_FLAGS),
                      help='XLA:CPU convolution library, set through XLA_FLAGS before JAX starts '
                           'its backend (default: XLA_FLAGS as given, else the package default, '
                           'eigen; see docs/performance.md)')
  args = parser.parse_args(argv)
  split = lambda text: tuple(s for s in text.split(',') if s)
  args.sections = split(args.sections)
  args.modules = split(args.modules)
  for name, values, allowed in (('--sections', args.sections, SECTIONS),
                                ('--modules', args.modules, tuple(cases.SCENE_MODULES))):
    bad = [v for v in values if v not in allowed]
    if bad:
      raise BenchmarkError(f'{name}: unknown {bad}, expected some of {list(allowed)}')
  if args.scales is not None:
    args.scales = split(args.scales)
    bad = [s for s in args.scales if s not in cases.SCALES]
    if bad:
      raise BenchmarkError(f'--scales: unknown {bad}, expected some of {list(cases.SCALES)}')
  if args.batches is not None:
    try:
      args.batches = tuple(int(b) for b in split(args.batches))
    except ValueError:
      raise BenchmarkError(f'--batches: expected integers, got {args.batches!r}') from None
    if not args.batches or min(args.batches) < 1:
      raise BenchmarkError('--batches: batch sizes must be >= 1')
  return args


def select_cpu_convs(library: str | None, scales: tuple[str, ...] = (),
                     training: bool = False) -> None:
  """Sets XLA:CPU's convolution library in XLA_FLAGS if no backend started yet: ``library`` if
  given, else the package default for the largest canvas of ``scales``; with ``training``, the
  fusions ``goalnet_jax.train`` runs with (for the whole process: what else it times, it times
  with those); and the host memory setting of every entry point (``host_memory``)."""
  if library is None:
    canvases = [geometry.padded_size(*geometry.JAAD_IMAGE_SIZE, cases.SCALES[s]) for s in scales]
    xla_defaults.apply(max(canvases, key=lambda c: c[0] * c[1]) if canvases else None, training)
  elif not xla_defaults.backend_started():
    flag = xla_defaults.for_training(CPU_CONVS_FLAGS[library], training)
    os.environ['XLA_FLAGS'] = xla_defaults.with_default(os.environ.get('XLA_FLAGS', ''), flag)
    host_memory.apply()


def main(argv: list[str] | None = None) -> int:
  argv = sys.argv[1:] if argv is None else argv
  try:
    args = parse_args(argv)
  except BenchmarkError as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  planned = plan(args.quick, args.sections, args.modules, args.scales, args.batches)
  select_cpu_convs(args.cpu_convs, planned['train_scales'] + planned['infer_scales'],
                   training='train' in planned['sections'])
  results = run(args, argv)
  json_path, markdown_path = report.write_results(args.out, results, report.markdown(results))
  print(f'wrote {json_path} and {markdown_path}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
