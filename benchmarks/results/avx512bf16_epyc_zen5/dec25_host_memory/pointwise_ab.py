"""Every 1x1 convolution of the 1/16 train step (batch 8): forward + both gradients on oneDNN
(layers.Conv today) against the same product as an einsum (XLA's dot), interleaved in one
process. usage: PYTHONPATH=. python pointwise_ab.py ROUNDS"""
import sys, time, statistics, collections
from goalnet_jax import xla_defaults
xla_defaults.apply((96, 128), training=True)
import jax, jax.numpy as jnp, numpy as np
from benchmarks import cases
from goalnet_jax import checkpoints, onednn_conv, parallel, steps, train_state
rounds = int(sys.argv[1])
shapes = collections.Counter()
real = onednn_conv.conv2d
def logging_conv2d(x, kernel, bias, spec, **kw):
  if kernel.shape[:2] == (1, 1) and spec.strides == (1, 1):
    shapes[(tuple(x.shape), tuple(kernel.shape))] += 1
  return real(x, kernel, bias, spec, **kw)
config = cases.make_config('trajectory', cases.SCALES['reduced'], 8, 'float32', ())
model = checkpoints.model_from_config(config)
variables = cases.init_variables(model, checkpoints.canvas_size(config))
mesh = parallel.make_mesh()
state = train_state.create_train_state(config, model, mesh, variables)
onednn_conv.conv2d = logging_conv2d  # after the initialisation: the step's shapes only
step = steps.make_train_step(model, config, mesh)
batch = parallel.global_batch(cases.train_batch(config, 8, with_scene=False), mesh)
jax.jit(step).lower(state, batch)  # trace only: collects the shapes
onednn_conv.conv2d = real
spec = onednn_conv.Spec(strides=(1, 1), padding=((0, 0), (0, 0)), dilation=(1, 1), groups=1)

def by_onednn(x, k, b):
  return real(x, k, b, spec, compute_dtype=jnp.float32, out_dtype=jnp.float32)
def by_einsum(x, k, b):
  return jnp.einsum('nhwc,co->nhwo', x, k[0, 0]) + b
def loss_grad(f):
  def g(x, k, b, dy):
    y, vjp = jax.vjp(f, x, k, b)
    return (y,) + vjp(dy)
  return jax.jit(g)
total = {'onednn': 0.0, 'einsum': 0.0}
for (xs, ks), count in sorted(shapes.items()):
  key = jax.random.key(0)
  x = jax.random.normal(key, xs); k = jax.random.normal(key, ks) * 0.1; b = jnp.zeros(ks[-1])
  dy = jax.random.normal(jax.random.key(1), xs[:3] + ks[-1:])
  fns = {'onednn': loss_grad(by_onednn).lower(x, k, b, dy).compile(),
         'einsum': loss_grad(by_einsum).lower(x, k, b, dy).compile()}
  outs = {n: [np.asarray(o) for o in f(x, k, b, dy)] for n, f in fns.items()}
  err = max(float(np.max(np.abs(a - c)) / (np.max(np.abs(c)) + 1e-30)) for a, c in zip(outs['einsum'], outs['onednn']))
  times = {n: [] for n in fns}
  for r in range(rounds):
    for n in (list(fns) if r % 2 == 0 else list(fns)[::-1]):
      t = time.perf_counter(); jax.block_until_ready(fns[n](x, k, b, dy)); times[n].append(time.perf_counter() - t)
  med = {n: statistics.median(ts[1:]) for n, ts in times.items()}
  for n in med: total[n] += count * med[n]
  print(f'x {xs} kernel {ks} x{count} per step: oneDNN {1e3*med["onednn"]:.2f} ms, einsum {1e3*med["einsum"]:.2f} ms '
        f'({med["onednn"]/med["einsum"]:.2f}x); max rel diff {err:.2g}', flush=True)
print(f'per step, all 1x1s: oneDNN {1e3*total["onednn"]:.1f} ms, einsum {1e3*total["einsum"]:.1f} ms')
