"""The record of a run: its sections, each guarded, written as JSON and Markdown after every
step."""

from __future__ import annotations

import json
import pathlib
import time
import traceback
from typing import Any, Callable

from benchmarks import report, timing
from benchmarks.device_run.plan import RESULTS_NAME

def error_text(error: BaseException) -> str:
  """'Type: first line of the message' (XLA's out-of-memory reports run to pages)."""
  lines = str(error).strip().splitlines()
  return f'{type(error).__name__}: {lines[0] if lines else ""}'[:500]


def write_results(results: dict[str, Any], out: pathlib.Path) -> None:
  """DIR/device_run.json and .md, each written whole to a temporary name and renamed (a run
  killed mid-write keeps the previous complete files)."""
  for suffix, text in (('.json', json.dumps(results, indent=1) + '\n'),
                       ('.md', markdown(results))):
    path = out / (RESULTS_NAME + suffix)
    partial = path.with_name(path.name + '.partial')
    partial.write_text(text)
    partial.replace(path)


class Run:
  """The results of one run, their files and the progress log."""

  def __init__(self, out: pathlib.Path, meta: dict[str, Any]):
    self.out = out
    self.results: dict[str, Any] = {'meta': meta, 'sections': {}}
    self._start = time.perf_counter()

  def log(self, message: str) -> None:
    print(f'[{time.perf_counter() - self._start:7.1f}s] {message}', flush=True)

  def save(self) -> None:
    self.results['meta']['wall_s'] = time.perf_counter() - self._start
    write_results(self.results, self.out)

  def section(self, name: str, fn: Callable[[dict[str, Any]], None], *,
              skip: str | None = None) -> dict[str, Any]:
    """Runs ``fn(section)``, which fills the section's dict; any exception is recorded."""
    section = self.results['sections'][name] = {'status': 'running'}
    if skip:
      section['status'] = 'skipped'
      section['reason'] = skip
      self.log(f'{name}: skipped ({skip})')
      self.save()
      return section
    self.log(f'{name}: start')
    self.save()
    start = time.perf_counter()
    try:
      fn(section)
      section['status'] = 'ok'
    except Exception as e:  # a failing section must not cost the sections after it
      traceback.print_exc()
      section['status'] = 'error'
      section['error'] = error_text(e)
    section['wall_s'] = time.perf_counter() - start
    section['device_peak_bytes'] = timing.device_peak_bytes()
    section['process_peak_rss_bytes'] = timing.process_peak_rss_bytes()
    self.save()
    self.log(f"{name}: {section['status']} in {section['wall_s']:.1f} s"
             + (f" ({section['error']})" if 'error' in section else ''))
    return section


def _number(value: Any) -> str:
  """A metric for a table: no decimals from 100 up (MSEs), else 4 significant digits."""
  if value is None:
    return '–'
  if isinstance(value, float):
    return f'{value:.0f}' if abs(value) >= 100 else f'{value:.4g}'
  return str(value)


def markdown(results: dict[str, Any]) -> str:
  """The results as a Markdown report (sections not run yet are left out)."""
  meta, sections = results['meta'], results['sections']
  parts = ['# GoalNet JAX: device run\n\n',
           f"`{meta['command']}` — {meta['date_utc']}, {meta.get('wall_s', 0):.0f} s.\n"]
  for name, section in sections.items():
    status = section['status']
    if status != 'ok':
      detail = section.get('error') or section.get('reason') or ''
      parts.append(f'\n**{name}: {status}**' + (f' — {detail}' if detail else '') + '\n')
  env = sections.get('environment', {})
  if env.get('status') == 'ok':
    parts.append(
        f"\n## Environment\n\n{env['platform']} ({env['device_kind']}, {env['device_count']} "
        f"device(s), {report.mib(env['device_memory_bytes'])} MiB, runtime "
        f"{env['platform_version']}), {env['cpu_count']} CPUs, jax {env['jax']}, jaxlib "
        f"{env['jaxlib']}, flax {env['flax']}, optax {env['optax']}, orbax "
        f"{env['orbax_checkpoint']}, Python {env['python']}, XLA_FLAGS "
        f"`{env['xla_flags'] or '-'}`, default matmul precision "
        f"{env['default_matmul_precision'] or 'default'}.\n")
  parts.append(_speed_markdown(sections.get('speed')))
  stream = sections.get('stream', {})
  if stream.get('status') == 'ok':
    from benchmarks import stream_latency
    parts.append('\n## Streaming latency\n\n' + stream_latency.markdown(stream))
  parts.append(_training_markdown(sections.get('training')))
  test = sections.get('test', {})
  if test.get('status') == 'ok':
    from goalnet_jax import evaluate
    parts.append(f"\n## Test split: {test['windows']} seeded windows (seed {test['subset_seed']}),"
                 f" best of {test['num_samples']} with TTST\n\n")
    parts.append(evaluate.markdown_table(test['method'], test['goalnet'])
                 + evaluate.format_row('Constant velocity', test['constant_velocity']) + '\n')
    parts.append(f"\nGoalNet scoring took {test['goalnet_wall_s']:.1f} s (compilation "
                 'included).\n')
  epoch = sections.get('epoch', {})
  if epoch.get('status') == 'ok' and epoch['rows']:
    parts.append(f"\n## Epoch time\n\nA JAAD epoch is {epoch['jaad_train_windows']:,} windows. "
                 f"The authors report {epoch['authors_epoch_hours']} h per epoch of "
                 f"{epoch['authors_epoch_samples']:,} augmented samples "
                 f"({epoch['authors_samples_per_s']:.2f} samples/s) on "
                 f"{epoch['authors_setup']}.\n\n")
    parts.append(report.table(
        ['rate measured', 'windows/s', 'h per 16,991-window epoch',
         "h per the authors' 65,648-sample epoch", 'x authors'],
        [[r['what'], r['windows_per_s'], r['epoch_hours'], r['authors_epoch_hours_here'],
          r['speedup_over_authors']] for r in epoch['rows']]))
  peaks = [(name, s['device_peak_bytes'], s['process_peak_rss_bytes'])
           for name, s in sections.items() if 'process_peak_rss_bytes' in s]
  if peaks:
    parts.append('\n## Peak memory (so far, after each section)\n\n')
    parts.append(report.table(['after', 'device peak MiB', 'host peak RSS MiB'],
                              [[n, report.mib(d), report.mib(h)] for n, d, h in peaks]))
  return ''.join(parts)


