"""Where the time of one train step or one TTST batch goes, from the JAX profiler.

``python -m benchmarks.profile --case train --module trajectory --scale paper --batch 8
--out DIR`` compiles the case, runs it once untimed, traces one call with ``jax.profiler`` and
attributes every traced XLA op to

* a category — forward convolution, convolution backward (input or weight gradient), dot,
  reduction (LayerNorm statistics, bias gradients, softmax), layout copy/transpose,
  concatenation, elementwise — read from the optimised HLO of the executable, and
* the model op it came from (the ``op_name`` metadata: module path and primitive).

Writes ``DIR/profile.md`` and ``DIR/profile.json`` and keeps the trace in ``DIR/trace`` (open
it with TensorBoard's profile plugin or perfetto). Op times are summed over the threads that
ran them, so they can exceed the wall time of the call on a multi-core machine. The timeline
section splits the traced span instead, so that its rows add up to the wall time: time when a
oneDNN convolution ran alone, when XLA's own ops ran beside one (the two then share the
cores), when only XLA's ops ran, and when nothing traced ran; and the time oneDNN calls spent
queued behind one another (they take one lock, so that two OpenMP teams never share the
cores). ``--calls N`` traces N calls and reports the mean per call.
"""

from __future__ import annotations

import argparse
import collections
import functools
import glob
import gzip
import json
import pathlib
import re
import resource
import sys
import time
from typing import Any

import jax

from benchmarks import cases, report, timing
from goalnet_jax import checkpoints, host_memory, inference, parallel, steps, train_state

_INSTRUCTION = re.compile(r'\s*(?:ROOT )?%([\w.\-]+) = ')
_COMPUTATION = re.compile(r'^%?([\w.\-]+) \(.*\{$')


def parse_hlo(text: str) -> tuple[dict[str, str], dict[str, str]]:
  """Instruction name -> its HLO line, and computation name -> its body, of an HLO module."""
  instructions, bodies, current, lines = {}, {}, None, []
  for line in text.splitlines():
    match = _COMPUTATION.match(line)
    if match:
      current, lines = match.group(1), []
      continue
    if line.startswith('}') and current is not None:
      bodies[current] = '\n'.join(lines)
      current = None
      continue
    if current is not None:
      lines.append(line)
    match = _INSTRUCTION.match(line)
    if match:
      instructions[match.group(1)] = line
  return instructions, bodies


def classify(name: str, instructions: dict[str, str], bodies: dict[str, str]
             ) -> tuple[str, str]:
  """(category, model op) of one executed HLO instruction."""
  line = instructions.get(name)
  if line is None:
    return 'runtime', name
  called = re.search(r'calls=%([\w.\-]+)', line)
  body = bodies.get(called.group(1), '') if called else line
  op = re.search(r'op_name="([^"]+)"', line)
  op = op.group(1) if op else ''
  backward = 'transpose(' in op
  op = re.sub(r'^jit\([^)]*\)/', '', op)
  onednn = re.search(r'custom_call_target="GoalnetOnednnConv(\w+)"', body)
  if onednn:
    category = {'Forward': 'conv', 'BackwardData': 'conv input gradient',
                'BackwardWeights': 'conv weight gradient'}[onednn.group(1)] + ' (oneDNN)'
  elif ' convolution(' in body:
    # The weight gradient is a convolution whose window is the whole feature map.
    window = re.search(r'window=\{size=(\d+)x(\d+)', body)
    big = window and int(window.group(1)) * int(window.group(2)) > 49
    category = 'conv weight gradient' if big else ('conv input gradient' if backward else 'conv')
  elif ' dot(' in body:
    category = 'dot (backward)' if backward else 'dot'
  elif ' reduce(' in body or ' reduce-window(' in body:
    category = 'reduction'
  elif ' transpose(' in body or re.search(r'\bcopy\b', name):
    category = 'layout copy/transpose'
  elif ' concatenate(' in body:
    category = 'concatenate'
  else:
    category = 'elementwise'
  return category, op


def _union(intervals: list[tuple[float, float]]) -> list[tuple[float, float]]:
  """The disjoint, sorted union of (start, end) intervals."""
  merged: list[tuple[float, float]] = []
  for start, end in sorted(intervals):
    if merged and start <= merged[-1][1]:
      merged[-1] = (merged[-1][0], max(merged[-1][1], end))
    else:
      merged.append((start, end))
  return merged


def _length(intervals: list[tuple[float, float]]) -> float:
  return sum(end - start for start, end in intervals)


