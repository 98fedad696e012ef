"""What compiling the model's initialisation unoptimised saves, and what it changes.

``python -m benchmarks.init_compile [--config jaad_cpu]`` compiles ``train_state.init_fn`` of
the config's model and canvas twice in this process, the way ``train_state.create_train_state``
does (``train_state.INIT_COMPILER_OPTIONS``) and with XLA's default optimisation, runs both on
the seed's key and prints the compile and run times of each and how far apart their parameters
are (leaves that differ, largest difference in units in the last place). Each build is lowered anew, so
neither reuses the other's work; the persistent compilation cache is not used.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax
import numpy as np

from goalnet_jax import checkpoints, config_checks, train_state

CONFIGS = pathlib.Path(__file__).resolve().parents[1] / 'configs'  # --config names one of these


def build(fn, key: jax.Array, compiler_options: dict | None) -> tuple[float, float, object]:
  """(compile seconds, run seconds, params) of ``fn`` jitted with ``compiler_options``."""
  start = time.perf_counter()
  compiled = jax.jit(fn).lower(key).compile(compiler_options=compiler_options)
  compiled_at = time.perf_counter()
  params, _, _ = jax.block_until_ready(compiled(key))
  return compiled_at - start, time.perf_counter() - compiled_at, params


def ulps(a: np.ndarray, b: np.ndarray) -> float:
  """Largest |a - b| in units in the last place of the larger of the two."""
  spacing = np.spacing(np.maximum(np.abs(a), np.abs(b)).astype(a.dtype))
  return float(np.max(np.abs(a - b) / spacing)) if a.size else 0.0


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--config', default='jaad_cpu', help='a module of configs/')
  args = parser.parse_args(argv)
  jax.config.update('jax_enable_compilation_cache', False)
  try:
    config = config_checks.load_file(CONFIGS / f'{args.config}.py')
  except config_checks.ConfigError as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  model = checkpoints.model_from_config(config)
  height, width = checkpoints.canvas_size(config)
  fn = train_state.init_fn(model, height, width, config.model.scene != 'none')
  key = jax.random.PRNGKey(config.seed)
  builds = {'unoptimised (train)': train_state.INIT_COMPILER_OPTIONS, 'XLA default': None}
  params = {}
  print(f'configs/{args.config}.py, canvas {height}x{width}, {jax.devices()[0].device_kind}')
  for name, options in builds.items():
    compile_s, run_s, params[name] = build(fn, key, options)
    print(f'{name}: compile {compile_s:.1f} s, run {run_s:.2f} s')
  first, second = (jax.tree.leaves(p) for p in params.values())
  differ = [ulps(np.asarray(a), np.asarray(b)) for a, b in zip(first, second)
            if not np.array_equal(a, b)]
  print(f'{len(differ)} of {len(first)} parameter arrays differ; largest difference '
        f'{max(differ, default=0):.0f} ulp')
  return 0


if __name__ == '__main__':
  sys.exit(main())
