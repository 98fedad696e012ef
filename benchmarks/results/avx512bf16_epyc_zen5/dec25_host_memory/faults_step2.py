"""Page faults and wall time per call of the 128x96 train step / TTST, in this process's
allocator mode. usage: PYTHONPATH=. python faults_step.py MODE {train,ttst} SCALE [CALLS]"""
import os, sys, ctypes, time, resource, statistics, functools
mode, case, scale_name = sys.argv[1], sys.argv[2], sys.argv[3]
calls = int(sys.argv[4]) if len(sys.argv) > 4 else 5
libc = ctypes.CDLL('libc.so.6')
if 'nommap' in mode:
  assert libc.mallopt(-4, 0) == 1 and libc.mallopt(-1, -1 if 'notrim' in mode else (1 << 31) - 1) == 1
if 'arena1' in mode:
  assert libc.mallopt(-8, 1) == 1
from benchmarks import run
run.select_cpu_convs(None, (scale_name,), training=case == 'train')
import jax, jax.numpy as jnp
from benchmarks import cases
from goalnet_jax import checkpoints, inference, models, parallel, steps, train_state
def flt(): r = resource.getrusage(resource.RUSAGE_SELF); return r.ru_minflt, r.ru_majflt
config = cases.make_config('trajectory', cases.SCALES[scale_name], int(os.environ.get('BATCH', 8)) if case == 'train' else 1, 'float32', ())
model = checkpoints.model_from_config(config)
canvas = checkpoints.canvas_size(config)
variables = cases.init_variables(model, canvas)
if case == 'train':
  mesh = parallel.make_mesh()
  state = train_state.create_train_state(config, model, mesh, variables)
  step = steps.make_train_step(model, config, mesh)
  batch = parallel.global_batch(cases.train_batch(config, config.train.batch_size, with_scene=False), mesh)
  def call():
    global state
    state, m = step(state, batch); jax.block_until_ready(state)
else:
  bbox = models.random_variables(models.BBoxWH(), jax.ShapeDtypeStruct((1, models.BBOX_IN), jnp.float32))
  obs = jnp.asarray(cases.synthetic_boxes(1)[:, :models.OBSERVED_STEPS])
  fn = jax.jit(functools.partial(inference.predict_fn, model, num_samples=20, ttst=True,
               rel_threshold=config.data.ttst_threshold, scale=cases.SCALES[scale_name], canvas=canvas,
               decode_chunk=cases.DECODE_CHUNK))
  args = (variables, bbox, obs, None, jax.random.split(jax.random.key(2), 1))
  def call(): jax.block_until_ready(fn(*args))
call(); call()
ts, fs = [], []
for _ in range(calls):
  f0 = flt()[0]; t = time.perf_counter(); call(); ts.append(time.perf_counter() - t); fs.append(flt()[0] - f0)
  rss = [l for l in open('/proc/self/status') if l.startswith(('VmRSS', 'VmHWM'))]
  print(f'  call {len(ts)}: {ts[-1]:.3f} s, {fs[-1]} faults, ' + ' '.join(r.split()[0] + r.split()[1] for r in rss), flush=True)
print(f'{mode} {case} {scale_name}: median {statistics.median(ts):.3f} s (min {min(ts):.3f}), '
      f'minor faults/call {statistics.median(fs):.0f} ({statistics.median(fs) * 4096 / 2**20:.0f} MiB of 4K pages)', flush=True)
