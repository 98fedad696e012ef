import sys, ctypes, time, resource, statistics
mode = sys.argv[1]
libc = ctypes.CDLL('libc.so.6')
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD, M_MMAP_MAX, M_ARENA_MAX = -1, -3, -4, -8
if 'nommap' in mode:
  assert libc.mallopt(M_MMAP_MAX, 0) == 1
  assert libc.mallopt(M_TRIM_THRESHOLD, (1 << 31) - 1) == 1  # never give the heap's top back
if 'arena1' in mode:
  assert libc.mallopt(M_ARENA_MAX, 1) == 1
import jax, jax.numpy as jnp
def flt(): return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
x = jax.random.normal(jax.random.key(0), (4, 288, 480, 32), jnp.float32)
g = jnp.linspace(0.5, 1.5, 32)
f = jax.jit(lambda x: jax.nn.relu(x * g + 1.0)).lower(x).compile()
jax.block_until_ready(f(x))
ts=[]; f0=flt()
for _ in range(10):
  t=time.perf_counter(); y=f(x); jax.block_until_ready(y); ts.append(time.perf_counter()-t); del y
print(f'{mode}: min {min(ts)*1e3:.1f} ms median {statistics.median(ts)*1e3:.1f}, faults/call {(flt()-f0)/10:.0f}')
