"""bf16 1/16 train step: logits from a float32 1x1 conv (now) vs a bf16 one cast after (before).
Both compiled in one process, interleaved step by step. usage: python ab.py ROUNDS"""
import functools, statistics, sys, time
from goalnet_jax import xla_defaults
xla_defaults.apply((96, 128), training=True)
import jax
import jax.numpy as jnp
from benchmarks import cases
from goalnet_jax import checkpoints, models, parallel, steps, train_state


class Bf16Logits(models.HeatmapDecoder):
  """The predictor before: computed in the model's dtype, then cast to float32."""

  def __call__(self, features, *, train=False):
    saved = models.output_dtype
    models.output_dtype = lambda dtype: dtype
    try:
      logits = super().__call__(features, train=train)
    finally:
      models.output_dtype = saved
    return logits.astype(jnp.float32)


rounds = int(sys.argv[1])
config = cases.make_config('trajectory', cases.SCALES['reduced'], 8, 'bfloat16', ())
mesh = parallel.make_mesh()
model = checkpoints.model_from_config(config)
state = train_state.create_train_state(config, model, mesh, cases.init_variables(model, checkpoints.canvas_size(config)))
batch = parallel.global_batch(cases.train_batch(config, 8, with_scene=False), mesh)
original, variants = models.HeatmapDecoder, []
for name, decoder in (('float32_logits', models.HeatmapDecoder), ('bf16_logits', Bf16Logits)):
  models.HeatmapDecoder = decoder
  j = jax.jit(functools.partial(steps.train_step, model=model, config=steps.step_config(config)))
  variants.append((name, j.lower(state, batch).compile()))
models.HeatmapDecoder = original
times = {n: [] for n, _ in variants}
losses = {}
for r in range(rounds + 1):
  for name, c in (variants if r % 2 == 0 else variants[::-1]):
    t = time.perf_counter(); out, m = c(state, batch); jax.block_until_ready(out); t = time.perf_counter() - t
    losses[name] = float(m['loss']) if 'loss' in m else m
    if r: times[name].append(t)
base = statistics.median(times['bf16_logits'])
for n, ts in times.items():
  print(f'{n}: median {statistics.median(ts):.3f} s/step, {base / statistics.median(ts):.3f}x of bf16_logits; min {min(ts):.3f}; loss {losses[n]}', flush=True)
