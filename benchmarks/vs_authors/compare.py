"""The run: rounds of every variant's worker in alternating order, the median ratios, the
report."""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import platform
import shlex
import statistics
import sys
import tempfile
from typing import Any

from benchmarks import workers
from benchmarks.vs_authors import machine
from benchmarks.vs_authors.inputs import (AUTHORS_KMEANS_ITERS, REPO_ROOT, BenchmarkError, Variant,
                                         ratio_pairs, resolve_canvas, variants, write_inputs)

MODEL_NAMES = {'trajectory': 'trajectory module', 'det': 'GoalNet-Det'}


def run_side(side: str, spec: dict[str, Any], python: str, env: dict[str, str]) -> dict[str, Any]:
  """One worker process; its JSON (the last stdout line)."""
  command = [python, '-m', 'benchmarks.vs_authors', '--worker', side, '--spec', json.dumps(spec)]
  return workers.run_worker(side, command, env=env, cwd=REPO_ROOT, error=BenchmarkError)


def _spread(values: list[float]) -> dict[str, Any]:
  return {'median': statistics.median(values), 'min': min(values), 'max': max(values),
          'per_round': values}


def variant_names(rounds: list[dict[str, Any]]) -> list[str]:
  """The variants of the rounds (``ours``, ``theirs``, ``ours_bf16``, ...), in the order of the
  even rounds."""
  return [key for key, value in rounds[0].items() if isinstance(value, dict)]


def summarize(rounds: list[dict[str, Any]], cases: tuple[str, ...]) -> dict[str, Any]:
  """Median over rounds of each variant's speed and of the per-round ratios ours/theirs.

  The ratio of a round divides numbers measured minutes apart under the same load; the median
  of those ratios, not the ratio of the medians, is the figure to read. Speeds: train
  samples/s; ttst trajectories/s (the inverse of s/trajectory). ``variants``: each variant's
  speed; ``ratios``: ``'A/B'`` for each pair of ``inputs.ratio_pairs`` (every float32 variant of
  ours over their float32, every bf16 one over their autocast and their float32), with
  ``speed_ratio`` > 1: ours faster, and ``cpu_ratio``: the same from process CPU time (all
  threads), steadier on a shared machine. ``ours``, ``theirs``, ``speed_ratio`` and
  ``cpu_ratio`` at the top are those of our float32 (first ``--convs`` path) over their float32
  where the run has both.
  """
  names = variant_names(rounds)
  summary = {}
  for case in cases:
    if case == 'train':
      speed = lambda e: e['samples_per_s']
      cpu = lambda e: 1 / e['cpu_s']
    else:
      speed = lambda e: 1 / e['s_per_trajectory']
      cpu = lambda e: 1 / e['cpu_s_per_trajectory']
    entries = {name: [r[name][case] for r in rounds] for name in names}
    ratios = {}
    for ours, theirs in ratio_pairs(names):
      pairs = list(zip(entries[ours], entries[theirs]))
      ratios[f'{ours}/{theirs}'] = {
          'ours': ours, 'theirs': theirs,
          'speed_ratio': _spread([speed(o) / speed(t) for o, t in pairs]),
          'cpu_ratio': _spread([cpu(o) / cpu(t) for o, t in pairs])}
    summary[case] = {'unit': 'samples/s' if case == 'train' else 'trajectories/s',
                     'variants': {name: _spread([speed(e) for e in entries[name]])
                                  for name in names},
                     'ratios': ratios}
    for name in ('ours', 'theirs'):
      if name in names:
        summary[case][name] = summary[case]['variants'][name]
    if 'ours/theirs' in ratios:
      summary[case]['speed_ratio'] = ratios['ours/theirs']['speed_ratio']
      summary[case]['cpu_ratio'] = ratios['ours/theirs']['cpu_ratio']
  return summary


