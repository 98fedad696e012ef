"""Our side, in a fresh process of this interpreter: the cases of ``spec['module']`` through
``benchmarks.cases``, in the model dtype ``spec['dtype']`` (float32 or bfloat16), the
convolutions on the path ``$GOALNET_CONV`` that the parent set for this variant."""

from __future__ import annotations

import os
import platform
from typing import Any

def ours_worker(spec: dict[str, Any]) -> dict[str, Any]:
  """``spec['cases']`` through the existing benchmark cases, in this (fresh) process."""
  from benchmarks import run
  # Before JAX starts its backend; a worker that trains runs with the training fusions, so
  # the parent runs each case in a worker of its own.
  run.select_cpu_convs(None, (spec['scale_name'],), training='train' in spec['cases'])
  import flax
  import jax
  from benchmarks import cases
  from goalnet_jax import host_memory, onednn_conv
  dtype = spec.get('dtype', 'float32')
  # Where the model's convolutions go (before per-shape checks): bf16 ones stay on XLA where
  # oneDNN has no bf16 kernels on this CPU.
  onednn = onednn_conv.active() and onednn_conv.dtype_supported(dtype == 'bfloat16')
  out: dict[str, Any] = {
      'jax': jax.__version__, 'flax': flax.__version__, 'python': platform.python_version(),
      'device_kind': jax.devices()[0].device_kind, 'xla_flags': os.environ.get('XLA_FLAGS', ''),
      'host_memory': host_memory.state(), 'dtype': dtype,
      'convs': onednn_conv.requested_route(), 'onednn': onednn,
      'onednn_version': onednn_conv.version() if onednn_conv.active() else None}
  if 'train' in spec['cases']:
    entry = cases.train_case(spec.get('module', 'trajectory'), spec['scale_name'],
                             spec['batch'], dtype=dtype, iters=spec['steps'])
    out['train'] = {key: entry[key] for key in ('times_s', 'median_s', 'cpu_s', 'compile_s',
                                                'samples_per_s', 'gflops', 'page_faults')}
    out['train']['xla_flags'] = out['xla_flags']
  if 'ttst' in spec['cases']:
    entry = cases.inference_case('trajectory', spec['scale_name'], spec['infer_batch'],
                                 dtype=dtype, iters=spec['infer_iters'], ttst=True,
                                 num_samples=spec['num_samples'])
    out['ttst'] = {key: entry[key] for key in ('times_s', 'median_s', 'cpu_s', 'compile_s',
                                               's_per_trajectory', 'page_faults')}
    out['ttst']['cpu_s_per_trajectory'] = entry['cpu_s'] / spec['infer_batch']
    out['ttst']['rel_threshold'] = entry['rel_threshold']
    out['ttst']['xla_flags'] = out['xla_flags']
  return out
