"""TTST (K=20) of one track: the trajectory decodes reading the track's features once
(RepeatedConcat, now) against features repeated for each goal (before), compiled in one
process and interleaved call by call. usage: PYTHONPATH=. python ttst_shared_features_ab.py ROUNDS {paper,reduced} BATCH"""
import functools, statistics, sys, time
from goalnet_jax import xla_defaults
rounds, scale_name, batch = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
xla_defaults.apply({'paper': (288, 480), 'reduced': (96, 128)}[scale_name])  # prediction's flags
import jax, jax.numpy as jnp, numpy as np
from benchmarks import cases
from goalnet_jax import checkpoints, inference, models

scale = cases.SCALES[scale_name]
config = cases.make_config('trajectory', scale, batch, 'float32', ())
model = checkpoints.model_from_config(config)
canvas = checkpoints.canvas_size(config)
variables = cases.init_variables(model, canvas)
bbox_variables = models.random_variables(models.BBoxWH(), jax.ShapeDtypeStruct((1, models.BBOX_IN), jnp.float32))
obs_boxes = jnp.asarray(cases.synthetic_boxes(batch)[:, :models.OBSERVED_STEPS])
args = (variables, bbox_variables, obs_boxes, None, jax.random.split(jax.random.key(2), batch))
shared_decode = models.GoalNet.decode_traj


def repeated_decode(self, features, goal_map, *, train=False):
  k = goal_map.shape[0] // features[0].shape[0]
  return shared_decode(self, [jnp.repeat(f, k, axis=0) for f in features], goal_map, train=train)


compiled, outputs = {}, {}
for name, method in (('shared', shared_decode), ('repeated', repeated_decode)):
  models.GoalNet.decode_traj = method
  jax.clear_caches()  # predict_fn is jitted inside: trace it again for this variant
  fn = functools.partial(inference.predict_fn, model, num_samples=20, ttst=True,
                         rel_threshold=config.data.ttst_threshold, scale=scale, canvas=canvas,
                         decode_chunk=cases.DECODE_CHUNK)
  compiled[name] = jax.jit(fn).lower(*args).compile()
models.GoalNet.decode_traj = shared_decode
times = {n: [] for n in compiled}
for r in range(rounds + 1):
  for name in (list(compiled) if r % 2 == 0 else list(compiled)[::-1]):
    t = time.perf_counter(); out = compiled[name](*args); jax.block_until_ready(out)
    t = time.perf_counter() - t
    outputs[name] = jax.tree.leaves(out)
    if r: times[name].append(t)
base = statistics.median(times['repeated'])
diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in zip(outputs['shared'], outputs['repeated']))
for n, ts in times.items():
  print(f'{scale_name} batch {batch} {n}: median {statistics.median(ts):.3f} s, {base / statistics.median(ts):.3f}x of repeated; min {min(ts):.3f}; per-round {[round(t, 3) for t in ts]}', flush=True)
print(f'max |shared - repeated| over the outputs: {diff:.3g}')
