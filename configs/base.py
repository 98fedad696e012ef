"""Defaults shared by every GoalNet configuration (the authors' JAAD recipe, SPEC §5).

Every experiment config starts from ``get_config()`` here, changes what differs and locks the
result, so that a misspelt ``--config.key=value`` override is an error naming the key.
``RULES`` below says what each key may hold and ``COMBINATIONS`` which values do not work
together; ``goalnet_jax.config_checks`` applies them wherever a config is loaded, and a failure
is one line naming the key, the value and what is allowed (exit code 2 from the commands).

Keys:
  seed: PRNG seed of parameter init, data order and augmentation.
  stage: 'goalnet' trains the heatmap model, 'bbox' the width/height module (SPEC §5), 'all'
    both, one after the other.
  data.name / data.data_dir: TFDS dataset ('jaad', 'pie', 'synthetic') and its data_dir.
  data.scale: resize factor s; data.image_size: original (height, width) of the frames.
  data.hflip / data.rotate90: training augmentation; data.num_workers: grain worker processes.
  data.build_if_missing: build the synthetic dataset when it is absent (demo only).
  data.eval_split: split used for validation, the learning-rate plateau and best checkpoint.
  data.max_eval_examples: validate on the first N windows of eval_split (-1: all).
  data.ttst_threshold: TTST's ``rel_threshold`` (SPEC §6), a dataset setting: goal-map pixels
    below this times the map's maximum are never sampled (the authors' JAAD and PIE configs:
    1e-4; 2e-3 is their SDD/inD long-term setting). Honoured by validation.score, evaluate,
    predict, export and the benchmarks; ``--ttst-threshold`` overrides it there.
  heatmap.sigma / heatmap.window: the Gaussian training targets' standard deviation and odd
    window side, in canvas cells (the authors': 4 and 31 at scale 0.25); with heatmap.physical
    they are cells of the scale-0.25 canvas, scaled by data.scale / 0.25 (same size in original
    pixels at every scale). heatmap.target_mode: 'official' (centre rounded to a cell) or
    'subpixel' (centred on the exact point).
  model.kind: 'goalnet' (``goalnet_jax.models.GoalNet``) or 'det' (``models.GoalNetDet``, the
    authors' deterministic GoalNet-Det of SPEC §4b: one decoder, one future, its own loss; its
    encoder is the max-pool one, model.downsample 'max'). A GoalNet-Det run validates its one
    future and scores no best of K (train.score_every 0).
  model.*: the fields of the model (``models.GoalNetBase``); model.dtype is 'float32',
    'bfloat16' (bf16 operands into the convolutions, float32 elsewhere) or 'auto' (bfloat16
    where oneDNN runs it on the CPU's bf16 units, else float32: ``goalnet_jax.precision``; a
    training run records the dtype it resolved to in its config.json).
  init.trunk_weights: ConvNeXt-T weights for scene='features' (converted torchvision file).
  init.checkpoint: a trained run (workdir, its best/ or checkpoints/, or a step folder) whose
    model variables start a new run instead of the seeded initialisation, e.g. at another
    data.scale (progressive resolution); the optimizer starts afresh. Resuming ignores it.
  train.batch_size: global windows per step; train.grad_accum_steps: steps per update.
  train.learning_rate / warmup_steps / grad_clip_norm (0: off) / loss_scale (x1000 in SPEC §5).
  train.goal_mean_loss_weight: 0 (the authors' loss) or the weight of a term added to it: the
    squared distance in heatmap pixels from each goal-decoder step's soft-argmax (GoalNet-Det:
    each of its steps') to its centre.
  train.lr_schedule: after the warm-up, 'step' (train.lr_decay_steps / lr_decay_factor:
    multiply the learning rate by the factor at each of these optimizer updates; none by
    default) or 'cosine' (a half cosine from the learning rate down to train.cosine_end_factor
    times it at update train.cosine_decay_steps, counted from 0 with the warm-up; constant after).
  train.plateau_*: ReduceLROnPlateau on the validation loss (factor, patience, min lr, rtol).
  train.num_epochs / num_train_steps (-1: epochs decide): how long to train.
  train.log_every / checkpoint_every: in steps; train.max_to_keep: periodic checkpoints kept.
  train.eval_every: also validate every N steps within an epoch (0: at epoch ends only); for
    learning curves and the best checkpoint, the plateau schedule still steps once per epoch.
  train.score_every: every N steps (0: never), also score the benchmark's way on a fixed seeded
    subset of eval_split: best of train.score_samples with TTST, C_MSE and CF_MSE
    (train.score_windows windows drawn with seed train.score_seed; the same numbers as
    ``evaluate --split val --subset N --subset-seed S`` on those weights). The K decodes run
    train.score_decode_chunk goals per trajectory-decoder call (``predict --decode-chunk``;
    a divisor of score_samples): all 20 at once need ~17 GiB at 480x288 and batch 8.
  train.ema_decay: 0 (off) or the decay of an exponential moving average of the parameters,
    updated every step (optax.ema, debiased). Every validation and score then also runs on the
    averaged weights, logged with an ``ema_`` prefix.
  train.best_metric: what ranks the weights kept in workdir/best/ (lowest wins): 'cmse' (the
    deterministic validation C_MSE, every validation) or 'score_cmse' (the best-of-20 score,
    only at the steps that score; needs score_every > 0); 'ema_cmse' / 'ema_score_cmse' rank
    and keep the averaged weights (need ema_decay > 0).
  train.eval_batch_size / async_checkpointing.
  bbox.*: the bbox stage (SPEC §5): Adam ``learning_rate``, ``batch_size``, ``num_epochs``,
    SmoothL1 ``smooth_l1_beta``, early dropout from ``dropout_p0`` to 0 over ``dropout_epochs``
    (the authors' schedule, ``train_bbox.dropout_rate``). How the epochs run, with the authors'
    values (their train_bbox-wh.py) here and ours in the CPU configs:
    ``shuffle`` (authors: False, the windows in record order every epoch), ``drop_remainder``
    (authors: False, the last partial batch is a step of its own), ``eval_every`` (authors: 1,
    every epoch) and ``select_by`` (authors: 'wh_mse', the validation MSE of widths and heights;
    or 'val_loss', the validation SmoothL1): the weights kept are those of the validated epoch
    with the lowest ``select_by``.
"""

