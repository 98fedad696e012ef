"""Keep the host memory that XLA:CPU frees, so that its next call reuses it.

Each call of a compiled XLA:CPU program allocates its temporary buffer with ``malloc`` and
frees it when the call ends. The buffer of the 1/16 train step at batch 8 is 537 MiB (480x288
TTST: 330 MiB). glibc serves a block that large with ``mmap`` and returns it with ``munmap``.
So every call takes its pages from the kernel again: 137,000 page faults per train step, each
a trip into the kernel and a page it zeroes. Three ``mallopt`` settings make glibc keep the
memory for the next call, and the faults go to none (docs/performance.md, "Host memory"):

* ``M_ARENA_MAX`` = 1: every thread allocates from the main heap. A thread's own arena cannot
  hold a block over 64 MiB, so it would fall back to ``mmap``.
* ``M_MMAP_MAX`` = 0: glibc serves no block with ``mmap``.
* ``M_TRIM_THRESHOLD`` = 2 GiB - 1: the free top of the heap goes back to the kernel only once
  it is larger than that.

The cost is that a process holds its peak heap until it exits (up to 2 GiB of it unused).

``xla_defaults.apply`` calls ``apply`` before JAX starts its backend, because a thread takes
its arena at its first allocation. Every entry point that runs a model calls
``xla_defaults.apply``. ``GOALNET_HOST_MEMORY=system`` keeps glibc's defaults. On a C library
other than glibc (macOS, musl), ``apply`` does nothing.

This module imports nothing that starts a backend.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

ENV = 'GOALNET_HOST_MEMORY'
CHOICES = ('keep', 'system')
# glibc's mallopt parameters (malloc.h).
M_TRIM_THRESHOLD, M_MMAP_MAX, M_ARENA_MAX = -1, -4, -8
SETTINGS = ((M_ARENA_MAX, 1), (M_MMAP_MAX, 0), (M_TRIM_THRESHOLD, 2**31 - 1))

_state = 'system'


def requested() -> str:
  """``$GOALNET_HOST_MEMORY`` (default ``keep``); a ValueError names the choices otherwise."""
  value = os.environ.get(ENV, 'keep')
  if value not in CHOICES:
    raise ValueError(f'{ENV}={value!r}: expected one of {", ".join(CHOICES)}')
  return value


def apply() -> str:
  """Sets ``SETTINGS`` with glibc's ``mallopt``, once per process, unless ``$GOALNET_HOST_MEMORY``
  is ``system`` or the C library is not glibc. Returns ``state()``."""
  global _state
  if _state == 'system' and requested() == 'keep' and platform.libc_ver()[0] == 'glibc':
    libc = ctypes.CDLL(ctypes.util.find_library('c'))
    if all(libc.mallopt(param, value) == 1 for param, value in SETTINGS):
      _state = 'keep'
  return _state


def state() -> str:
  """``keep`` once ``apply`` set the settings in this process, else ``system``."""
  return _state
