"""What both training stages use: the error type, the dataset check and the metrics log.

``train`` (GoalNet) and ``train_bbox`` (the bbox module) each import this module rather than
each other.
"""

from __future__ import annotations

import json
import pathlib
import sys
from typing import Any

import jax
import ml_collections

from goalnet_jax import checkpoints
from goalnet_jax import precision


class TrainingError(Exception):
  """A run that cannot go on (non-finite loss, bad configuration); the message says why."""


def ensure_dataset(config: ml_collections.ConfigDict) -> None:
  """Builds the synthetic dataset when it is missing and ``data.build_if_missing`` is set."""
  from data_prep import build
  if build.dataset_exists(config.data.data_dir, config.data.name):
    return
  if not config.data.build_if_missing:
    raise TrainingError(f'dataset {config.data.name!r} not found in {config.data.data_dir!r}: '
                        'build it first (python -m data_prep.build)')
  if jax.process_index() == 0:
    build.build(config.data.name, data_dir=config.data.data_dir, scale=config.data.scale)
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils
    multihost_utils.sync_global_devices('dataset built')


def resolve_dtype(config: ml_collections.ConfigDict, workdir: str | pathlib.Path) -> None:
  """Sets ``config.model.dtype`` to what a training run in ``workdir`` computes in
  (``precision.for_run`` with the workdir's recorded config), before the run writes its
  ``config.json``; says what ``'auto'`` became."""
  workdir = pathlib.Path(workdir)
  recorded = (checkpoints.load_config(workdir)
              if (workdir / checkpoints.CONFIG_FILE).exists() else None)
  requested = config.model.dtype
  config.model.dtype = precision.for_run(config, recorded)
  if requested == precision.AUTO and jax.process_index() == 0:
    why = 'for this machine' if recorded is None or recorded.model.dtype == precision.AUTO else (
        'as this workdir recorded')
    print(f'model.dtype auto: {config.model.dtype} ({why})', file=sys.stderr)


class MetricsWriter:
  """Appends JSON lines to workdir/metrics.jsonl (process 0) and TensorBoard when available."""

  def __init__(self, workdir: pathlib.Path):
    self._active = jax.process_index() == 0
    self._path = workdir / checkpoints.METRICS_FILE
    self._tensorboard = None
    if self._active:
      try:
        from tensorboardX import SummaryWriter
      except ImportError:
        SummaryWriter = None
      if SummaryWriter is not None:
        self._tensorboard = SummaryWriter(str(workdir / 'tensorboard'))

  def write(self, step: int, values: dict[str, Any]) -> None:
    if not self._active:
      return
    with self._path.open('a') as f:
      f.write(json.dumps({'step': step, **values}) + '\n')
    if self._tensorboard is not None:
      for key, value in values.items():
        if isinstance(value, (int, float)) and key != 'epoch':
          self._tensorboard.add_scalar(key, value, step)
      self._tensorboard.flush()