from __future__ import annotations

import ml_collections

from data_prep import builders, synthetic
from goalnet_jax import geometry, heatmaps, layers, models, precision
from goalnet_jax import config_rules as rule

STAGES = ('all', 'goalnet', 'bbox')
LR_SCHEDULES = ('step', 'cosine')
# What may rank workdir/best/ (train.best_metric): deterministic validation or the score, of
# the trained weights or of their moving average (the 'ema_' prefix).
BEST_METRICS = ('cmse', 'score_cmse', 'ema_cmse', 'ema_score_cmse')
BBOX_SELECT_BY = ('wh_mse', 'val_loss')


def get_config() -> ml_collections.ConfigDict:
  """The authors' JAAD settings (scale 0.25, scene features, Adam 1e-4, batch 8)."""
  config = ml_collections.ConfigDict()
  config.seed = 0
  config.stage = 'all'

  config.data = ml_collections.ConfigDict()
  config.data.name = 'jaad'
  config.data.data_dir = 'data/tfds'
  config.data.scale = 0.25
  config.data.image_size = geometry.JAAD_IMAGE_SIZE
  config.data.hflip = True
  config.data.rotate90 = True
  config.data.num_workers = 0
  config.data.build_if_missing = False
  config.data.train_split = 'train'
  config.data.eval_split = 'val'
  config.data.max_eval_examples = -1
  config.data.ttst_threshold = 1e-4  # rel_threshold of the authors' config/jaad.yaml

  config.heatmap = ml_collections.ConfigDict()
  config.heatmap.sigma = 4.0
  config.heatmap.window = 31
  config.heatmap.physical = False
  config.heatmap.target_mode = 'official'

  config.model = ml_collections.ConfigDict()
  config.model.kind = 'goalnet'
  config.model.scene = 'features'
  config.model.attention = True
  config.model.aspp = True
  config.model.norm = 'layer'
  config.model.activation = 'relu'
  config.model.downsample = 'conv'
  config.model.final_bias_init = 0.0
  config.model.dtype = 'float32'

  config.init = ml_collections.ConfigDict()
  config.init.trunk_weights = ''
  config.init.checkpoint = ''

  config.train = ml_collections.ConfigDict()
  config.train.batch_size = 1
  config.train.grad_accum_steps = 8
  config.train.learning_rate = 1e-4
  config.train.warmup_steps = 0
  config.train.lr_schedule = 'step'
  config.train.lr_decay_steps = ()
  config.train.lr_decay_factor = 0.2
  config.train.cosine_decay_steps = 0
  config.train.cosine_end_factor = 0.0
  config.train.grad_clip_norm = 0.0
  config.train.loss_scale = 1000.0
  config.train.goal_mean_loss_weight = 0.0
  config.train.plateau_factor = 0.2
  config.train.plateau_patience = 3
  config.train.plateau_min_lr = 1e-10
  config.train.plateau_rtol = 1e-4
  config.train.num_epochs = 50
  config.train.num_train_steps = -1
  config.train.log_every = 50
  config.train.checkpoint_every = 5000
  config.train.eval_every = 0
  config.train.score_every = 0
  config.train.score_windows = 300
  config.train.score_seed = 0
  config.train.score_samples = 20
  config.train.score_decode_chunk = 4
  config.train.ema_decay = 0.0
  config.train.best_metric = 'cmse'
  config.train.max_to_keep = 2
  config.train.eval_batch_size = 8
  config.train.async_checkpointing = True

  config.bbox = ml_collections.ConfigDict()
  config.bbox.learning_rate = 5e-4
  config.bbox.batch_size = 128
  config.bbox.num_epochs = 4000
  config.bbox.smooth_l1_beta = 1.0
  config.bbox.dropout_p0 = 0.05
  config.bbox.dropout_epochs = 500
  config.bbox.shuffle = False
  config.bbox.drop_remainder = False
  config.bbox.eval_every = 1
  config.bbox.select_by = 'wh_mse'
  return config


