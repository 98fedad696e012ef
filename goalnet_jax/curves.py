"""Learning curves from training workdirs, as a PNG.

  python -m goalnet_jax.curves workdir/a[=label] [workdir/b[=label] ...] --output curves.png
      [--baseline-cmse 1569] [--target-cmse 146]

Reads each workdir's ``metrics.jsonl`` and ``config.json``; plots the training loss, the
validation C_MSE of deterministic decoding and, for runs that logged it (``train.score_every``),
the benchmark's best-of-20 TTST C_MSE on the seeded validation subset, against the number of
training windows seen (steps x batch size), one line per run, with optional horizontal lines
for a baseline and a target C_MSE. Needs matplotlib (``pip install goalnet-jax[plot]``).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Any

from goalnet_jax import checkpoints


class CurvesError(Exception):
  """A workdir without readable metrics; the message names the file."""


def read_run(workdir: pathlib.Path) -> dict[str, list[tuple[float, float]]]:
  """``{'train_loss' | 'cmse' | 'score_cmse' | 'score_cv_cmse': [(windows, value)]}`` of one
  workdir."""
  metrics_path = workdir / checkpoints.METRICS_FILE
  if not metrics_path.is_file():
    raise CurvesError(f'{metrics_path}: no such file (is {workdir} a training workdir?)')
  config = checkpoints.load_config(workdir)
  batch = int(config.train.batch_size)
  # A resumed run repeats the steps after its last checkpoint: the later record of a step wins.
  by_step: dict[str, dict[int, float]] = {'train_loss': {}, 'cmse': {}, 'score_cmse': {},
                                          'score_cv_cmse': {}}
  for line_number, line in enumerate(metrics_path.read_text().splitlines(), start=1):
    try:
      record: dict[str, Any] = json.loads(line)
    except json.JSONDecodeError as e:
      raise CurvesError(f'{metrics_path}:{line_number}: not JSON ({e.msg})') from None
    if record.get('stage') == 'bbox':
      continue
    for key, values in by_step.items():
      if key in record:
        values[int(record['step'])] = float(record[key])
  if not by_step['train_loss']:
    raise CurvesError(f'{metrics_path}: no training-loss records')
  return {key: [(step * batch, value) for step, value in sorted(values.items())]
          for key, values in by_step.items()}


def plot(runs: dict[str, dict[str, list[tuple[float, float]]]], output: pathlib.Path, *,
         baseline_cmse: float | None = None, target_cmse: float | None = None) -> None:
  """Panels (training loss; validation C_MSE, log scale; best of 20 when any run scored it),
  one line per run."""
  try:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
  except ImportError:
    raise CurvesError('plotting needs matplotlib: pip install "goalnet-jax[plot]"') from None
  scored = any(curves['score_cmse'] for curves in runs.values())
  fig, axes = plt.subplots(1, 3 if scored else 2, figsize=(16 if scored else 11, 4))
  loss_ax, cmse_ax = axes[:2]
  # One colour per run in every panel, also where only some runs have a curve.
  palette = plt.rcParams['axes.prop_cycle'].by_key()['color']
  for index, (label, curves) in enumerate(runs.items()):
    color = palette[index % len(palette)]
    loss_ax.plot(*zip(*curves['train_loss']), color=color, label=label)
    if curves['cmse']:
      cmse_ax.plot(*zip(*curves['cmse']), color=color, marker='o', label=label)
    if scored and curves['score_cmse']:
      axes[2].plot(*zip(*curves['score_cmse']), color=color, marker='o', label=label)
      if curves['score_cv_cmse']:  # constant velocity on the run's own scoring windows
        axes[2].axhline(curves['score_cv_cmse'][-1][1], color=color, linestyle='--',
                        alpha=0.6, label=f'constant velocity ({label} windows)')
  # Log scales: recipes differ by orders of magnitude early on (e.g. the final-bias init).
  loss_ax.set(xlabel='training windows seen', ylabel='training loss (BCE x scale)',
              yscale='log', title='training loss')
  cmse_ax.set(xlabel='training windows seen', ylabel='validation C_MSE (px²)', yscale='log',
              title='validation C_MSE (deterministic decoding)')
  if scored:
    axes[2].set(xlabel='training windows seen', ylabel='validation C_MSE (px²)', yscale='log',
                title='best of 20 with TTST, seeded validation subset')
  if baseline_cmse is not None:
    cmse_ax.axhline(baseline_cmse, color='grey', linestyle='--', label='constant velocity')
  for ax in axes[1:]:
    if target_cmse is not None:
      ax.axhline(target_cmse, color='black', linestyle=':', label='target')
  for ax in axes:
    ax.grid(alpha=0.3)
    ax.legend(fontsize='small')
  fig.tight_layout()
  output.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(output, dpi=110)
  plt.close(fig)


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog='python -m goalnet_jax.curves', description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('runs', nargs='+', help='training workdirs, each optionally =label')
  parser.add_argument('--output', required=True, type=pathlib.Path, help='PNG to write')
  parser.add_argument('--baseline-cmse', type=float, default=None,
                      help='draw this C_MSE on the validation panel as a dashed line (e.g. '
                           'constant velocity; the best-of-20 panel draws the runs\' own)')
  parser.add_argument('--target-cmse', type=float, default=None,
                      help='draw this C_MSE as a dotted line (e.g. the method to beat)')
  args = parser.parse_args(argv)
  try:
    runs = {}
    for spec in args.runs:
      path, _, label = spec.partition('=')
      runs[label or pathlib.Path(path).name] = read_run(pathlib.Path(path))
    plot(runs, args.output, baseline_cmse=args.baseline_cmse, target_cmse=args.target_cmse)
  except (CurvesError, checkpoints.CheckpointError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  print(f'wrote {args.output}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
