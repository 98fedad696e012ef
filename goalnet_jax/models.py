"""GoalNet in Flax linen (SPEC §1, §4), NHWC, pure ``apply``.

``GoalNet`` holds the scene feature module (``trunk`` = ConvNeXt-T, ``head`` = upsampling head),
the trajectory ``encoder`` and the ``goal_decoder`` / ``traj_decoder``; ``GoalNetDet``, the
authors' deterministic model (SPEC §4b), the same scene module, a max-pool ``encoder`` and one
``decoder``; ``BBoxWH`` is the separate width/height module. The Table 3 ablations are fields
of both (``GoalNetBase``).

With ``norm='batch'`` the running statistics live in the ``batch_stats`` collection: pass
``mutable=['batch_stats']`` to ``apply`` when ``train=True``.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from goalnet_jax import heatmaps
from goalnet_jax.layers import (ACTIVATIONS, DOWNSAMPLES, NORMS, ConvNormAct, RepeatedConcat,
                                activate, as_array, check_choice, conv, dense, downsample,
                                layer_norm, normalize, resize_bilinear)

SCENES = ('features', 'rgb', 'none')
# config.model.dtype by name, and config.model.kind: GoalNet, or the authors' deterministic
# GoalNet-Det (SPEC §4b).
DTYPES = {'float32': jnp.float32, 'bfloat16': jnp.bfloat16, 'float16': jnp.float16}
KINDS = ('goalnet', 'det')
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

OBSERVED_STEPS = 15
FUTURE_STEPS = 45
SCENE_CHANNELS = 6
ENCODER_CHANNELS = (32, 32, 64, 64, 64)
DECODER_CHANNELS = (64, 64, 64, 32, 32)
ASPP_DILATIONS = (6, 12, 18)
CONVNEXT_DEPTHS = (3, 3, 9, 3)
CONVNEXT_WIDTHS = (96, 192, 384, 768)
HEAD_STEPS = ((2, 384), (2, 192), (2, 96), (4, 48))  # (upsampling factor, conv channels)


def output_dtype(dtype: Any) -> Any:
  """Dtype of module outputs: at least float32, so losses never see bfloat16 logits."""
  return jnp.promote_types(dtype, jnp.float32)


# --- Trajectory module ---------------------------------------------------------------------


class EncoderStage(nn.Module):
  """Downsample by 2 (C_in channels), then two 3×3 ``ConvNormAct`` to ``features`` channels."""
  features: int
  norm: str = 'layer'
  activation: str = 'relu'
  downsample: str = 'conv'
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, *, train: bool = False) -> jax.Array:
    block = dict(norm=self.norm, activation=self.activation, dtype=self.dtype)
    x = downsample(self.downsample, x, train=train, **block)
    x = ConvNormAct(self.features, name='conv0', **block)(x, train=train)
    return ConvNormAct(self.features, name='conv1', **block)(x, train=train)


class TrajectoryEncoder(nn.Module):
  """U-Net encoder: ``(N, H, W, C_in)`` -> 6 features at strides 1, 2, ..., 32.

  Channels of the features: 32, 32, 64, 64, 64, 64.
  """
  channels: Sequence[int] = ENCODER_CHANNELS
  norm: str = 'layer'
  activation: str = 'relu'
  downsample: str = 'conv'
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, *, train: bool = False) -> list[jax.Array]:
    block = dict(norm=self.norm, activation=self.activation, dtype=self.dtype)
    x = ConvNormAct(self.channels[0], name='stage0', **block)(x, train=train)
    features = [x]
    for i, out_channels in enumerate(self.channels[1:], start=1):
      x = EncoderStage(out_channels, downsample=self.downsample, name=f'stage{i}',
                       **block)(x, train=train)
      features.append(x)
    x = downsample(self.downsample, x, train=train, name=f'stage{len(self.channels)}', **block)
    features.append(x)
    return features


class ASPP(nn.Module):
  """Atrous spatial pyramid pooling → norm → activation, ``C -> features`` channels.

  Five branches of ``features`` channels each — image-level average → 1×1 conv (broadcast back),
  1×1 conv, 3×3 convs with dilations 6, 12, 18 — concatenated and projected by a 1×1 conv.
  """
  features: int
  norm: str = 'layer'
  activation: str = 'relu'
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, *, train: bool = False) -> jax.Array:
    pooled = jnp.mean(x, axis=(1, 2), keepdims=True)
    pooled = conv(self.features, 1, dtype=self.dtype, name='pool_conv')(pooled)
    branches = [jnp.broadcast_to(pooled, x.shape[:3] + (self.features,)),
                conv(self.features, 1, dtype=self.dtype, name='branch1')(x)]
    branches += [conv(self.features, 3, dilation=d, dtype=self.dtype, name=f'branch{d}')(x)
                 for d in ASPP_DILATIONS]
    x = conv(self.features, 1, dtype=self.dtype, name='project')(jnp.concatenate(branches, -1))
    x = normalize(self.norm, x, train=train, dtype=self.dtype)
    return activate(self.activation, x)


class AttentionGate(nn.Module):
  """Additive attention on a skip feature: ``skip · σ(psi(ReLU(W_g g + W_x skip)))``."""
  inter_channels: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, gate: jax.Array, skip: jax.Array | RepeatedConcat) -> jax.Array:
    g = conv(self.inter_channels, 1, dtype=self.dtype, name='w_g')(gate)
    s = conv(self.inter_channels, 1, dtype=self.dtype, name='w_x')(skip)
    psi = conv(1, 1, dtype=self.dtype, name='psi')(nn.relu(g + s))
    return as_array(skip) * nn.sigmoid(psi)


class DoubleConv(nn.Module):
  """Two 3×3 ``ConvNormAct`` with ``features`` channels."""
  features: int
  norm: str = 'layer'
  activation: str = 'relu'
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, *, train: bool = False) -> jax.Array:
    block = dict(norm=self.norm, activation=self.activation, dtype=self.dtype)
    x = ConvNormAct(self.features, name='conv0', **block)(x, train=train)
    return ConvNormAct(self.features, name='conv1', **block)(x, train=train)


class HeatmapDecoder(nn.Module):
  """U-Net decoder: encoder features (strides 1..32) -> ``(N, H, W, out_channels)`` logits.

  Centre on the deepest feature (C channels -> 2C, ASPP or a plain 3×3 ``ConvNormAct``), then per
  level: bilinear ×2, 3×3 conv, attention gate on the skip feature, concatenation
  ``[x, skip]``, ``DoubleConv``; a final 1×1 conv gives the logits.
  """
  channels: Sequence[int] = DECODER_CHANNELS
  out_channels: int = FUTURE_STEPS
  attention: bool = True
  aspp: bool = True
  norm: str = 'layer'
  activation: str = 'relu'
  final_bias_init: float = 0.0
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, features: Sequence[jax.Array | RepeatedConcat], *,
               train: bool = False) -> jax.Array:
    if len(features) != len(self.channels) + 1:
      raise ValueError(f'expected {len(self.channels) + 1} features, got {len(features)}')
    block = dict(norm=self.norm, activation=self.activation, dtype=self.dtype)
    x = as_array(features[-1])
    centre = ASPP if self.aspp else ConvNormAct
    x = centre(2 * x.shape[-1], name='center', **block)(x, train=train)
    for i, (width, skip) in enumerate(zip(self.channels, reversed(features[:-1]))):
      x = conv(width, 3, dtype=self.dtype, name=f'up{i}')(resize_bilinear(x, 2))
      if self.attention:
        inter = (width + skip.shape[-1]) // 2
        skip = AttentionGate(inter, dtype=self.dtype, name=f'gate{i}')(x, skip)
      x = DoubleConv(width, name=f'block{i}', **block)(
          jnp.concatenate([x, as_array(skip)], -1), train=train)
    # The logits' conv runs in float32 whatever the model's dtype. Its result is float32 like
    # every Conv's (near the -16 prior bias a bf16 logit would move in steps of 0.125, 13% in
    # exp(logit)); its operands too: its weight gradients sum the logits' cotangents over the
    # canvas, which cancel (bf16 operands: the goal decoder's were 10-14% off float32's). It is
    # ~1% of the step's FLOPs.
    return conv(self.out_channels, 1, dtype=output_dtype(self.dtype),
                bias_value=self.final_bias_init, name='predictor')(x)


# --- Scene feature module ------------------------------------------------------------------


class ConvNeXtBlock(nn.Module):
  """ConvNeXt block: dw 7×7 → LN → Linear ×4 → GELU (erf) → Linear → layer scale, + residual."""
  layer_scale_init: float = 1e-6
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    channels = x.shape[-1]
    y = conv(channels, 7, groups=channels, dtype=self.dtype, name='dwconv')(x)
    y = layer_norm(dtype=self.dtype, name='norm')(y)
    y = dense(4 * channels, dtype=self.dtype, name='pwconv1')(y)
    y = nn.gelu(y, approximate=False)
    y = dense(channels, dtype=self.dtype, name='pwconv2')(y)
    scale = self.param('layer_scale', nn.initializers.constant(self.layer_scale_init),
                       (channels,))
    # Stochastic depth is the identity at inference and the trunk is frozen.
    return x + y * scale.astype(self.dtype)


class ConvNeXtTiny(nn.Module):
  """ConvNeXt-T trunk (torchvision layout).

  ``(N, H, W, 3)`` ImageNet-normalised image -> ``(N, H/32, W/32, 768)`` features.
  """
  depths: Sequence[int] = CONVNEXT_DEPTHS
  widths: Sequence[int] = CONVNEXT_WIDTHS
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    x = conv(self.widths[0], 4, strides=4, dtype=self.dtype, name='stem_conv')(x)
    x = layer_norm(dtype=self.dtype, name='stem_norm')(x)
    for s, (depth, width) in enumerate(zip(self.depths, self.widths)):
      if s > 0:
        x = layer_norm(dtype=self.dtype, name=f'down{s}_norm')(x)
        x = conv(width, 2, strides=2, dtype=self.dtype, name=f'down{s}_conv')(x)
      for b in range(depth):
        x = ConvNeXtBlock(dtype=self.dtype, name=f'stage{s}_block{b}')(x)
    return x


class UpsamplingHead(nn.Module):
  """Trunk features ``(N, H/32, W/32, 768)`` -> ``(N, H, W, 6)`` channel probabilities.

  Bilinear ×2, ×2, ×2, ×4, each followed by a 3×3 conv (384, 192, 96, 48 channels), then a 3×3
  conv to ``out_channels`` and a softmax over the channels.
  """
  steps: Sequence[tuple[int, int]] = HEAD_STEPS
  out_channels: int = SCENE_CHANNELS
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    for i, (factor, width) in enumerate(self.steps):
      x = conv(width, 3, dtype=self.dtype, name=f'up{i}')(resize_bilinear(x, factor))
    x = conv(self.out_channels, 3, dtype=self.dtype, name='predictor')(x)
    return jax.nn.softmax(x.astype(output_dtype(self.dtype)), axis=-1)


def normalize_image(image: jax.Array) -> jax.Array:
  """ImageNet normalisation of ``(N, H, W, 3)`` RGB in [0, 1]."""
  mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
  std = jnp.asarray(IMAGENET_STD, jnp.float32)
  return (jnp.asarray(image, jnp.float32) - mean) / std


# --- GoalNet and GoalNet-Det ---------------------------------------------------------------


class GoalNetBase(nn.Module):
  """What ``GoalNet`` and ``GoalNetDet`` share: the scene module, the trajectory encoder and
  the fields of both; each adds its decoders.

  Attributes:
    scene: ``'features'`` (ConvNeXt-T + upsampling head, 6 channels), ``'rgb'`` (the normalised
      image, 3 channels) or ``'none'`` (observed maps only).
    attention: attention gates on the decoder skips.
    aspp: ASPP at the decoder centre (else a plain 3×3 conv block).
    norm: trajectory-module normalisation, one of ``NORMS``.
    activation: trajectory-module activation, one of ``ACTIVATIONS`` (the attention gates keep
      their ReLU).
    downsample: encoder downsampling, one of ``DOWNSAMPLES``.
    final_bias_init: bias init of the decoders' final 1×1 convs (official 0.0).
    freeze_trunk: stop gradients at the trunk output (the trunk is frozen in training).
    dtype: the convolutions' operand dtype (parameters stay float32; convolution results,
      norms, activations and so the logits are at least float32).
  """
  scene: str = 'features'
  attention: bool = True
  aspp: bool = True
  norm: str = 'layer'
  activation: str = 'relu'
  downsample: str = 'conv'
  final_bias_init: float = 0.0
  freeze_trunk: bool = True
  dtype: Any = jnp.float32

  def __post_init__(self):
    check_choice('scene', self.scene, SCENES)
    check_choice('norm', self.norm, NORMS)
    check_choice('activation', self.activation, ACTIVATIONS)
    check_choice('downsample', self.downsample, DOWNSAMPLES)
    check_choice('attention', self.attention, (True, False))
    check_choice('aspp', self.aspp, (True, False))
    super().__post_init__()

  def setup(self):
    if self.scene == 'features':
      self.trunk = ConvNeXtTiny(dtype=self.dtype)
      self.head = UpsamplingHead(dtype=self.dtype)
    self.encoder = TrajectoryEncoder(downsample=self.downsample, norm=self.norm,
                                     activation=self.activation, dtype=self.dtype)

  def _heatmap_decoder(self) -> HeatmapDecoder:
    """A decoder with this model's fields (assign it in ``setup``)."""
    return HeatmapDecoder(attention=self.attention, aspp=self.aspp, norm=self.norm,
                          activation=self.activation, final_bias_init=self.final_bias_init,
                          dtype=self.dtype)

  @property
  def encoder_channels(self) -> int:
    """Channels of ``encoder_input``: scene channels + the 15 observed maps."""
    return {'features': SCENE_CHANNELS, 'rgb': 3, 'none': 0}[self.scene] + OBSERVED_STEPS

  def scene_features(self, image: jax.Array) -> jax.Array:
    """``(N, H, W, 3)`` ImageNet-normalised image -> ``(N, H, W, 6)`` channel probabilities."""
    if self.scene != 'features':
      raise ValueError(f"scene_features needs scene='features', got scene={self.scene!r}")
    features = self.trunk(jnp.asarray(image, self.dtype))
    if self.freeze_trunk:
      features = jax.lax.stop_gradient(features)
    return self.head(features)

  def encoder_input(self, obs_maps: jax.Array, scene_image: jax.Array | None, *,
                    train: bool = False) -> jax.Array:
    """``[scene, observed]``: ``(N, H, W, 15)`` maps and ``(N, H, W, 3)`` RGB in [0, 1] ->
    ``(N, H, W, encoder_channels)``. The image is unused (may be None) when ``scene='none'``.
    """
    del train  # The scene module has no train-time behaviour (frozen trunk, no dropout).
    obs_maps = jnp.asarray(obs_maps, self.dtype)
    if self.scene == 'none':
      return obs_maps
    if scene_image is None:
      raise ValueError(f'scene_image is required with scene={self.scene!r}')
    image = normalize_image(scene_image)
    scene = self.scene_features(image) if self.scene == 'features' else image
    return jnp.concatenate([scene.astype(self.dtype), obs_maps], axis=-1)

  def encode(self, x: jax.Array, *, train: bool = False) -> list[jax.Array]:
    """``(N, H, W, C_in)`` -> 6 features ``(N, H/2^i, W/2^i, c_i)``, i = 0..5."""
    return self.encoder(jnp.asarray(x, self.dtype), train=train)


