"""bf16 1/16 train step: float32 results for the convolutions that feed a norm and a float32
attention gate (now) against bf16 ones (before), both compiled in one process and
interleaved step by step. usage: PYTHONPATH=. python ab.py ROUNDS"""
import functools, statistics, sys, time
from goalnet_jax import xla_defaults
xla_defaults.apply((96, 128), training=True)
import flax.linen as nn
import jax
from benchmarks import cases
from goalnet_jax import checkpoints, layers, models, parallel, steps, train_state


class Bf16Gate(models.AttentionGate):
  """The gate before: psi, the sigmoid and the product in the model's dtype."""

  @nn.compact
  def __call__(self, gate, skip):
    g = layers.conv(self.inter_channels, 1, dtype=self.dtype, name='w_g')(gate)
    s = layers.conv(self.inter_channels, 1, dtype=self.dtype, name='w_x')(skip)
    psi = layers.conv(1, 1, dtype=self.dtype, name='psi')(nn.relu(g + s))
    return layers.as_array(skip) * nn.sigmoid(psi)


rounds = int(sys.argv[1])
config = cases.make_config('trajectory', cases.SCALES['reduced'], 8, 'bfloat16', ())
mesh = parallel.make_mesh()
model = checkpoints.model_from_config(config)
state = train_state.create_train_state(config, model, mesh, cases.init_variables(model, checkpoints.canvas_size(config)))
batch = parallel.global_batch(cases.train_batch(config, 8, with_scene=False), mesh)
original = models.AttentionGate, layers.norm_input_dtype
variants = []
for name, gate, norm_input in (('float32_norm_inputs_and_gate', original[0], original[1]),
                               ('bf16', Bf16Gate, lambda norm, dtype: dtype)):
  models.AttentionGate, layers.norm_input_dtype, models.norm_input_dtype = gate, norm_input, norm_input
  jax.clear_caches()
  j = jax.jit(functools.partial(steps.train_step, model=model, config=steps.step_config(config)))
  variants.append((name, j.lower(state, batch).compile()))
models.AttentionGate, layers.norm_input_dtype = original
models.norm_input_dtype = original[1]
times, losses = {n: [] for n, _ in variants}, {}
for r in range(rounds + 1):
  for name, c in (variants if r % 2 == 0 else variants[::-1]):
    t = time.perf_counter(); out, m = c(state, batch); jax.block_until_ready(out); t = time.perf_counter() - t
    losses[name] = float(m['loss'])
    if r: times[name].append(t)
base = statistics.median(times['bf16'])
for n, ts in times.items():
  print(f'{n}: median {statistics.median(ts):.3f} s/step, {base / statistics.median(ts):.3f}x of bf16; min {min(ts):.3f}; loss {losses[n]}', flush=True)