def _intersection(a: list[tuple[float, float]], b: list[tuple[float, float]]) -> float:
  """Length of the overlap of two disjoint, sorted interval lists."""
  total, i, j = 0.0, 0, 0
  while i < len(a) and j < len(b):
    total += max(0.0, min(a[i][1], b[j][1]) - max(a[i][0], b[j][0]))
    if a[i][1] < b[j][1]:
      i += 1
    else:
      j += 1
  return total


def timeline(native: list[tuple[float, float]], xla: list[tuple[float, float]],
             span: tuple[float, float]) -> dict[str, float]:
  """How the ``span`` of a traced call splits between oneDNN calls (``native``) and XLA's own
  ops (``xla``), as (start, end) intervals on any thread: the first four entries partition the
  span; ``native_queued`` is call time beyond their union (calls waiting for one another)."""
  native_union, xla_union = _union(native), _union(xla)
  both = _intersection(native_union, xla_union)
  native_time, xla_time = _length(native_union), _length(xla_union)
  return {'native_alone': native_time - both, 'native_beside_xla': both,
          'xla_only': xla_time - both,
          'nothing': (span[1] - span[0]) - native_time - xla_time + both,
          'native_queued': _length(native) - native_time}


def summarize_trace(trace_dir: pathlib.Path, hlo_text: str, top: int = 30,
                    calls: int = 1) -> dict[str, Any]:
  """Per-category and per-op time of the newest trace under ``trace_dir``, and its timeline
  (``timeline``), each divided by the ``calls`` traced."""
  path = sorted(glob.glob(str(trace_dir / 'plugins' / 'profile' / '*' / '*.trace.json.gz')))[-1]
  with gzip.open(path) as f:
    events = json.load(f)['traceEvents']
  instructions, bodies = parse_hlo(hlo_text)
  by_category, by_op = collections.Counter(), collections.Counter()
  native, xla = [], []
  for event in events:
    if event.get('ph') != 'X' or event['name'] not in instructions:
      continue
    category, op = classify(event['name'], instructions, bodies)
    by_category[category] += event['dur'] / 1e6 / calls
    by_op[(category, op)] += event['dur'] / 1e6 / calls
    interval = (event['ts'] / 1e6, (event['ts'] + event['dur']) / 1e6)
    (native if '(oneDNN)' in category else xla).append(interval)
  total = sum(by_category.values())
  traced = native + xla
  span = (min(s for s, _ in traced), max(e for _, e in traced)) if traced else (0.0, 0.0)
  return {
      'op_seconds': total,
      'span_s': (span[1] - span[0]) / calls,
      'timeline': {k: v / calls for k, v in timeline(native, xla, span).items()},
      'categories': [{'category': k, 's': v, 'fraction': v / total}
                     for k, v in by_category.most_common()],
      'ops': [{'category': k[0], 'op': k[1], 's': v, 'fraction': v / total}
              for k, v in by_op.most_common(top)],
  }


def build_case(args: argparse.Namespace) -> tuple[Any, tuple[Any, ...], bool]:
  """(jitted function, arguments, carry) of the requested case."""
  if args.case == 'train':
    config = cases.make_config(args.module, cases.SCALES[args.scale], args.batch, args.dtype)
    mesh = parallel.make_mesh()
    model = checkpoints.model_from_config(config)
    state = train_state.create_train_state(config, model, mesh)
    data = cases.train_batch(config, args.batch, with_scene=args.module == 'full')
    return (steps.make_train_step(model, config, mesh),
            (state, parallel.global_batch(data, mesh)), True)
  config = cases.make_config(args.module, cases.SCALES[args.scale], args.batch, args.dtype)
  model = checkpoints.model_from_config(config)
  canvas = checkpoints.canvas_size(config)
  variables = cases.init_variables(model, canvas)
  obs_boxes = jax.numpy.asarray(cases.synthetic_boxes(args.batch)[:, :15])
  scene = None if model.scene == 'none' else jax.numpy.asarray(
      cases.synthetic_scene(args.batch, canvas))
  num_samples = 1 if inference.is_det(model) else cases.NUM_SAMPLES
  fn = functools.partial(inference.predict_fn, model, num_samples=num_samples, ttst=True,
                         rel_threshold=config.data.ttst_threshold, scale=config.data.scale,
                         canvas=canvas, decode_chunk=cases.DECODE_CHUNK)
  keys = jax.random.split(jax.random.key(2), args.batch)
  return jax.jit(fn), (variables, None, obs_boxes, scene, keys), False


