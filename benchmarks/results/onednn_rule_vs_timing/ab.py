"""A/B: base (bea6444) vs the working tree, fresh process per measurement, order alternating.
usage: python ab2.py ROUNDS case... (case: train:SCALE:BATCH or ttst:SCALE:BATCH)"""
import json, subprocess, sys, os, statistics
rounds = int(sys.argv[1]); cases = sys.argv[2:]
code = '''
import json, sys
from benchmarks import cases
kind, scale, batch = sys.argv[1].split(':')
if kind == 'train':
  r = cases.train_case('trajectory', scale, int(batch), dtype='float32', iters=int(sys.argv[2]))
  print(json.dumps({'value': r['samples_per_s'], 'unit': 'samples/s'}))
else:
  r = cases.inference_case('trajectory', scale, int(batch), dtype='float32', iters=int(sys.argv[2]), ttst=True, num_samples=20)
  print(json.dumps({'value': r['s_per_trajectory'], 'unit': 's/track'}))
'''
out = {}
for case in cases:
  iters = '5' if case.startswith('train:reduced') else '3'
  for r in range(rounds):
    order = ['base', 'main'] if r % 2 == 0 else ['main', 'base']
    for tree in order:
      d = f'/work/{tree}'
      res = subprocess.run([sys.executable, '-c', code, case, iters], cwd=d, capture_output=True, text=True,
                           env=dict(os.environ, PYTHONPATH=d))
      v = json.loads(res.stdout.strip().splitlines()[-1]) if res.returncode == 0 else {'error': res.stderr[-500:]}
      load = open('/proc/loadavg').read().split()[0]
      print(case, tree, r, v, 'load', load, flush=True)
      out.setdefault(case, {}).setdefault(tree, []).append(v.get('value'))
for case, trees in out.items():
  b, m = statistics.median(trees['base']), statistics.median(trees['main'])
  print(f'{case}: base median {b:.4g}, main median {m:.4g}, main/base {m/b:.3f}', flush=True)
