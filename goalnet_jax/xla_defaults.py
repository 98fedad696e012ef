"""The XLA:CPU settings measured fastest for GoalNet, applied before JAX starts its backend.

XLA reads ``XLA_FLAGS`` once, when the first backend starts, so a flag set after that has no
effect. XLA:CPU runs convolutions through YNNPACK by default; Eigen's are faster for GoalNet
from the 1/16 canvas (96x128) up and YNNPACK's at 64x64 (measured side by side with
``python -m benchmarks.cpu_flags``, numbers in docs/performance.md):

============  ===============  =====================  ============================
canvas        scale            train step (Eigen)     TTST prediction (Eigen)
============  ===============  =====================  ============================
64x64         1/32             0.94x YNNPACK's speed  0.83x
96x128        1/16 (jaad_cpu)  1.64x                  1.36x
288x480       0.25 (paper)     1.31x                  1.42x
============  ===============  =====================  ============================

The demo's 32x64 (1/34) is smaller than 64x64.

A training process also turns off XLA's YNNPACK reduction fusions (on by default in jax 0.10):
they take LayerNorm's channel sums out of XLA's own loop fusions, and XLA then writes each of
their broadcast operands to memory first (``wrapped_broadcast`` passes over the 8x96x128x32
maps). Without them the train step ran 1.04-1.10x at 96x128, 1.05x for GoalNet-Det and
1.06-1.29x at 288x480; TTST prediction, whose k-means reduces over thousands of samples, ran
0.78x at 32x64 and 0.95x at 96x128 without them (1.07x at 288x480), so prediction keeps them
(docs/performance.md, "YNNPACK reductions").

Importing ``goalnet_jax`` changes no flag (nor
anything else in ``os.environ``); the entry points that know their canvas before their first
computation call ``apply(canvas)``: training (from its config), loading a model for inference
(``checkpoints.load_for_inference``, used by ``evaluate``, ``predict``, ``stream`` and
``visualize``), the exported predictor, ``benchmarks.run`` and ``goalnet_jax.trunk_cache``. A
convolution flag in the ``XLA_FLAGS`` the process started with is the user's choice and is never
changed. On GPU and TPU these flags do nothing.

``apply`` also makes glibc keep the memory that XLA:CPU frees for its next call
(``host_memory``), at the same moment: before the backend's threads allocate.

Once a backend has started, ``apply`` leaves the allocator alone, and ``XLA_FLAGS`` too: the
backend has read it, and a changed value would only change the key of JAX's persistent
compilation cache (so that the programs compiled before it are compiled again) and the flags
of the processes started later.

This module imports nothing that starts a backend.
"""

from __future__ import annotations

import os
import sys
from typing import Sequence

from goalnet_jax import host_memory

CONVOLUTION_FLAG = '--xla_cpu_experimental_ynn_fusion_type'
EIGEN_CONVOLUTIONS = f'{CONVOLUTION_FLAG}=-individual_convolution'
YNNPACK_CONVOLUTIONS = f'{CONVOLUTION_FLAG}=+individual_convolution'
# Appended to either for a training process: no YNNPACK reduction fusions.
TRAINING_FUSIONS = ',-reduce'
# Canvases of at least this many pixels use Eigen convolutions: between 64x64 (4,096;
# YNNPACK faster) and 1/16's 96x128 (12,288; Eigen faster).
EIGEN_MIN_PIXELS = 8192
# XLA_FLAGS as the process started (before this package changed it): the user's own flags.
USER_XLA_FLAGS = os.environ.get('XLA_FLAGS', '')


def flag_name(flag: str) -> str:
  """``--name`` of ``--name=value`` (or of a bare ``--name``)."""
  return flag.split('=', 1)[0]


def convolution_flag(canvas: Sequence[int] | None = None, training: bool = False) -> str:
  """The faster convolution library's flag for a ``(height, width)`` canvas (None: large),
  without YNNPACK's reduction fusions when ``training``."""
  if canvas is not None and canvas[0] * canvas[1] < EIGEN_MIN_PIXELS:
    return for_training(YNNPACK_CONVOLUTIONS, training)
  return for_training(EIGEN_CONVOLUTIONS, training)


def for_training(library_flag: str, training: bool) -> str:
  """``EIGEN_CONVOLUTIONS`` or ``YNNPACK_CONVOLUTIONS``, without YNNPACK's reduction fusions
  when ``training``."""
  return library_flag + TRAINING_FUSIONS if training else library_flag


def with_default(xla_flags: str, default: str, user_flags: str = '') -> str:
  """``xla_flags`` with ``default`` in place of any flag of its name, unless ``user_flags``
  (the user's own XLA_FLAGS) set that name: then ``xla_flags`` unchanged."""
  name = flag_name(default)
  if name in {flag_name(flag) for flag in user_flags.split()}:
    return xla_flags
  kept = [flag for flag in xla_flags.split() if flag_name(flag) != name]
  return ' '.join(kept + [default])


def backend_started() -> bool:
  """Whether JAX has started a backend in this process (found without importing JAX; False
  where this JAX lacks the private query, which keeps the flags settable as before)."""
  started = getattr(sys.modules.get('jax._src.xla_bridge'), 'backends_are_initialized', None)
  return started is not None and started()


def apply(canvas: Sequence[int] | None = None, training: bool = False) -> None:
  """Sets the convolution library for ``canvas`` (and, ``training``, no YNNPACK reductions) in
  ``os.environ['XLA_FLAGS']``, and ``host_memory.apply()``, if no backend has started yet (the
  user's own choice stands)."""
  if not backend_started():
    os.environ['XLA_FLAGS'] = with_default(os.environ.get('XLA_FLAGS', ''),
                                           convolution_flag(canvas, training), USER_XLA_FLAGS)
    host_memory.apply()
