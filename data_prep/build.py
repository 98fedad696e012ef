"""Builds the ``jaad``, ``pie`` or ``synthetic`` TFDS records.

  python -m data_prep.build jaad --root JAAD --clips JAAD/JAAD_clips --scale 0.25 --data-dir DIR
  python -m data_prep.build pie --root PIE --clips PIE/PIE_clips --data-dir DIR
  python -m data_prep.build synthetic --data-dir DIR [--size 48] [--seed 0]

Without ``--clips`` the records hold trajectories only (``scene_jpeg == b''``). Problems with
the input (missing folder or split file, malformed XML, a bad box, an empty split) end with a
one-line message and exit code 2.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import tensorflow_datasets as tfds
import tqdm

from data_prep import builders, common, synthetic


def dataset_exists(data_dir: str | pathlib.Path, name: str) -> bool:
  """Whether complete records of ``name`` (this builder version) are under ``data_dir``."""
  if name not in builders.BUILDERS:
    raise common.DatasetError(f'unknown dataset {name!r} (expected one of '
                              f'{sorted(builders.BUILDERS)})')
  return builders.is_built(data_dir, name)


def build(name: str, *, data_dir: str | pathlib.Path, root: str | pathlib.Path | None = None,
          clips: str | pathlib.Path | None = None, scale: float = builders.DEFAULT_SCALE,
          size: int = synthetic.DEFAULT_SIZE, seed: int = 0, overwrite: bool = False,
          show_progress: bool = True) -> tfds.core.DatasetBuilder:
  """Writes the records of every split of ``name`` under ``data_dir`` and returns the builder.

  Raises:
    DatasetError: bad input, or records already present without ``overwrite``.
  """
  if name not in builders.BUILDERS:
    raise common.DatasetError(f'unknown dataset {name!r} (expected one of '
                              f'{sorted(builders.BUILDERS)})')
  kwargs = dict(data_dir=str(data_dir), file_format='array_record', scale=scale)
  if name == 'synthetic':
    kwargs.update(size=size, seed=seed)
  else:
    if root is None:
      raise common.DatasetError(f'{name} needs --root (the annotations folder)')
    common.require_dir(pathlib.Path(root), f'{name} root')
    if clips is not None:
      common.require_dir(pathlib.Path(clips), 'clips folder')
    kwargs.update(root=str(root), clips=None if clips is None else str(clips))
  if builders.is_built(data_dir, name) and not overwrite:
    raise common.DatasetError(f'{builders.version_dir(data_dir, name)}: records already exist '
                              '(pass --overwrite to rebuild)')
  builder = builders.BUILDERS[name](**kwargs)
  tfds.disable_progress_bar()  # ours counts windows across splits
  # Parse every split first: annotation errors surface before anything is written.
  total = sum(len(w) for w in builder.split_windows().values())
  with tqdm.tqdm(total=total, unit=' windows', desc=f'building {name}',
                 disable=not show_progress) as bar:
    builder.progress = bar.update
    # A version folder without dataset_info.json is debris, not records: replace it too.
    replace = overwrite or builder.data_path.exists()
    mode = (tfds.download.GenerateMode.FORCE_REDOWNLOAD if replace
            else tfds.download.GenerateMode.REUSE_DATASET_IF_EXISTS)
    builder.download_and_prepare(
        download_config=tfds.download.DownloadConfig(download_mode=mode))
  return builder


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog='python -m data_prep.build',
                                   description=__doc__.split('\n')[0])
  parser.add_argument('name', choices=sorted(builders.BUILDERS))
  parser.add_argument('--root', help='annotations root (jaad, pie)')
  parser.add_argument('--clips', help='clips or extracted-frame folders (see data_prep.frames)')
  parser.add_argument('--scale', type=float, default=builders.DEFAULT_SCALE,
                      help='resize factor of the stored scene frames')
  parser.add_argument('--data-dir', required=True, help='TFDS data dir to write into')
  parser.add_argument('--size', type=int, default=synthetic.DEFAULT_SIZE,
                      help='synthetic: number of training videos (val/test get a fifth)')
  parser.add_argument('--seed', type=int, default=0, help='synthetic: random seed')
  parser.add_argument('--overwrite', action='store_true', help='replace existing records')
  args = parser.parse_args(argv)
  try:
    builder = build(args.name, data_dir=args.data_dir, root=args.root, clips=args.clips,
                    scale=args.scale, size=args.size, seed=args.seed, overwrite=args.overwrite)
  except common.DatasetError as err:
    print(f'error: {err}', file=sys.stderr)
    return 2
  print(f'records: {builder.data_path}')
  for split, info in builder.info.splits.items():
    print(f'  {split}: {info.num_examples} windows')
  return 0


if __name__ == '__main__':
  sys.exit(main())
