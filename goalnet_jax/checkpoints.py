"""Workdir layout, Orbax checkpoint managers and loading a trained model for inference.

A training workdir holds::

  workdir/config.json      the ml_collections config of the run, as JSON; its ``stage`` says
                           what the folder holds (``all`` once both stages ran in it)
  workdir/checkpoints/     periodic full training states (Orbax; resuming continues exactly)
  workdir/best/            model variables of the best validation by train.best_metric (Orbax)
  workdir/bbox/            bbox-module variables, best by validation SmoothL1 (Orbax)
  workdir/metrics.jsonl    one JSON object per log step / validation
  workdir/tensorboard/     TensorBoard events (only when tensorboardX is installed)

Each Orbax step folder holds the items ``state`` (checkpoints/), ``variables`` (best/, bbox/)
and ``meta`` (JSON: epoch, position in the epoch, metrics).

A trained model to share (no optimizer state, no periodic checkpoints) is a workdir with only
config.json, best/, bbox/ and metrics.jsonl::

  python -m goalnet_jax.checkpoints export WORKDIR DEST [--data-dir data/tfds]
  python -m goalnet_jax.checkpoints export WORKDIR/checkpoints/STEP DEST   # another step's weights
"""

from __future__ import annotations

import argparse
import json
import logging
import pathlib
import shutil
import sys
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

from goalnet_jax import config_checks, geometry, xla_defaults

CONFIG_FILE = 'config.json'
METRICS_FILE = 'metrics.jsonl'
PERIODIC_DIR = 'checkpoints'
BEST_DIR = 'best'
BBOX_DIR = 'bbox'
REASON_CHARS = 300  # of a failed restore's message, in the one line of its error


class CheckpointError(Exception):
  """A workdir or checkpoint that cannot be loaded; the message names the path."""


def model_kind(config: ml_collections.ConfigDict) -> str:
  """``config.model.kind``, one of ``models.KINDS``; 'goalnet' in a config saved before the key
  existed."""
  return config.model.get('kind', 'goalnet')


def model_kwargs(config: ml_collections.ConfigDict) -> dict[str, Any]:
  """The model's field values from ``config.model``: all but ``kind``, dtype given by name
  (``'auto'`` resolved by ``precision.resolve``)."""
  from goalnet_jax import models, precision
  kwargs = dict(config.model)
  kwargs.pop('kind', None)
  kwargs['dtype'] = models.DTYPES[precision.resolve(kwargs.get('dtype', 'float32'))]
  return kwargs


def model_from_config(config: ml_collections.ConfigDict):
  """The module described by ``config.model``: ``GoalNet``, or ``GoalNetDet`` (kind 'det')."""
  from goalnet_jax import models
  model_class = {'goalnet': models.GoalNet, 'det': models.GoalNetDet}[model_kind(config)]
  return model_class(**model_kwargs(config))


def model_shapes(config: ml_collections.ConfigDict) -> dict[str, Any]:
  """The variables of the config's model as ``jax.ShapeDtypeStruct``s (traced, not run)."""
  from goalnet_jax import models
  model = model_from_config(config)
  height, width = canvas_size(config)
  with_scene = config.model.scene != 'none'
  return jax.eval_shape(lambda: model.init(
      jax.random.key(0), *models.init_inputs(model, height, width, with_scene)))


def check_shapes(got: Any, want: Any, source: str, wanted_by: str) -> None:
  """``CheckpointError`` naming the first variable that ``got`` (restored from ``source``)
  lacks, has in excess or holds in another shape than ``want`` (what ``wanted_by`` needs)."""
  shapes = lambda tree: {jax.tree_util.keystr(path): tuple(np.shape(leaf))
                         for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}
  got, want = shapes(got), shapes(want)
  for name in sorted(set(got) | set(want)):
    if got.get(name) != want.get(name):
      raise CheckpointError(f'{source}: {name} is {got.get(name, "missing")} there and '
                            f'{want.get(name, "missing")} in {wanted_by}')


def canvas_size(config: ml_collections.ConfigDict) -> tuple[int, int]:
  """Heatmap canvas (H, W) of the configured dataset and scale."""
  height, width = config.data.image_size
  return geometry.padded_size(height, width, config.data.scale)


# The folders each stage of training fills.
STAGE_DIRS = {'goalnet': (PERIODIC_DIR, BEST_DIR), 'bbox': (BBOX_DIR,)}


def _holds(folder: pathlib.Path) -> bool:
  return folder.is_dir() and any(folder.iterdir())


def save_config(config: ml_collections.ConfigDict, workdir: str | pathlib.Path) -> None:
  """Writes ``workdir/config.json``. Its ``stage`` says what the folder holds: a stage run in a
  folder that holds the other one's checkpoints (the bbox module trained after GoalNet, say)
  writes ``all``, so the file never describes half of the folder."""
  workdir = pathlib.Path(workdir)
  fields = json.loads(config.to_json_best_effort())
  ran = fields.get('stage')
  if ran in STAGE_DIRS and any(_holds(workdir / name) for other, names in STAGE_DIRS.items()
                               if other != ran for name in names):
    fields['stage'] = 'all'
  workdir.mkdir(parents=True, exist_ok=True)
  (workdir / CONFIG_FILE).write_text(json.dumps(fields, indent=2, sort_keys=True) + '\n')


