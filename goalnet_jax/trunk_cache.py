"""Frozen-trunk cache: the ConvNeXt-T output of every scene of a split, stored once in float16.

The trunk is frozen in training (SPEC §5), so its output for a given scene canvas never changes;
computing it once per scene and augmentation lets training run only the (trained) upsampling
head and the trajectory module. An augmentation changes the image the trunk sees and the trunk is
not flip-equivariant, so there is one entry per scene and *variant* ``(flip, turns)``: the
horizontal flip and the quarter turns that ``goalnet_jax.input_pipeline`` may apply.

A cache folder holds::

  index.json    {"dataset", "split", "scale", "canvas": [H, W], "variants": [[flip, turns], ...],
                 "shape": [H/32, W/32, 768], "keys": [[set_id, video_id, scene_frame], ...]}
  features.npy  float16 (num_keys, num_variants, H/32, W/32, 768), memory-mapped when read

At 480x288 an entry is 9 x 15 x 768 float16 = 207 KiB.

``python -m goalnet_jax.trunk_cache --data-dir D --name jaad --split train --trunk-weights W
--out CACHE`` builds one; ``apply_cached`` is the ``GoalNet`` forward pass from cached features.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Any, Iterable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from goalnet_jax import data_source
from goalnet_jax import geometry
from goalnet_jax import input_pipeline
from goalnet_jax import models
from goalnet_jax import xla_defaults

INDEX_FILE = 'index.json'
FEATURES_FILE = 'features.npy'
TRUNK_STRIDE = 32
TRUNK_CHANNELS = models.CONVNEXT_WIDTHS[-1]
CACHE_DTYPE = np.float16

Key = tuple[str, str, int]


class TrunkCacheError(Exception):
  """An unusable cache folder or build request; the message names the file or field."""


def variants(hflip: bool, rotate90: bool, image_size: tuple[int, int], scale: float
             ) -> list[tuple[bool, int]]:
  """The ``(flip, turns)`` augmentations training may apply, identity first."""
  turns = input_pipeline.allowed_turns(image_size, scale) if rotate90 else (0,)
  return [(flip, t) for flip in ((False, True) if hflip else (False,)) for t in turns]


def record_key(record: dict[str, Any]) -> Key:
  """``(set_id, video_id, scene_frame)`` of a record: windows of one frame share the scene."""
  text = lambda v: v.decode() if isinstance(v, bytes) else str(v)
  return text(record['set_id']), text(record['video_id']), int(record['scene_frame'])


def scene_canvas(record: dict[str, Any], *, scale: float, canvas: tuple[int, int], flip: bool,
                 turns: int) -> np.ndarray:
  """The ``(H, W, 3)`` uint8 canvas training feeds for ``record`` under one augmentation."""
  example = input_pipeline.make_example(record, 0, scale=scale, canvas=canvas, with_scene=True,
                                        flip=flip, turns=turns)
  return example['scene']


def trunk_features(trunk_variables: Any, scenes: jax.Array, *, dtype: Any = jnp.float32
                   ) -> jax.Array:
  """``(N, H, W, 3)`` uint8 canvases -> ``(N, H/32, W/32, 768)`` float16 trunk output.

  The same computation as ``GoalNet.scene_features`` up to the head: [0, 1] scaling, ImageNet
  normalisation, ConvNeXt-T.
  """
  image = models.normalize_image(scenes.astype(jnp.float32) / 255.0)
  out = models.ConvNeXtTiny(dtype=dtype).apply(trunk_variables, image.astype(dtype))
  return out.astype(CACHE_DTYPE)


def apply_cached(module: models.GoalNet, trunk_out: jax.Array, obs_maps: jax.Array,
                 goal_map: jax.Array, *, train: bool = False) -> tuple[jax.Array, jax.Array]:
  """``GoalNet.__call__`` from cached trunk output; use as ``model.apply(..., method=...)``.

  Args:
    module: the bound ``GoalNet`` (``scene='features'``).
    trunk_out: ``(N, H/32, W/32, 768)`` cached trunk output (any float dtype).
    obs_maps: ``(N, H, W, 15)`` observed distance maps.
    goal_map: ``(N, H, W, 1)`` goal distance map.
    train: training mode of the trajectory module.

  Returns:
    Goal and trajectory logits, each ``(N, H, W, 45)``.
  """
  if module.scene != 'features':
    raise ValueError(f"apply_cached needs scene='features', got scene={module.scene!r}")
  scene = module.head(jnp.asarray(trunk_out, module.dtype))
  x = jnp.concatenate([scene.astype(module.dtype), jnp.asarray(obs_maps, module.dtype)], -1)
  features = module.encode(x, train=train)
  return (module.decode_goal(features, train=train),
          module.decode_traj(features, goal_map, train=train))


def unique_scenes(source: Sequence[dict[str, Any]]) -> tuple[list[Key], list[int]]:
  """Distinct scene keys of a split in record order, and one record index for each."""
  keys, first = [], []
  seen = set()
  for index in range(len(source)):
    key = record_key(source[index])
    if key not in seen:
      seen.add(key)
      keys.append(key)
      first.append(index)
  return keys, first


def _batches(items: list[Any], size: int) -> Iterable[list[Any]]:
  for start in range(0, len(items), size):
    yield items[start:start + size]


def build(data_dir: str, name: str, split: str, out_dir: str | pathlib.Path, *,
          trunk_variables: Any, scale: float | None = None, hflip: bool = True,
          rotate90: bool = False, batch_size: int = 8, dtype: Any = jnp.float32,
          show_progress: bool = True) -> pathlib.Path:
  """Computes and stores the trunk output of every scene variant of a split.

  Args:
    data_dir, name, split: the TFDS records (built with scenes).
    out_dir: cache folder to create (must not hold a cache yet).
    trunk_variables: ``{'params': GoalNet params['trunk']}``.
    scale: resize factor s (default: the one the records were built at).
    hflip, rotate90: the training augmentations to cover.
    batch_size: canvases per trunk call (the last call is padded: one compiled shape).
    dtype: trunk computation dtype.

  Returns:
    ``out_dir``.
  """
  out_dir = pathlib.Path(out_dir)
  if (out_dir / INDEX_FILE).exists():
    raise TrunkCacheError(f'{out_dir / INDEX_FILE}: a cache already exists')
  source, metadata = data_source.open_split(data_dir, name, split)
  if not metadata.get('with_scene', False):
    raise TrunkCacheError(f'{name!r} in {data_dir!r} was built without scenes: nothing to cache')
  scale = float(metadata['scale'] if scale is None else scale)
  image_size = tuple(int(v) for v in metadata['image_size'])
  canvas = geometry.padded_size(*image_size, scale)
  kinds = variants(hflip, rotate90, image_size, scale)
  keys, first = unique_scenes(source)
  if not keys:
    raise TrunkCacheError(f'split {split!r} of {name!r} is empty')
  shape = (canvas[0] // TRUNK_STRIDE, canvas[1] // TRUNK_STRIDE, TRUNK_CHANNELS)
  out_dir.mkdir(parents=True, exist_ok=True)
  features = np.lib.format.open_memmap(out_dir / FEATURES_FILE, mode='w+', dtype=CACHE_DTYPE,
                                       shape=(len(keys), len(kinds), *shape))
  run = jax.jit(lambda v, s: trunk_features(v, s, dtype=dtype))
  jobs = [(row, v) for row in range(len(keys)) for v in range(len(kinds))]
  for chunk in tqdm(list(_batches(jobs, batch_size)), desc=f'trunk cache {name}/{split}',
                    unit='batch', disable=not show_progress):
    canvases = [scene_canvas(source[first[row]], scale=scale, canvas=canvas, flip=kinds[v][0],
                             turns=kinds[v][1]) for row, v in chunk]
    canvases += [canvases[-1]] * (batch_size - len(canvases))
    out = np.asarray(run(trunk_variables, jnp.asarray(np.stack(canvases))))
    for (row, v), value in zip(chunk, out):
      features[row, v] = value
  features.flush()
  index = {'dataset': name, 'split': split, 'scale': scale, 'canvas': list(canvas),
           'variants': [[bool(f), int(t)] for f, t in kinds], 'shape': list(shape),
           'keys': [list(k) for k in keys]}
  (out_dir / INDEX_FILE).write_text(json.dumps(index))
  return out_dir


class TrunkCache:
  """A built cache, memory-mapped; ``lookup`` gathers the entries of a batch.

  Attributes:
    index: the parsed index.json.
    features: float16 memmap (num_keys, num_variants, H/32, W/32, 768).
  """

  def __init__(self, path: str | pathlib.Path):
    path = pathlib.Path(path)
    index_path = path / INDEX_FILE
    if not index_path.exists():
      raise TrunkCacheError(f'{index_path}: no such file (not a trunk cache)')
    try:
      self.index = json.loads(index_path.read_text())
    except json.JSONDecodeError as e:
      raise TrunkCacheError(f'{index_path}: not valid JSON ({e})') from None
    for field in ('keys', 'variants', 'shape', 'canvas', 'scale'):
      if field not in self.index:
        raise TrunkCacheError(f'{index_path}: missing field {field!r}')
    self.features = np.load(path / FEATURES_FILE, mmap_mode='r')
    expected = (len(self.index['keys']), len(self.index['variants']), *self.index['shape'])
    if self.features.shape != expected:
      raise TrunkCacheError(f'{path / FEATURES_FILE}: shape {self.features.shape}, index.json '
                            f'says {expected}')
    self._rows = {tuple(k): i for i, k in enumerate(self.index['keys'])}
    self._variants = {(bool(f), int(t)): i for i, (f, t) in enumerate(self.index['variants'])}

  def __len__(self) -> int:
    return len(self._rows)

  def lookup(self, keys: Sequence[Key], flips: Sequence[bool] | None = None,
             turns: Sequence[int] | None = None) -> np.ndarray:
    """``(B, H/32, W/32, 768)`` float16 entries of ``keys`` under the given augmentations."""
    flips = [False] * len(keys) if flips is None else flips
    turns = [0] * len(keys) if turns is None else turns
    rows, kinds = [], []
    for key, flip, turn in zip(keys, flips, turns):
      key = (str(key[0]), str(key[1]), int(key[2]))
      if key not in self._rows:
        raise TrunkCacheError(f'scene {key} is not in the cache')
      if (bool(flip), int(turn)) not in self._variants:
        raise TrunkCacheError(f'augmentation flip={bool(flip)} turns={int(turn)} is not in the '
                              f'cache (it has {self.index["variants"]})')
      rows.append(self._rows[key])
      kinds.append(self._variants[(bool(flip), int(turn))])
    return np.stack([self.features[r, v] for r, v in zip(rows, kinds)])


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog='python -m goalnet_jax.trunk_cache',
                                   description=__doc__.split('\n\n')[0])
  parser.add_argument('--data-dir', required=True, help='TFDS data_dir of the records')
  parser.add_argument('--name', required=True, help='dataset: jaad, pie or synthetic')
  parser.add_argument('--split', default='train')
  parser.add_argument('--trunk-weights', required=True,
                      help='converted checkpoint folder or ConvNeXt-T state dict')
  parser.add_argument('--out', required=True, help='cache folder to create')
  parser.add_argument('--scale', type=float, default=None)
  parser.add_argument('--no-hflip', action='store_true', help='do not cache flipped scenes')
  parser.add_argument('--rotate90', action='store_true', help='also cache the allowed turns')
  parser.add_argument('--batch-size', type=int, default=8)
  args = parser.parse_args(argv)
  xla_defaults.apply()  # the large-canvas library: the trunk runs at the records' scale
  from goalnet_jax import convert
  try:
    trunk = convert.load_trunk(args.trunk_weights)
    out = build(args.data_dir, args.name, args.split, args.out, trunk_variables={'params': trunk},
                scale=args.scale, hflip=not args.no_hflip, rotate90=args.rotate90,
                batch_size=args.batch_size)
  except (TrunkCacheError, convert.ConversionError, data_source.DatasetNotFoundError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  print(f'wrote {out}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
