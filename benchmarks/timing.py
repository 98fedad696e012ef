"""Timing, cost and memory measurement of jitted functions, the same on CPU, GPU and TPU.

Every measurement compiles ahead of time (``jit(f).lower(...).compile()``) so that compile time
is reported apart from the steady state, then runs the compiled executable ``warmup`` times
untimed and ``iters`` times timed, each call ended by ``jax.block_until_ready``.
"""

from __future__ import annotations

import dataclasses
import math
import resource
import statistics
import sys
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp


@dataclasses.dataclass
class Measurement:
  """What one benchmarked executable cost.

  Attributes:
    compile_s: lowering + compilation, seconds.
    times_s: the timed calls, seconds each (wall clock).
    cpu_times_s: the process's CPU time (all threads) during each timed call: on a machine
      shared with other work it varies much less than the wall clock.
    flops: XLA's cost-analysis FLOPs of one call (multiply + add counted as 2).
    bytes_accessed: XLA's estimate of the bytes one call reads and writes.
    memory_bytes: XLA's buffer assignment peak of the executable: arguments + outputs +
      temporaries, minus outputs aliased to donated arguments.
    device_peak_bytes: the device allocator's peak so far (GPU/TPU), None where the platform
      does not report it (CPU).
    process_peak_rss_bytes: the process's peak resident memory so far (host; monotonic over the
      whole run).
    page_faults: the process's minor page faults during each timed call (host memory the
      kernel had to map, and zero, for it; ``goalnet_jax.host_memory``).
  """
  compile_s: float
  times_s: list[float]
  cpu_times_s: list[float]
  flops: float
  bytes_accessed: float
  memory_bytes: int
  device_peak_bytes: int | None
  process_peak_rss_bytes: int
  page_faults: list[int]

  @property
  def median_s(self) -> float:
    return statistics.median(self.times_s)

  @property
  def min_s(self) -> float:
    return min(self.times_s)

  def summary(self) -> dict[str, Any]:
    """JSON-ready fields (times in seconds, FLOP/s of the median call)."""
    return {
        'compile_s': self.compile_s,
        'median_s': self.median_s,
        'min_s': self.min_s,
        'times_s': self.times_s,
        'cpu_s': statistics.median(self.cpu_times_s),
        'gflops': self.flops / 1e9,
        'gflops_per_s': self.flops / self.median_s / 1e9,
        'bytes_accessed': self.bytes_accessed,
        'memory_bytes': self.memory_bytes,
        'device_peak_bytes': self.device_peak_bytes,
        'process_peak_rss_bytes': self.process_peak_rss_bytes,
        'page_faults': statistics.median(self.page_faults),
    }


def cost(compiled: Any) -> tuple[float, float]:
  """(flops, bytes accessed) of a compiled executable from XLA's cost analysis."""
  analysis = compiled.cost_analysis()
  if isinstance(analysis, (list, tuple)):  # older jax: one dict per partition
    analysis = analysis[0] if analysis else {}
  analysis = analysis or {}
  return float(analysis.get('flops', 0.0)), float(analysis.get('bytes accessed', 0.0))


# XLA's cost analysis reads the program after its HLO passes, which run at every backend
# optimisation level: a program compiled only for its cost skips LLVM's optimisations.
COST_ONLY_COMPILER_OPTIONS = {'xla_backend_optimization_level': 0,
                              'xla_llvm_disable_expensive_passes': True}


def cost_of(lowered: Any) -> tuple[float, float]:
  """``cost`` of a lowered program compiled for its cost only (never run)."""
  return cost(lowered.compile(COST_ONLY_COMPILER_OPTIONS))


def memory_bytes(compiled: Any) -> int:
  """Arguments + outputs + temporaries - aliased bytes of a compiled executable (0 if unknown)."""
  stats = compiled.memory_analysis()
  if stats is None:
    return 0
  return int(stats.argument_size_in_bytes + stats.output_size_in_bytes
             + stats.temp_size_in_bytes - stats.alias_size_in_bytes)


def device_peak_bytes() -> int | None:
  """Peak bytes in use on the default device, where the runtime tracks it."""
  stats = jax.devices()[0].memory_stats()
  if not stats:
    return None
  peak = stats.get('peak_bytes_in_use')
  return None if peak is None else int(peak)


def process_peak_rss_bytes() -> int:
  """Peak resident set size of this process (ru_maxrss is KiB on Linux, bytes on macOS)."""
  peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
  return int(peak if sys.platform == 'darwin' else peak * 1024)


def measure(fn: Callable[..., Any], args: tuple[Any, ...], *, iters: int, warmup: int = 1,
            carry: bool = False, jit_kwargs: dict[str, Any] | None = None) -> Measurement:
  """Compiles ``fn`` for ``args`` and times it.

  Args:
    fn: the function; jitted here unless it already is a ``jax.jit`` result.
    args: positional arguments.
    iters: timed calls.
    warmup: untimed calls after compiling (first-call allocation, caches).
    carry: ``fn`` returns ``(new_first_arg, aux)`` and donates its first argument (a train
      step): each call gets the previous call's first output.
    jit_kwargs: passed to ``jax.jit`` when ``fn`` is not jitted yet.

  Returns:
    The ``Measurement``.
  """
  jitted = fn if hasattr(fn, 'lower') else jax.jit(fn, **(jit_kwargs or {}))
  start = time.perf_counter()
  compiled = jitted.lower(*args).compile()
  compile_s = time.perf_counter() - start
  flops, accessed = cost(compiled)
  args = list(args)
  times, cpu_times, faults = [], [], []
  for i in range(warmup + iters):
    start, cpu_start, faults_start = time.perf_counter(), time.process_time(), minor_faults()
    out = compiled(*args)
    jax.block_until_ready(out)
    if i >= warmup:
      times.append(time.perf_counter() - start)
      cpu_times.append(time.process_time() - cpu_start)
      faults.append(minor_faults() - faults_start)
    if carry:
      args[0] = out[0]
  return Measurement(compile_s=compile_s, times_s=times, cpu_times_s=cpu_times, flops=flops,
                     bytes_accessed=accessed, memory_bytes=memory_bytes(compiled),
                     device_peak_bytes=device_peak_bytes(),
                     process_peak_rss_bytes=process_peak_rss_bytes(), page_faults=faults)


def minor_faults() -> int:
  """The process's minor page faults so far."""
  return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def matmul_peak(n: int = 2048, *, dtype: Any = jnp.float32, iters: int = 5) -> dict[str, Any]:
  """Achieved FLOP/s of an ``n x n`` matmul: the machine's practical dense peak.

  The best of ``iters`` calls: the peak is what the hardware can do, not a typical call.
  """
  a = jax.random.normal(jax.random.key(0), (n, n), dtype)
  b = jax.random.normal(jax.random.key(1), (n, n), dtype)
  result = measure(lambda x, y: x @ y, (a, b), iters=iters, warmup=1)
  flops = 2.0 * n ** 3
  return {'n': n, 'dtype': jnp.dtype(dtype).name, 'min_s': result.min_s,
          'gflops_per_s': flops / result.min_s / 1e9}


def finite_positive(value: Any) -> bool:
  return isinstance(value, (int, float)) and math.isfinite(value) and value > 0
