"""Building blocks shared by the GoalNet modules (NHWC).

Normalisation, activation and downsampling are chosen by name so that the ablations of the
paper's Table 3 are module fields. ``ConvNormAct`` is the one conv → norm → activation block used
everywhere in the trajectory module.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from goalnet_jax import onednn_conv
from goalnet_jax.heatmaps import avg_pool

NORMS = ('none', 'batch', 'group', 'layer')
ACTIVATIONS = ('relu', 'leaky_relu', 'prelu', 'silu', 'gelu')
DOWNSAMPLES = ('conv', 'max', 'avg')

# Official init: truncated normal weights with std 0.02, zero biases. JAX's ``stddev`` is that of
# the normal before truncation at ±2 of it; dividing by the truncated/untruncated std ratio
# (0.8796) makes the weights' std 0.02.
TRUNCATED_STD_RATIO = 0.87962566103423978
kernel_init = nn.initializers.truncated_normal(stddev=0.02 / TRUNCATED_STD_RATIO)
bias_init = nn.initializers.zeros

LN2D_EPS = 1e-6  # LayerNorm over the channels of each pixel ("LN2d").
GROUP_NORM_GROUPS = 32


def check_choice(field: str, value: Any, allowed: Sequence[Any]) -> None:
  """Raise ``ValueError`` naming ``field`` unless ``value`` is one of ``allowed``."""
  if value not in allowed:
    raise ValueError(f'{field} must be one of {tuple(allowed)}, got {value!r}')


class RepeatedConcat(NamedTuple):
  """``concatenate([repeat(shared, K), own], -1)``, not built: ``shared`` ``(N, H, W, Cs)`` is
  the same for each K consecutive rows of ``own`` ``(N * K, H, W, Co)``, as a track's features
  are for its K goals in TTST. A ``Conv`` of it computes the shared channels' part once per N.
  """
  shared: jax.Array
  own: jax.Array

  @property
  def repeats(self) -> int:
    return self.own.shape[0] // self.shared.shape[0]

  @property
  def shape(self) -> tuple[int, ...]:
    return (*self.own.shape[:-1], self.shared.shape[-1] + self.own.shape[-1])


def as_array(x: jax.Array | RepeatedConcat) -> jax.Array:
  """``x``, with a ``RepeatedConcat`` built."""
  if isinstance(x, RepeatedConcat):
    return jnp.concatenate(
        [jnp.repeat(x.shared, x.repeats, axis=0), x.own.astype(x.shared.dtype)], axis=-1)
  return x


class Conv(nn.Module):
  """A biased 2-D convolution of NHWC images with an HWIO kernel, on oneDNN or XLA.

  The parameters, their initialisers and the computation are those of the ``nn.Conv`` it
  replaces (``kernel`` (k, k, C/groups, features), ``bias``, float32, operands cast to
  ``dtype``), so checkpoints are interchangeable. Where ``onednn_conv.supports`` the problem
  when traced, it runs on oneDNN: ``dtype`` operands, float32 accumulation (bias included),
  a result of at least float32 (bf16 models run their convolutions on bf16 operands and all
  else in float32: their activations in bf16 made the 1/16 step 1.22x slower, XLA converting
  them around each elementwise op, and bf16 results rounded before a norm lost its spread).
  Elsewhere (an accelerator, several devices,
  ``GOALNET_CONV=xla``, no oneDNN, a convolution oneDNN has no kernel for) it is
  ``lax.conv_general_dilated`` as in ``nn.Conv``. Leading batch axes beyond one are folded
  into it. A 1x1 ``Conv`` of a ``RepeatedConcat`` convolves its shared channels once per
  repeated row and adds the own channels' products.
  """
  features: int
  kernel_size: int
  strides: int = 1
  padding: int = 0
  dilation: int = 1
  groups: int = 1
  dtype: Any = jnp.float32
  bias_value: float = 0.0

  @nn.compact
  def __call__(self, x: jax.Array | RepeatedConcat) -> jax.Array:
    size = self.kernel_size
    kernel = self.param('kernel', kernel_init,
                        (size, size, x.shape[-1] // self.groups, self.features))
    bias = self.param('bias', nn.initializers.constant(self.bias_value), (self.features,))
    if not isinstance(x, RepeatedConcat):
      return self._convolve(x, kernel, bias)
    if size != 1 or self.groups != 1 or self.strides != 1:
      raise ValueError('a RepeatedConcat is convolved by ungrouped 1x1 stride-1 Convs only')
    split = x.shared.shape[-1]
    shared = self._convolve(x.shared, kernel[:, :, :split], bias)
    # The own channels (the goal map) are few: their products are elementwise, for XLA to fuse
    # with the sum and whatever reads it.
    wide = jnp.promote_types(self.dtype, jnp.float32)
    own = jnp.einsum('...c,co->...o', x.own.astype(wide), kernel[0, 0, split:])
    return jnp.repeat(shared, x.repeats, axis=0) + own

  def _convolve(self, x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    images = x.reshape(-1, *x.shape[-3:])
    spec = onednn_conv.Spec(strides=(self.strides,) * 2, padding=((self.padding,) * 2,) * 2,
                            dilation=(self.dilation,) * 2, groups=self.groups)
    out_dtype = jnp.promote_types(self.dtype, jnp.float32)
    bf16 = jnp.dtype(self.dtype) == jnp.bfloat16
    if jnp.dtype(self.dtype) in (jnp.float32, jnp.bfloat16) and onednn_conv.supports(
        images.shape, kernel.shape, spec, bf16):
      y = onednn_conv.conv2d(images, kernel, bias, spec, compute_dtype=self.dtype,
                             out_dtype=out_dtype)
    else:
      y = jax.lax.conv_general_dilated(
          images.astype(self.dtype), kernel.astype(self.dtype), spec.strides, spec.padding,
          rhs_dilation=spec.dilation, dimension_numbers=onednn_conv.DIMENSIONS,
          feature_group_count=self.groups, preferred_element_type=out_dtype)
      y = y + bias.astype(out_dtype)
    return y.reshape(*x.shape[:-3], *y.shape[-3:])


def conv(features: int, kernel_size: int, *, strides: int = 1, dilation: int = 1,
         groups: int = 1, dtype: Any = jnp.float32, bias_value: float = 0.0,
         name: str | None = None) -> Conv:
  """A biased convolution; stride-1 kernels are zero-padded to keep the size ("same")."""
  pad = dilation * (kernel_size - 1) // 2 if strides == 1 else 0
  return Conv(features, kernel_size, strides=strides, padding=pad, dilation=dilation,
              groups=groups, dtype=dtype, bias_value=bias_value, name=name)


def dense(features: int, *, dtype: Any = jnp.float32, name: str | None = None) -> nn.Dense:
  return nn.Dense(features, dtype=dtype, kernel_init=kernel_init, bias_init=bias_init, name=name)


def layer_norm(epsilon: float = LN2D_EPS, *, dtype: Any = jnp.float32,
               name: str | None = None) -> nn.LayerNorm:
  """LayerNorm over the last (channel) axis; two-pass variance for float32 accuracy."""
  return nn.LayerNorm(epsilon=epsilon, use_fast_variance=False, dtype=dtype, name=name)


def group_count(channels: int, groups: int = GROUP_NORM_GROUPS) -> int:
  """``groups`` groups, or the largest divisor of ``groups`` that divides ``channels``.

  The trajectory decoder has odd channel counts (65, 130), where 32 groups do not fit.
  """
  return math.gcd(channels, groups)


def normalize(kind: str, x: jax.Array, *, train: bool, dtype: Any = jnp.float32,
              name: str = 'norm') -> jax.Array:
  """Apply the normalisation ``kind`` (one of ``NORMS``) over the channels of ``x``.

  Must be called inside a compact method: the layer becomes a submodule called ``name``.
  ``'batch'`` keeps running statistics in the ``batch_stats`` collection (mutable when training).
  The result is at least float32, like a ``Conv``'s.
  """
  check_choice('norm', kind, NORMS)
  dtype = jnp.promote_types(dtype, jnp.float32)
  if kind == 'none':
    return x
  if kind == 'layer':
    return layer_norm(dtype=dtype, name=name)(x)
  if kind == 'group':
    return nn.GroupNorm(num_groups=group_count(x.shape[-1]), epsilon=1e-5,
                        use_fast_variance=False, dtype=dtype, name=name)(x)
  return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5,
                      use_fast_variance=False, dtype=dtype, name=name)(x)


def activate(kind: str, x: jax.Array, *, name: str = 'act') -> jax.Array:
  """Apply the activation ``kind`` (one of ``ACTIVATIONS``); PReLU is a submodule ``name``."""
  check_choice('activation', kind, ACTIVATIONS)
  functions: dict[str, Callable[[jax.Array], jax.Array]] = {
      'relu': nn.relu,
      'leaky_relu': lambda y: nn.leaky_relu(y, negative_slope=0.1),
      'silu': nn.silu,
      'gelu': lambda y: nn.gelu(y, approximate=False),
  }
  if kind == 'prelu':
    # PyTorch's PReLU default: one slope shared by all channels, initialised to 0.25.
    return nn.PReLU(negative_slope_init=0.25, name=name)(x)
  return functions[kind](x)


def _upsample_axis(x: jax.Array, factor: int, axis: int) -> jax.Array:
  """Bilinear upsampling by an integer ``factor`` along ``axis`` (half-pixel centres).

  Output sample ``factor * m + p`` sits at input coordinate ``m + (p + 0.5) / factor - 0.5``:
  a fixed two-tap blend of ``x[m]`` with its left or right neighbour, the border sample
  repeated. Written as shifted slices and a stack, XLA fuses it into one elementwise loop; the
  general resampler (``jax.image.resize``) instead contracts with a dense (out x in) weight
  matrix per axis, hundreds of multiply-adds per output value at 480x288.
  """
  size = x.shape[axis]
  take = lambda start, stop: jax.lax.slice_in_dim(x, start, stop, axis=axis)
  previous = jnp.concatenate([take(0, 1), take(0, size - 1)], axis)
  following = jnp.concatenate([take(1, size), take(size - 1, size)], axis)
  phases = []
  for p in range(factor):
    offset = (p + 0.5) / factor - 0.5
    neighbour = following if offset >= 0 else previous
    phases.append((1 - abs(offset)) * x + abs(offset) * neighbour)
  shape = list(x.shape)
  shape[axis] = size * factor
  return jnp.stack(phases, axis + 1).reshape(shape)


def resize_bilinear(x: jax.Array, factor: int) -> jax.Array:
  """Bilinear upsampling of ``(N, H, W, C)`` by ``factor`` with half-pixel centres.

  Equals PyTorch's ``interpolate(mode='bilinear', align_corners=False)`` and
  ``jax.image.resize(method='bilinear')`` for integer upsampling factors.
  """
  return _upsample_axis(_upsample_axis(x, factor, 1), factor, 2)


class ConvNormAct(nn.Module):
  """Convolution → normalisation → activation, ``(N, H, W, C) -> (N, H', W', features)``."""
  features: int
  kernel_size: int = 3
  strides: int = 1
  dilation: int = 1
  norm: str = 'layer'
  activation: str = 'relu'
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, *, train: bool = False) -> jax.Array:
    x = conv(self.features, self.kernel_size, strides=self.strides, dilation=self.dilation,
             dtype=self.dtype, name='conv')(x)
    x = normalize(self.norm, x, train=train, dtype=self.dtype)
    return activate(self.activation, x)


def downsample(kind: str, x: jax.Array, *, norm: str, activation: str, train: bool,
               dtype: Any = jnp.float32, name: str = 'down') -> jax.Array:
  """Halve the resolution of ``(N, H, W, C)``, keeping C channels.

  ``'conv'``: a 2×2 stride-2 ``ConvNormAct`` (official); ``'max'``/``'avg'``: a 2×2 pool alone.
  """
  check_choice('downsample', kind, DOWNSAMPLES)
  if kind == 'max':
    return nn.max_pool(x, (2, 2), strides=(2, 2))
  if kind == 'avg':
    return avg_pool(x, 2)
  return ConvNormAct(x.shape[-1], kernel_size=2, strides=2, norm=norm, activation=activation,
                     dtype=dtype, name=name)(x, train=train)
