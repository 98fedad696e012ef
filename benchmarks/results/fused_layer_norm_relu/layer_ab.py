import time, functools
import jax, jax.numpy as jnp, numpy as np
import flax.linen as nn
EPS = 1e-6

def ref(x, scale, bias):
  y = nn.LayerNorm(epsilon=EPS, use_fast_variance=False).apply({'params': {'scale': scale, 'bias': bias}}, x)
  return nn.relu(y)

@jax.custom_vjp
def fused(x, scale, bias):
  return _fwd(x, scale, bias)[0]

def _cmean(v):
  c = v.shape[-1]
  return jnp.matmul(v, jnp.full((c, 1), 1 / c, v.dtype), precision='highest')

def _stats(x):
  mean = _cmean(x)
  xc = x - mean
  var = _cmean(jnp.square(xc))
  return mean, jax.lax.rsqrt(var + EPS)

def _fwd(x, scale, bias):
  mean, rstd = _stats(x)
  y = jnp.maximum((x - mean) * rstd * scale + bias, 0)
  return y, (x, mean, rstd, scale, bias)

def _bwd(res, g):
  x, mean, rstd, scale, bias = res
  xhat = (x - mean) * rstd
  g = jnp.where(xhat * scale + bias > 0, g, 0)
  dxhat = g * scale
  c = x.shape[-1]
  a = _cmean(dxhat)
  b = _cmean(dxhat * xhat)
  dx = rstd * (dxhat - a - xhat * b)
  axes = tuple(range(x.ndim - 1))
  return dx, jnp.sum(g * xhat, axes), jnp.sum(g, axes)

fused.defvjp(_fwd, _bwd)

def loss(f, x, s, b, w):
  return jnp.sum(f(x, s, b) * w)

for shape in [(8, 96, 128, 32), (8, 48, 64, 64), (8, 24, 32, 64)]:
  k = jax.random.split(jax.random.key(0), 4)
  x = jax.random.normal(k[0], shape) * 3 + 1
  s = 1 + 0.1 * jax.random.normal(k[1], shape[-1:])
  b = 0.1 * jax.random.normal(k[2], shape[-1:])
  w = jax.random.normal(k[3], shape)
  fr = jax.jit(jax.value_and_grad(functools.partial(loss, ref), argnums=(0, 1, 2)))
  ff = jax.jit(jax.value_and_grad(functools.partial(loss, fused), argnums=(0, 1, 2)))
  vr, gr = fr(x, s, b, w); vf, gf = ff(x, s, b, w)
  errs = [float(jnp.max(jnp.abs(a - c)) / jnp.max(jnp.abs(a))) for a, c in zip(gr, gf)]
  times = {'ref': [], 'fused': []}
  for _ in range(15):
    for name, f in (('ref', fr), ('fused', ff)):
      t = time.perf_counter(); jax.block_until_ready(f(x, s, b, w)); times[name].append(time.perf_counter() - t)
  mr, mf = np.min(times['ref']), np.min(times['fused'])
  print(shape, f"ref {mr*1e3:.1f} ms fused {mf*1e3:.1f} ms ratio {mr/mf:.2f} relerr {errs}")