def _convolutions(name: str, entry: dict[str, Any]) -> str:
  """Where a variant's convolutions ran, as its worker reported it."""
  if name.startswith('theirs'):
    version = entry.get('onednn_version')
    return 'torch' + (f' (oneDNN {version})' if version else '')
  if entry.get('onednn'):
    return f'oneDNN {entry.get("onednn_version")}'
  convs = entry.get('convs')
  if convs in (None, 'xla'):
    return 'XLA'
  if entry.get('onednn_version'):
    return f'XLA (GOALNET_CONV={convs}: oneDNN has no {entry.get("dtype")} kernels on this CPU)'
  return f'XLA (GOALNET_CONV={convs}: oneDNN did not load)'


def _cpu_line(meta: dict[str, Any]) -> str:
  cpu = meta.get('cpu')
  if not cpu:
    return ''
  has = ' '.join(cpu['flags']) or 'none'
  lacks = f', lacks {" ".join(cpu["missing_flags"])}' if cpu.get('missing_flags') else ''
  versions = []
  if meta.get('jax'):
    versions.append(f'jax {meta["jax"]}, oneDNN {meta.get("onednn") or "not loaded"} (ours: '
                    + ', '.join(f'{n} {"on oneDNN" if on else "on XLA"}'
                                for n, on in meta.get('onednn_active', {}).items()) + ')')
  if meta.get('torch'):
    versions.append(f'torch {meta["torch"]} (oneDNN {meta.get("torch_onednn")})')
  numbers = (f' (family {cpu["family"]}, model {cpu["model"]})'
             if cpu.get('family') is not None else '')
  return (f'CPU: {cpu["name"]}{numbers}, {cpu["cores"]} cores; has {has}{lacks}. '
          + '; '.join(versions) + ('.' if versions else '') + '\n\n')


def _page_faults(entry: dict[str, Any]) -> str:
  """A case's median minor page faults per timed call ('-' in results from before they were
  counted)."""
  return f'{entry["page_faults"]:,.0f}' if 'page_faults' in entry else '-'


