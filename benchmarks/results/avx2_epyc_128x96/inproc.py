"""In one process, compiled variants of the 1/16 train step interleaved step by step.
usage: python inproc.py ROUNDS VARIANT...  VARIANT: name[:opt=val,...][:omp=N][:blocked=SPEC]"""
import os, sys, time, statistics
import jax
from benchmarks import cases
from goalnet_jax import checkpoints, parallel, steps, train_state
rounds = int(sys.argv[1])
module = os.environ.get('MODULE', 'trajectory'); batch_n = int(os.environ.get('BATCH', '8'))
config = cases.make_config(module, cases.SCALES[os.environ.get('SCALE', 'reduced')], batch_n, os.environ.get('DT', 'float32'), ())
mesh = parallel.make_mesh(); model = checkpoints.model_from_config(config)
state = train_state.create_train_state(config, model, mesh, cases.init_variables(model, checkpoints.canvas_size(config)))
batch = parallel.global_batch(cases.train_batch(config, batch_n, with_scene=module == 'full'), mesh)
fn, variants = steps.train_step, []
import functools
for spec in sys.argv[2:]:
  name, *parts = spec.split(':'); opts, omp, blocked = {}, None, ''
  for p in parts:
    k, v = p.split('=', 1)
    if k == 'omp': omp = v
    elif k == 'blocked': blocked = v
    else: opts[k] = {'true': True, 'false': False}.get(v, v)
  if omp: os.environ['OMP_NUM_THREADS'] = omp
  else: os.environ.pop('OMP_NUM_THREADS', None)
  j = jax.jit(functools.partial(fn, model=model, config=steps.step_config(config)), donate_argnums=0)
  compiled = j.lower(state, batch).compile(compiler_options=opts or None)
  variants.append((name, compiled, blocked))
os.environ.pop('OMP_NUM_THREADS', None)
times = {n: [] for n, _, _ in variants}
for r in range(rounds + 1):
  for name, c, blocked in (variants if r % 2 == 0 else variants[::-1]):
    os.environ['GOALNET_ONEDNN_BLOCKED'] = blocked
    t = time.perf_counter(); state, m = c(state, batch); jax.block_until_ready(state); t = time.perf_counter() - t
    if r: times[name].append(t)
base = statistics.median(times[variants[0][0]])
for n, ts in times.items():
  print(f'{n}: median {statistics.median(ts):.3f} s/step ({batch_n/statistics.median(ts):.2f} samples/s), {base/statistics.median(ts):.3f}x of {variants[0][0]}; min {min(ts):.3f}', flush=True)
