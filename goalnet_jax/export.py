"""Exports a trained GoalNet or GoalNet-Det (with or without the scene module) as one file that
jax alone runs.

Command line::

  python -m goalnet_jax.export --checkpoint WORKDIR --output goalnet.jaxexport \\
      [--num-samples 20] [--no-ttst] [--ttst-threshold T] [--decode-chunk C] \\
      [--platforms cpu cuda tpu]

The whole jitted ``inference.predict_fn`` (distance maps, encoder, goal decoder, TTST or top-k
sampling, the K trajectory decodes, the bbox module; GoalNet-Det: its one U-Net pass and
soft-argmax, K = 1) is serialised with ``jax.export``, the
weights included as constants and the batch size symbolic, behind the signature
``(obs_boxes float32[N, 15, 4], seeds uint32[N]) -> {'boxes', 'centers', 'goals',
'probabilities'}`` (the K futures most probable first) for a
trajectory-only model and ``(obs_boxes float32[N, 15, 4], scenes uint8[N, H, W, 3], seeds
uint32[N])`` for one with the scene module (``model.scene`` 'features': the ConvNeXt-T trunk and
its head are exported too; or 'rgb'), the scenes being the RGB frames at the last observed step
on the model's padded (H, W) canvas, as ``predictor.scene_canvas`` makes them; each track's key
is ``sampling.seed_keys`` of its seed, as in ``predictor.Predictor(seeds=...)`` (GoalNet-Det
takes the seeds too, and draws nothing with them).
``goalnet_jax.exported.load`` reads the file (format in its docstring) without flax or the model
code; ``python -m goalnet_jax.predict --exported FILE`` uses it like a checkpoint.

``--platforms`` lowers for several backends at once (``cuda`` and ``tpu`` lower on a CPU-only
machine too); the default is the CPU only.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any, Sequence

import jax
import jax.numpy as jnp
from jax import export as jax_export

from goalnet_jax import exported, inference, onednn_conv, predict, predictor as predictors
from goalnet_jax import readouts, sampling

PLATFORMS = ('cpu', 'cuda', 'rocm', 'tpu')


class ExportError(Exception):
  """The checkpoint cannot be exported as asked; the message is one line."""


def export_predictor(checkpoint: str, *, num_samples: int | None = None, ttst: bool = True,
                     ttst_threshold: float | None = None, decode_chunk: int | None = None,
                     platforms: Sequence[str] = ('cpu',)) -> tuple[dict[str, Any], bytes]:
  """The metadata and serialised prediction function of a checkpoint.

  Args:
    checkpoint: a training workdir or checkpoint folder (``checkpoints.load_for_inference``).
    num_samples: K futures per track (None: the model kind's, 20 for GoalNet, 1 for
      GoalNet-Det; K = 1 of GoalNet: the deterministic future of the ``readouts.DEFAULT``
      readout, recorded in the metadata as ``readout``).
    ttst: goals by the test-time sampling trick (else top-k sampling without replacement).
    ttst_threshold: TTST's threshold (None: the checkpoint's dataset setting); recorded in the
      metadata as ``ttst_threshold``.
    decode_chunk: at most this many goals per trajectory-decoder call
      (``inference.decode_chunk_of``: gcd with K; None: all K at once).
    platforms: ``jax.export`` platforms to lower for.

  Returns:
    ``(metadata, serialized)`` for ``exported.write``.

  Raises:
    ExportError: bad settings. checkpoints.CheckpointError: no checkpoint.
  """
  if num_samples is not None and num_samples < 1:
    raise ExportError(f'--num-samples must be >= 1, got {num_samples}')
  predict.check_ttst_threshold(ttst_threshold, ExportError)
  predict.check_decode_chunk(decode_chunk, ExportError)
  unknown = sorted(set(platforms) - set(PLATFORMS))
  if unknown or not platforms:
    raise ExportError(f'--platforms: {unknown or "none"} not among {list(PLATFORMS)}')
  readout = readouts.DEFAULT
  try:
    predictor = predictors.Predictor(checkpoint, num_samples=num_samples, ttst=ttst,
                                     ttst_threshold=ttst_threshold, readout=readout)
  except inference.ModelKindError as e:
    raise ExportError(str(e)) from None
  num_samples = predictor.num_samples
  decode_chunk = inference.decode_chunk_of(inference.decoded_futures(num_samples, readout),
                                           decode_chunk)
  canvas = predictor.canvas()

  def predict_seeded(obs_boxes: jax.Array, scenes: jax.Array | None, seeds: jax.Array
                     ) -> dict[str, jax.Array]:
    # The weights become constants of the module; behind the barrier XLA compiles them as the
    # arguments they are under Predictor, not folded into the bbox module's matmuls, which
    # moved boxes by one float32 ulp (1.2e-4 px) from the checkpoint's.
    # The threshold too: a traced value under Predictor, it is one here as well.
    variables, bbox_variables, rel_threshold = jax.lax.optimization_barrier(
        (predictor.variables, predictor.bbox_variables, jnp.float32(predictor.rel_threshold)))
    return inference.predict_fn(predictor.model, variables, bbox_variables,
                                obs_boxes, scenes, sampling.seed_keys(seeds),
                                num_samples=num_samples, ttst=ttst,
                                rel_threshold=rel_threshold, scale=predictor.scale,
                                canvas=canvas, decode_chunk=decode_chunk, readout=readout,
                                temperature=predictor.temperature)

  batch, = jax_export.symbolic_shape('N')
  obs_boxes = jax.ShapeDtypeStruct((batch, exported.OBSERVED_STEPS, 4), jnp.float32)
  seeds = jax.ShapeDtypeStruct((batch,), jnp.uint32)
  if predictor.uses_scene:
    scenes = jax.ShapeDtypeStruct((batch, *canvas, 3), jnp.uint8)
    function, inputs = predict_seeded, (obs_boxes, scenes, seeds)
  else:
    function, inputs = (lambda boxes, keys: predict_seeded(boxes, None, keys)), (obs_boxes, seeds)
  with onednn_conv.route('xla'):  # a portable file: no custom calls of this machine's library
    lowered = jax_export.export(jax.jit(function), platforms=tuple(platforms))(*inputs)
  metadata = {'model': 'det' if predictor.is_det else 'goalnet',
              'num_samples': num_samples, 'ttst': ttst, 'readout': readout,
              'ttst_threshold': predictor.rel_threshold, 'scale': predictor.scale,
              'image_size': list(predictor.image_size), 'canvas': list(canvas),
              'bbox_module': predictor.bbox_variables is not None,
              'uses_scene': predictor.uses_scene,
              'platforms': list(lowered.platforms), 'dataset': str(predictor.config.data.name),
              'jax_version': jax.__version__}
  return metadata, bytes(lowered.serialize())


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--checkpoint', required=True, help='training workdir or checkpoint folder')
  parser.add_argument('--output', '--out', dest='output', required=True,
                      help='file to write (--out: the same)')
  parser.add_argument('--num-samples', type=int,
                      help=f'K futures per track (default {inference.DEFAULT_NUM_SAMPLES}; a '
                      'GoalNet-Det checkpoint predicts one future)')
  parser.add_argument('--no-ttst', action='store_true', help='sample goals without TTST')
  parser.add_argument('--ttst-threshold', type=float, help=predict.TTST_THRESHOLD_HELP)
  parser.add_argument('--decode-chunk', type=int, help=predict.DECODE_CHUNK_HELP)
  parser.add_argument('--platforms', nargs='+', default=['cpu'], metavar='PLATFORM',
                      help=f'jax.export platforms among {", ".join(PLATFORMS)} (default: cpu)')
  args = parser.parse_args(argv)
  from goalnet_jax import checkpoints
  try:
    metadata, serialized = export_predictor(
        args.checkpoint, num_samples=args.num_samples, ttst=not args.no_ttst,
        ttst_threshold=args.ttst_threshold, decode_chunk=args.decode_chunk,
        platforms=args.platforms)
  except (ExportError, checkpoints.CheckpointError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  size = exported.write(args.output, metadata, serialized)
  print(f'wrote {args.output} ({size / 2**20:.1f} MiB; K={metadata["num_samples"]}, '
        f'{"TTST" if metadata["ttst"] else "no TTST"}, inputs '
        f'{"obs_boxes, scenes, seeds" if metadata["uses_scene"] else "obs_boxes, seeds"}, '
        f'platforms {",".join(metadata["platforms"])})')
  return 0


if __name__ == '__main__':
  sys.exit(main())
