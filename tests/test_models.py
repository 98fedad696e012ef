"""GoalNet, GoalNet-Det and BBoxWH: parameter counts, the Table 3 ablations, helpers, batching.

Compiling random initialisers is by far the slowest part of these modules on a CPU, so most
tests build the variables with ``jax.eval_shape`` (which traces the whole init) and fill them
from numpy, then run the model eagerly: the per-op compilations are shared by all tests of the
same shapes (those of the official reference too).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goalnet_jax import layers, models

from goalnet_jax.models import random_variables

H, W = 64, 96  # the reference canvas
N = 2


def inputs(height=H, width=W, with_scene=True, seed=0):
  keys = jax.random.split(jax.random.key(seed), 3)
  obs = jax.random.uniform(keys[0], (N, height, width, models.OBSERVED_STEPS))
  goal = jax.random.uniform(keys[1], (N, height, width, 1))
  scene = jax.random.uniform(keys[2], (N, height, width, 3)) if with_scene else None
  return obs, goal, scene


@pytest.fixture(scope='session')
def goalnet_shapes():
  """Parameter shapes of the official GoalNet, without computing any weights."""
  obs, goal, scene = inputs()
  return jax.eval_shape(models.GoalNet().init, jax.random.key(0), obs, goal, scene)['params']


@pytest.mark.parametrize('submodule, count', [
    ('encoder', 286_784),
    ('goal_decoder', 915_410),
    ('traj_decoder', 929_200),
    ('trunk', 27_818_592),
    ('head', 3_528_438),
])
def test_parameter_counts(goalnet_shapes, submodule, count):
  assert models.parameter_count(goalnet_shapes[submodule]) == count


def test_feature_module_and_bbox_parameter_counts(goalnet_shapes):
  feature_module = goalnet_shapes['trunk'], goalnet_shapes['head']
  assert models.parameter_count(feature_module) == 31_347_030
  bbox = jax.eval_shape(models.BBoxWH().init, jax.random.key(0), jnp.zeros((1, 150)))
  assert models.parameter_count(bbox['params']) == 173_970


def test_submodule_names(goalnet_shapes):
  assert set(goalnet_shapes) == {'trunk', 'head', 'encoder', 'goal_decoder', 'traj_decoder'}


def test_det_parameter_counts_and_submodule_names(goalnet_shapes):
  obs, _, scene = inputs()
  shapes = jax.eval_shape(models.GoalNetDet().init, jax.random.key(0), obs, scene)['params']
  assert set(shapes) == {'trunk', 'head', 'encoder', 'decoder'}
  assert models.parameter_count(shapes['encoder']) == 228_672
  assert models.parameter_count(shapes['decoder']) == 915_410
  # The scene module is GoalNet's, the decoder its goal decoder and the encoder its encoder with
  # max-pool downsampling.
  max_pool_encoder = jax.eval_shape(models.GoalNet(downsample='max').init, jax.random.key(0),
                                    obs, obs[..., :1], scene)['params']['encoder']
  same = (('trunk', goalnet_shapes['trunk']), ('head', goalnet_shapes['head']),
          ('decoder', goalnet_shapes['goal_decoder']), ('encoder', max_pool_encoder))
  for name, expected in same:
    assert jax.tree.map(np.shape, shapes[name]) == jax.tree.map(np.shape, expected), name


def init_and_apply(model, with_scene):
  obs, goal, scene = inputs(with_scene=with_scene)
  variables = random_variables(model, obs, goal, scene)
  goal_logits, traj_logits = model.apply(variables, obs, goal, scene)
  return variables, goal_logits, traj_logits


# Each ablation is applied to the trajectory-only model (the feature module is not ablated).
ABLATIONS = [
    dict(scene='rgb'),
    dict(attention=False),
    dict(aspp=False),
    dict(norm='none'),
    dict(norm='batch'),
    dict(norm='group'),
    dict(activation='leaky_relu'),
    dict(activation='prelu'),
    dict(activation='silu'),
    dict(activation='gelu'),
    dict(downsample='max'),
    dict(downsample='avg'),
]


@pytest.mark.parametrize('fields', ABLATIONS,
                         ids=lambda f: ','.join(f'{k}={v}' for k, v in f.items()))
def test_ablation_builds_and_runs(fields):
  model = models.GoalNet(**{'scene': 'none', **fields})
  variables, goal_logits, traj_logits = init_and_apply(model, with_scene=model.scene != 'none')
  assert goal_logits.shape == traj_logits.shape == (N, H, W, models.FUTURE_STEPS)
  assert np.all(np.isfinite(goal_logits)) and np.all(np.isfinite(traj_logits))
  first_conv = variables['params']['encoder']['stage0']['conv']['kernel']
  assert first_conv.shape[2] == model.encoder_channels


def test_ablations_change_the_parameters_they_should():
  base = models.GoalNet(scene='none')
  obs, goal, _ = inputs(with_scene=False)

  def params(**fields):
    model = models.GoalNet(**{'scene': 'none', **fields})
    return jax.eval_shape(model.init, jax.random.key(0), obs, goal)['params']

  base_params = params()
  assert 'gate0' in base_params['goal_decoder']
  assert 'gate0' not in params(attention=False)['goal_decoder']
  assert 'project' not in params(aspp=False)['goal_decoder']['center']
  assert 'down' not in params(downsample='max')['encoder']['stage1']
  assert 'norm' not in params(norm='none')['encoder']['stage0']
  assert 'act' in params(activation='prelu')['encoder']['stage0']
  assert base.encoder_channels == 15
  assert models.GoalNet(scene='rgb').encoder_channels == 18
  assert models.GoalNet().encoder_channels == 21


def test_batch_norm_trains_with_mutable_statistics():
  model = models.GoalNet(scene='none', norm='batch')
  obs, goal, _ = inputs(with_scene=False)
  variables = random_variables(model, obs, goal)
  (goal_logits, _), updates = model.apply(variables, obs, goal, train=True,
                                          mutable=['batch_stats'])
  assert goal_logits.shape == (N, H, W, models.FUTURE_STEPS)
  before = variables['batch_stats']['encoder']['stage0']['norm']['mean']
  after = updates['batch_stats']['encoder']['stage0']['norm']['mean']
  assert not np.allclose(before, after)


@pytest.mark.parametrize('field, value', [
    ('scene', 'depth'), ('norm', 'instance'), ('activation', 'tanh'), ('downsample', 'stride'),
    ('attention', 'yes'), ('aspp', None),
])
def test_bad_field_values_raise(field, value):
  with pytest.raises(ValueError, match=f'{field} must be one of'):
    models.GoalNet(**{field: value})


def test_final_bias_init_reaches_both_decoders():
  model = models.GoalNet(scene='none', final_bias_init=-16.0)
  obs, goal, _ = inputs(with_scene=False)
  bound = model.bind(random_variables(model, obs, goal))
  assert bound.goal_decoder.final_bias_init == bound.traj_decoder.final_bias_init == -16.0


def test_official_init_truncated_normal_002_and_bias_value():
  params = layers.conv(256, 3, bias_value=-16.0).init(jax.random.key(0),
                                                      jnp.zeros((1, 4, 4, 64)))['params']
  kernel = np.asarray(params['kernel'])
  assert abs(kernel.std() - 0.02) < 0.001
  assert np.abs(kernel).max() <= 2 * 0.02 / layers.TRUNCATED_STD_RATIO + 1e-6
  np.testing.assert_array_equal(params['bias'], -16.0)


def test_trajectory_methods_compose_to_call():
  model = models.GoalNet(scene='none')
  obs, goal, _ = inputs(with_scene=False)
  variables = random_variables(model, obs, goal)
  goal_logits, traj_logits = model.apply(variables, obs, goal)
  x = model.apply(variables, obs, None, method=models.GoalNet.encoder_input)
  features = model.apply(variables, x, method=models.GoalNet.encode)
  assert [f.shape for f in features] == [
      (N, H >> i, W >> i, c) for i, c in enumerate((32, 32, 64, 64, 64, 64))]
  np.testing.assert_allclose(model.apply(variables, features, method=models.GoalNet.decode_goal),
                             goal_logits, rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(
      model.apply(variables, features, goal, method=models.GoalNet.decode_traj),
      traj_logits, rtol=1e-6, atol=1e-6)


def test_det_methods_compose_to_call():
  model = models.GoalNetDet(scene='rgb', aspp=False)
  obs, _, scene = inputs()
  variables = random_variables(model, obs, scene)
  logits = model.apply(variables, obs, scene)
  assert logits.shape == (N, H, W, models.FUTURE_STEPS)
  x = model.apply(variables, obs, scene, method=models.GoalNetDet.encoder_input)
  features = model.apply(variables, x, method=models.GoalNetDet.encode)
  assert [f.shape[1:3] for f in features] == [(H >> i, W >> i) for i in range(6)]
  np.testing.assert_allclose(model.apply(variables, features, method=models.GoalNetDet.decode),
                             logits, rtol=1e-6, atol=1e-6)


def test_samples_are_independent_in_a_batch():
  model = models.GoalNet(scene='rgb')
  obs, goal, scene = inputs()
  variables = random_variables(model, obs, goal, scene)
  other_obs, other_goal, other_scene = inputs(seed=1)
  first = model.apply(variables, obs, goal, scene)
  # Replacing sample 0 leaves the outputs of sample 1 alone.
  second = model.apply(variables, obs.at[0].set(other_obs[0]), goal.at[0].set(other_goal[0]),
                       scene.at[0].set(other_scene[0]))
  for a, b in zip(first, second):
    np.testing.assert_allclose(a[1], b[1], rtol=1e-5, atol=1e-6)
    assert not np.allclose(a[0], b[0])


def test_jit_matches_eager():
  model = models.GoalNet(scene='none', aspp=False, attention=False)
  obs, goal, _ = inputs(with_scene=False)
  variables = random_variables(model, obs, goal)
  for a, b in zip(jax.jit(model.apply)(variables, obs, goal), model.apply(variables, obs, goal)):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_scene_image_required_unless_scene_none():
  model = models.GoalNet(scene='rgb')
  obs, goal, _ = inputs(with_scene=False)
  with pytest.raises(ValueError, match='scene_image'):
    model.init(jax.random.key(0), obs, goal)


def test_rgb_scene_is_imagenet_normalised():
  model = models.GoalNet(scene='rgb')
  obs, _, scene = inputs()
  x = model.apply({}, obs, scene, method=models.GoalNet.encoder_input)
  mean, std = np.array(models.IMAGENET_MEAN), np.array(models.IMAGENET_STD)
  np.testing.assert_allclose(x[..., :3], (np.asarray(scene) - mean) / std, rtol=1e-5, atol=1e-6)
  np.testing.assert_array_equal(x[..., 3:], obs)


def test_bbox_module_dropout_rate_is_traceable():
  module = models.BBoxWH()
  x = jnp.asarray(np.random.default_rng(0).normal(0, 100, (4, 150)), jnp.float32)
  variables = random_variables(module, x)

  @jax.jit
  def train_apply(rate):
    return module.apply(variables, x, dropout_rate=rate, deterministic=False,
                        rngs={'dropout': jax.random.key(2)})

  eval_out = module.apply(variables, x)
  assert eval_out.shape == (4, 90)
  np.testing.assert_allclose(train_apply(0.0), eval_out, rtol=1e-5, atol=1e-4)
  assert not np.allclose(train_apply(0.5), eval_out)
  assert train_apply._cache_size() == 1  # one compilation for both rates


def test_bbox_input_and_boxes_round_trip():
  boxes = jnp.array([[[10.0, 20.0, 30.0, 60.0]] * 60, [[0.0, 5.0, 4.0, 25.0]] * 60])
  centers = (boxes[..., :2] + boxes[..., 2:]) / 2
  x150 = models.bbox_input(boxes[:, :15], centers)
  assert x150.shape == (2, 150)
  np.testing.assert_array_equal(x150[0, :60], 20.0)
  np.testing.assert_array_equal(x150[0, 60:120], 40.0)
  np.testing.assert_array_equal(x150[0, 120:135], 20.0)
  np.testing.assert_array_equal(x150[0, 135:], 40.0)
  wh = jnp.concatenate([boxes[:, 15:, 2] - boxes[:, 15:, 0], boxes[:, 15:, 3] - boxes[:, 15:, 1]],
                       axis=-1)
  np.testing.assert_allclose(models.boxes_from_wh(centers[:, 15:], wh), boxes[:, 15:])


@pytest.mark.parametrize('factor', [2, 4])
def test_bilinear_stencil_equals_jax_image_resize(factor):
  # The decoders and the head upsample with a fixed two-tap stencil; jax.image.resize's
  # bilinear (half-pixel centres) is the reference that matches PyTorch's align_corners=False.
  x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 5, 7, 3)), jnp.float32)
  n, h, w, c = x.shape
  expected = jax.image.resize(x, (n, h * factor, w * factor, c), method='bilinear')
  np.testing.assert_allclose(layers.resize_bilinear(x, factor), expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize('kind', [models.GoalNet, models.GoalNetDet])
def test_bf16_model_computes_its_logits_in_float32(kind):
  # Near the -16 prior bias bf16 has a spacing of 0.125: logits rounded to bf16 would all lie
  # on that grid. Computed in float32 from the bf16 activations, almost none do.
  model = kind(scene='none', final_bias_init=-16.0, dtype=jnp.bfloat16)
  obs, goal, _ = inputs(with_scene=False)
  args = (obs, goal) if kind is models.GoalNet else (obs,)
  outputs = model.apply(random_variables(model, *args), *args)
  for logits in (outputs if kind is models.GoalNet else (outputs,)):
    assert logits.dtype == jnp.float32
    logits = np.asarray(logits)
    on_bf16_grid = logits == np.asarray(jnp.asarray(logits).astype(jnp.bfloat16), np.float32)
    assert on_bf16_grid.mean() < 0.05


@pytest.mark.parametrize('attention', [True, False])
def test_k_goals_decode_from_shared_features_as_from_repeated_ones(attention):
  # TTST decodes K goals of each track: the decoder reads the N tracks' features once
  # (layers.RepeatedConcat) instead of N * K copies, and gives what the copies give.
  model = models.GoalNet(scene='none', attention=attention)
  obs, _, _ = inputs(with_scene=False)
  k = 3
  goal_maps = jax.random.uniform(jax.random.key(5), (N * k, H, W, 1))
  variables = random_variables(model, obs, goal_maps[:N])
  features = model.apply(variables, model.apply(variables, obs, None,
                                                method=models.GoalNet.encoder_input),
                         method=models.GoalNet.encode)
  shared = model.apply(variables, features, goal_maps, method=models.GoalNet.decode_traj)
  repeated = model.apply(variables, [jnp.repeat(f, k, axis=0) for f in features], goal_maps,
                         method=models.GoalNet.decode_traj)
  assert shared.shape == (N * k, H, W, models.FUTURE_STEPS)
  np.testing.assert_allclose(shared, repeated, rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match='5 goal maps are not a whole number for each of 2'):
    model.apply(variables, features, goal_maps[:5], method=models.GoalNet.decode_traj)


def test_conv_of_a_repeated_concat_is_the_conv_of_the_concatenation():
  rng = np.random.default_rng(0)
  x = layers.RepeatedConcat(jnp.asarray(rng.normal(size=(2, 5, 7, 6)), jnp.float32),
                            jnp.asarray(rng.normal(size=(6, 5, 7, 1)), jnp.float32))
  assert x.repeats == 3 and x.shape == (6, 5, 7, 7)
  built = layers.as_array(x)
  np.testing.assert_array_equal(built[4, ..., :6], x.shared[1])
  np.testing.assert_array_equal(built[4, ..., 6:], x.own[4])
  conv = layers.conv(4, 1, bias_value=0.5)
  variables = conv.init(jax.random.key(0), built)
  np.testing.assert_allclose(conv.apply(variables, x), conv.apply(variables, built),
                             rtol=1e-5, atol=1e-6)
  with pytest.raises(ValueError, match='ungrouped 1x1 stride-1'):
    layers.conv(4, 3).init(jax.random.key(0), x)


def test_bf16_conv_norm_act_keeps_the_channel_spread_under_a_large_mean():
  # A bf16 model's conv writes float32 for its norm, which writes float32: a channel mean of 64
  # and a spread of ~0.2 would keep under 2 bits of the spread in bf16 (spacing 0.25-0.5).
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=(2, 8, 8, 16)), jnp.float32).astype(jnp.bfloat16)
  block = layers.ConvNormAct(16, norm='layer')
  variables = block.init(jax.random.key(0), x.astype(jnp.float32))
  variables['params']['conv']['bias'] = jnp.full((16,), 64.0)
  want = block.apply(variables, x.astype(jnp.float32))
  got = block.clone(dtype=jnp.bfloat16).apply(variables, x)
  assert got.dtype == jnp.float32 and float(jnp.std(want)) > 0.3
  np.testing.assert_allclose(got, want, atol=0.05)


def test_bf16_attention_gate_gradients_survive_cancelling_channels():
  # psi's gradient sums skip x the output's cotangent over the channels; here they cancel to 1%
  # of each term. In float32 (a bf16 model's gate runs only its convolutions' operands in bf16)
  # the bias gradients stay within 1% of float32's (all in bf16: 16% and 9% off).
  rng = np.random.default_rng(0)
  bf16_values = lambda a: jnp.asarray(a, jnp.float32).astype(jnp.bfloat16).astype(jnp.float32)
  gate = bf16_values(rng.normal(size=(2, 8, 8, 16)))
  skip = bf16_values(np.repeat(rng.normal(size=(2, 8, 8, 8)) * 4, 2, axis=-1))  # equal pairs
  cotangent = bf16_values(np.tile([1.0, -0.99], 8) * np.ones((2, 8, 8, 16)))
  module = models.AttentionGate(8)
  variables = module.init(jax.random.key(0), gate, skip)

  def bias_gradients(dtype):
    loss = lambda v: jnp.sum(module.clone(dtype=dtype).apply(
        v, gate.astype(dtype), skip.astype(dtype)).astype(jnp.float32) * cotangent)
    grads = jax.grad(loss)(variables)['params']
    return {name: np.asarray(grads[name]['bias']) for name in ('psi', 'w_x')}

  want, got = bias_gradients(jnp.float32), bias_gradients(jnp.bfloat16)
  for name in want:
    error = np.linalg.norm(got[name] - want[name]) / np.linalg.norm(want[name])
    assert error < 0.01, (name, error)