def _speed_markdown(speed_section: dict[str, Any] | None) -> str:
  if not speed_section or not speed_section.get('cases'):
    return ''
  peaks = ', '.join(f"{dtype} {peak['gflops_per_s'] / 1e3:.4g} TFLOP/s"
                    for dtype, peak in speed_section['matmul_peak'].items())
  entries = speed_section['cases']
  done = lambda kind: [e for e in entries if e['kind'] == kind and 'median_s' in e]
  parts = [f"\n## Speed ({speed_section['scale']} scale)\n\nMatmul peak measured in this run: "
           f'{peaks}.\n']
  if done('train'):
    parts.append('\n### Train step\n\n')
    parts.append(report.table(
        ['module', 'dtype', 'canvas', 'batch', 'samples/s', 'step ms', 'compile s',
         'GFLOP/step', 'of peak', 'XLA memory MiB', 'h per JAAD epoch'],
        [[report.module_label(e), e['dtype'], f"{e['canvas'][1]}x{e['canvas'][0]}", e['batch'],
          e['samples_per_s'], 1e3 * e['median_s'], e['compile_s'], e['gflops'],
          f"{100 * e['peak_fraction']:.0f}%", report.mib(e['memory_bytes']), e['epoch_hours']]
         for e in done('train')]))
  if done('predict'):
    parts.append('\n### TTST prediction (K = 20)\n\n')
    parts.append(report.table(
        ['module', 'dtype', 'canvas', 'batch', 'ms/trajectory', 'trajectories/s', 'batch ms',
         'compile s', 'of peak', 'XLA memory MiB'],
        [[report.module_label(e), e['dtype'], f"{e['canvas'][1]}x{e['canvas'][0]}", e['batch'],
          1e3 * e['s_per_trajectory'], e['trajectories_per_s'], 1e3 * e['median_s'],
          e['compile_s'], f"{100 * e['peak_fraction']:.0f}%", report.mib(e['memory_bytes'])]
         for e in done('predict')]))
  if speed_section.get('cache'):
    parts.append('\n### Cached trunk vs full model (train step)\n\n')
    parts.append(report.table(
        ['dtype', 'batch', 'full step ms', 'cached step ms', 'speed-up'],
        [[c['dtype'], c['batch'], 1e3 * c['full_step_s'], 1e3 * c['cached_step_s'],
          c['speedup']] for c in speed_section['cache']]))
  missing = [e for e in entries if 'median_s' not in e]
  if missing:
    parts.append('\nNot measured:\n\n' + ''.join(
        f"- {e['kind']} {e['module']} batch {e['batch']} {e['dtype']}: "
        f"{e.get('error') or e.get('skipped')}\n" for e in missing))
  return ''.join(parts)


def _training_markdown(training: dict[str, Any] | None) -> str:
  if not training or 'end_step' not in training:
    return ''
  height, width = training['canvas']
  parts = [f"\n## Training segment\n\n`{training['recipe']}` at scale {training['scale']} "
           f"({width}x{height}), trajectory only, batch {training['batch_size']}, in "
           f"`{training['workdir']}`: steps {training['resumed_from_step']} -> "
           f"{training['end_step']} ({training['windows']:,} windows) in "
           f"{len(training['chunks'])} chunk(s), {training['windows_per_s']:.1f} windows/s "
           'in training steps. Validation on the first '
           f"{training['val_windows']} validation windows, score (best of 20, TTST) on "
           f"{training['score_windows']} seeded ones, every {training['eval_every']} steps.\n\n"]
  columns = ('step', 'epoch', 'val_loss', 'cmse', 'cfmse', 'score_cmse', 'score_cfmse',
             'cv_cmse')
  parts.append(report.table(list(columns), [[_number(row.get(c)) for c in columns]
                                            for row in training['validations']]))
  best = training.get('best_validation')
  if best:
    parts.append(f"\nBest validation C_MSE of the workdir: {_number(best['cmse'])} at step "
                 f"{best['step']}.\n")
  return ''.join(parts)
