"""Side-by-side CPU speed of this implementation and the authors' PyTorch GoalNet, in one run.

``python -m benchmarks.vs_authors --authors-repo PATH --authors-python PY`` times, on the same
machine and in the same run:

* ``train``: one optimizer step of the trajectory module (encoder + goal decoder + trajectory
  decoder) on a batch: heatmap inputs built from the tracks, the goal decoder, the trajectory
  decoder teacher-forced with the ground-truth goal map (and its average-pooled copies), BCE-with-
  logits on the goal and trajectory maps x1000, backward, Adam. Ours is
  ``benchmarks.cases.train_case('trajectory', ...)`` (the real ``goalnet_jax.train`` step, 15
  observed maps in); theirs is the inner step of their ``model/train.py`` (``train_byscene``) on
  their ``GoalNetTorch`` built with the values of their ``config/jaad.yaml``: 15 observed
  distance maps cut from their template by their ``get_patch`` + 6 scene channels (a fixed
  random softmax over 6 channels standing in for their feature module's output, which is not
  part of the trajectory module; 1% more FLOPs in their first convolution).
* ``train`` with ``--module det``: one optimizer step of GoalNet-Det (SPEC §4b: the max-pool
  encoder and one decoder, one BCE term x1000). Ours is ``benchmarks.cases.train_case('det',
  ...)``; theirs is the inner step of their ``model_det/train.py`` ``train`` on their
  ``model_det`` ``GoalNetTorch``, built and fed as for the trajectory module. GoalNet-Det
  predicts one future per track, so it has no ``ttst`` case.
* ``ttst``: prediction of K=20 futures per track with the test-time sampling trick. Ours is
  ``benchmarks.cases.inference_case('trajectory', ..., ttst=True)`` (``goalnet_jax.predict``);
  theirs is the body of their ``model/test.py`` ``evaluate_byscene`` for one batch: encoder,
  goal decoder, sigmoid, their ``sampling`` of 10,000 pixels, their per-track ``kmeans`` (19
  clusters, tol 1e-3, at most 1000 iterations), their soft-argmax goal, then one trajectory-decoder
  pass per goal with the goal map cut by ``get_patch``. Both with random weights (std 0.02, zero
  biases, as both inits): both goal maps are nearly flat, so both k-means cluster nearly uniform
  samples with the same stopping rule (theirs reports how many iterations it ran; speed does
  not depend on the weights otherwise).

Variants of each side, each its own worker (``--ours``, ``--theirs``, ``--convs``; default all,
convolutions ``auto``):

* ours ``float32`` and ``bfloat16`` (``config.model.dtype``: bf16 convolutions with float32
  accumulation, float32 logits and loss), each once per ``--convs`` path (``$GOALNET_CONV``:
  ``auto``, oneDNN on a one-device CPU where it loads; ``xla``, the XLA-only baseline;
  ``onednn``), named ``ours``, ``ours_bf16``, ``ours_xla``, ``ours_bf16_xla``, ...;
* theirs ``float32`` (``theirs``) and ``autocast`` (``theirs_autocast``): their train step's
  forward pass and loss under ``torch.autocast('cpu', dtype=torch.bfloat16)``, the backward
  outside it as PyTorch recommends, and their TTST's network calls under it (their outputs cast
  back to float32 for the sampling, k-means and soft-argmax, as PyTorch advises for tensors that
  leave an autocast region).

Each variant runs in its own fresh subprocess (ours in this interpreter, which has JAX; theirs in
``--authors-python``, which has torch and needs nothing from this package), one subprocess per
variant per round, ours and theirs interleaved, the order reversed every other round so that all
see the same machine load on average. Machines shared with other work are noisy: the results to
read are the medians over rounds of per-round speed ratios (> 1: ours faster), never absolute
times across runs: our float32 over their float32, our bf16 over their autocast and over their
float32 (every such pair the run has).

The authors' code is imported from ``--authors-repo`` (a checkout of their repository), never
copied here, and never edited; what the harness does around it at run time:

* ``GoalNetTorch`` is built directly with ``feature_extract=False`` and no segmentation model
  (their ``GoalNet`` wrapper and ``feature_extract=True`` load ImageNet ConvNeXt weights; the
  trajectory module does not use them).
* ``torchvision.ops`` (imported by their ``utils/modules.py`` for ``DeformableConv2d`` only,
  which GoalNet does not use) and ``segmentation_models_pytorch`` (imported by their
  ``model/model.py`` for the ``GoalNet`` wrapper's image normalisation only) are replaced by
  stand-in modules when they cannot be imported; the JSON lists the ones that were.
* Their ``evaluate``/``train`` loops need DataLoaders over pickled JAAD frames and scene images;
  the harness calls their functions and modules in the order those loops do, on tensors.
* ``utils.kmeans.pairwise_distance`` is wrapped by a call counter (one call per k-means
  iteration) to report the iterations.
* Nothing in the paths timed here calls ``.cuda()``; everything runs on ``torch.device('cpu')``
  with ``torch.set_num_threads(--threads)`` (default: every core, as XLA:CPU uses).

Results go to ``--out`` (default ``benchmarks/results/vs_authors``) as ``results.json`` and
``results.md``: versions (jax, flax, torch, our oneDNN and torch's), the machine (CPU model and
which of amx_bf16, avx512_bf16, avx512f, avx2 it has, cores, load average), whether each of our
variants' convolutions went to oneDNN (``onednn_conv.active()``), per-round times of every
variant, and the median ratios.
One module per job: ``inputs`` (the constants both sides share, the canvases and the tracks
written for the torch side), ``ours`` and ``theirs`` (the two workers), ``machine`` (how busy
the cores are, the workers' environment), ``compare`` (the alternating rounds, the ratios and
the report) and ``cli`` (the command line).
"""