def with_det_model(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """``config``'s recipe with GoalNet-Det (SPEC §4b): the max-pool encoder and one decoder, whose
  one future every validation scores (so no best-of-K score, and best/ by its C_MSE)."""
  config.unlock()
  config.model.kind = 'det'
  config.model.downsample = 'max'
  config.model.dtype = 'float32'  # bf16 parity is measured for GoalNet only
  config.train.score_every = 0
  config.train.best_metric = 'cmse'
  config.lock()
  return config


# What each key may hold, checked once where a config is loaded (goalnet_jax/config_checks.py):
# a new key needs its line here. rule.STEPS and ranges from 0 say where 0 is legal, and why.
RULES = {
    'seed': rule.STEPS,
    'stage': rule.OneOf(STAGES),
    'data.name': rule.OneOf(tuple(builders.BUILDERS)),
    'data.data_dir': rule.TEXT,
    'data.scale': rule.POSITIVE,
    'data.image_size': rule.ListOf(rule.COUNT, length=2),
    'data.hflip': rule.FLAG,
    'data.rotate90': rule.FLAG,
    'data.num_workers': rule.STEPS,  # 0: batches made in this process
    'data.build_if_missing': rule.FLAG,
    'data.train_split': rule.OneOf(synthetic.SPLITS),  # every builder's splits
    'data.eval_split': rule.OneOf(synthetic.SPLITS),
    'data.max_eval_examples': rule.integer(1, also={-1: 'all'}),
    'data.ttst_threshold': rule.FRACTION,  # 0: every pixel may be drawn
    'heatmap.sigma': rule.POSITIVE,
    'heatmap.window': rule.integer(1, odd=True),  # the window is centred on a cell
    'heatmap.physical': rule.FLAG,
    'heatmap.target_mode': rule.OneOf(heatmaps.MODES),
    'model.scene': rule.OneOf(models.SCENES),
    'model.attention': rule.FLAG,
    'model.aspp': rule.FLAG,
    'model.norm': rule.OneOf(layers.NORMS),
    'model.activation': rule.OneOf(layers.ACTIVATIONS),
    'model.downsample': rule.OneOf(layers.DOWNSAMPLES),
    'model.final_bias_init': rule.real(),  # a logit: any sign
    'model.dtype': rule.OneOf(precision.CHOICES),
    'model.kind': rule.OneOf(models.KINDS),
    'init.trunk_weights': rule.TEXT,  # '': none
    'init.checkpoint': rule.TEXT,  # '': the seeded initialisation
    'train.batch_size': rule.COUNT,
    'train.grad_accum_steps': rule.COUNT,
    'train.learning_rate': rule.POSITIVE,
    'train.warmup_steps': rule.STEPS,  # 0: no warm-up
    'train.lr_schedule': rule.OneOf(LR_SCHEDULES),
    'train.lr_decay_steps': rule.ListOf(rule.STEPS),
    'train.lr_decay_factor': rule.POSITIVE,
    'train.cosine_decay_steps': rule.STEPS,  # 0 only with lr_schedule 'step', which ignores it
    'train.cosine_end_factor': rule.real(0, 1),  # 1: the rate held flat
    'train.grad_clip_norm': rule.real(0),  # 0: off
    'train.loss_scale': rule.POSITIVE,
    'train.goal_mean_loss_weight': rule.real(0),  # 0: the authors' loss
    'train.plateau_factor': rule.real(0, 1, '()'),  # optax's reduce_on_plateau
    'train.plateau_patience': rule.STEPS,  # 0: reduce after one epoch without improvement
    'train.plateau_min_lr': rule.real(0),
    'train.plateau_rtol': rule.real(0, 1, '(]'),  # with atol 0, optax needs rtol > 0
    'train.num_epochs': rule.STEPS,  # 0: nothing to train (a resumed run that is done)
    'train.num_train_steps': rule.integer(0, also={-1: 'the epochs decide'}),
    'train.log_every': rule.COUNT,
    'train.checkpoint_every': rule.COUNT,
    'train.eval_every': rule.STEPS,  # 0: at epoch ends only
    'train.score_every': rule.STEPS,  # 0: never
    'train.score_windows': rule.COUNT,
    'train.score_seed': rule.STEPS,
    'train.score_samples': rule.COUNT,
    'train.score_decode_chunk': rule.COUNT,  # any: gcd with score_samples goals per call
    'train.ema_decay': rule.FRACTION,  # 0: off
    'train.best_metric': rule.OneOf(BEST_METRICS),
    'train.max_to_keep': rule.integer(1, also={None: 'keep all'}),
    'train.eval_batch_size': rule.COUNT,
    'train.async_checkpointing': rule.FLAG,
    'bbox.learning_rate': rule.POSITIVE,
    'bbox.batch_size': rule.COUNT,
    'bbox.num_epochs': rule.STEPS,  # 0: no bbox module
    'bbox.smooth_l1_beta': rule.POSITIVE,
    'bbox.dropout_p0': rule.FRACTION,  # 0: no dropout
    'bbox.dropout_epochs': rule.STEPS,  # 0: no dropout
    'bbox.shuffle': rule.FLAG,
    'bbox.drop_remainder': rule.FLAG,
    'bbox.eval_every': rule.COUNT,
    'bbox.select_by': rule.OneOf(BBOX_SELECT_BY),
}

# Values that work alone but not together.
COMBINATIONS = (
    rule.Combination('data.scale', ('data.image_size',),
                     lambda scale, size: min(geometry.scaled_size(*size, scale)) >= 1,
                     'must leave at least one pixel of the frame'),
    rule.Combination('train.cosine_decay_steps', ('train.lr_schedule', 'train.warmup_steps'),
                     lambda steps, schedule, warmup: schedule != 'cosine' or steps > warmup,
                     'must exceed train.warmup_steps with the cosine schedule'),
    rule.Combination('train.best_metric', ('train.score_every',),
                     lambda metric, every: 'score' not in metric or every > 0,
                     'ranks by the score, which needs train.score_every > 0'),
    # GoalNet-Det's one future is what every validation scores; it samples no goals for a best
    # of K with TTST.
    rule.Combination('train.score_every', ('model.kind',),
                     lambda every, kind: kind != 'det' or every == 0,
                     "must be 0 for GoalNet-Det, whose one future every validation scores"),
    rule.Combination('train.best_metric', ('train.ema_decay',),
                     lambda metric, decay: not metric.startswith('ema_') or decay > 0,
                     'ranks the moving average, which needs train.ema_decay > 0'),
)
