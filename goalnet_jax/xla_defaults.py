"""The XLA:CPU settings measured fastest for GoalNet, applied before JAX starts its backend.

XLA reads ``XLA_FLAGS`` once, when the first backend starts, so a flag exported after that has
no effect. Importing ``goalnet_jax`` (which every entry point does before its first JAX
computation) adds ``DEFAULT_FLAGS`` to ``XLA_FLAGS``, except a flag the user's ``XLA_FLAGS``
already sets in any way: the user's value always wins. On GPU and TPU the flags do nothing.

Why these flags (measured side by side with ``python -m benchmarks.cpu_flags``, numbers in
docs/performance.md): XLA:CPU sends convolutions to YNNPACK by default, whose weight-gradient
convolution (a window as large as the feature map) is slow; Eigen's is faster for GoalNet's
training step and TTST prediction at every canvas this project uses (demo 1/32, 1/16, 1/4).
Set ``XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=+individual_convolution`` to keep
YNNPACK's convolutions.

This module imports nothing but ``os``: it must not start a backend.
"""

from __future__ import annotations

import os

EIGEN_CONVOLUTIONS = '--xla_cpu_experimental_ynn_fusion_type=-individual_convolution'
DEFAULT_FLAGS = (EIGEN_CONVOLUTIONS,)


def flag_name(flag: str) -> str:
  """``--name`` of ``--name=value`` (or of a bare ``--name``)."""
  return flag.split('=', 1)[0]


def with_defaults(xla_flags: str, defaults: tuple[str, ...] = DEFAULT_FLAGS) -> str:
  """``xla_flags`` followed by each default flag whose name it does not set."""
  given = xla_flags.split()
  names = {flag_name(flag) for flag in given}
  return ' '.join(given + [flag for flag in defaults if flag_name(flag) not in names])


def apply() -> None:
  """Adds the defaults to ``os.environ['XLA_FLAGS']`` (effective if no backend started yet)."""
  os.environ['XLA_FLAGS'] = with_defaults(os.environ.get('XLA_FLAGS', ''))