def markdown(result: dict[str, Any]) -> str:
  # Imported here: report imports JAX, which their worker (this package under torch alone)
  # does not have.
  from benchmarks import report
  meta = result['meta']
  height, width = meta['canvas']
  names = {'train': f'train step, batch {meta["batch"]}',
           'ttst': f'TTST K={meta["num_samples"]}, batch {meta["infer_batch"]}'}
  labels = {v['name']: v['label'] for v in meta.get('variants', [])}
  last = result['rounds'][-1]
  label = lambda name: labels.get(name, name)
  rows = []  # the ratios, our float32 over their float32 first
  for case, s in result['summary'].items():
    for r in s['ratios'].values():
      rows.append([names[case], s['unit'], s['variants'][r['ours']]['median'],
                   s['variants'][r['theirs']]['median'], f'{r["speed_ratio"]["median"]:.3g}x',
                   f'{r["speed_ratio"]["min"]:.3g}-{r["speed_ratio"]["max"]:.3g}',
                   f'{r["cpu_ratio"]["median"]:.3g}x',
                   f'{label(r["ours"])} / {label(r["theirs"])}'])
  model = MODEL_NAMES[meta.get('module', 'trajectory')]
  text = [f'# Ours vs the authors\' PyTorch code, {model}, {width}x{height}\n',
          f'\n**Warning: {meta["busy_warning"]}.**\n\n' if meta.get('busy_warning') else '\n',
          _cpu_line(meta)]
  if rows:
    text += [report.table(['case', 'unit', 'ours', 'theirs', 'speed ours/theirs',
                           'per-round range', 'CPU-time ratio', 'variants'], rows), '\n']
  for case, s in result['summary'].items():
    rows = [[label(name), v['median'], f'{v["min"]:.4g}-{v["max"]:.4g}',
             _convolutions(name, last[name]), _page_faults(last[name][case])]
            for name, v in s['variants'].items()]
    text += [f'{names[case]}, every variant:\n\n',
             report.table(['variant', s['unit'], 'per-round range', 'convolutions',
                           'page faults / call (last round)'], rows), '\n']
  ours = next((last[n] for n in variant_names([last]) if n.startswith('ours')), None)
  theirs_names = [n for n in variant_names([last]) if n.startswith('theirs')]
  theirs = last[theirs_names[0]] if theirs_names else None
  sides = []
  if ours:
    per_case = [f'{case} `{ours[case]["xla_flags"]}`' for case in ('train', 'ttst')
                if 'xla_flags' in ours.get(case, {})]
    sides.append(f'ours: jax {ours["jax"]}, XLA_FLAGS '
                 + ('; '.join(per_case) if per_case else f'`{ours["xla_flags"]}`')
                 + (f', host memory {ours["host_memory"]}' if 'host_memory' in ours else ''))
  if theirs:
    sides.append(f'theirs: torch {theirs["torch"]}'
                 + (f' (oneDNN {theirs["onednn_version"]}, CPU capability '
                    f'{theirs.get("cpu_capability")})' if theirs.get('onednn_version') else '')
                 + f', {theirs["torch_threads"]} threads, stand-ins for '
                   f'{theirs["stand_ins"] or "nothing"}')
  text.append(
      f'Medians of {meta["rounds"]} rounds, each one fresh process per variant in alternating '
      f'order ({meta["steps"]} timed training steps, {meta["infer_iters"]} timed TTST calls per '
      f'process, after one untimed); a ratio is the median of the per-round ratios (> 1: ours '
      f'faster). {meta["nproc"]} cores, load average {meta["load_average_start"]} at the start '
      f'and {meta["load_average_end"]} at the end. {"; ".join(sides)}. Their autocast variant '
      "runs their forward pass and loss (train) and their network calls (TTST) under "
      "`torch.autocast('cpu', dtype=torch.bfloat16)`, backward outside; ours bfloat16 is the "
      "model dtype (bf16 convolutions with float32 accumulation, float32 logits and loss).\n")
  if theirs and 'train' in theirs:
    text.append(f'\nTheir training step spends {theirs["train"]["heatmaps_s"]:.3g} s of '
                f'{theirs["train"]["median_s"]:.3g} s cutting heatmaps on the host; their '
                f'encoder gets {theirs["train"]["input_channels"]} channels, ours 15.\n')
  for name in theirs_names:
    if 'ttst' not in last[name]:
      continue
    ttst = last[name]['ttst']
    text.append(f'\n{labels.get(name, name).capitalize()} TTST: k-means '
                f'{ttst["kmeans_s_per_trajectory"]:.3g} s of {ttst["s_per_trajectory"]:.3g} s per '
                f'trajectory, {ttst["kmeans_iterations"]} iterations per track (limit '
                f'{AUTHORS_KMEANS_ITERS}); pixels below {ttst["rel_threshold"]:g} x the maximum '
                'zeroed (their config/jaad.yaml)'
                + (f', ours {ours["ttst"]["rel_threshold"]:g} (SPEC §6)' if ours and 'ttst' in ours
                   else '') + '.\n')
  if theirs_names and ours and 'ttst' in ours:
    text.append('\nOur TTST includes the bbox module (0.17 MFLOPs), theirs does not (it needs '
                'their trained weights file).\n')
  return ''.join(text)


def _variant_spec(variant: Variant) -> dict[str, Any]:
  if variant.side == 'ours':
    return {'dtype': variant.dtype}
  return {'autocast': variant.dtype == 'autocast'}


def _variant_env(env: dict[str, str], variant: Variant) -> dict[str, str]:
  """Our workers get the variant's ``$GOALNET_CONV``; theirs the environment as it is."""
  if variant.side == 'ours':
    return dict(env, GOALNET_CONV=variant.convs)
  return env


def _run_variant(variant: Variant, spec: dict[str, Any], python: str, env: dict[str, str]
                 ) -> dict[str, Any]:
  """One variant's results: theirs from one worker; ours from one worker per case, since our
  training processes run with other XLA fusions than predicting ones (goalnet_jax.xla_defaults).
  """
  spec, env = dict(spec, **_variant_spec(variant)), _variant_env(env, variant)
  if variant.side == 'theirs':
    return run_side('theirs', spec, python, env)
  result: dict[str, Any] = {'process_wall_s': 0.0}
  for case in spec['cases']:
    part = run_side('ours', dict(spec, cases=[case]), python, env)
    result.update(part, process_wall_s=result['process_wall_s'] + part['process_wall_s'])
  return result


