"""The benchmark cases: training steps, TTST inference, heatmap ops, per-module costs.

Every case builds its inputs from synthetic trajectories (no dataset or trained weights needed:
speed does not depend on the weights, except the number of k-means iterations, which the ops
case measures on a peaked synthetic goal map) and returns a JSON-ready dict.

Modules:
  ``trajectory``: encoder + goal decoder + trajectory decoder, the real training step of
    ``goalnet_jax.steps`` with ``scene='none'`` (15 observed maps in; the authors' module also
    gets the 6 scene channels, 1% more FLOPs in the first convolution).
  ``full``: ConvNeXt-T trunk (frozen, no gradient) + upsampling head + trajectory module, the
    real training step with ``scene='features'`` on uint8 scene canvases.
  ``cached``: ``full`` from cached trunk output (``goalnet_jax.trunk_cache``): head + trajectory
    module, the same loss and optimizer.
  ``det``: GoalNet-Det (SPEC §4b) with ``scene='none'``: max-pool encoder + one decoder, its
    training step and its one-future prediction (no goal sampling: one inference case).
"""

from __future__ import annotations

import functools
import pathlib
import tempfile
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from benchmarks import timing
from configs import base
from goalnet_jax import checkpoints, config_checks, geometry, heatmaps, losses, metrics, models
from goalnet_jax import inference, parallel, sampling, steps, train_state, trunk_cache

# Canvases 288x480, 96x128, 32x64 (the demo's), 64x96.
SCALES = {'paper': 0.25, 'reduced': 1 / 16, 'demo': 1 / 34, 'tiny': 0.05}
NUM_SAMPLES = 20  # K
# Goals per trajectory-decoder call in inference: all 20 at once needs 17 GiB at 480x288 and
# batch 8 (XLA's buffer assignment), 4 at a time 3.4 GiB.
DECODE_CHUNK = 4
SCENE_MODULES = {'trajectory': 'none', 'full': 'features', 'cached': 'features', 'det': 'none'}
# Fields of config.model for the smallest GoalNet (no ASPP, attention gates or normalisation
# layers): the quick smoke runs' model, whose steps compile in about half the time.
SMALLEST_GOALNET = (('aspp', False), ('attention', False), ('norm', 'none'))
PAPER_TABLE1_G = {'extract': 22.770, 'trajectory': 20.821, 'bbox': 0.174e-3}


@functools.lru_cache(maxsize=1)
def random_trunk_weights() -> str:
  """A converted-checkpoint folder with random ConvNeXt-T weights (speed does not depend on them;
  training refuses to start the full model without trunk weights)."""
  from goalnet_jax import convert
  shapes = jax.eval_shape(models.ConvNeXtTiny().init, jax.random.key(0),
                          jax.ShapeDtypeStruct((1, 32, 32, 3), jnp.float32))['params']
  rng = np.random.default_rng(0)
  trunk = jax.tree.map(lambda s: rng.normal(0, 0.02, s.shape).astype(np.float32), shapes)
  folder = pathlib.Path(tempfile.mkdtemp(prefix='goalnet_bench_')) / 'trunk'
  return str(convert.save_checkpoint({'model': {'params': {'trunk': trunk}}}, folder))


def override_model(config, model_overrides: tuple[tuple[str, Any], ...]) -> None:
  """Replaces fields of ``config.model`` (e.g. ``SMALLEST_GOALNET``'s)."""
  for field, value in model_overrides:
    config.model[field] = value


def make_config(module: str, scale: float, batch_size: int, dtype: str,
                model_overrides: tuple[tuple[str, Any], ...] = ()):
  """The base (authors') config with real batches, one model and canvas per case;
  ``model_overrides`` replace fields of config.model."""
  config = base.get_config()
  if module == 'det':
    base.with_det_model(config)
  config.model.scene = SCENE_MODULES[module]
  override_model(config, model_overrides)
  if config.model.scene == 'features':
    config.init.trunk_weights = random_trunk_weights()
  config.model.dtype = dtype
  config.data.scale = scale
  config.train.batch_size = batch_size
  config.train.grad_accum_steps = 1
  config_checks.check(config, 'benchmark config')
  return config


