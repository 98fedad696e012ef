"""The 1/16 train step (trajectory, batch 8) with training's XLA and host-memory defaults applied
first, as goalnet_jax.train applies them. usage: step_faults.py ITERS (DT=bfloat16 for bf16)"""
import sys, json, os
from goalnet_jax import xla_defaults
xla_defaults.apply((96, 128), training=True)
from goalnet_jax import host_memory
from benchmarks import cases
r = cases.train_case('trajectory', 'reduced', 8, dtype=os.environ.get('DT', 'float32'), iters=int(sys.argv[1]))
print('RESULT', host_memory.state(), json.dumps({k: r.get(k) for k in ('samples_per_s', 'median_s', 'page_faults')}), flush=True)
