"""Workdir layout, Orbax checkpoint managers and loading a trained model for inference.

A training workdir holds::

  workdir/config.json      the ml_collections config of the run, as JSON
  workdir/checkpoints/     periodic full training states (Orbax; resuming continues exactly)
  workdir/best/            model variables of the best epoch by validation C_MSE (Orbax)
  workdir/bbox/            bbox-module variables, best by validation SmoothL1 (Orbax)
  workdir/metrics.jsonl    one JSON object per log step / validation
  workdir/tensorboard/     TensorBoard events (only when tensorboardX is installed)

Each Orbax step folder holds the items ``state`` (checkpoints/), ``variables`` (best/, bbox/)
and ``meta`` (JSON: epoch, position in the epoch, metrics).
"""

from __future__ import annotations

import json
import pathlib
from typing import Any

import jax.numpy as jnp
import ml_collections
import orbax.checkpoint as ocp

CONFIG_FILE = 'config.json'
METRICS_FILE = 'metrics.jsonl'
PERIODIC_DIR = 'checkpoints'
BEST_DIR = 'best'
BBOX_DIR = 'bbox'
DTYPES = {'float32': jnp.float32, 'bfloat16': jnp.bfloat16, 'float16': jnp.float16}


class CheckpointError(Exception):
  """A workdir or checkpoint that cannot be loaded; the message names the path."""


def model_kwargs(config: ml_collections.ConfigDict) -> dict[str, Any]:
  """``GoalNet`` field values from ``config.model`` (dtype given by name in the config)."""
  kwargs = dict(config.model)
  name = kwargs.get('dtype', 'float32')
  if name not in DTYPES:
    raise ValueError(f'config.model.dtype: unknown dtype {name!r}, expected one of {list(DTYPES)}')
  kwargs['dtype'] = DTYPES[name]
  return kwargs


def model_from_config(config: ml_collections.ConfigDict):
  """The ``GoalNet`` module described by ``config.model``."""
  from goalnet_jax import models
  return models.GoalNet(**model_kwargs(config))


def save_config(config: ml_collections.ConfigDict, workdir: str | pathlib.Path) -> None:
  path = pathlib.Path(workdir) / CONFIG_FILE
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_text(config.to_json_best_effort(indent=2, sort_keys=True) + '\n')


def load_config(workdir: str | pathlib.Path) -> ml_collections.ConfigDict:
  path = pathlib.Path(workdir) / CONFIG_FILE
  if not path.exists():
    raise CheckpointError(f'{path}: no such file (not a training workdir)')
  return ml_collections.ConfigDict(json.loads(path.read_text()))


def manager(directory: str | pathlib.Path, *, max_to_keep: int | None,
            best_metric: str | None = None, async_save: bool = True
            ) -> ocp.CheckpointManager:
  """A CheckpointManager keeping the ``max_to_keep`` latest (or best by ``best_metric``, min)."""
  options = ocp.CheckpointManagerOptions(
      max_to_keep=max_to_keep,
      best_fn=(lambda metrics: metrics[best_metric]) if best_metric else None,
      best_mode='min',
      keep_checkpoints_without_metrics=False,
      enable_async_checkpointing=async_save,
      create=True)
  return ocp.CheckpointManager(pathlib.Path(directory).absolute(), options=options)


def save(mngr: ocp.CheckpointManager, step: int, item_name: str, item: Any,
         meta: dict[str, Any], metrics: dict[str, float] | None = None) -> None:
  """Saves ``item`` (a pytree) and ``meta`` (JSON) as checkpoint ``step``."""
  mngr.save(step, args=ocp.args.Composite(**{item_name: ocp.args.StandardSave(item),
                                             'meta': ocp.args.JsonSave(meta)}),
            metrics=metrics)


def restore(mngr: ocp.CheckpointManager, step: int, item_name: str, target: Any = None
            ) -> tuple[Any, dict[str, Any]]:
  """(item, meta) of checkpoint ``step``; ``target`` gives the structure and shardings."""
  restored = mngr.restore(step, args=ocp.args.Composite(**{
      item_name: ocp.args.StandardRestore(target), 'meta': ocp.args.JsonRestore()}))
  return restored[item_name], restored['meta']


def _find_workdir(path: pathlib.Path) -> pathlib.Path:
  for candidate in (path, *path.parents):
    if (candidate / CONFIG_FILE).exists():
      return candidate
  raise CheckpointError(f'{path}: no {CONFIG_FILE} here or in a parent folder '
                        '(expected a training workdir or a checkpoint folder inside one)')


def _restore_variables(directory: pathlib.Path, step: int | None) -> dict[str, Any]:
  """Model variables from a best/ or bbox/ (``variables``) or checkpoints/ (``state``) folder."""
  with ocp.CheckpointManager(directory.absolute(),
                             options=ocp.CheckpointManagerOptions(read_only=True)) as mngr:
    if step is None:
      step = mngr.best_step() if directory.name != PERIODIC_DIR else mngr.latest_step()
      step = mngr.latest_step() if step is None else step
    if step is None:
      raise CheckpointError(f'{directory}: no checkpoints')
    item_name = 'state' if directory.name == PERIODIC_DIR else 'variables'
    item, _ = restore(mngr, step, item_name)
  if item_name == 'state':
    return {'params': item['params'], **item['model_state']}
  return item


def load_for_inference(path: str | pathlib.Path
                       ) -> tuple[ml_collections.ConfigDict, dict[str, Any], dict[str, Any] | None]:
  """(config, model_variables, bbox_variables or None) of a trained run.

  Args:
    path: a workdir (the best-by-validation model, else the latest periodic checkpoint), one
      of its checkpoint folders (best/, checkpoints/) or one step folder inside them.
  """
  path = pathlib.Path(path)
  if not path.exists():
    raise CheckpointError(f'{path}: no such file or directory')
  workdir = _find_workdir(path)
  config = load_config(workdir)
  step = None
  if path.name.isdigit() and path != workdir:
    path, step = path.parent, int(path.name)
  if path == workdir:
    best = workdir / BEST_DIR
    path = best if best.exists() and any(best.iterdir()) else workdir / PERIODIC_DIR
  if not path.exists():
    raise CheckpointError(f'{path}: no checkpoints in this workdir')
  variables = _restore_variables(path, step)
  bbox_dir = workdir / BBOX_DIR
  bbox_variables = (_restore_variables(bbox_dir, None)
                    if bbox_dir.exists() and any(bbox_dir.iterdir()) else None)
  return config, variables, bbox_variables