def synthetic_boxes(batch: int, seed: int = 0) -> np.ndarray:
  """(B, 60, 4) walking-pedestrian boxes in 1920x1080 pixels (constant velocity + jitter)."""
  rng = np.random.default_rng(seed)
  height, width = geometry.JAAD_IMAGE_SIZE
  start = rng.uniform([200, 400], [width - 200, height - 200], (batch, 1, 2))
  velocity = rng.uniform(-6, 6, (batch, 1, 2))
  steps = np.arange(60)[None, :, None]
  centers = start + velocity * steps + rng.normal(0, 1.5, (batch, 60, 2))
  size = rng.uniform([30, 80], [60, 160], (batch, 1, 2))
  return np.concatenate([centers - size / 2, centers + size / 2], -1).astype(np.float32)


def synthetic_scene(batch: int, canvas: tuple[int, int], seed: int = 0) -> np.ndarray:
  return np.random.default_rng(seed).integers(0, 256, (batch, *canvas, 3), dtype=np.uint8)


def train_batch(config, batch_size: int, with_scene: bool) -> dict[str, np.ndarray]:
  boxes = synthetic_boxes(batch_size)
  out = {'centers': (metrics.box_centers(boxes) * config.data.scale).astype(np.float32),
         'mask': np.ones(batch_size, bool)}
  if with_scene:
    out['scene'] = synthetic_scene(batch_size, checkpoints.canvas_size(config))
  return out


def _case_fields(module: str, scale_name: str, batch: int, dtype: str,
                 measurement: timing.Measurement, items: int) -> dict[str, Any]:
  fields = {'module': module, 'scale': scale_name, 'canvas': list(
      geometry.padded_size(*geometry.JAAD_IMAGE_SIZE, SCALES[scale_name])),
            'batch': batch, 'dtype': dtype}
  fields.update(measurement.summary())
  fields['items_per_s'] = items / measurement.median_s
  return fields


def cached_train_step(config, model):
  """Train step from cached trunk output: ``steps.train_step``'s loss and optimizer, with the
  forward pass of ``trunk_cache.apply_cached`` (batch key ``trunk`` instead of ``scene``)."""
  tx = train_state.make_optimizer(config)

  def step(state: train_state.TrainState, batch):
    obs_maps, goal_map, targets = steps.render_batch(batch['centers'], config)

    def loss_fn(params):
      goal_logits, traj_logits = model.apply({'params': params}, batch['trunk'], obs_maps,
                                             goal_map, train=True, method=trunk_cache.apply_cached)
      per_sample = losses.goalnet_loss_per_sample(goal_logits, traj_logits, targets,
                                                  loss_scale=config.train.loss_scale)
      return losses.masked_mean(per_sample, batch['mask'])

    loss, grads = jax.value_and_grad(loss_fn)(state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state), loss

  return jax.jit(step, donate_argnums=0)


def train_case(module: str, scale_name: str, batch: int, *, dtype: str, iters: int,
               model_overrides: tuple[tuple[str, Any], ...] = ()) -> dict[str, Any]:
  """Samples/s of one optimizer step on a batch of ``batch`` windows."""
  config = make_config(module, SCALES[scale_name], batch, dtype, model_overrides)
  mesh = parallel.make_mesh()
  model = checkpoints.model_from_config(config)
  state = train_state.create_train_state(config, model, mesh,
                                         init_variables(model, checkpoints.canvas_size(config)))
  data = train_batch(config, batch, with_scene=module == 'full')
  if module == 'cached':
    trunk_params = {'params': state.params['trunk']}
    data['trunk'] = jax.jit(trunk_cache.trunk_features)(
        trunk_params, jnp.asarray(synthetic_scene(batch, checkpoints.canvas_size(config))))
    step = cached_train_step(config, model)
    args = (state, {k: jnp.asarray(v) for k, v in data.items()})
  else:
    step = steps.make_train_step(model, config, mesh)
    args = (state, parallel.global_batch(data, mesh))
  measurement = timing.measure(step, args, iters=iters, carry=True)
  fields = _case_fields(module, scale_name, batch, dtype, measurement, batch)
  fields['model_overrides'] = dict(model_overrides)
  fields['samples_per_s'] = fields.pop('items_per_s')
  return fields


def init_variables(model: models.GoalNetBase, canvas: tuple[int, int]) -> Any:
  return models.random_variables(
      model, *models.init_inputs(model, *canvas, with_scene=model.scene != 'none'))


