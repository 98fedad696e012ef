"""Everything one short accelerator window can tell: speed, a JAAD training segment at the paper's
scale and its test score, in one command.

  python -m benchmarks.device_run --out DIR [--minutes 3] [--resume WORKDIR] [--quick]

Sections, in this order, each guarded (one that fails is recorded with its error and the next
runs); ``DIR/device_run.json`` and ``DIR/device_run.md`` are rewritten after every section,
every speed case and every training chunk, so a run stopped by a time limit keeps what it had:

* ``environment``: device kind and count, platform and runtime version, jax / jaxlib / flax /
  optax / orbax versions, XLA_FLAGS, the default matmul precision.
* ``speed`` (cases started while ``--speed-minutes`` last, most wanted first, see
  ``SPEED_CASES``): the dense matmul peak; train-step samples/s at 480x288 of the trajectory
  module, the full model (frozen trunk) and the cached-trunk path, batches 8 and 32, float32 and
  bfloat16 (``benchmarks.cases.train_case``); TTST latency (batch 1) and throughput (batch 64)
  per trajectory (``cases.inference_case``). A case that fails (out of memory) keeps its error.
* ``stream``: per-frame latency of ``goalnet_jax.stream.StreamingPredictor`` with the shipped
  JAAD model, 1, 8 and 32 active tracks, one deterministic future and K = 20 with TTST
  (``benchmarks.stream_latency``).
* ``data``: the JAAD annotations (``--jaad-root``: the .tar.xz or an unpacked folder; default
  ``data/jaad_annotations.tar.xz`` of ``../shared`` or ``$GOALNET_SHARED``) unpacked to DIR/jaad
  and built into trajectory records in DIR/tfds.
* ``training``: the best recipe (``configs/jaad_cpu.py``) at the paper's scale 0.25, trajectory
  only, in DIR/train or the workdir given with ``--resume``, for ``--minutes`` of wall time. It
  trains in chunks of whole validation periods (``--eval-every`` steps, each ending with
  validation on a fixed subset, the benchmark's best-of-20 TTST score on seeded validation
  windows and a checkpoint); every chunk resumes the workdir (resuming is exact) and is sized
  from the step rate and validation cost measured in the chunks before it.
* ``test``: best of 20 with TTST on ``--test-windows`` seeded test windows (``evaluate
  --subset``) with the best-by-validation weights, next to constant velocity on the same windows.
* ``epoch``: the time of a JAAD epoch (16,991 windows) implied by the training segment's rate
  and by each train-step case, next to the authors' 5.8 h on an RTX 2080 Ti (SPEC §5).

Every section records the device allocator's peak memory so far (where the runtime reports it)
and the process's peak RSS. Compiled programs are cached in DIR/jax_cache, so a second run into
the same DIR (``--resume DIR/train``) compiles little.

``--quick`` runs the same code at tiny sizes (the demo's 32x64 canvas, two videos per split,
one speed case and two training steps of the smallest GoalNet (no ASPP, attention gates or
norms), a handful of validation and test windows), compiled without XLA's backend
optimisations, in 1-2 minutes on 2 CPU cores: the CI smoke test.

One module per job: ``plan`` (what a run measures and at which sizes), ``results`` (the
sections' record, its JSON and Markdown files), ``environment``, ``speed``, ``data``,
``training``, ``scoring`` (the test split and the epoch times) and ``cli`` (the command line,
which runs the sections in order).
"""
