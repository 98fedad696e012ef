"""Our training code reproduces one training step of the authors' trajectory module and of
their deterministic model, GoalNet-Det (SPEC §4b).

``../shared/fixtures/official/official_train_step.npz`` and the ``step.*`` part of
``official_det_reference.npz`` (float64, canvas 64x96, batch 2, template side 1050) hold the
maps cut from the authors' templates, the loss, the gradient of every weight and the weights
after one Adam step. The rendering (``steps.render_batch``), the loss (``steps.train_loss``) and
the whole jitted step (``steps.make_train_step``) run here in float32 with the authors'
configuration and must agree with it; each test runs on both references.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import base
from goalnet_jax import checkpoints, convert, geometry, models, parallel, steps, train_state
from tests.conftest import require_shared


class GivenScene:
  """Encoder input ``[scene, observed maps]`` with the scene channels given.

  The fixtures hold the six scene channels the authors' feature module produced, not an image,
  so they stand in for ``scene_input``'s image (scene='rgb' makes the trainer pass it).
  """

  def encoder_input(self, obs_maps, scene_image, *, train=False):
    del train
    return jnp.concatenate([scene_image, obs_maps], axis=-1)


class GivenSceneGoalNet(GivenScene, models.GoalNet):
  pass


class GivenSceneGoalNetDet(GivenScene, models.GoalNetDet):
  pass


@dataclasses.dataclass(frozen=True)
class Reference:
  """One reference training step: its file, the prefix of its inputs and loss, its weights'
  prefixes, the ``model.kind`` and model that take it."""
  file: str
  io: str
  weights: tuple[str, ...]
  kind: str
  model: type


REFERENCES = {
    'goalnet': Reference('official_train_step.npz', 'io.',
                         ('encoder.', 'goal_decoder.', 'traj_decoder.'), 'goalnet',
                         GivenSceneGoalNet),
    'det': Reference('official_det_reference.npz', 'step.', ('encoder.', 'decoder.'), 'det',
                     GivenSceneGoalNetDet),
}


@dataclasses.dataclass(frozen=True)
class Step:
  """A reference step's arrays: ``io`` (inputs, maps, loss), ``weights``, ``grads``, ``after``
  (official keys without their prefix for the last two)."""
  reference: Reference
  io: dict[str, np.ndarray]
  weights: dict[str, np.ndarray]
  grads: dict[str, np.ndarray]
  after: dict[str, np.ndarray]


@pytest.fixture(scope='module', params=sorted(REFERENCES))
def official_step(request):
  reference = REFERENCES[request.param]
  with np.load(require_shared(f'fixtures/official/{reference.file}')) as data:
    arrays = {k: data[k] for k in data.files}
  part = lambda prefix: {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}
  return Step(reference, io=part(reference.io),
              weights={k: v for k, v in arrays.items() if k.startswith(reference.weights)},
              grads=part('grad.'), after=part('after.'))


def nhwc(array: np.ndarray) -> np.ndarray:
  return np.transpose(array, (0, 2, 3, 1))


def authors_config(kind: str = 'goalnet'):
  """``configs/base.py`` (the authors' recipe) on the fixture's 64x96 canvas, one real batch,
  for GoalNet or (``kind='det'``) GoalNet-Det, as ``configs/jaad_det.py`` sets it."""
  config = base.get_config()
  config.data.scale = 0.25
  config.data.image_size = (256, 384)  # -> a 64x96 canvas at scale 0.25
  config.model.kind = kind
  config.model.scene = 'rgb'
  if kind == 'det':
    config.model.downsample = 'max'
  config.train.batch_size = 2
  config.train.grad_accum_steps = 1  # the fixture's step is one Adam update on both samples
  return config


def setup(official_step):
  config = authors_config(official_step.reference.kind)
  assert config.train.learning_rate == float(official_step.io['learning_rate'])
  assert checkpoints.canvas_size(config) == (64, 96)
  converted = convert.from_official(official_step.weights)
  params = jax.tree.map(jnp.asarray, converted['model']['params'])
  model = official_step.reference.model(**checkpoints.model_kwargs(config))
  assert type(checkpoints.model_from_config(config)) in type(model).__mro__
  tx, plateau = train_state.make_optimizer(config), train_state.make_plateau(config)
  state = train_state.TrainState(step=jnp.zeros((), jnp.int32), params=params, model_state={},
                                 opt_state=tx.init(params), plateau_state=plateau.init(params),
                                 rng=jax.random.PRNGKey(0))
  batch = {'centers': jnp.asarray(official_step.io['centers'], jnp.float32),
           'mask': jnp.ones((2,), bool),
           # scene_input divides by 255: the channels arrive unchanged.
           'scene': jnp.asarray(nhwc(official_step.io['scene6']) * 255.0, jnp.float32)}
  return config, model, state, batch


def test_rendered_maps_equal_the_authors_templates(official_step):
  config, _, _, batch = setup(official_step)
  if 'template_side' in official_step.io:
    assert geometry.template_side(config.data.scale) == int(official_step.io['template_side'])
  obs_maps, goal_map, targets = steps.render_batch(batch['centers'], config)
  np.testing.assert_allclose(obs_maps, nhwc(official_step.io['observed_maps']), rtol=1e-6,
                             atol=1e-6)
  if 'goal_map' in official_step.io:  # GoalNet-Det has no teacher-forced goal
    np.testing.assert_allclose(goal_map, nhwc(official_step.io['goal_map']), rtol=1e-6,
                               atol=1e-6)
  np.testing.assert_allclose(targets, nhwc(official_step.io['target_maps']), rtol=1e-5,
                             atol=1e-9)


def test_loss_equals_the_authors_in_float32(official_step):
  config, model, state, batch = setup(official_step)
  loss, _ = jax.jit(lambda p: steps.train_loss(p, state, batch, jax.random.PRNGKey(1),
                                               model=model, config=config))(state.params)
  np.testing.assert_allclose(float(loss), float(official_step.io['loss']), rtol=1e-6)


@pytest.mark.optimized_xla  # float64 convolutions, several times slower unoptimised
def test_every_gradient_equals_the_authors_in_float64(official_step):
  # float32 gradients differ from the float64 reference by up to ~6e-4 of a tensor's largest
  # value (sums over the canvas); in float64 the gradient of the same code is exact to ~1e-7
  # (the maps are rendered in float32), which proves the mathematics.
  with jax.enable_x64(True):
    config, model, state, batch = setup(official_step)
    model = model.clone(dtype=jnp.float64)
    params = jax.tree.map(lambda a: a.astype(jnp.float64), state.params)
    batch = {**batch, 'scene': batch['scene'].astype(jnp.float64)}
    grads = jax.jit(jax.grad(
        lambda p: steps.train_loss(p, state, batch, jax.random.PRNGKey(1), model=model,
                                   config=config)[0]))(params)
    official_grads = convert.to_official({'params': jax.device_get(grads)})
  assert set(official_grads) == set(official_step.grads)
  for key, reference in official_step.grads.items():
    np.testing.assert_allclose(official_grads[key], reference, rtol=0,
                               atol=1e-6 * np.abs(reference).max(), err_msg=key)


def test_jitted_train_step_makes_the_authors_adam_update(official_step):
  config, model, state, batch = setup(official_step)
  before = convert.to_official({'params': jax.device_get(state.params)})
  mesh = parallel.make_mesh(jax.devices()[:1])
  step = steps.make_train_step(model, config, mesh)
  new_state, metrics = step(state, parallel.global_batch(batch, mesh))
  np.testing.assert_allclose(float(metrics['loss']), float(official_step.io['loss']), rtol=1e-6)
  after = convert.to_official({'params': jax.device_get(new_state.params)})
  lr = float(official_step.io['learning_rate'])
  for key, start in before.items():
    grad = official_step.grads[key]
    # Adam's first step is lr * g / (|g| + eps): about lr * sign(g) where g is clearly non-zero.
    clear = np.abs(grad) > 1e-3 * np.abs(grad).max()
    np.testing.assert_allclose((after[key] - start)[clear],
                               (official_step.after[key] - official_step.weights[key])[clear],
                               rtol=0, atol=0.01 * lr, err_msg=key)
  assert int(new_state.step) == 1
