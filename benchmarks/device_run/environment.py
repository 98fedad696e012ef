"""The ``environment`` section: the device, its runtime, the versions and flags."""

from __future__ import annotations

import os
import platform
from typing import Any

import jax

def environment(section: dict[str, Any]) -> None:
  """The device, its runtime and the software versions and flags that shape the numbers."""
  import flax
  import jaxlib
  import numpy as np
  import optax
  from importlib import metadata
  device = jax.devices()[0]
  stats = device.memory_stats() or {}
  section.update({
      'platform': device.platform, 'device_kind': device.device_kind,
      'device_count': jax.device_count(), 'process_count': jax.process_count(),
      'platform_version': device.client.platform_version,
      'compute_capability': getattr(device, 'compute_capability', None),
      'device_memory_bytes': stats.get('bytes_limit'),
      'jax': jax.__version__, 'jaxlib': jaxlib.__version__, 'flax': flax.__version__,
      'optax': optax.__version__, 'orbax_checkpoint': metadata.version('orbax-checkpoint'),
      'numpy': np.__version__, 'python': platform.python_version(),
      'os': platform.platform(), 'cpu_count': os.cpu_count(),
      'xla_flags': os.environ.get('XLA_FLAGS', ''),
      'jax_platforms': os.environ.get('JAX_PLATFORMS', ''),
      'default_matmul_precision': jax.config.jax_default_matmul_precision,
  })