def load_config(workdir: str | pathlib.Path) -> ml_collections.ConfigDict:
  """The workdir's config, checked (``config_checks.load_json``)."""
  path = pathlib.Path(workdir) / CONFIG_FILE
  if not path.exists():
    raise CheckpointError(f'{path}: no such file (not a training workdir)')
  try:
    return config_checks.load_json(path)
  except config_checks.ConfigError as e:
    raise CheckpointError(str(e)) from None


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


def _silence_abandoned_reads() -> None:
  """Drops the "Event loop is closed" errors of a restore that failed, from now on in this
  process: Orbax closes its event loop on the first array that cannot be read, and
  tensorstore's reads of the others still report to it from their threads, each an
  unraisable exception whose traceback Python prints (dozens, around the one line of the
  error). Other unraisable exceptions are reported as before."""
  previous = sys.unraisablehook
  if getattr(previous, 'drops_abandoned_reads', False):
    return

  def hook(unraisable) -> None:
    error = unraisable.exc_value
    if not (isinstance(error, RuntimeError) and str(error) == 'Event loop is closed'):
      previous(unraisable)

  hook.drops_abandoned_reads = True
  sys.unraisablehook = hook


def restore(mngr: ocp.CheckpointManager, step: int, item_name: str, target: Any = None
            ) -> tuple[Any, dict[str, Any]]:
  """(item, meta) of checkpoint ``step``; ``target`` gives the structure and shardings.

  Raises:
    CheckpointError: the step folder is damaged (truncated or missing array files, metadata),
      or holds another structure or shapes than ``target``; the message names the folder.
  """
  # Before the restore, not on its failure: the abandoned reads may report while the error is
  # still on its way up through Orbax.
  _silence_abandoned_reads()
  try:
    restored = mngr.restore(step, args=ocp.args.Composite(**{
        item_name: ocp.args.StandardRestore(target), 'meta': ocp.args.JsonRestore()}))
  except (ValueError, OSError, KeyError) as e:
    # Tensorstore and Orbax say which array or file failed; a structure mismatch lists the
    # whole tree, so the reason is cut to its start.
    reason = config_checks.one_line(e)
    reason = reason if len(reason) <= REASON_CHARS else reason[:REASON_CHARS] + ' ...'
    raise CheckpointError(f'{mngr.directory / str(step)}: cannot be restored, damaged or not '
                          f'this model\'s ({type(e).__name__}: {reason})') from None
  return restored[item_name], restored['meta']


def _find_workdir(path: pathlib.Path) -> pathlib.Path:
  for candidate in (path, *path.parents):
    if (candidate / CONFIG_FILE).exists():
      return candidate
  raise CheckpointError(f'{path}: no {CONFIG_FILE} here or in a parent folder '
                        '(expected a training workdir or a checkpoint folder inside one)')


class _DropReadOnlyNotice(logging.Filter):
  """Drops Orbax's "Given directory is read only=..." warning, which every read-only manager
  logs: loading a model never writes, so there is nothing for the user to act on."""

  def filter(self, record: logging.LogRecord) -> bool:
    return not str(record.msg).startswith('Given directory is read only')


def _read_only_manager(directory: pathlib.Path) -> ocp.CheckpointManager:
  """A CheckpointManager that only reads ``directory``, opened without Orbax's warnings."""
  # save_interval_steps=0 and create=False are what read_only forces anyway; setting them here
  # spares the "read_only=True, setting ..." warnings.
  options = ocp.CheckpointManagerOptions(read_only=True, save_interval_steps=0, create=False)
  notice = _DropReadOnlyNotice()
  orbax_logger = logging.getLogger('absl')  # Orbax logs through absl.logging
  orbax_logger.addFilter(notice)
  try:
    return ocp.CheckpointManager(directory.absolute(), options=options)
  finally:
    orbax_logger.removeFilter(notice)


def _model_folder(path: pathlib.Path, workdir: pathlib.Path
                  ) -> tuple[pathlib.Path, int | None]:
  """(checkpoint folder, step or None for its default) of the model variables ``path`` names:
  a workdir (best/, else the latest periodic checkpoint), one of its folders or a step folder."""
  step = None
  if path.name.isdigit() and path != workdir:
    path, step = path.parent, int(path.name)
  if path == workdir:
    best = workdir / BEST_DIR
    path = best if _holds(best) else workdir / PERIODIC_DIR
  if not path.exists():
    raise CheckpointError(f'{path}: no checkpoints in this workdir')
  return path, step