class GoalNet(GoalNetBase):
  """Scene features + trajectory encoder + goal and trajectory decoders (SPEC §1); the fields
  are ``GoalNetBase``'s."""

  def setup(self):
    super().setup()
    self.goal_decoder = self._heatmap_decoder()
    self.traj_decoder = self._heatmap_decoder()

  def decode_goal(self, features: Sequence[jax.Array], *, train: bool = False) -> jax.Array:
    """Encoder features -> ``(N, H, W, 45)`` goal logits."""
    return self.goal_decoder(features, train=train)

  def decode_traj(self, features: Sequence[jax.Array], goal_map: jax.Array, *,
                  train: bool = False) -> jax.Array:
    """Encoder features of N tracks and ``(N * K, H, W, 1)`` goal distance maps, K for each
    track in a row -> ``(N * K, H, W, 45)`` logits.

    The goal map, average-pooled to each level, is concatenated to every feature. For K > 1 the
    features are not repeated K times: the attention gates convolve them once per track.
    """
    n, goals = features[0].shape[0], goal_map.shape[0]
    if goals % n:
      raise ValueError(f'{goals} goal maps are not a whole number for each of {n} tracks')
    pyramid = heatmaps.pool_pyramid(jnp.asarray(goal_map, self.dtype), levels=len(features))
    if goals == n:
      features = [jnp.concatenate([f, g.astype(f.dtype)], axis=-1)
                  for f, g in zip(features, pyramid)]
    else:
      features = [RepeatedConcat(f, g) for f, g in zip(features, pyramid)]
    return self.traj_decoder(features, train=train)

  def __call__(self, obs_maps: jax.Array, goal_map: jax.Array,
               scene_image: jax.Array | None = None, *,
               train: bool = False) -> tuple[jax.Array, jax.Array]:
    """Observed maps ``(N, H, W, 15)``, goal map ``(N, H, W, 1)``, scene ``(N, H, W, 3)`` RGB in
    [0, 1] (or None with ``scene='none'``) -> goal and trajectory logits, each ``(N, H, W, 45)``.
    """
    features = self.encode(self.encoder_input(obs_maps, scene_image, train=train), train=train)
    return (self.decode_goal(features, train=train),
            self.decode_traj(features, goal_map, train=train))


