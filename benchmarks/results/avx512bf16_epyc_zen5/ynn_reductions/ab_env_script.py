"""Environment A/B of a timing script; a fresh process per variant, order rotating.
usage: SCRIPT=path python ab_env.py ROUNDS ARGS NAME=K:V[;K:V] ...  (ARGS: the script's, space-separated)"""
import json, os, subprocess, sys, statistics
rounds, script_args = int(sys.argv[1]), sys.argv[2].split()
variants = [a.split('=', 1) for a in sys.argv[3:]]
res = {}
for r in range(rounds):
  order = variants[r % len(variants):] + variants[:r % len(variants)]
  for name, spec in order:
    env = dict(os.environ)
    for kv in filter(None, spec.split(';')):
      k, v = kv.split(':', 1); env[k] = v
    out = subprocess.run([sys.executable, os.environ['SCRIPT'], *script_args], cwd='/work/main',
                         env=env, capture_output=True, text=True)
    line = [l for l in out.stdout.splitlines() if l.startswith('RESULT')]
    v = json.loads(line[0][7:])['samples_per_s'] if line else None
    if v is None: print(out.stderr[-1500:])
    print(r, name, v, flush=True)
    res.setdefault(name, []).append(v)
base = res[variants[0][0]]
for name, vs in res.items():
  ratios = [a / b for a, b in zip(vs, base)]
  print(f'{name}: median {statistics.median(vs):.4g}/s; per-round ratio to {variants[0][0]}: median {statistics.median(ratios):.3f}x, {sum(x > 1 for x in ratios)}/{len(ratios)} faster; {[round(v, 4) for v in vs]}')
