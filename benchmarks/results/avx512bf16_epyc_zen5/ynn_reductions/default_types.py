"""The 1/16 train step compiled with the YNN fusion types given in compiler_options, its HLO
compared with the default compile: which types XLA enables by default.
usage: python default_types.py TYPES..."""
import functools, os, sys
import jax
from benchmarks import cases
from goalnet_jax import checkpoints, parallel, steps, train_state
config = cases.make_config('trajectory', cases.SCALES['reduced'], 8, 'float32', ())
mesh = parallel.make_mesh(); model = checkpoints.model_from_config(config)
state = train_state.create_train_state(config, model, mesh, cases.init_variables(model, checkpoints.canvas_size(config)))
batch = parallel.global_batch(cases.train_batch(config, 8, with_scene=False), mesh)
j = jax.jit(functools.partial(steps.train_step, model=model, config=steps.step_config(config)), donate_argnums=0)
low = j.lower(state, batch)
import re
def norm(t): return re.sub(r'metadata=\{[^}]*\}', '', t)
base = norm(low.compile().as_text())
print('XLA_FLAGS', os.environ.get('XLA_FLAGS'), 'ynn fusions in base:', base.count('__ynn_fusion'))
for v in sys.argv[1:]:
    t = norm(low.compile(compiler_options={'xla_cpu_experimental_ynn_fusion_type': v}).as_text())
    print(v, 'ynn:', t.count('__ynn_fusion'), 'same as base:', t == base)