class GoalNetDet(GoalNetBase):
  """GoalNet-Det, the authors' deterministic model (SPEC §4b): scene features + encoder + one
  decoder whose 45 logit maps are the one future, step by step (their soft-argmax centres).

  The encoder is GoalNet's with max-pool downsampling (``downsample='max'``, the default here):
  2×2 max-pools instead of the stride-2 conv blocks, none learned after the last pool. The
  decoder is GoalNet's goal decoder; there is no goal map. The other fields are
  ``GoalNetBase``'s.
  """
  downsample: str = 'max'

  def setup(self):
    super().setup()
    self.decoder = self._heatmap_decoder()

  def decode(self, features: Sequence[jax.Array], *, train: bool = False) -> jax.Array:
    """Encoder features -> ``(N, H, W, 45)`` logits, one map per future step."""
    return self.decoder(features, train=train)

  def __call__(self, obs_maps: jax.Array, scene_image: jax.Array | None = None, *,
               train: bool = False) -> jax.Array:
    """Observed maps ``(N, H, W, 15)`` and scene ``(N, H, W, 3)`` RGB in [0, 1] (or None with
    ``scene='none'``) -> ``(N, H, W, 45)`` logits."""
    features = self.encode(self.encoder_input(obs_maps, scene_image, train=train), train=train)
    return self.decode(features, train=train)


