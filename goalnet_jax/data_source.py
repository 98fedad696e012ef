"""The TFDS records of a split, opened for random access.

Below both readers of the records: ``input_pipeline`` batches them for training and validation,
``windows`` reads a split's windows and ids from them (``evaluate``, ``predict --split``).
"""

from __future__ import annotations


class DatasetNotFoundError(FileNotFoundError):
  """The requested records are not under ``data_dir``."""


class DamagedRecordsError(DatasetNotFoundError):
  """A shard file of the records is missing, truncated or not an array_record file."""


def open_split(data_dir: str, name: str, split: str):
  """The TFDS random-access source of a split and its builder's metadata dict.

  Raises:
    DatasetNotFoundError: when ``name`` has not been built under ``data_dir``.
    DamagedRecordsError: a shard file of the split is missing or damaged (``check_shards``).
  """
  # Imported here: tensorflow_datasets and the builders take about a second to import, and
  # most commands that import this module (through windows) never open the records.
  import tensorflow_datasets as tfds
  from data_prep import builders  # registers jaad, pie, synthetic
  if name not in builders.BUILDERS:
    raise DatasetNotFoundError(f'unknown dataset {name!r} (expected one of '
                               f'{sorted(builders.BUILDERS)})')
  if not builders.is_built(data_dir, name):
    raise DatasetNotFoundError(f'dataset {name!r} not found in {data_dir!r}: build it with '
                               f'python -m data_prep.build {name} --data-dir {data_dir}')
  builder = tfds.builder(name, data_dir=data_dir)
  if split not in builder.info.splits:
    raise DatasetNotFoundError(f'dataset {name!r} in {data_dir!r} has no split {split!r} '
                               f'(it has {sorted(builder.info.splits)})')
  source = builder.as_data_source(split)
  check_shards(source, builder.info.splits[split], f'python -m data_prep.build {name} '
               f'--data-dir {data_dir} --overwrite')
  return source, dict(builder.info.metadata)


def check_shards(source, split_info, rebuild: str) -> None:
  """Reads the first and the last record of every shard of a split: a shard file that is
  missing, truncated or foreign fails here, in one line naming it and the ``rebuild`` command,
  instead of in a reader thread of the pipeline, mid-epoch."""
  start = 0
  for path, length in zip(split_info.filepaths, split_info.shard_lengths):
    try:
      for index in {start, start + length - 1} if length else ():
        source[index]
    except (RuntimeError, OSError, ValueError) as e:
      reason = ' '.join(str(e).split())
      raise DamagedRecordsError(f'{path}: a missing or damaged shard of the records '
                                f'({reason}); rebuild them: {rebuild}') from None
    start += length
