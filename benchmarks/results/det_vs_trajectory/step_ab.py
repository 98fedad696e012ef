"""Det vs trajectory train step at 128x96 batch 8, alternating in one process."""
import json, sys
from benchmarks import cases
rows = []
for rep in range(2):
  for module in ('trajectory', 'det'):
    r = cases.train_case(module, 'reduced', 8, dtype='float32', iters=10)
    rows.append({'rep': rep, 'module': module, 'median_s': r['median_s'], 'min_s': r['min_s'],
                 'samples_per_s': r['samples_per_s']})
    print(rows[-1], flush=True)
json.dump(rows, open(sys.argv[1], 'w'), indent=1)
