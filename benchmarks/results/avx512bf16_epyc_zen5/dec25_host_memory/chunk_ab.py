"""TTST (K=20) of one track at each decode chunk (goals per trajectory-decoder call), compiled
in one process and interleaved call by call.
usage: PYTHONPATH=. python chunk_ab.py ROUNDS {paper,reduced} BATCH DTYPE CHUNK[,CHUNK...]"""
import functools, statistics, sys, time
from goalnet_jax import xla_defaults
rounds, scale_name, batch, dtype = int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), sys.argv[4]
chunks = [int(c) for c in sys.argv[5].split(',')]
xla_defaults.apply({'paper': (288, 480), 'reduced': (96, 128)}[scale_name])  # prediction's flags
import jax, jax.numpy as jnp, numpy as np
from benchmarks import cases
from goalnet_jax import checkpoints, inference, models

scale = cases.SCALES[scale_name]
config = cases.make_config('trajectory', scale, batch, dtype, ())
model = checkpoints.model_from_config(config)
canvas = checkpoints.canvas_size(config)
variables = cases.init_variables(model, canvas)
bbox_variables = models.random_variables(models.BBoxWH(), jax.ShapeDtypeStruct((1, models.BBOX_IN), jnp.float32))
obs_boxes = jnp.asarray(cases.synthetic_boxes(batch)[:, :models.OBSERVED_STEPS])
args = (variables, bbox_variables, obs_boxes, None, jax.random.split(jax.random.key(2), batch))
compiled, outputs = {}, {}
for c in chunks:
  fn = functools.partial(inference.predict_fn, model, num_samples=20, ttst=True,
                         rel_threshold=config.data.ttst_threshold, scale=scale, canvas=canvas,
                         decode_chunk=c)
  compiled[c] = jax.jit(fn).lower(*args).compile()
times = {c: [] for c in compiled}
for r in range(rounds + 1):
  for c in (chunks if r % 2 == 0 else chunks[::-1]):
    t = time.perf_counter(); out = compiled[c](*args); jax.block_until_ready(out)
    t = time.perf_counter() - t
    outputs[c] = jax.tree.leaves(out)
    if r: times[c].append(t)
base = statistics.median(times[4]) if 4 in times else None
for c, ts in times.items():
  diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in zip(outputs[c], outputs[chunks[0]]))
  rel = f', {base / statistics.median(ts):.3f}x of chunk 4' if base else ''
  print(f'{scale_name} batch {batch} {dtype} chunk {c}: median {statistics.median(ts):.3f} s{rel}; min {min(ts):.3f}; '
        f'max |out - chunk {chunks[0]}| {diff:.3g}; per-round {[round(t, 3) for t in ts]}', flush=True)