def inference_case(module: str, scale_name: str, batch: int, *, dtype: str, iters: int,
                   ttst: bool = True, num_samples: int = NUM_SAMPLES,
                   model_overrides: tuple[tuple[str, Any], ...] = ()) -> dict[str, Any]:
  """Prediction of ``batch`` tracks, K futures each, through ``inference.predict_fn``
  (GoalNet-Det: its one future, whatever ``num_samples`` and ``ttst`` say).

  With random weights the goal map is nearly flat, the worst case for TTST's k-means (it runs
  to its iteration limit); ``ttst=False`` (K goals drawn without replacement, no k-means) times
  the network alone, and ``ops_cases`` times TTST goal sampling on a peaked map.
  """
  scale = SCALES[scale_name]
  config = make_config(module, scale, batch, dtype, model_overrides)
  model = checkpoints.model_from_config(config)
  canvas = checkpoints.canvas_size(config)
  variables = init_variables(model, canvas)
  if inference.is_det(model):
    num_samples, ttst = 1, False
  bbox_variables = models.random_variables(models.BBoxWH(), _abstract((1, models.BBOX_IN)))
  obs_boxes = jnp.asarray(synthetic_boxes(batch)[:, :models.OBSERVED_STEPS])
  scene = None if model.scene == 'none' else jnp.asarray(synthetic_scene(batch, canvas))
  fn = functools.partial(inference.predict_fn, model, num_samples=num_samples, ttst=ttst,
                         rel_threshold=config.data.ttst_threshold, scale=scale, canvas=canvas,
                         decode_chunk=DECODE_CHUNK)
  keys = jax.random.split(jax.random.key(2), batch)
  args = (variables, bbox_variables, obs_boxes, scene, keys)
  measurement = timing.measure(jax.jit(fn), args, iters=iters)
  # XLA's cost analysis counts a loop body once: take the cost of the unchunked program
  # (compiled for its cost only, never run) for one track, times the batch. Tracks are
  # independent, so the FLOPs are the batch's to 0.02% (bytes: an upper bound, the weights
  # counted per track); the unchunked program of a large batch would not fit on a GPU to
  # autotune.
  whole = functools.partial(fn, decode_chunk=None)
  one_track = (variables, bbox_variables, obs_boxes[:1], None if scene is None else scene[:1],
               keys[:1])
  flops, accessed = timing.cost_of(jax.jit(whole).lower(*one_track))
  measurement.flops, measurement.bytes_accessed = batch * flops, batch * accessed
  fields = _case_fields(module, scale_name, batch, dtype, measurement, batch)
  fields['model_overrides'] = dict(model_overrides)
  fields['trajectories_per_s'] = fields.pop('items_per_s')
  fields['num_samples'] = num_samples
  fields['goals'] = 'one future' if inference.is_det(model) else 'ttst' if ttst else 'top-k'
  fields['rel_threshold'] = config.data.ttst_threshold
  fields['decode_chunk'] = DECODE_CHUNK
  fields['s_per_trajectory'] = measurement.median_s / batch
  return fields


def peaked_goal_logits(batch: int, canvas: tuple[int, int], seed: int = 0) -> jax.Array:
  """(B, H, W) logits of a trained-looking goal map: a few Gaussian modes on a -12 floor."""
  rng = np.random.default_rng(seed)
  height, width = canvas
  rows, cols = np.mgrid[:height, :width]
  logits = np.full((batch, height, width), -12.0, np.float32)
  for b in range(batch):
    for _ in range(3):
      cy, cx = rng.uniform(0, height), rng.uniform(0, width)
      sigma = rng.uniform(0.02, 0.06) * width
      bump = 12.0 * np.exp(-((rows - cy) ** 2 + (cols - cx) ** 2) / (2 * sigma ** 2))
      logits[b] = np.maximum(logits[b], -12.0 + bump * rng.uniform(0.8, 1.2))
  return jnp.asarray(logits)