def compare(args: argparse.Namespace, env: dict[str, str], argv: list[str]) -> dict[str, Any]:
  scale_name, scale, canvas = resolve_canvas(args.canvas)
  chosen = variants(args.ours, args.theirs, args.convs)
  load_start = list(os.getloadavg())
  busy = machine.busy_machine(machine.busy_cores(), os.cpu_count() or 1)
  if busy:
    print(f'warning: {busy}', file=sys.stderr, flush=True)
  rounds = []
  with tempfile.TemporaryDirectory(prefix='goalnet_vs_authors_') as folder:
    spec = {'scale_name': scale_name, 'scale': scale, 'canvas': list(canvas),
            'batch': args.batch, 'infer_batch': args.infer_batch, 'steps': args.steps,
            'infer_iters': args.infer_iters, 'num_samples': args.num_samples,
            'threads': args.threads, 'module': args.module, 'cases': list(args.cases),
            'authors_repo': str(args.authors_repo.resolve()),
            'inputs': write_inputs(pathlib.Path(folder), scale, args.batch, args.infer_batch)}
    pythons = {'ours': sys.executable, 'theirs': args.authors_python}
    for r in range(args.rounds):
      order = workers.alternating(chosen, r)
      done = {}
      for variant in order:
        result = _run_variant(variant, spec, pythons[variant.side], env)
        done[variant.name] = result
        parts = []
        if 'train' in result:
          parts.append(f'train {result["train"]["samples_per_s"]:.4g} samples/s')
        if 'ttst' in result:
          parts.append(f'TTST {result["ttst"]["s_per_trajectory"]:.4g} s/trajectory')
        print(f'round {r + 1}/{args.rounds} {variant.label}: {", ".join(parts)} '
              f'(process {result["process_wall_s"]:.1f} s)', flush=True)
      entry: dict[str, Any] = {v.name: done[v.name] for v in chosen}
      entry['order'] = [v.name for v in order]
      rounds.append(entry)
  first = rounds[0]
  ours = next((first[v.name] for v in chosen if v.side == 'ours'), {})
  theirs = next((first[v.name] for v in chosen if v.side == 'theirs'), {})
  meta = {
      'command': 'python -m benchmarks.vs_authors ' + ' '.join(shlex.quote(a) for a in argv),
      'date_utc': datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds'),
      'module': args.module, 'canvas': list(canvas), 'scale': scale, 'scale_name': scale_name,
      'batch': args.batch,
      'infer_batch': args.infer_batch, 'num_samples': args.num_samples, 'rounds': args.rounds,
      'steps': args.steps, 'infer_iters': args.infer_iters, 'threads': args.threads,
      'nproc': os.cpu_count(), 'processor': platform.processor() or platform.machine(),
      'cpu': machine.cpu(),
      'variants': [dict(v._asdict(), label=v.label) for v in chosen],
      'authors_repo': spec['authors_repo'], 'authors_commit': machine.git_head(args.authors_repo),
      'authors_python': args.authors_python,
      'jax': ours.get('jax'), 'flax': ours.get('flax'), 'torch': theirs.get('torch'),
      'onednn': next((first[v.name]['onednn_version'] for v in chosen
                      if v.side == 'ours' and first[v.name].get('onednn_version')), None),
      'onednn_active': {v.name: first[v.name]['onednn'] for v in chosen if v.side == 'ours'},
      'torch_onednn': theirs.get('onednn_version'),
      'load_average_start': load_start, 'load_average_end': list(os.getloadavg()),
      'busy_warning': busy}
  return {'meta': meta, 'summary': summarize(rounds, args.cases), 'rounds': rounds}
