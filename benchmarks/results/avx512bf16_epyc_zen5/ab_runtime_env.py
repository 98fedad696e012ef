"""One compiled 1/16 train step (trajectory, batch 8, float32), run with environment settings
the oneDNN binding reads on every call, interleaved step by step (ABBA) in one process.
usage: python ab_runtime_env.py ROUNDS NAME=K:V[;K:V] ...   (first variant is the base)"""
import os, sys, time, statistics, functools
import jax
from benchmarks import cases
from goalnet_jax import checkpoints, parallel, steps, train_state
rounds = int(sys.argv[1])
variants = []
for arg in sys.argv[2:]:
  name, spec = arg.split('=', 1)
  variants.append((name, dict(kv.split(':', 1) for kv in filter(None, spec.split(';')))))
module = os.environ.get('MODULE', 'trajectory'); batch_n = 8
config = cases.make_config(module, cases.SCALES['reduced'], batch_n, os.environ.get('DT', 'float32'), ())
mesh = parallel.make_mesh(); model = checkpoints.model_from_config(config)
state = train_state.create_train_state(config, model, mesh, cases.init_variables(model, checkpoints.canvas_size(config)))
batch = parallel.global_batch(cases.train_batch(config, batch_n, with_scene=module == 'full'), mesh)
step = jax.jit(functools.partial(steps.train_step, model=model, config=steps.step_config(config)), donate_argnums=0)
compiled = step.lower(state, batch).compile()
times = {n: [] for n, _ in variants}
for r in range(rounds + 1):
  for name, env in (variants if r % 2 == 0 else variants[::-1]):
    for n, e in variants:
      for k in e: os.environ.pop(k, None)
    os.environ.update(env)
    t = time.perf_counter(); state, m = compiled(state, batch); jax.block_until_ready(state); t = time.perf_counter() - t
    if r: times[name].append(t)
base = statistics.median(times[variants[0][0]])
for n, ts in times.items():
  med = statistics.median(ts)
  print(f'{n}: median {med:.3f} s/step ({batch_n/med:.2f} samples/s), {base/med:.3f}x of {variants[0][0]}; min {min(ts):.3f}; {[round(t, 3) for t in ts]}', flush=True)
