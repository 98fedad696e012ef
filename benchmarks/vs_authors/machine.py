"""The machine the rounds run on: its CPU, how many cores other work keeps busy, the workers'
environment and the authors' commit."""

from __future__ import annotations

import os
import pathlib
import subprocess
import time

from benchmarks.vs_authors.inputs import BUSY_LOAD_FRACTION

# The CPU flags that decide which kernels oneDNN (ours and torch's) picks for float32 and bf16.
CPU_FLAGS = ('amx_bf16', 'avx512_bf16', 'avx512f', 'avx2')


def cpu(cpuinfo_path: str = '/proc/cpuinfo') -> dict[str, object]:
  """The CPU's model name, family and model numbers (a virtual machine often names only the
  vendor, "AMD EPYC", and the numbers tell its generation), which of ``CPU_FLAGS`` it has and
  its core count (from /proc/cpuinfo; name 'unknown', no numbers and no flags where it cannot
  be read)."""
  name, flags, numbers = 'unknown', set(), {}
  try:
    with open(cpuinfo_path) as f:
      for line in f:
        key, _, value = line.partition(':')
        key = key.strip()
        if key == 'model name' and name == 'unknown':
          name = value.strip()
        elif key in ('cpu family', 'model') and key not in numbers and value.strip().isdigit():
          numbers[key] = int(value)
        elif key == 'flags' and not flags:
          flags = set(value.split())
  except OSError:
    pass
  return {'name': name, 'family': numbers.get('cpu family'), 'model': numbers.get('model'),
          'flags': [f for f in CPU_FLAGS if f in flags],
          'missing_flags': [f for f in CPU_FLAGS if f not in flags], 'cores': os.cpu_count()}

def busy_cores(interval_s: float = 1.0, stat_path: str = '/proc/stat') -> float:
  """How many cores other work kept busy over the last ``interval_s`` (from /proc/stat).

  Not the load average: its 1-minute figure lags, so a job stopped seconds before the run
  still reads as load. Where /proc/stat is missing (not Linux), the load average it is.
  """
  def totals() -> tuple[int, int]:
    with open(stat_path) as f:
      fields = [int(x) for x in f.readline().split()[1:]]
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return sum(fields[:8]), idle  # guest time (fields 9-10) is already counted in user/nice
  try:
    total0, idle0 = totals()
    time.sleep(interval_s)
    total1, idle1 = totals()
  except (OSError, ValueError, IndexError):
    return os.getloadavg()[0]
  elapsed = max(total1 - total0, 1)
  return (1 - (idle1 - idle0) / elapsed) * (os.cpu_count() or 1)


def busy_machine(cores_busy: float, nproc: int) -> str | None:
  """A warning when other work keeps at least half the cores busy, else None."""
  if cores_busy < BUSY_LOAD_FRACTION * nproc:
    return None
  return (f'{cores_busy:.2f} of {nproc} cores busy just before the run: with every core busy, '
          "torch's OpenMP threads wait for descheduled threads at each parallel region (their "
          'training step at 96x64 measured tens of times slower with 2 threads than with 1 under '
          'such load), so the ratios say more about the load than the code; run it idle')


def git_head(repo: pathlib.Path) -> str | None:
  try:
    done = subprocess.run(['git', '-C', str(repo), 'rev-parse', 'HEAD'], capture_output=True,
                          text=True, check=True)
  except (OSError, subprocess.CalledProcessError):
    return None
  return done.stdout.strip() or None


def worker_env() -> dict[str, str]:
  """This process's environment with XLA_FLAGS as the user gave it: importing goalnet_jax sets
  a convolution flag here, which our worker must not inherit as if the user had chosen it (it
  picks the library for its own canvas)."""
  from goalnet_jax import xla_defaults
  env = dict(os.environ)
  env.pop('XLA_FLAGS', None)
  if xla_defaults.USER_XLA_FLAGS:
    env['XLA_FLAGS'] = xla_defaults.USER_XLA_FLAGS
  return env
