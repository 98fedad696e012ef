"""The bf16 parity table of #47 from training workdirs (or copies of their metrics.jsonl and
config.json): per run, the mean logged training loss per 500 updates, the validation loss and
deterministic C_MSE at each evaluation, best of 20 with TTST on the 300 seeded validation
windows at each scoring, and the run's median samples/s; then whether each bf16 run's best of
20 lies within the float32 runs' range.

usage: python summarize.py DIR=label [DIR=label ...]   (labels starting 'float32' or 'bf16')
"""
import json
import pathlib
import statistics
import sys


def read(directory):
  records = {}
  for line in (pathlib.Path(directory) / 'metrics.jsonl').read_text().splitlines():
    record = json.loads(line)
    if record.get('stage') != 'bbox':  # a resumed run repeats steps: the later record wins
      records.setdefault(record['step'], {}).update(record)
  return dict(sorted(records.items()))


runs = {label: read(path) for path, _, label in (a.partition('=') for a in sys.argv[1:])}
print('| run | update | train loss (mean of the 500 before) | val loss | C_MSE, one future | '
      'best of 20: C_MSE / CF_MSE | samples/s (median so far) |')
print('|---|---:|---:|---:|---:|---:|---:|')
scores = {}
for label, records in runs.items():
  for step, record in records.items():
    if 'val_loss' not in record:
      continue
    losses = [r['train_loss'] for s, r in records.items() if step - 500 < s <= step and 'train_loss' in r]
    rates = [r['samples_per_s'] for s, r in records.items() if s <= step and 'samples_per_s' in r]
    best = (f"{record['score_cmse']:.1f} / {record['score_cfmse']:.1f}" if 'score_cmse' in record
            else '–')
    if 'score_cmse' in record:
      scores.setdefault(step, {})[label] = (record['score_cmse'], record['score_cfmse'])
    print(f"| {label} | {step} | {statistics.mean(losses):.4f} | {record['val_loss']:.4f} | "
          f"{record['cmse']:.0f} | {best} | {statistics.median(rates):.2f} |")
print()
for step, by_run in scores.items():
  floats = [v for k, v in by_run.items() if k.startswith('float32')]
  if len(floats) < 2:
    continue
  for metric, index in (('C_MSE', 0), ('CF_MSE', 1)):
    low, high = min(v[index] for v in floats), max(v[index] for v in floats)
    verdicts = ', '.join(f"{k} {v[index]:.1f} ({'inside' if low <= v[index] <= high else f'{v[index] / high - 1:+.1%} off the top' if v[index] > high else 'below'})"
                         for k, v in by_run.items() if k.startswith('bf16'))
    print(f'update {step}, {metric}: float32 seeds {low:.1f}-{high:.1f} (spread {high / low - 1:.1%}); {verdicts}')
