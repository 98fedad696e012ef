"""Weights in the authors' PyTorch layout <-> Flax variables of ``GoalNet``, ``GoalNetDet`` and
``BBoxWH``.

The official state dict has the prefixes ``encoder.``, ``goal_decoder.``, ``traj_decoder.``,
``feature_extract_.`` (torchvision ConvNeXt-T), ``feature_extract_trans.`` (upsampling head) and
``bbox_wh.``; tensors are PyTorch's (conv ``(O, I, kh, kw)``, linear ``(out, in)``). The
authors' deterministic model (GoalNet-Det, SPEC §4b) has ``encoder.`` in its max-pool layout
and ``decoder.`` instead of the two decoders, with the same scene module and bbox keys. Any
subset of these groups converts, but a group converts whole. torchvision's own ConvNeXt-T files
(keys ``features.*``, ``classifier.*``) convert to the trunk; the classifier is dropped.

``from_official(state_dict)`` returns ``{'model': {'params': {...}} or None, 'bbox':
{'params': {...}} or None}`` where ``model`` holds the submodules found (``trunk``, ``head``,
``encoder``, and ``goal_decoder``, ``traj_decoder`` of a ``GoalNet`` or ``decoder`` of a
``GoalNetDet``) and ``bbox`` the ``BBoxWH`` params. ``to_official`` inverts it; ``load_trunk``
gives the ImageNet trunk for training. CLI::

  python -m goalnet_jax.convert SRC DST   # SRC .npz/.safetensors/.pt/.pth -> Orbax checkpoint
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import pathlib
import sys
from typing import Any, Iterable, Iterator, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from goalnet_jax import models

Tree = dict[str, Any]


class ConversionError(ValueError):
  """A state dict or file that does not fit the official GoalNet layout."""


@dataclasses.dataclass(frozen=True)
class Layer:
  """One parametrised layer: its official key prefix and its Flax module path."""
  official: str
  flax: tuple[str, ...]
  kind: str  # 'conv', 'dense', 'norm' or 'layer_scale'


# Parameter names per layer kind: (official suffix, Flax name).
_PARAM_NAMES = {
    'conv': (('weight', 'kernel'), ('bias', 'bias')),
    'dense': (('weight', 'kernel'), ('bias', 'bias')),
    'norm': (('weight', 'scale'), ('bias', 'bias')),
    'layer_scale': (('', 'layer_scale'),),
}


def _conv_norm_act(official_conv: str, official_norm: str, flax: tuple[str, ...]) -> list[Layer]:
  return [Layer(official_conv, flax + ('conv',), 'conv'),
          Layer(official_norm, flax + ('norm',), 'norm')]


def _encoder_layers(downsample: str) -> list[Layer]:
  """GoalNet's encoder (``downsample='conv'``) or GoalNet-Det's (``'max'``: its pools hold no
  weights, so stage 5 has no keys)."""
  layers = _conv_norm_act('stages.0.0', 'stages.0.1', ('stage0',))
  # Sequential indices of stages 1-4. conv: 0 conv, 1 norm, 2 ReLU, 3 conv, 4 norm, 5 ReLU,
  # 6 conv, 7 norm, 8 ReLU. max: 0 MaxPool, 1 conv, 2 norm, 3 ReLU, 4 conv, 5 norm, 6 ReLU.
  blocks = {'conv': (('down', 0), ('conv0', 3), ('conv1', 6)),
            'max': (('conv0', 1), ('conv1', 4))}[downsample]
  for i in range(1, len(models.ENCODER_CHANNELS)):
    for flax_name, conv_index in blocks:
      layers += _conv_norm_act(f'stages.{i}.{conv_index}', f'stages.{i}.{conv_index + 1}',
                               (f'stage{i}', flax_name))
  if downsample == 'conv':
    last = len(models.ENCODER_CHANNELS)
    layers += _conv_norm_act(f'stages.{last}.0', f'stages.{last}.1', (f'stage{last}',))
  return layers


def _decoder_layers() -> list[Layer]:
  layers = [Layer('center.0.conv', ('center', 'pool_conv'), 'conv'),
            Layer('center.0.atrous_block1', ('center', 'branch1'), 'conv')]
  layers += [Layer(f'center.0.atrous_block{d}', ('center', f'branch{d}'), 'conv')
             for d in models.ASPP_DILATIONS]
  layers += [Layer('center.0.conv_5trans', ('center', 'project'), 'conv'),
             Layer('center.1', ('center', 'norm'), 'norm')]
  for i in range(len(models.DECODER_CHANNELS)):
    layers += [Layer(f'upsample_conv.{i}', (f'up{i}',), 'conv'),
               Layer(f'attention.{i}.W_g.0', (f'gate{i}', 'w_g'), 'conv'),
               Layer(f'attention.{i}.W_x.0', (f'gate{i}', 'w_x'), 'conv'),
               Layer(f'attention.{i}.psi.0', (f'gate{i}', 'psi'), 'conv')]
    layers += _conv_norm_act(f'decoder.{i}.0', f'decoder.{i}.1', (f'block{i}', 'conv0'))
    layers += _conv_norm_act(f'decoder.{i}.3', f'decoder.{i}.4', (f'block{i}', 'conv1'))
  layers.append(Layer('predictor', ('predictor',), 'conv'))
  return layers


def _trunk_layers() -> list[Layer]:
  """torchvision ``convnext_tiny``: features.0 stem, odd = stages, even > 0 = downsampling."""
  layers = [Layer('features.0.0', ('stem_conv',), 'conv'),
            Layer('features.0.1', ('stem_norm',), 'norm')]
  for s, depth in enumerate(models.CONVNEXT_DEPTHS):
    if s > 0:
      layers += [Layer(f'features.{2 * s}.0', (f'down{s}_norm',), 'norm'),
                 Layer(f'features.{2 * s}.1', (f'down{s}_conv',), 'conv')]
    for b in range(depth):
      block, flax = f'features.{2 * s + 1}.{b}', f'stage{s}_block{b}'
      layers += [Layer(f'{block}.block.0', (flax, 'dwconv'), 'conv'),
                 Layer(f'{block}.block.2', (flax, 'norm'), 'norm'),
                 Layer(f'{block}.block.3', (flax, 'pwconv1'), 'dense'),
                 Layer(f'{block}.block.5', (flax, 'pwconv2'), 'dense'),
                 Layer(f'{block}.layer_scale', (flax,), 'layer_scale')]
  return layers


def _head_layers() -> list[Layer]:
  layers = [Layer(f'upsample_conv.{i}', (f'up{i}',), 'conv')
            for i in range(len(models.HEAD_STEPS))]
  return layers + [Layer('head', ('predictor',), 'conv')]


def _bbox_layers() -> list[Layer]:
  layers = [Layer(f'fc1.{i}', (f'fc1_{i}',), 'dense') for i in range(3)]
  # Sequential indices: 0 LayerNorm, 1 GELU, then Linear layers (fc4: 4 is Dropout).
  for block, linear_indices in (('fc2', (2, 3)), ('fc3', (2, 3)), ('fc4', (2, 3, 5))):
    layers.append(Layer(f'{block}.0', (f'{block}_norm',), 'norm'))
    layers += [Layer(f'{block}.{index}', (f'{block}_{i}',), 'dense')
               for i, index in enumerate(linear_indices)]
  return layers + [Layer('trans1', ('trans1',), 'dense'), Layer('trans2', ('trans2',), 'dense')]


@dataclasses.dataclass(frozen=True)
class Group:
  """A block of official keys sharing a prefix, converted as a whole."""
  prefix: str  # official key prefix, e.g. 'encoder.'
  target: str  # 'model' or 'bbox'
  module: str | None  # GoalNet submodule name; None for the bbox module itself
  layers: tuple[Layer, ...]


SHARED_GROUPS = (
    Group('feature_extract_.', 'model', 'trunk', tuple(_trunk_layers())),
    Group('feature_extract_trans.', 'model', 'head', tuple(_head_layers())),
    Group('bbox_wh.', 'bbox', None, tuple(_bbox_layers())),
)
# The groups of each model's state dict (models.GoalNet, models.GoalNetDet).
LAYOUTS = {
    'goalnet': (Group('encoder.', 'model', 'encoder', tuple(_encoder_layers('conv'))),
                Group('goal_decoder.', 'model', 'goal_decoder', tuple(_decoder_layers())),
                Group('traj_decoder.', 'model', 'traj_decoder', tuple(_decoder_layers())),
                *SHARED_GROUPS),
    'det': (Group('encoder.', 'model', 'encoder', tuple(_encoder_layers('max'))),
            Group('decoder.', 'model', 'decoder', tuple(_decoder_layers())),
            *SHARED_GROUPS),
}
TORCHVISION_PREFIX = 'features.'
TORCHVISION_CLASSIFIER = 'classifier.'


def _entries(group: Group) -> Iterator[tuple[str, tuple[str, ...], str]]:
  """``(official key, Flax path inside the target's params, layer kind)`` of every tensor."""
  for layer in group.layers:
    base = (group.module,) if group.module else ()
    for official_suffix, flax_name in _PARAM_NAMES[layer.kind]:
      key = group.prefix + layer.official + (f'.{official_suffix}' if official_suffix else '')
      yield key, base + layer.flax + (flax_name,), layer.kind


def _to_flax(array: np.ndarray, kind: str, flax_name: str) -> np.ndarray:
  if flax_name == 'kernel' and kind == 'conv':
    return np.transpose(array, (2, 3, 1, 0))  # (O, I, kh, kw) -> (kh, kw, I, O)
  if flax_name == 'kernel' and kind == 'dense':
    return np.transpose(array)  # (out, in) -> (in, out)
  if kind == 'layer_scale':
    return np.reshape(array, (-1,))  # (C, 1, 1) -> (C,)
  return array


def _to_official(array: np.ndarray, kind: str, flax_name: str) -> np.ndarray:
  if flax_name == 'kernel' and kind == 'conv':
    return np.transpose(array, (3, 2, 0, 1))
  if flax_name == 'kernel' and kind == 'dense':
    return np.transpose(array)
  if kind == 'layer_scale':
    return np.reshape(array, (-1, 1, 1))
  return array


@functools.cache
def official_shapes(layout: str = 'goalnet') -> dict[str, tuple[int, ...]]:
  """Shape of every official key of a ``LAYOUTS`` entry, derived from the Flax modules (no
  weights computed)."""
  obs = jnp.zeros((1, 32, 32, models.OBSERVED_STEPS))
  image = jnp.zeros((1, 32, 32, 3))
  if layout == 'det':
    model = jax.eval_shape(models.GoalNetDet().init, jax.random.key(0), obs, image)
  else:
    goal = jnp.zeros((1, 32, 32, 1))
    model = jax.eval_shape(models.GoalNet().init, jax.random.key(0), obs, goal, image)
  bbox = jax.eval_shape(models.BBoxWH().init, jax.random.key(0),
                        jnp.zeros((1, models.BBOX_IN)))
  flax_shapes = {'model': model['params'], 'bbox': bbox['params']}
  shapes = {}
  for group in LAYOUTS[layout]:
    for key, path, kind in _entries(group):
      leaf = _get(flax_shapes[group.target], path)
      shapes[key] = _to_official(np.empty(leaf.shape, np.uint8), kind, path[-1]).shape
  return shapes


def _get(tree: Mapping[str, Any], path: tuple[str, ...]) -> Any:
  for name in path:
    tree = tree[name]
  return tree


def _set(tree: Tree, path: tuple[str, ...], value: Any) -> None:
  for name in path[:-1]:
    tree = tree.setdefault(name, {})
  tree[path[-1]] = value


def _format_keys(keys: list[str], limit: int = 8) -> str:
  shown = ', '.join(sorted(keys)[:limit])
  return shown + (f' (+{len(keys) - limit} more)' if len(keys) > limit else '')


def _from_torchvision(state_dict: Mapping[str, Any]) -> dict[str, Any]:
  """torchvision ConvNeXt-T keys (``features.*``) under the official trunk prefix."""
  if not any(k.startswith(TORCHVISION_PREFIX) for k in state_dict):
    return dict(state_dict)
  trunk_prefix = next(g.prefix for g in SHARED_GROUPS if g.module == 'trunk')
  return {(trunk_prefix + k if k.startswith(TORCHVISION_PREFIX) else k): v
          for k, v in state_dict.items() if not k.startswith(TORCHVISION_CLASSIFIER)}


def official_layout(keys: Iterable[str]) -> str:
  """The ``LAYOUTS`` entry of official keys: ``'det'`` when one of them is GoalNet-Det's alone
  (its ``decoder.``, its max-pool encoder), else ``'goalnet'`` (the scene module and the bbox
  module are the same in both)."""
  det_only = official_shapes('det').keys() - official_shapes('goalnet').keys()
  return 'det' if any(key in det_only for key in keys) else 'goalnet'


def from_official(state_dict: Mapping[str, Any], *, dtype: Any = np.float32
                  ) -> dict[str, Tree | None]:
  """Convert official (or torchvision ConvNeXt-T) weights to Flax variables.

  Args:
    state_dict: key -> array (numpy or anything ``np.asarray`` takes), official layout: of
      GoalNet, or of GoalNet-Det (``official_layout``).
    dtype: dtype of the returned arrays.

  Returns:
    ``{'model': {'params': {submodule: ...}} or None, 'bbox': {'params': ...} or None}``; the
    model params hold only the submodules whose prefix occurs in ``state_dict``.

  Raises:
    ConversionError: unexpected keys, missing keys of a present group, or shape mismatches.
  """
  state_dict = _from_torchvision(state_dict)
  layout = official_layout(state_dict)
  shapes = official_shapes(layout)
  unexpected = [k for k in state_dict if k not in shapes]
  if unexpected:
    raise ConversionError(f'unexpected keys: {_format_keys(unexpected)}')
  result: dict[str, Tree] = {}
  for group in LAYOUTS[layout]:
    entries = list(_entries(group))
    present = [key for key, _, _ in entries if key in state_dict]
    if not present:
      continue
    missing = [key for key, _, _ in entries if key not in state_dict]
    if missing:
      raise ConversionError(f'missing keys of {group.prefix}*: {_format_keys(missing)}')
    for key, path, kind in entries:
      array = np.asarray(state_dict[key])
      if tuple(array.shape) != shapes[key]:
        raise ConversionError(f'shape mismatch for {key}: got {tuple(array.shape)}, '
                              f'expected {shapes[key]}')
      _set(result.setdefault(group.target, {'params': {}})['params'], path,
           np.asarray(_to_flax(array, kind, path[-1]), dtype))
  return {'model': result.get('model'), 'bbox': result.get('bbox')}


def to_official(model: Mapping[str, Any] | None = None, bbox: Mapping[str, Any] | None = None
                ) -> dict[str, np.ndarray]:
  """Flax variables (``GoalNet`` or ``GoalNetDet``, and/or ``BBoxWH``) -> official state dict
  of numpy arrays.

  Every submodule present in ``model['params']`` (and ``bbox['params']``) is converted, in
  GoalNet-Det's layout when they hold its ``decoder``.
  """
  params = {'model': (model or {}).get('params', {}), 'bbox': (bbox or {}).get('params', {})}
  layout = 'det' if 'decoder' in params['model'] else 'goalnet'
  state_dict = {}
  for group in LAYOUTS[layout]:
    tree = params[group.target]
    if group.module is not None and group.module not in tree:
      continue
    if group.module is None and not tree:
      continue
    for key, path, kind in _entries(group):
      try:
        leaf = _get(tree, path)
      except KeyError as error:
        raise ConversionError(f'missing Flax parameter {"/".join(path)} for {key}') from error
      state_dict[key] = _to_official(np.asarray(leaf), kind, path[-1])
  return state_dict


# --- Files ---------------------------------------------------------------------------------


def read_state_dict(path: str | pathlib.Path) -> dict[str, np.ndarray]:
  """Read key -> array from ``.npz``, ``.safetensors`` or (with torch) ``.pt``/``.pth``."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise ConversionError(f'{path}: no such file')
  suffix = path.suffix.lower()
  try:
    if suffix == '.npz':
      with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}
    if suffix == '.safetensors':
      import safetensors.numpy
      return safetensors.numpy.load_file(str(path))
    if suffix in ('.pt', '.pth'):
      return _read_torch(path)
  except ConversionError:
    raise
  except Exception as error:  # Any reader failure means the file is unreadable.
    raise ConversionError(f'{path}: cannot read ({type(error).__name__}: {error})') from error
  raise ConversionError(f'{path}: unknown format {suffix!r} (use .npz, .safetensors, .pt, .pth)')


def _read_torch(path: pathlib.Path) -> dict[str, np.ndarray]:
  try:
    import torch
  except ImportError as error:
    raise ConversionError(f'{path}: reading PyTorch files needs torch '
                          '(pip install "goalnet-jax[torch]")') from error
  data = torch.load(path, map_location='cpu', weights_only=True)
  if isinstance(data, dict) and isinstance(data.get('state_dict'), dict):
    data = data['state_dict']
  if not isinstance(data, dict):
    raise ConversionError(f'{path}: expected a state dict, got {type(data).__name__}')
  return {k: v.detach().to(torch.float32).numpy() if v.is_floating_point() else v.numpy()
          for k, v in data.items() if isinstance(v, torch.Tensor)}


def save_checkpoint(converted: Mapping[str, Any], destination: str | pathlib.Path) -> pathlib.Path:
  """Write the non-empty entries of ``from_official``'s result as an Orbax checkpoint."""
  import orbax.checkpoint as ocp
  destination = pathlib.Path(destination).resolve()
  if destination.exists():
    raise ConversionError(f'{destination}: already exists')
  tree = {name: value for name, value in converted.items() if value is not None}
  checkpointer = ocp.StandardCheckpointer()
  checkpointer.save(destination, tree)
  checkpointer.wait_until_finished()
  return destination


def load_checkpoint(path: str | pathlib.Path) -> dict[str, Tree]:
  """Read a checkpoint written by ``save_checkpoint``: ``{'model': ..., 'bbox': ...}`` (present
  entries only)."""
  import orbax.checkpoint as ocp
  return ocp.StandardCheckpointer().restore(pathlib.Path(path).resolve())


def load_trunk(path: str | pathlib.Path) -> Tree:
  """ConvNeXt-T trunk params (``params['trunk']`` of ``GoalNet``) from a checkpoint directory
  written by this module or from a state-dict file (official or torchvision layout)."""
  path = pathlib.Path(path)
  if path.is_dir():
    model = load_checkpoint(path).get('model')
  else:
    model = from_official(read_state_dict(path))['model']
  trunk = (model or {}).get('params', {}).get('trunk')
  if trunk is None:
    raise ConversionError(f'{path}: holds no ConvNeXt-T trunk weights')
  return trunk


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(
      prog='python -m goalnet_jax.convert',
      description='Convert official GoalNet / torchvision ConvNeXt-T weights to an Orbax '
                  'checkpoint {"model": {"params": ...}, "bbox": {"params": ...}}.')
  parser.add_argument('src', help='.npz, .safetensors, .pt or .pth state dict')
  parser.add_argument('dst', help='checkpoint directory to create')
  args = parser.parse_args(argv)
  try:
    state_dict = read_state_dict(args.src)
    try:
      converted = from_official(state_dict)
    except ConversionError as error:
      raise ConversionError(f'{args.src}: {error}') from error
    if all(value is None for value in converted.values()):
      raise ConversionError(f'{args.src}: holds no GoalNet, GoalNet-Det or ConvNeXt-T weights')
    destination = save_checkpoint(converted, args.dst)
  except ConversionError as error:
    print(f'error: {error}', file=sys.stderr)
    return 2
  found = [f'{name}: {", ".join(sorted(value["params"]))}' if name == 'model' else name
           for name, value in converted.items() if value is not None]
  print(f'wrote {destination} ({"; ".join(found)})')
  return 0


if __name__ == '__main__':
  sys.exit(main())
