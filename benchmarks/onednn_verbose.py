"""oneDNN's own time per step, from a log of ``ONEDNN_VERBOSE=profile_exec``.

oneDNN prints one line per primitive it runs, with the time the primitive itself took. Summed
over a run and divided by the steps in it, that is oneDNN's share of a step as oneDNN sees it,
against which the step's wall time and the profiler's view of the custom calls can be held.
The log of any process works: ours (oneDNN 3.2, ``onednn_verbose,exec,...``) and PyTorch's
(oneDNN 3.4+, ``onednn_verbose,v1,primitive,exec,...``) alike::

    ONEDNN_VERBOSE=profile_exec python -m benchmarks.profile ... > ours.log
    python -m benchmarks.onednn_verbose ours.log --steps 2 [--top 20]

``--steps`` is how many steps the log holds (every step of the process, warm-up included).
Prints, per step: milliseconds by primitive kind and direction, and the convolutions by problem
(calls, milliseconds, GFLOP/s), slowest first.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import pathlib
import re
import sys

from benchmarks import report


@dataclasses.dataclass(frozen=True)
class Execution:
  """One primitive run: what it was and how long oneDNN says it took."""
  primitive: str       # convolution, reorder, layer_normalization, ...
  implementation: str  # the kernel, e.g. brgconv:avx2
  direction: str       # forward_training, backward_data, backward_weights, undef, ...
  problem: str         # e.g. mb8_ic32oc32_ih96oh96kh3sh1dh0ph1_iw128ow128kw3sw1dw0pw1
  ms: float


def parse_line(line: str) -> Execution | None:
  """The execution a verbose line reports, or None for any other line."""
  fields = line.rstrip('\n').split(',')
  if fields[:2] != ['onednn_verbose', 'exec'] and fields[:4] != [
      'onednn_verbose', 'v1', 'primitive', 'exec']:
    return None
  rest = fields[2:] if fields[1] == 'exec' else fields[4:]
  # engine, primitive, implementation, direction, memory descriptors, attributes, auxiliary,
  # problem, time
  if len(rest) < 9:
    return None
  try:
    ms = float(rest[-1])
  except ValueError:
    return None
  return Execution(rest[1], rest[2], rest[3], rest[-2], ms)


def convolution_flops(problem: str) -> float | None:
  """2 x multiply-adds of a convolution problem string, or None when it is not one."""
  values = {}
  for key in ('mb', 'g', 'ic', 'oc', 'oh', 'ow', 'kh', 'kw'):
    found = re.search(rf'(?:^|_|\d){key}(\d+)', problem)
    if found:
      values[key] = int(found.group(1))
  if not all(k in values for k in ('mb', 'ic', 'oc', 'oh', 'ow', 'kh', 'kw')):
    return None
  per_group = values['ic'] * values['oc'] / values.get('g', 1)
  return 2.0 * values['mb'] * values['oh'] * values['ow'] * values['kh'] * values['kw'] * per_group


def summarize(executions: list[Execution], steps: int, top: int = 20) -> dict:
  """Per-step milliseconds by (primitive, direction) and by convolution problem."""
  by_kind, by_problem = collections.Counter(), collections.Counter()
  calls, kernels = collections.Counter(), {}
  for e in executions:
    by_kind[(e.primitive, e.direction)] += e.ms / steps
    if e.primitive == 'convolution':
      key = (e.direction, e.problem)
      by_problem[key] += e.ms / steps
      calls[key] += 1 / steps
      kernels[key] = e.implementation
  problems = []
  for (direction, problem), ms in by_problem.most_common(top):
    flops = convolution_flops(problem)
    per_step = calls[(direction, problem)]
    problems.append({'direction': direction, 'problem': problem,
                     'kernel': kernels[(direction, problem)], 'calls': per_step, 'ms': ms,
                     'gflops_per_s': flops * per_step / ms / 1e6 if flops else None})
  conv_flops = sum(convolution_flops(e.problem) or 0.0 for e in executions
                   if e.primitive == 'convolution') / steps
  return {'steps': steps, 'total_ms': sum(by_kind.values()),
          'convolution_gflop': conv_flops / 1e9,
          'kinds': [{'primitive': p, 'direction': d, 'ms': ms}
                    for (p, d), ms in by_kind.most_common()],
          'problems': problems}


def markdown(summary: dict, source: str) -> str:
  kinds = report.table(['primitive', 'direction', 'ms / step'],
                       [[k['primitive'], k['direction'], f"{k['ms']:.1f}"]
                        for k in summary['kinds']])
  problems = report.table(
      ['direction', 'problem', 'kernel', 'calls / step', 'ms / step', 'GFLOP/s'],
      [[p['direction'], p['problem'], p['kernel'], f"{p['calls']:g}", f"{p['ms']:.1f}",
        '-' if p['gflops_per_s'] is None else f"{p['gflops_per_s']:.0f}"]
       for p in summary['problems']])
  return (f"# oneDNN's own time per step: {source}\n\n"
          f"{summary['total_ms']:.0f} ms per step in oneDNN primitives "
          f"({summary['convolution_gflop']:.1f} GFLOP of convolutions), over "
          f"{summary['steps']} steps.\n\n" + kinds + '\n' + problems)


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog='python -m benchmarks.onednn_verbose',
                                   description=__doc__.split('\n\n')[0])
  parser.add_argument('log', type=pathlib.Path, help='output of a run with ONEDNN_VERBOSE set')
  parser.add_argument('--steps', type=int, required=True,
                      help='steps (or calls) the log holds, warm-up included')
  parser.add_argument('--top', type=int, default=20, help='convolution problems listed')
  args = parser.parse_args(sys.argv[1:] if argv is None else argv)
  if args.steps < 1 or args.top < 0:
    print('error: --steps must be >= 1 and --top >= 0', file=sys.stderr)
    return 2
  try:
    with args.log.open(errors='replace') as f:
      executions = [e for e in map(parse_line, f) if e is not None]
  except OSError as error:
    print(f'error: cannot read {args.log}: {error.strerror}', file=sys.stderr)
    return 2
  if not executions:
    print(f'error: {args.log} has no oneDNN execution lines (was ONEDNN_VERBOSE=profile_exec '
          'set?)', file=sys.stderr)
    return 2
  print(markdown(summarize(executions, args.steps, args.top), str(args.log)), end='')
  return 0


if __name__ == '__main__':
  sys.exit(main())
