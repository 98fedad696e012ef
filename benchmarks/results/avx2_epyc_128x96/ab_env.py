"""A/B of env settings on the 1/16 train step (or $SCRIPT, run as `SCRIPT ITERS MODULE` and
printing a RESULT line as step_time.py does); fresh process each, order rotating.
usage: python ab_env.py ROUNDS ITERS NAME=ENVSPEC ...   (ENVSPEC: K:V;K:V or empty)"""
import json, os, pathlib, subprocess, sys, statistics
rounds, iters = int(sys.argv[1]), sys.argv[2]
variants = [a.split('=', 1) for a in sys.argv[3:]]
module = os.environ.get('MODULE', 'trajectory')
res = {}
for r in range(rounds):
  order = variants[r % len(variants):] + variants[:r % len(variants)]
  for name, spec in order:
    env = dict(os.environ)
    for kv in filter(None, spec.split(';')):
      k, v = kv.split(':', 1); env[k] = v
    here = pathlib.Path(__file__).resolve().parent
    script = os.environ.get('SCRIPT') or str(here / 'step_time.py')
    out = subprocess.run([sys.executable, script, iters, module], cwd=here.parents[2],
                         env=env, capture_output=True, text=True)
    line = [l for l in out.stdout.splitlines() if l.startswith('RESULT')]
    v = json.loads(line[0][7:])['samples_per_s'] if line else None
    if v is None: print(out.stderr[-1500:])
    print(r, name, v, 'load', open('/proc/loadavg').read().split()[0], flush=True)
    res.setdefault(name, []).append(v)
base = statistics.median(res[variants[0][0]])
for name, vs in res.items():
  m = statistics.median(vs); print(f'{name}: median {m:.3f} samples/s ({m/base:.3f}x of {variants[0][0]}) {vs}')
