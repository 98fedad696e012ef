"""``model.dtype = 'auto'``: bfloat16 where it trains as well as float32 and faster, else float32.

bf16 here means bf16 operands into the convolutions, with float32 results and float32 everywhere
else (``layers.Conv``). Measured on ``configs/jaad_cpu.py`` (docs/performance.md, "bf16 parity"):
two seeds of each dtype for 3,000 updates, both bf16 runs inside or below the float32 seeds'
range in best of 20 and below both in validation loss; the step 1.28-1.39x our float32's on an
AVX512-BF16 EPYC (Zen 5). So ``auto`` is bf16 exactly where oneDNN runs the convolutions on the
CPU's own bf16 instructions; anywhere else (XLA's convolutions, several devices, an
accelerator, a CPU without bf16 units, where oneDNN would emulate them) it is float32, the
dtype whose speed there is measured.

A training run resolves ``auto`` once, before it writes ``config.json``, so the workdir records
the dtype it ran in and a resumed run keeps it (``for_run``, applied by
``training_common.resolve_dtype``).
"""

from __future__ import annotations

import ml_collections

from goalnet_jax import models, onednn_conv

AUTO = 'auto'
CHOICES = (*models.DTYPES, AUTO)


def resolve(name: str) -> str:
  """The dtype ``name`` stands for in this process: itself, or for ``'auto'`` ``'bfloat16'``
  where oneDNN runs bf16 convolutions on this CPU's bf16 units and ``'float32'`` elsewhere.
  Starts JAX's backend when ``name`` is ``'auto'``."""
  if name != AUTO:
    return name
  bf16 = (onednn_conv.active() and onednn_conv.native_bf16()
          and onednn_conv.dtype_supported(bf16=True))
  return 'bfloat16' if bf16 else 'float32'


def for_run(config: ml_collections.ConfigDict,
            recorded: ml_collections.ConfigDict | None) -> str:
  """The dtype a training run of ``config`` computes in: ``recorded`` (the workdir's config, if
  it has one) for ``'auto'``, so that resuming on another CPU never changes it mid-run; else
  ``resolve``'s."""
  name = config.model.dtype
  if name == AUTO and recorded is not None and recorded.model.dtype != AUTO:
    return recorded.model.dtype
  return resolve(name)

