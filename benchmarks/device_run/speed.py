"""The ``speed`` section: the plan's train-step and TTST cases while the speed budget lasts."""

from __future__ import annotations

import time
import traceback
from typing import Any

import jax.numpy as jnp

from benchmarks import cases, report, timing
from benchmarks.device_run.plan import Plan, SpeedCase, epoch_hours
from benchmarks.device_run.results import Run, error_text

def stream(section: dict[str, Any], plan: Plan) -> None:
  """Per-frame latency of the streaming predictor with the shipped JAAD model
  (``benchmarks.stream_latency``) for the plan's track counts and modes."""
  from benchmarks import stream_latency
  section.update(stream_latency.run(track_counts=plan.stream_tracks, modes=plan.stream_modes,
                                    frames=plan.stream_frames))


def speed(section: dict[str, Any], plan: Plan, budget_s: float, run: Run) -> None:
  """The speed cases of ``plan`` started while ``budget_s`` lasts (the last one may overrun)."""
  start = time.perf_counter()
  dtypes = sorted({case.dtype for case in plan.speed_cases})
  section.update({'scale': plan.speed_scale, 'budget_s': budget_s, 'matmul_peak': {
      dtype: timing.matmul_peak(plan.matmul_n, dtype=jnp.dtype(dtype)) for dtype in dtypes},
                  'cases': []})
  for case in plan.speed_cases:
    entry: dict[str, Any] = case._asdict()
    name = f'{case.kind} {case.module} b{case.batch} {case.dtype}'
    if time.perf_counter() - start > budget_s:
      entry['skipped'] = f'the speed budget of {budget_s:.0f} s was spent'
    else:
      try:
        entry.update(speed_case(case, plan))
      except Exception as e:  # out of memory, say: the next cases still run
        traceback.print_exc()
        entry['error'] = error_text(e)
    if 'gflops_per_s' in entry:
      entry['peak_fraction'] = (entry['gflops_per_s']
                                / section['matmul_peak'][case.dtype]['gflops_per_s'])
    section['cases'].append(entry)
    run.save()
    run.log(f'speed: {name}: {speed_summary(entry)}')
  section['cache'] = [row | {'dtype': dtype} for dtype in dtypes for row in report.cache_summary(
      {'train': [e for e in section['cases'] if e['kind'] == 'train' and e['dtype'] == dtype
                 and 'median_s' in e]})]


def speed_case(case: SpeedCase, plan: Plan) -> dict[str, Any]:
  """The fields of ``cases.train_case`` or ``cases.inference_case`` for ``case``."""
  if case.kind == 'train':
    fields = cases.train_case(case.module, plan.speed_scale, case.batch, dtype=case.dtype,
                              iters=plan.train_iters, model_overrides=plan.model_overrides)
    fields['epoch_hours'] = epoch_hours(fields['samples_per_s'])
    return fields
  return cases.inference_case(case.module, plan.speed_scale, case.batch, dtype=case.dtype,
                              iters=plan.predict_iters, model_overrides=plan.model_overrides)


def speed_summary(entry: dict[str, Any]) -> str:
  """One line of progress for a speed case."""
  if 'skipped' in entry or 'error' in entry:
    return entry.get('skipped') or entry['error']
  if entry['kind'] == 'train':
    rate = f"{entry['samples_per_s']:.2f} samples/s (step {1e3 * entry['median_s']:.1f} ms)"
  else:
    rate = (f"{1e3 * entry['s_per_trajectory']:.2f} ms/trajectory "
            f"({entry['trajectories_per_s']:.2f} trajectories/s)")
  return (f"{rate}, compile {entry['compile_s']:.1f} s, XLA memory "
          f"{report.mib(entry['memory_bytes'])} MiB")
