"""bf16 1/16 train step: norm outputs (the activations between convolutions) in float32 against
the model's dtype (shipped), compiled in one process, interleaved. usage: PYTHONPATH=. python ab_f32norm.py ROUNDS"""
import functools, statistics, sys, time
from goalnet_jax import xla_defaults
xla_defaults.apply((96, 128), training=True)
import jax, jax.numpy as jnp
from benchmarks import cases
from goalnet_jax import checkpoints, layers, models, parallel, steps, train_state

rounds = int(sys.argv[1])
config = cases.make_config('trajectory', cases.SCALES['reduced'], 8, 'bfloat16', ())
mesh = parallel.make_mesh()
model = checkpoints.model_from_config(config)
state = train_state.create_train_state(config, model, mesh, cases.init_variables(model, checkpoints.canvas_size(config)))
batch = parallel.global_batch(cases.train_batch(config, 8, with_scene=False), mesh)
plain = layers.normalize
def f32_normalize(kind, x, *, train, dtype=jnp.float32, name='norm'):
  return plain(kind, x, train=train, dtype=jnp.promote_types(dtype, jnp.float32), name=name)
from goalnet_jax import onednn_conv
shipped_convolve = layers.Conv._convolve
def f32_out(self, x, kernel, bias):  # every bf16 convolution writes float32
  images = x.reshape(-1, *x.shape[-3:])
  spec = onednn_conv.Spec(strides=(self.strides,) * 2, padding=((self.padding,) * 2,) * 2,
                          dilation=(self.dilation,) * 2, groups=self.groups)
  bf16 = jnp.dtype(self.dtype) == jnp.bfloat16
  if onednn_conv.supports(images.shape, kernel.shape, spec, bf16, bf16_out=False):
    y = onednn_conv.conv2d(images, kernel, bias, spec, compute_dtype=self.dtype, out_dtype=jnp.float32)
  else:
    y = jax.lax.conv_general_dilated(images.astype(self.dtype), kernel.astype(self.dtype), spec.strides, spec.padding,
        rhs_dilation=spec.dilation, dimension_numbers=onednn_conv.DIMENSIONS,
        feature_group_count=self.groups, preferred_element_type=jnp.float32) + bias
  return y.reshape(*x.shape[:-3], *y.shape[-3:])
variants = []
for name, norm, convolve in (('shipped', plain, shipped_convolve),
                             ('float32_norm_outputs', f32_normalize, shipped_convolve),
                             ('float32_norm_and_conv_outputs', f32_normalize, f32_out)):
  layers.normalize = models.normalize = norm
  layers.Conv._convolve = convolve
  jax.clear_caches()
  j = jax.jit(functools.partial(steps.train_step, model=model, config=steps.step_config(config)))
  variants.append((name, j.lower(state, batch).compile()))
layers.normalize = models.normalize = plain
layers.Conv._convolve = shipped_convolve
times, losses = {n: [] for n, _ in variants}, {}
for r in range(rounds + 1):
  for name, c in (variants if r % 2 == 0 else variants[::-1]):
    t = time.perf_counter(); out, m = c(state, batch); jax.block_until_ready(out); t = time.perf_counter() - t
    losses[name] = float(m['loss'])
    if r: times[name].append(t)
base = statistics.median(times['shipped'])
for n, ts in times.items():
  print(f'{n}: median {statistics.median(ts):.3f} s/step, {base / statistics.median(ts):.3f}x of shipped; min {min(ts):.3f}; loss {losses[n]}', flush=True)
