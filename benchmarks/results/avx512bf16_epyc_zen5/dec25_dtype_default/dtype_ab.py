"""The 1/16 train step (trajectory, batch 8) in float32 and in bf16, both compiled in one
process with training's defaults, interleaved ABBA, so machine drift hits both alike.
usage: PYTHONPATH=. python dtype_ab.py ROUNDS"""
import functools, statistics, sys, time
from goalnet_jax import xla_defaults
xla_defaults.apply((96, 128), training=True)
import jax
from benchmarks import cases
from goalnet_jax import checkpoints, host_memory, parallel, steps, train_state

rounds = int(sys.argv[1])
mesh = parallel.make_mesh()
variants = []
for dtype in ('float32', 'bfloat16'):
  config = cases.make_config('trajectory', cases.SCALES['reduced'], 8, dtype, ())
  model = checkpoints.model_from_config(config)
  state = train_state.create_train_state(config, model, mesh, cases.init_variables(
      model, checkpoints.canvas_size(config)))
  batch = parallel.global_batch(cases.train_batch(config, 8, with_scene=False), mesh)
  step = jax.jit(functools.partial(steps.train_step, model=model, config=steps.step_config(config)))
  variants.append((dtype, step.lower(state, batch).compile(), state, batch))
times = {name: [] for name, *_ in variants}
for r in range(rounds + 1):
  for name, compiled, state, batch in (variants if r % 2 == 0 else variants[::-1]):
    t = time.perf_counter(); out, _ = compiled(state, batch); jax.block_until_ready(out)
    if r:  # round 0 warms both up
      times[name].append(time.perf_counter() - t)
f32, bf16 = (statistics.median(times[n]) for n in ('float32', 'bfloat16'))
print(f'host memory {host_memory.state()}; {rounds} rounds')
for name, ts in times.items():
  print(f'{name}: median {statistics.median(ts):.3f} s/step (min {min(ts):.3f}, max {max(ts):.3f})')
print(f'bf16 step speed / float32: {f32 / bf16:.3f}x')
