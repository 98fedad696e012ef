"""Data parallelism over every device of every process (jax.sharding).

One 1-D mesh with axis ``'data'`` spans all devices; parameters and optimizer state are
replicated, batches are split along their leading axis. Each process feeds only its own shard
of the input (``input_pipeline.create_dataset(shard_index=jax.process_index(),
shard_count=jax.process_count())``) and ``global_batch`` assembles the global array.
"""

from __future__ import annotations

from typing import Any, Mapping

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = 'data'


def initialize_distributed(coordinator_address: str, num_processes: int, process_id: int,
                           ) -> None:
  """Joins a multi-process run; does nothing for a single process.

  Must run before any other JAX computation.
  """
  if num_processes <= 1:
    return
  if not coordinator_address:
    raise ValueError('--coordinator_address is required when --num_processes > 1')
  # Only affects the CPU backend (which has no cross-process collectives by default).
  jax.config.update('jax_cpu_collectives_implementation', 'gloo')
  jax.distributed.initialize(coordinator_address=coordinator_address,
                             num_processes=num_processes, process_id=process_id)


def make_mesh(devices: list[jax.Device] | None = None) -> Mesh:
  """A 1-D mesh over ``devices`` (default: all devices of all processes)."""
  return Mesh(np.asarray(jax.devices() if devices is None else devices), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, PartitionSpec())


def batch_sharded(mesh: Mesh) -> NamedSharding:
  """Leading axis split over ``'data'``, the rest whole."""
  return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def local_batch_size(global_batch_size: int) -> int:
  """Per-process batch size of a global size that splits evenly over the devices
  (``config_checks.check_devices``)."""
  return global_batch_size // jax.process_count()


def global_batch(local: Mapping[str, np.ndarray], mesh: Mesh,
                 keys: tuple[str, ...] | None = None) -> dict[str, jax.Array]:
  """Global arrays sharded along ``'data'`` from this process's part of the batch.

  Args:
    local: numpy arrays with leading axis local_batch_size.
    mesh: the data mesh.
    keys: which entries to transfer (default: all).

  Returns:
    Dict of jax.Arrays of leading size local_batch_size * process_count.
  """
  sharding = batch_sharded(mesh)
  keys = tuple(local) if keys is None else keys
  return {k: jax.make_array_from_process_local_data(sharding, np.asarray(local[k]))
          for k in keys}


def replicate(tree: Any, mesh: Mesh) -> Any:
  """Places a pytree (identical on every process) replicated on the mesh."""
  return jax.device_put(tree, replicated(mesh))
