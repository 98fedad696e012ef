"""TTST (K=20, batch 1, float32) compiled with and without XLA's YNN reduction fusions, in one
process, calls interleaved (ABBA). usage: python ttst_inproc.py ROUNDS SCALE"""
import functools, statistics, sys, time
import jax, jax.numpy as jnp
from benchmarks import cases
from goalnet_jax import checkpoints, inference, models
rounds, scale_name = int(sys.argv[1]), sys.argv[2]
scale = cases.SCALES[scale_name]
config = cases.make_config('trajectory', scale, 1, 'float32', ())
model = checkpoints.model_from_config(config); canvas = checkpoints.canvas_size(config)
variables = cases.init_variables(model, canvas)
bbox = models.random_variables(models.BBoxWH(), cases._abstract((1, models.BBOX_IN)))
obs = jnp.asarray(cases.synthetic_boxes(1)[:, :models.OBSERVED_STEPS])
fn = functools.partial(inference.predict_fn, model, num_samples=20, ttst=True,
                       rel_threshold=config.data.ttst_threshold, scale=scale, canvas=canvas,
                       decode_chunk=cases.DECODE_CHUNK)
args = (variables, bbox, obs, None, jax.random.split(jax.random.key(2), 1))
low = jax.jit(fn).lower(*args)
variants = [('base', low.compile()),
            ('noreduce', low.compile(compiler_options={
                'xla_cpu_experimental_ynn_fusion_type': 'LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT'}))]
times = {n: [] for n, _ in variants}
for r in range(rounds + 1):
  for name, c in (variants if r % 2 == 0 else variants[::-1]):
    t = time.perf_counter(); jax.block_until_ready(c(*args)); t = time.perf_counter() - t
    if r: times[name].append(t)
base = statistics.median(times['base'])
for n, ts in times.items():
  print(f'{n}: median {statistics.median(ts):.3f} s, {base / statistics.median(ts):.3f}x of base; min {min(ts):.3f}; {[round(t, 3) for t in ts]}', flush=True)