# --- Box width/height module ---------------------------------------------------------------

BBOX_IN = 150
BBOX_OUT = 90
BBOX_HIDDEN = (BBOX_IN + BBOX_OUT) // 2
BBOX_LN_EPS = 1e-5


def init_inputs(model: nn.Module, height: int, width: int, with_scene: bool
                ) -> tuple[jax.Array | None, ...]:
  """Zero inputs of ``model.init`` at a (height, width) canvas, batch 1: the observed maps,
  GoalNet's goal map (GoalNet-Det takes none), and the scene ``with_scene``."""
  maps = lambda channels: jnp.zeros((1, height, width, channels), jnp.float32)
  scene = maps(3) if with_scene else None
  if isinstance(model, GoalNetDet):
    return maps(OBSERVED_STEPS), scene
  return maps(OBSERVED_STEPS), maps(1), scene


def dropout(x: jax.Array, rate: jax.Array | float, rng: jax.Array) -> jax.Array:
  """Inverted dropout whose ``rate`` may be a traced scalar in [0, 1)."""
  keep = 1.0 - jnp.asarray(rate, x.dtype)
  mask = jax.random.bernoulli(rng, keep, x.shape)
  return jnp.where(mask, x / keep, 0.0)


class BBoxWH(nn.Module):
  """Box width/height module (SPEC §4): ``(N, 150) -> (N, 90)`` = 45 widths, 45 heights.

  Input (original pixels): 60 centre x (15 observed + 45 future), 60 centre y, 15 observed
  widths, 15 observed heights; see ``bbox_input``.
  """
  dtype: Any = jnp.float32

  def _residual_mlp(self, x: jax.Array, widths: Sequence[int], prefix: str, *,
                    dropout_rate: jax.Array | float = 0.0, deterministic: bool = True,
                    ) -> jax.Array:
    """LayerNorm → GELU → Linear layers of ``widths``; dropout before the last of three."""
    x = nn.gelu(nn.LayerNorm(epsilon=BBOX_LN_EPS, use_fast_variance=False, dtype=self.dtype,
                             name=f'{prefix}_norm')(x), approximate=False)
    for i, width in enumerate(widths):
      if i == 2 and not deterministic:
        x = dropout(x, dropout_rate, self.make_rng('dropout'))
      x = dense(width, dtype=self.dtype, name=f'{prefix}_{i}')(x)
    return x

  @nn.compact
  def __call__(self, x150: jax.Array, *, dropout_rate: jax.Array | float = 0.0,
               deterministic: bool = True) -> jax.Array:
    """``(N, 150)`` -> ``(N, 90)``; with ``deterministic=False`` needs a ``'dropout'`` rng."""
    x = jnp.asarray(x150, self.dtype)
    y = x
    for i in range(3):
      y = dense(BBOX_IN, dtype=self.dtype, name=f'fc1_{i}')(y)
    x = y + x
    x = (self._residual_mlp(x, (BBOX_HIDDEN, BBOX_HIDDEN), 'fc2')
         + dense(BBOX_HIDDEN, dtype=self.dtype, name='trans1')(x))
    x = (self._residual_mlp(x, (BBOX_OUT, BBOX_OUT), 'fc3')
         + dense(BBOX_OUT, dtype=self.dtype, name='trans2')(x))
    x = self._residual_mlp(x, (BBOX_OUT,) * 3, 'fc4', dropout_rate=dropout_rate,
                           deterministic=deterministic) + x
    return x.astype(output_dtype(self.dtype))


