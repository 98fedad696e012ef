"""Fused LayerNorm+ReLU against flax LayerNorm then relu, one process, steps interleaved."""
import sys, time, json
import jax, numpy as np
from goalnet_jax import layers, models, checkpoints, parallel, steps, train_state
from benchmarks import cases

fused = layers.normalize_activate
def unfused(norm, activation, x, *, train, dtype=jax.numpy.float32):
  return layers.activate(activation, layers.normalize(norm, x, train=train, dtype=dtype))

scale, dtype, rounds = sys.argv[1], sys.argv[2], int(sys.argv[3])
built = {}
import jax.numpy as jnp
dot_mean = layers._channel_mean
def fused_reduce(*a, **k):
  layers._channel_mean = lambda v: jnp.mean(v, -1, keepdims=True)
  return fused(*a, **k)
def fused_dot(*a, **k):
  layers._channel_mean = dot_mean
  return fused(*a, **k)
for name, fn in (('unfused', unfused), ('fused_dot', fused_dot), ('fused_reduce', fused_reduce)):
  layers.normalize_activate = models.normalize_activate = fn
  config = cases.make_config('trajectory', cases.SCALES[scale], 8, dtype, ())
  mesh = parallel.make_mesh()
  model = checkpoints.model_from_config(config)
  state = train_state.create_train_state(config, model, mesh, cases.init_variables(model, checkpoints.canvas_size(config)))
  batch = parallel.global_batch(cases.train_batch(config, 8, with_scene=False), mesh)
  step = steps.make_train_step(model, config, mesh)
  state, _ = step(state, batch); jax.block_until_ready(state)
  built[name] = [step, state, batch]
times = {k: [] for k in built}
for _ in range(rounds):
  for name, entry in built.items():
    step, state, batch = entry
    t = time.perf_counter(); state, _ = step(state, batch); jax.block_until_ready(state)
    times[name].append(time.perf_counter() - t); entry[1] = state
print(json.dumps({k: {'median_s': float(np.median(v)), 'min_s': float(np.min(v))} for k, v in times.items()}))