def _restore_variables(directory: pathlib.Path, step: int | None
                       ) -> tuple[dict[str, Any], int, dict[str, Any]]:
  """(model variables, step, meta) from a best/ or bbox/ (``variables``) or checkpoints/
  (``state``) folder; ``step`` None: the best step, else the latest."""
  with _read_only_manager(directory) as mngr:
    if step is None:
      step = mngr.best_step() if directory.name != PERIODIC_DIR else mngr.latest_step()
      step = mngr.latest_step() if step is None else step
    if step is None:
      raise CheckpointError(f'{directory}: no checkpoints')
    item_name = 'state' if directory.name == PERIODIC_DIR else 'variables'
    item, meta = restore(mngr, step, item_name)
  if item_name == 'state':
    item = {'params': item['params'], **item['model_state']}
  return item, step, meta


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
  # Before the restore below starts JAX's backend: the CPU convolutions for this canvas.
  xla_defaults.apply(canvas_size(config))
  folder, step = _model_folder(path, workdir)
  variables, step, _ = _restore_variables(folder, step)
  # Another model's weights (a folder copied into the wrong workdir) would load and fail at
  # the first prediction, deep in flax.
  check_shapes(variables, model_shapes(config), str(folder / str(step)),
               f'the model of {workdir / CONFIG_FILE}')
  bbox_variables = None
  if _holds(workdir / BBOX_DIR):
    bbox_variables, _, _ = _restore_variables(workdir / BBOX_DIR, None)
  return config, variables, bbox_variables


def latest_meta(directory: pathlib.Path) -> tuple[int, dict[str, Any]]:
  """(step, meta) of the best (else latest) checkpoint of a variables folder, read-only."""
  with _read_only_manager(directory) as mngr:
    step = mngr.best_step()
    step = mngr.latest_step() if step is None else step
    if step is None:
      raise CheckpointError(f'{directory}: no checkpoints')
    _, meta = restore(mngr, step, 'variables')
  return step, meta


def export_for_inference(source: str | pathlib.Path, dest: str | pathlib.Path, *,
                         data_dir: str | None = None) -> pathlib.Path:
  """Writes the inference part of a training workdir (see the module docstring) to ``dest``.

  ``source`` is the workdir (its best/ model) or a checkpoint inside it, as
  ``load_for_inference`` takes it: e.g. ``workdir/checkpoints/1000`` for the trained weights of
  update 1,000 when best/ holds other weights (their moving average, or another step). The
  model variables and the bbox variables keep their step numbers, metadata and validation
  metrics, and best/ its ranking (weights from checkpoints/ were not ranked: unranked);
  ``data_dir`` replaces the machine-specific ``config.data.data_dir``.
  """
  source, dest = pathlib.Path(source), pathlib.Path(dest)
  if dest.exists():
    raise CheckpointError(f'{dest}: already exists')
  if not source.exists():
    raise CheckpointError(f'{source}: no such file or directory')
  workdir = _find_workdir(source)
  config = load_config(workdir)
  if data_dir is not None:
    config.data.data_dir = data_dir
  folder, step = _model_folder(source, workdir)
  variables, step, meta = _restore_variables(folder, step)
  # (folder, variables, step, meta, the metric train.py / train_bbox.py rank that folder by;
  # best/ says which in its meta, 'cmse' before train.best_metric existed)
  ranking = None if folder.name == PERIODIC_DIR else meta.get('ranked_by', 'cmse')
  parts = [(BEST_DIR, variables, step, meta, ranking)]
  bbox_dir = workdir / BBOX_DIR
  if _holds(bbox_dir):
    parts.append((BBOX_DIR, *_restore_variables(bbox_dir, None), 'val_loss'))
  for name, item, step, meta, best_metric in parts:
    metric = meta.get('metrics', {}).get(best_metric) if best_metric else None
    ranked = metric is not None
    with manager(dest / name, max_to_keep=1, async_save=False,
                 best_metric=best_metric if ranked else None) as mngr:
      save(mngr, step, 'variables', item, meta,
           metrics={best_metric: metric} if ranked else None)
  if (workdir / METRICS_FILE).exists():
    shutil.copyfile(workdir / METRICS_FILE, dest / METRICS_FILE)
  save_config(config, dest)  # after the checkpoints: its stage says what dest holds
  return dest


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog='python -m goalnet_jax.checkpoints',
                                   description='Checkpoint utilities.')
  commands = parser.add_subparsers(dest='command', required=True)
  export = commands.add_parser('export', help='copy the inference part of a training workdir')
  export.add_argument('workdir', help='the run (its best/ model) or a checkpoint in it, e.g. '
                      'WORKDIR/checkpoints/1000 (the trained weights of update 1,000)')
  export.add_argument('dest')
  export.add_argument('--data-dir', help='config.data.data_dir to write (default: unchanged)')
  args = parser.parse_args(argv)
  try:
    dest = export_for_inference(args.workdir, args.dest, data_dir=args.data_dir)
  except CheckpointError as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  size = sum(f.stat().st_size for f in dest.rglob('*') if f.is_file())
  print(f'wrote {dest} ({size / 2**20:.1f} MiB)')
  return 0


if __name__ == '__main__':
  sys.exit(main())