def bbox_input(obs_boxes: jax.Array, centers: jax.Array) -> jax.Array:
  """BBox module input.

  Args:
    obs_boxes: ``(N, 15, 4)`` observed boxes ``[x1, y1, x2, y2]``, original pixels.
    centers: ``(N, 60, 2)`` centres (15 observed + 45 future), original pixels.

  Returns:
    ``(N, 150)``: 60 x, 60 y, 15 widths, 15 heights.
  """
  widths = obs_boxes[..., 2] - obs_boxes[..., 0]
  heights = obs_boxes[..., 3] - obs_boxes[..., 1]
  return jnp.concatenate([centers[..., 0], centers[..., 1], widths, heights], axis=-1)


def boxes_from_wh(centers: jax.Array, wh: jax.Array) -> jax.Array:
  """Boxes from centres and the bbox module's output.

  Args:
    centers: ``(N, 45, 2)`` future centres, original pixels.
    wh: ``(N, 90)`` 45 widths then 45 heights.

  Returns:
    ``(N, 45, 4)`` boxes ``[x1, y1, x2, y2]``.
  """
  steps = centers.shape[-2]
  half = jnp.stack([wh[..., :steps], wh[..., steps:]], axis=-1) / 2
  return jnp.concatenate([centers - half, centers + half], axis=-1)