_TIMELINE_ROWS = (
    ('native_alone', 'a oneDNN convolution, no XLA op beside it'),
    ('native_beside_xla', 'a oneDNN convolution and XLA ops at once (sharing the cores)'),
    ('xla_only', "XLA's own ops only"),
    ('nothing', 'no traced op (dispatch, waits)'),
)


def markdown(summary: dict[str, Any], meta: dict[str, Any]) -> str:
  share = lambda entry: f"{100 * entry['fraction']:.1f}%"
  wall, line = meta['wall_s'], summary['timeline']
  rows = [[text, f'{line[key]:.3f}', f'{100 * line[key] / wall:.1f}%']
          for key, text in _TIMELINE_ROWS]
  rows.append(['outside the traced span (launch, transfers)',
               f"{wall - summary['span_s']:.3f}", f"{100 * (1 - summary['span_s'] / wall):.1f}%"])
  per_call = f" (mean of {meta['calls']} calls)" if meta.get('calls', 1) > 1 else ''
  return (f"# Profile: {meta['command']}\n\n"
          f"Wall time of the traced call{per_call} {wall:.3f} s; op time summed over threads "
          f"{summary['op_seconds']:.3f} s; {meta['minor_faults_per_call']:,.0f} page faults per "
          f"call (host memory: {meta['host_memory']}).\n\n"
          '## Timeline: the wall time, split\n\n'
          + report.table(['while', 's', 'of wall'], rows) + '\n'
          f"oneDNN calls also spent {line['native_queued']:.3f} s queued behind one another "
          '(their lock), not counted above.\n\n'
          '## Op time by category and op\n\n'
          + report.table(['category', 's', 'share'],
                         [[c['category'], f"{c['s']:.3f}", share(c)]
                          for c in summary['categories']]) + '\n'
          + report.table(['category', 'op', 's', 'share'],
                         [[o['category'], f"`{o['op'] or '-'}`", f"{o['s']:.3f}", share(o)]
                          for o in summary['ops']]))


def main(argv: list[str] | None = None) -> int:
  argv = sys.argv[1:] if argv is None else argv
  parser = argparse.ArgumentParser(prog='python -m benchmarks.profile',
                                   description=__doc__.split('\n\n')[0])
  parser.add_argument('--case', choices=('train', 'inference'), default='train')
  parser.add_argument('--module', choices=('trajectory', 'full', 'det'), default='trajectory')
  parser.add_argument('--scale', choices=tuple(cases.SCALES), default='paper')
  parser.add_argument('--batch', type=int, default=8)
  parser.add_argument('--dtype', choices=('float32', 'bfloat16'), default='float32')
  parser.add_argument('--top', type=int, default=30, help='ops listed')
  parser.add_argument('--calls', type=int, default=1,
                      help='calls traced (after one untimed); figures are means per call')
  parser.add_argument('--cpu-convs', default='ynnpack', choices=('eigen', 'ynnpack'),
                      help='XLA:CPU convolution library; Eigen convolutions run outside the '
                           'traced thunks and show as no time')
  parser.add_argument('--out', required=True, help='output folder')
  args = parser.parse_args(argv)
  if args.batch < 1 or args.calls < 1:
    print('error: --batch and --calls must be >= 1', file=sys.stderr)
    return 2
  from benchmarks import run
  run.select_cpu_convs(args.cpu_convs, training=args.case == 'train')
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  fn, call_args, carry = build_case(args)
  compiled = fn.lower(*call_args).compile()
  hlo_text = compiled.as_text()
  (out / 'optimized_hlo.txt').write_text(hlo_text)
  call_args = list(call_args)
  result = compiled(*call_args)
  jax.block_until_ready(result)
  if carry:
    call_args[0] = result[0]
  jax.profiler.start_trace(str(out / 'trace'), create_perfetto_trace=True)
  faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
  start = time.perf_counter()
  for _ in range(args.calls):
    result = compiled(*call_args)
    jax.block_until_ready(result)
    if carry:
      call_args[0] = result[0]
  wall = (time.perf_counter() - start) / args.calls
  faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / args.calls
  jax.profiler.stop_trace()
  summary = summarize_trace(out / 'trace', hlo_text, args.top, args.calls)
  meta = {'command': 'python -m benchmarks.profile ' + ' '.join(argv), 'wall_s': wall,
          'calls': args.calls, 'flops': timing.cost(compiled)[0],
          'minor_faults_per_call': faults, 'host_memory': host_memory.state()}
  report.write_results(out, {'meta': meta, **summary}, markdown(summary, meta), name='profile')
  print(markdown(summary, meta))
  return 0


if __name__ == '__main__':
  sys.exit(main())
