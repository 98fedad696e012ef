"""How far a bf16 model's gradients are from float32's, per parameter, on real JAAD batches:
the same weights (a checkpoint of a run) and batches, train_loss's gradient computed with
model.dtype float32 and bfloat16. usage: python gradfid.py CHECKPOINT DATA_DIR BATCHES"""
import functools, sys
from goalnet_jax import checkpoints, xla_defaults
config, variables, _ = checkpoints.load_for_inference(sys.argv[1])
xla_defaults.apply(checkpoints.canvas_size(config), training=True)
import jax, jax.numpy as jnp, numpy as np
from goalnet_jax import steps, train as train_cli

config.unlock()
config.data.data_dir = sys.argv[2]
batches = []
for i, batch in enumerate(train_cli.train_batches(config, 0)):
  if i == int(sys.argv[3]):
    break
  batches.append({k: jnp.asarray(v) for k, v in batch.items()})


class _State:  # train_loss reads the state's model_state only (none: LayerNorm)
  model_state = {}


def grads(dtype):
  config.model.dtype = dtype
  model = checkpoints.model_from_config(config)
  fn = jax.jit(jax.value_and_grad(lambda p, b: steps.train_loss(p, _State, b, jax.random.key(0), model=model, config=config)[0]))
  return [fn(variables['params'], b) for b in batches]


f32, bf16 = grads('float32'), grads('bfloat16')
variant = sys.argv[4] if len(sys.argv) > 4 else 'bf16'
from goalnet_jax import layers, models, onednn_conv
import flax.linen as nn
if variant == 'f32norm':  # norm outputs (and so the activations between convs) in float32
  plain = layers.normalize
  def f32_normalize(kind, x, *, train, dtype=jnp.float32, name='norm'):
    return plain(kind, x, train=train, dtype=jnp.promote_types(dtype, jnp.float32), name=name)
  layers.normalize = models.normalize = f32_normalize
elif variant == 'f32out':  # bf16 convolutions write float32 results
  def f32_out(self, x, kernel, bias):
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
  layers.Conv._convolve = f32_out
elif variant == 'f32gates':  # the attention gates in float32
  class GateF32(models.AttentionGate):
    @nn.compact
    def __call__(self, gate, skip):
      g = layers.conv(self.inter_channels, 1, name='w_g')(gate)
      s = layers.conv(self.inter_channels, 1, name='w_x')(skip)
      psi = layers.conv(1, 1, name='psi')(nn.relu(g + s))
      return (layers.as_array(skip) * nn.sigmoid(psi)).astype(self.dtype)
  models.AttentionGate = GateF32
if variant != 'bf16':
  jax.clear_caches()
  bf16 = grads('bfloat16')
print('loss f32 / bf16 per batch:', [(round(float(a[0]), 4), round(float(b[0]), 4)) for a, b in zip(f32, bf16)])
flat32 = [jax.tree_util.tree_flatten_with_path(g[1])[0] for g in f32]
flat16 = [jax.tree_util.tree_flatten_with_path(g[1])[0] for g in bf16]
rows = []
for j, (path, _) in enumerate(flat32[0]):
  a = np.stack([np.asarray(f[j][1]).ravel() for f in flat32])
  b = np.stack([np.asarray(f[j][1]).ravel() for f in flat16])
  rel = np.linalg.norm(a - b, axis=1) / np.maximum(np.linalg.norm(a, axis=1), 1e-30)
  cos = np.sum(a * b, axis=1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-30)
  rows.append((float(np.median(rel)), float(np.min(cos)), jax.tree_util.keystr(path), float(np.median(np.linalg.norm(a, axis=1)))))
rows.sort(reverse=True)
print('| parameter | median relative error of its gradient | min cosine | median f32 grad norm |')
for rel, cos, name, norm in rows[:25]:
  print(f'| {name} | {rel:.3f} | {cos:.3f} | {norm:.3g} |')
allrel = [r[0] for r in rows]
print('median over parameters', np.median(allrel), 'global:', )
g32 = np.concatenate([np.concatenate([np.asarray(x[1]).ravel() for x in f]) for f in flat32[:1]])
g16 = np.concatenate([np.concatenate([np.asarray(x[1]).ravel() for x in f]) for f in flat16[:1]])
print('whole gradient, batch 0: relative error', np.linalg.norm(g32 - g16) / np.linalg.norm(g32), 'cosine', g32 @ g16 / np.linalg.norm(g32) / np.linalg.norm(g16))