def parameter_count(params: Any) -> int:
  """Number of scalars in a parameter tree (works on ``jax.eval_shape`` results)."""
  return sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(params))


def random_variables(module: nn.Module, *args: Any, seed: int = 0,
                     kernel_std: float | None = 0.02) -> Any:
  """Variables of ``module.init(key, *args)`` filled with random values, without compiling init.

  For tests and speed benchmarks: compiling the initialisers costs tens of seconds per model on
  a small CPU, while ``jax.eval_shape`` only traces (``args`` may be abstract). Kernels ~ N(0,
  kernel_std), or with ``kernel_std=None`` N(0, 1 / fan-in) (LeCun, flax's default for dense
  kernels: without normalisation layers the activations then keep enough of their scale that
  the outputs depend on the inputs and on the sampling seeds); other weights N(0, 0.02), norm
  scales 1, biases 0, batch statistics mean 0 / variance 1.
  """
  rng = np.random.default_rng(seed)

  def fill(path, leaf):
    name = str(path[-1].key)
    if path[0].key != 'params':
      return np.full(leaf.shape, 1.0 if name == 'var' else 0.0, leaf.dtype)
    if name in ('scale', 'bias'):
      return np.full(leaf.shape, 1.0 if name == 'scale' else 0.0, leaf.dtype)
    if kernel_std is None and leaf.ndim >= 2:  # a kernel: fan-in is every axis but the last
      std = 1 / np.sqrt(np.prod(leaf.shape[:-1]))
    else:
      std = 0.02 if kernel_std is None else kernel_std
    return (std * rng.standard_normal(leaf.shape)).astype(leaf.dtype)

  shapes = jax.eval_shape(module.init, jax.random.key(0), *args)
  return jax.tree_util.tree_map_with_path(fill, shapes)
