"""GoalNet's training state and what shapes it: the optimiser, the plateau schedule, the
weights' moving average and the initialisation (SPEC §5).

Adam (optionally clipped, warmed up, accumulated over ``train.grad_accum_steps`` with
optax.MultiSteps) is multiplied by the scale of a ReduceLROnPlateau
(optax.contrib.reduce_on_plateau) that the loop steps once per epoch with the validation loss.
The ConvNeXt trunk is frozen: it gets ``set_to_zero`` updates, no optimizer state and no
moving average. With ``train.ema_decay`` the state also carries a moving average of the
trained parameters (optax.ema), which ``averaged_params`` debiases.
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from goalnet_jax import checkpoints
from goalnet_jax import convert
from goalnet_jax import models
from goalnet_jax import parallel
from goalnet_jax.training_common import TrainingError

NUM_OBSERVED = 15
FROZEN = 'frozen'
TRAINABLE = 'trainable'
FROZEN_MODULES = ('trunk',)


@flax.struct.dataclass
class TrainState:
  """Everything that changes during training; a pytree, replicated over the mesh.

  Attributes:
    step: number of train steps (mini-batches) done.
    params: model parameters.
    model_state: the model's other variable collections (e.g. batch_stats), {} if none.
    opt_state: optimizer state (no entries for the frozen trunk).
    plateau_state: optax.contrib.reduce_on_plateau state; its ``scale`` multiplies updates.
    rng: PRNG key (raw uint32) for dropout-like randomness in the model.
    ema: optax.EmaState of the trained parameters' moving average (``train.ema_decay``; none
      of the frozen trunk's), None if off; ``averaged_params`` gives the debiased average.
  """
  step: jax.Array
  params: Any
  model_state: Any
  opt_state: Any
  plateau_state: Any
  rng: jax.Array
  ema: Any = None


def model_variables(state: TrainState, params: Any | None = None) -> dict[str, Any]:
  """The variables ``model.apply`` takes: ``params`` (default: the state's) and the other
  collections."""
  return {'params': state.params if params is None else params, **state.model_state}


# ---------------------------------------------------------------------------------- optimizer


def learning_rate_schedule(config: ml_collections.ConfigDict) -> optax.Schedule:
  """Linear warm-up over ``train.warmup_steps`` optimizer updates, then ``train.lr_schedule``:
  'step' (constant, times ``train.lr_decay_factor`` at each of ``train.lr_decay_steps``) or
  'cosine' (down to ``train.cosine_end_factor`` times the rate at ``train.cosine_decay_steps``)."""
  lr = config.train.learning_rate
  warmup_steps = config.train.warmup_steps
  if config.train.lr_schedule == 'cosine':
    return optax.warmup_cosine_decay_schedule(
        init_value=lr / warmup_steps if warmup_steps > 0 else lr, peak_value=lr,
        warmup_steps=max(warmup_steps, 0), decay_steps=config.train.cosine_decay_steps,
        end_value=lr * config.train.cosine_end_factor)
  if warmup_steps <= 0:
    warmup = optax.constant_schedule(lr)
  else:
    warmup = optax.linear_schedule(lr / warmup_steps, lr, warmup_steps)
  boundaries = tuple(config.train.get('lr_decay_steps', ()))
  if not boundaries:
    return warmup
  decay = optax.piecewise_constant_schedule(
      1.0, {int(step): config.train.lr_decay_factor for step in boundaries})
  return lambda count: warmup(count) * decay(count)


def param_labels(params: Any) -> Any:
  """``FROZEN`` for the parameters of ``FROZEN_MODULES``, ``TRAINABLE`` for the rest."""
  return {name: jax.tree.map(lambda _: FROZEN if name in FROZEN_MODULES else TRAINABLE, sub)
          for name, sub in params.items()}


def trainable(params: Any) -> Any:
  """The parameters that training changes: all but those of ``FROZEN_MODULES``."""
  return {name: sub for name, sub in params.items() if name not in FROZEN_MODULES}


def make_optimizer(config: ml_collections.ConfigDict) -> optax.GradientTransformation:
  """Adam (clipped, warmed up, accumulated) on the trainable parameters, zero on the trunk."""
  chain = []
  if config.train.grad_clip_norm > 0:
    chain.append(optax.clip_by_global_norm(config.train.grad_clip_norm))
  chain.append(optax.adam(learning_rate_schedule(config)))
  inner = optax.chain(*chain)
  if config.train.grad_accum_steps > 1:
    inner = optax.MultiSteps(inner, every_k_schedule=config.train.grad_accum_steps)
  return optax.multi_transform({TRAINABLE: inner, FROZEN: optax.set_to_zero()}, param_labels)


def make_ema(config: ml_collections.ConfigDict) -> optax.GradientTransformation | None:
  """The moving average (optax.ema, debiased) of the ``trainable`` parameters, None when
  ``train.ema_decay`` is 0."""
  decay = config.train.ema_decay
  if decay == 0:
    return None
  return optax.ema(decay, debias=True)


def averaged_params(config: ml_collections.ConfigDict, state: TrainState) -> Any:
  """The parameters with the trainable ones replaced by their debiased moving average
  (``train.ema_decay`` > 0); the frozen trunk never moves, so it is its own average."""
  if state.ema is None:
    raise TrainingError('train.ema_decay is 0: there is no moving average of the parameters')
  average = _bias_correction(state.ema.ema, jnp.float32(config.train.ema_decay),
                             state.ema.count)
  return {**state.params, **average}


# One program for all the parameters (eagerly it would be one dispatch per array); the average
# keeps the parameters' (replicated) placement.
_bias_correction = jax.jit(optax.tree.bias_correction)


def make_plateau(config: ml_collections.ConfigDict) -> optax.GradientTransformationExtraArgs:
  """ReduceLROnPlateau as PyTorch's (mode min, relative threshold), stepped once per epoch."""
  # PyTorch reduces when more than `patience` epochs did not improve, optax when `patience` did.
  return optax.contrib.reduce_on_plateau(
      factor=config.train.plateau_factor, patience=config.train.plateau_patience + 1,
      rtol=config.train.plateau_rtol, atol=0.0,
      min_scale=config.train.plateau_min_lr / config.train.learning_rate)


def step_plateau(config: ml_collections.ConfigDict, state: TrainState, val_loss: float
                 ) -> TrainState:
  """Feeds one validation loss to the plateau schedule."""
  plateau = make_plateau(config)
  _, plateau_state = plateau.update(updates={}, state=state.plateau_state,
                                    value=jnp.asarray(val_loss, jnp.float32))
  return state.replace(plateau_state=plateau_state)


def current_learning_rate(config: ml_collections.ConfigDict, state: TrainState) -> float:
  """Learning rate of the next update: warm-up schedule times the plateau scale."""
  updates = int(state.step) // max(config.train.grad_accum_steps, 1)
  return float(learning_rate_schedule(config)(updates) * state.plateau_state.scale)


# ------------------------------------------------------------------------------------- state


def load_trunk_weights(config: ml_collections.ConfigDict, params: Any) -> Any:
  """Replaces the trunk's initial parameters by the converted ImageNet weights."""
  if config.model.scene != 'features':
    return params
  if not config.init.trunk_weights:
    # A random frozen trunk would train without error and give a useless feature module.
    raise TrainingError(
        "config.init.trunk_weights: required with model.scene='features' (torchvision's "
        'ConvNeXt-T IMAGENET1K_V1 state dict, or its conversion by python -m goalnet_jax.convert)')
  return {**params, 'trunk': convert.load_trunk(config.init.trunk_weights)}


def start_from_checkpoint(config: ml_collections.ConfigDict, state: TrainState, mesh
                          ) -> TrainState:
  """``state`` with the model variables of the trained run ``init.checkpoint`` instead of the
  seeded ones; the optimizer, schedule and moving average start afresh.

  The layers hold no canvas size, so weights trained at one ``data.scale`` continue at another
  (progressive resolution); any other difference of the model is an error naming a parameter.
  """
  source = config.init.checkpoint
  current = model_variables(state)
  try:
    _, variables, _ = checkpoints.load_for_inference(source)
    checkpoints.check_shapes(variables, current, f'{source}',
                             "this config's model (the same model.* is needed)")
  except checkpoints.CheckpointError as e:
    raise TrainingError(f'init.checkpoint: {e}') from e
  variables = jax.tree.map(lambda v, c: np.asarray(v, c.dtype), variables, current)
  return state.replace(params=parallel.replicate(variables.pop('params'), mesh),
                       model_state=parallel.replicate(variables, mesh))


def create_train_state(config: ml_collections.ConfigDict, model, mesh,
                       variables: Any | None = None) -> TrainState:
  """Initial state from ``config.seed``, replicated over ``mesh``.

  ``variables`` (all of the model's collections) replace the seeded initialisation where given:
  the speed benchmarks draw them on the host, since a step's speed does not depend on the
  values and compiling the initialisation would add tens of seconds to every case.
  """
  if variables is None:
    height, width = checkpoints.canvas_size(config)
    init = _jitted_init(model, height, width, config.model.scene != 'none', mesh)
    params, model_state, rng = init(jax.random.PRNGKey(config.seed))
  else:
    params = variables['params']
    model_state = parallel.replicate({k: v for k, v in variables.items() if k != 'params'}, mesh)
    rng = parallel.replicate(jax.random.split(jax.random.PRNGKey(config.seed))[1], mesh)
  params = parallel.replicate(load_trunk_weights(config, params), mesh)
  tx, plateau, ema = make_optimizer(config), make_plateau(config), make_ema(config)
  opt_state, plateau_state, ema_state = jax.jit(
      lambda p: (tx.init(p), plateau.init(p), ema.init(trainable(p)) if ema else None),
      out_shardings=parallel.replicated(mesh))(params)
  return TrainState(step=parallel.replicate(jnp.zeros((), jnp.int32), mesh), params=params,
                    model_state=model_state, opt_state=opt_state, plateau_state=plateau_state,
                    rng=rng, ema=ema_state)


def init_fn(model, height: int, width: int, with_scene: bool
            ) -> Callable[[jax.Array], tuple[Any, Any, jax.Array]]:
  """The pure rng -> (params, other collections, state rng) that ``create_train_state`` jits."""

  def init(rng):
    init_rng, state_rng = jax.random.split(rng)
    variables = model.init(init_rng, *models.init_inputs(model, height, width, with_scene))
    params = variables['params']
    model_state = {k: v for k, v in variables.items() if k != 'params'}
    return params, model_state, state_rng

  return init


# The initialisation runs once: compiled without the backend's (LLVM's) optimisations, whose
# work on its hundreds of initialisers (threefry bits, then their scaling) was most of a run's
# start-up. ``python -m benchmarks.init_compile`` (configs/jaad_cpu.py, 96x128, beside another
# job on 2 cores): compiled in 23.7 s instead of 50.1 s; 86 of the 248 parameter arrays differ
# from the optimised build's, by at most 3 units in the last place.
INIT_COMPILER_OPTIONS = {'xla_backend_optimization_level': 0}


@functools.lru_cache(maxsize=8)
def _jitted_init(model, height: int, width: int, with_scene: bool, mesh):
  """``init_fn`` jitted, unoptimised (``INIT_COMPILER_OPTIONS``) and cached.

  The forward pass that ``model.init`` traces is not what costs: XLA drops it (no output
  depends on it), and ``model.lazy_init``, which skips it, compiled in the same time.
  """
  return jax.jit(init_fn(model, height, width, with_scene),
                 out_shardings=parallel.replicated(mesh), compiler_options=INIT_COMPILER_OPTIONS)
