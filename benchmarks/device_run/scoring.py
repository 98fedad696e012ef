"""The ``test`` section (best of 20 on seeded test windows, next to constant velocity) and the
``epoch`` section (hours per JAAD epoch at every measured rate, next to the authors')."""

from __future__ import annotations

import pathlib
import time
from typing import Any

from benchmarks.device_run.plan import (AUTHORS_EPOCH_HOURS, AUTHORS_EPOCH_SAMPLES,
                                        JAAD_TRAIN_WINDOWS, TEST_SEED, epoch_hours)

def score_test_split(section: dict[str, Any], workdir: pathlib.Path, data_dir: pathlib.Path,
                     out: pathlib.Path, windows: int, batch_size: int, decode_chunk: int) -> None:
  """Best of 20 with TTST (the best-by-validation weights) and constant velocity on the same
  seeded test windows, as ``python -m goalnet_jax.evaluate --subset`` scores them.

  ``decode_chunk`` goals per decoder call: the training segment's scoring program
  (``train.score_decode_chunk``), which this process compiled already.
  """
  from goalnet_jax import evaluate
  common = ['--data-dir', str(data_dir), '--split', 'test', '--subset', str(windows),
            '--subset-seed', str(TEST_SEED), '--batch-size', str(batch_size)]
  start = time.perf_counter()
  method, model, _ = evaluate.run(evaluate.parse_args(
      ['--checkpoint', str(workdir), '--nll-samples', '0', '--decode-chunk', str(decode_chunk),
       '--output', str(out / 'eval_test')] + common))
  model_s = time.perf_counter() - start
  _, baseline, _ = evaluate.run(evaluate.parse_args(
      ['--baseline', 'cv', '--dataset', 'jaad', '--output', str(out / 'eval_cv_test')]
      + common))
  section.update({'windows': windows, 'subset_seed': TEST_SEED, 'num_samples': 20,
                  'ttst': True, 'method': method, 'goalnet': model,
                  'constant_velocity': baseline, 'goalnet_wall_s': model_s,
                  'files': ['eval_test.json', 'eval_cv_test.json']})
  print(evaluate.markdown_table(method, model) + evaluate.format_row('Constant velocity',
                                                                     baseline), flush=True)


# ------------------------------------------------------------------------------------- epoch


def epoch_times(section: dict[str, Any], results: dict[str, Any]) -> None:
  """Hours per JAAD epoch implied by each measured training rate, next to the authors'."""
  sections = results['sections']
  rates = []
  training = sections.get('training', {})
  if training.get('windows_per_s'):
    rates.append((f"training segment (trajectory module, float32, batch "
                  f"{training['batch_size']}, input pipeline and checkpoints included)",
                  training['windows_per_s']))
  for entry in sections.get('speed', {}).get('cases', []):
    if entry['kind'] == 'train' and 'samples_per_s' in entry:
      rates.append((f"train step alone: {entry['module']}, {entry['dtype']}, batch "
                    f"{entry['batch']}", entry['samples_per_s']))
  authors_rate = AUTHORS_EPOCH_SAMPLES / (AUTHORS_EPOCH_HOURS * 3600)
  section.update({
      'jaad_train_windows': JAAD_TRAIN_WINDOWS, 'authors_epoch_hours': AUTHORS_EPOCH_HOURS,
      'authors_epoch_samples': AUTHORS_EPOCH_SAMPLES, 'authors_samples_per_s': authors_rate,
      'authors_setup': 'RTX 2080 Ti, full model with scene features recomputed per scene, '
                       'batch 1, heatmaps cut on the host (SPEC §5)',
      'rows': [{'what': what, 'windows_per_s': rate, 'epoch_hours': epoch_hours(rate),
                'authors_epoch_hours_here': AUTHORS_EPOCH_SAMPLES / rate / 3600,
                'speedup_over_authors': rate / authors_rate} for what, rate in rates]})