def ops_cases(scale_name: str, batch: int, *, iters: int) -> list[dict[str, Any]]:
  """Heatmap rendering, soft-argmax, TTST goal sampling (pixel draws + k-means), k-means alone,
  bilinear x2 upsampling: each alone, on the canvas of ``scale_name``."""
  scale = SCALES[scale_name]
  canvas = geometry.padded_size(*geometry.JAAD_IMAGE_SIZE, scale)
  side = geometry.template_side(scale)
  centers = jnp.asarray(metrics.box_centers(synthetic_boxes(batch)) * scale)
  logits = peaked_goal_logits(batch, canvas)
  keys = jax.random.split(jax.random.key(1), batch)
  rel_threshold = base.get_config().data.ttst_threshold
  samples = jax.vmap(lambda k, p: sampling.sample_pixels(k, p, sampling.NUM_PIXEL_SAMPLES,
                                                         rel_threshold))(
      keys, jax.nn.sigmoid(logits))
  kmeans = jax.vmap(lambda key, points: sampling.kmeans(key, points, NUM_SAMPLES - 1))
  feature = jnp.ones((batch, canvas[0] // 2, canvas[1] // 2, 32), jnp.float32)
  cases = {
      'render_inputs': (lambda c: steps.render_inputs(c, *canvas, side), (centers,)),
      'soft_argmax': (heatmaps.soft_argmax,
                      (jnp.repeat(logits[..., None], models.FUTURE_STEPS, -1),)),
      'ttst_goals': (lambda k, x: sampling.ttst_goals(k, x, NUM_SAMPLES,
                                                      rel_threshold=rel_threshold),
                     (keys, logits)),
      'kmeans': (kmeans, (keys, samples)),
      'upsample_x2_32ch': (lambda x: models.resize_bilinear(x, 2), (feature,)),
  }
  results = []
  for name, (fn, args) in cases.items():
    measurement = timing.measure(fn, args, iters=iters)
    fields = _case_fields(name, scale_name, batch, 'float32', measurement, batch)
    fields['op'] = fields.pop('module')
    fields.pop('items_per_s')
    results.append(fields)
  return results


def _abstract(shape: tuple[int, ...], dtype: Any = jnp.float32) -> jax.ShapeDtypeStruct:
  return jax.ShapeDtypeStruct(shape, dtype)


def module_costs(scale_name: str, dtype: str) -> dict[str, Any]:
  """Parameters and XLA cost-analysis FLOPs of each module for one sample at ``scale_name``.

  The trajectory module is costed with the 21-channel input of the paper (6 scene channels +
  15 observed maps). ``gmacs`` = FLOPs / 2, the multiply-accumulate count that profilers such as
  thop report (the paper's Table 1 unit, by its values: see docs/performance.md).
  """
  config = make_config('full', SCALES[scale_name], 1, dtype)
  model = checkpoints.model_from_config(config)
  height, width = checkpoints.canvas_size(config)
  maps = lambda c: _abstract((1, height, width, c))
  variables = jax.eval_shape(model.init, jax.random.key(0), maps(15), maps(1), maps(3))
  params = variables['params']
  features = jax.eval_shape(
      lambda v, x: model.apply(v, x, method=models.GoalNet.encode), variables,
      maps(model.encoder_channels))
  trunk_out = _abstract((1, height // 32, width // 32, models.CONVNEXT_WIDTHS[-1]))
  pieces = {
      'trunk': (lambda m, x: m.trunk(x), (maps(3),)),
      'head': (lambda m, x: m.head(x), (trunk_out,)),
      'encoder': (models.GoalNet.encode, (maps(model.encoder_channels),)),
      'goal_decoder': (models.GoalNet.decode_goal, (features,)),
      'traj_decoder': (models.GoalNet.decode_traj, (features, maps(1))),
  }
  out = {}
  for name, (method, args) in pieces.items():
    flops, _ = timing.cost_of(jax.jit(
        lambda v, *a, method=method: model.apply(v, *a, method=method)).lower(variables, *args))
    out[name] = {'params': models.parameter_count(params[name]), 'gflops': flops / 1e9,
                 'gmacs': flops / 2e9}
  bbox_vars = jax.eval_shape(models.BBoxWH().init, jax.random.key(0),
                             _abstract((1, models.BBOX_IN)))
  flops, _ = timing.cost_of(jax.jit(models.BBoxWH().apply).lower(
      bbox_vars, _abstract((1, models.BBOX_IN))))
  out['bbox'] = {'params': models.parameter_count(bbox_vars), 'gflops': flops / 1e9,
                 'gmacs': flops / 2e9}
  groups = {'extract': ('trunk', 'head'), 'trajectory': ('encoder', 'goal_decoder', 'traj_decoder'),
            'bbox': ('bbox',)}
  table = {}
  for group, names in groups.items():
    table[group] = {key: sum(out[n][key] for n in names) for key in ('params', 'gflops', 'gmacs')}
    table[group]['paper_g'] = PAPER_TABLE1_G[group]
  return {'scale': scale_name, 'canvas': [height, width], 'modules': out, 'table1': table}
