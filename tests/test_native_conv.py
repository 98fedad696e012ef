"""The native (AMX-tile) convolution against XLA, forward and gradients, and its fallback.

Every native backend that works here is tested: ``'emulated'`` wherever a C++ compiler is (the
same kernel with the tile instructions emulated), ``'amx'`` on CPUs with AMX. The reference is
XLA's float32 convolution of the same bf16-rounded operands at HIGHEST precision: each product
of two bf16 numbers is exact in float32, so the two results differ only in the order of their
float32 sums. For a sum of K terms in any order that difference is at most
(K - 1) * 2^-24 * sum |term| per sum (to first order); the tolerance is twice that (both sides
round), with the sum of |term| computed as the same convolution of the operands' magnitudes.
"""

from __future__ import annotations

import ctypes
import logging
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goalnet_jax import native_conv

UNIT_ROUNDOFF = 2.0 ** -24


def _native_backends() -> list[str]:
  return [b for b in ('emulated', 'amx') if native_conv.resolve_backend(b) == b]


NATIVE_BACKENDS = _native_backends()
needs_native = pytest.mark.skipif(not NATIVE_BACKENDS, reason='no native backend builds here '
                                  '(no C++ compiler?)')

# (kernel size, N, H, W, in channels, out channels): odd channel counts and widths that are not
# tile multiples.
SHAPES = [(3, 2, 5, 9, 21, 45), (3, 1, 4, 7, 65, 32), (1, 2, 3, 11, 33, 1),
          (1, 1, 4, 6, 16, 64)]


def _bf16(a):
  return a.astype(jnp.bfloat16).astype(jnp.float32)


def _reference_conv(x, kernel):
  return jax.lax.conv_general_dilated(x, kernel, (1, 1), 'SAME',
                                      dimension_numbers=('NHWC', 'HWIO', 'NHWC'),
                                      precision=jax.lax.Precision.HIGHEST)


def _operands(shape, seed=0):
  size, n, h, w, c, o = shape
  rng = np.random.default_rng(seed)
  x = jnp.asarray(rng.normal(size=(n, h, w, c)), jnp.float32)
  kernel = jnp.asarray(rng.normal(size=(size, size, c, o)), jnp.float32)
  cotangent = jnp.asarray(rng.normal(size=(n, h, w, o)), jnp.float32)
  return x, kernel, cotangent


def _reference(x, kernel, cotangent):
  """Output, (dx, dW) and their summation-order tolerances, from bf16-rounded operands."""
  xb, wb, ctb = _bf16(x), _bf16(kernel), _bf16(cotangent)
  out, vjp = jax.vjp(_reference_conv, xb, wb)
  grads = vjp(ctb)
  abs_out, abs_vjp = jax.vjp(_reference_conv, jnp.abs(xb), jnp.abs(wb))
  abs_grads = abs_vjp(jnp.abs(ctb))
  size, _, c, o = kernel.shape
  n, h, w, _ = x.shape
  terms = (size * size * c, size * size * o, n * h * w)  # K of out, dx, dW
  bounds = [2 * (k - 1) * UNIT_ROUNDOFF * a + 1e-30
            for k, a in zip(terms, (abs_out, *abs_grads))]
  return (out, *grads), bounds


def _assert_within(actual, expected, bound, what):
  error = np.abs(np.asarray(actual, np.float64) - np.asarray(expected, np.float64))
  worst = np.unravel_index(np.argmax(error / np.asarray(bound)), error.shape)
  assert np.all(error <= np.asarray(bound)), (
      f'{what}: error {error[worst]:.3g} > bound {np.asarray(bound)[worst]:.3g} at {worst}')


# The XLA-dot weight gradient on one shape per kernel size.
VARIANTS = ([(shape, 'native') for shape in SHAPES]
            + [(shape, 'dot') for shape in (SHAPES[0], SHAPES[2])])


@needs_native
@pytest.mark.parametrize('backend', NATIVE_BACKENDS)
@pytest.mark.parametrize('shape,weight_grad', VARIANTS, ids=lambda v: v if isinstance(v, str)
                         else '{}x{} {}x{}x{}x{} -> {}'.format(v[0], v[0], *v[1:]))
def test_forward_and_gradients_match_xla(shape, weight_grad, backend):
  x, kernel, cotangent = _operands(shape)
  conv = jax.jit(lambda x, k: native_conv.conv2d(x, k, backend=backend,
                                                 weight_grad=weight_grad))
  out, vjp = jax.vjp(conv, x, kernel)
  dx, dw = vjp(cotangent)
  expected, bounds = _reference(x, kernel, cotangent)
  assert out.dtype == dx.dtype == dw.dtype == jnp.float32
  for name, actual, want, bound in zip(('output', 'dx', 'dW'), (out, dx, dw), expected, bounds):
    assert actual.shape == want.shape
    _assert_within(actual, want, bound, name)


@needs_native
def test_bias_gradient_and_bf16_operands():
  backend = NATIVE_BACKENDS[0]
  x, kernel, cotangent = _operands(SHAPES[0])
  bias = jnp.linspace(-1.0, 1.0, kernel.shape[-1])
  x16, k16 = x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16)

  def loss(x, k, b):
    return jnp.sum(native_conv.conv2d(x, k, b, backend=backend) * cotangent)

  dx, dk, db = jax.grad(loss, argnums=(0, 1, 2))(x16, k16, bias)
  assert (dx.dtype, dk.dtype, db.dtype) == (jnp.bfloat16, jnp.bfloat16, jnp.float32)
  np.testing.assert_allclose(db, cotangent.sum((0, 1, 2)), rtol=1e-6)
  expected, bounds = _reference(x, kernel, cotangent)
  # bf16 gradients: the float32 bound plus one bf16 rounding of the result.
  for actual, want, bound in zip((dx, dk), expected[1:], bounds[1:]):
    _assert_within(actual, want, bound + np.abs(np.asarray(want)) * 2.0 ** -8, 'bf16 grad')


@needs_native
@pytest.mark.parametrize('batched_kernel', [False, True], ids=['shared', 'per-example'])
def test_vmap_matches_a_loop(batched_kernel):
  backend = NATIVE_BACKENDS[0]
  rng = np.random.default_rng(1)
  x = jnp.asarray(rng.normal(size=(3, 2, 4, 5, 20)), jnp.float32)
  kernels = jnp.asarray(rng.normal(size=(3, 3, 3, 20, 17)), jnp.float32)
  # A linear loss: its output gradient is exact, so batched and looped calls see the same
  # bf16 cotangent and the kernel sums in the same order.
  weights = jnp.asarray(rng.normal(size=(2, 4, 5, 17)), jnp.float32)

  def loss(x, k):
    return jnp.sum(native_conv.conv2d(x, k, backend=backend) * weights)

  value_and_grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
  kernel_axis = 0 if batched_kernel else None
  batched = jax.jit(jax.vmap(value_and_grad, in_axes=(0, kernel_axis)))(
      x, kernels if batched_kernel else kernels[0])
  for i in range(3):
    value, (dx, dk) = value_and_grad(x[i], kernels[i if batched_kernel else 0])
    np.testing.assert_allclose(batched[0][i], value, rtol=1e-6)
    np.testing.assert_allclose(batched[1][0][i], dx, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(batched[1][1][i], dk, rtol=1e-6, atol=1e-5)


SHARDED_SCRIPT = textwrap.dedent('''
    import jax, jax.numpy as jnp, numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    from goalnet_jax import native_conv
    assert jax.device_count() == 2
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(4, 5, 6, 24)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 3, 24, 16)), jnp.float32)
    weights = jnp.asarray(rng.normal(size=(4, 5, 6, 16)), jnp.float32)
    loss = lambda x, k: jnp.sum(native_conv.conv2d(x, k, backend='emulated') * weights)
    grad = jax.value_and_grad(loss, argnums=(0, 1))
    expected = jax.jit(grad)(x, k)
    mesh = Mesh(np.array(jax.devices()), ('data',))
    xs = jax.device_put(x, NamedSharding(mesh, P('data')))
    sharded = jax.jit(grad)(xs, k)
    def per_device(x, k, weights):
      value, (dx, dk) = jax.value_and_grad(
          lambda x, k: jnp.sum(native_conv.conv2d(x, k, backend='emulated') * weights),
          argnums=(0, 1))(x, k)
      # dk is already summed over devices: the kernel is replicated (see _vary_alike).
      return jax.lax.psum(value, 'data'), dx, dk
    mapped = jax.jit(jax.shard_map(per_device, mesh=mesh, in_specs=(P('data'), P(), P('data')),
                                   out_specs=(P(), P('data'), P())))(xs, k, weights)
    mapped = (mapped[0], mapped[1:])
    for got in (sharded, mapped):
      np.testing.assert_allclose(got[0], expected[0], rtol=1e-5)
      np.testing.assert_allclose(got[1][0], expected[1][0], rtol=1e-5, atol=1e-5)
      np.testing.assert_allclose(got[1][1], expected[1][1], rtol=1e-5, atol=1e-4)
    print('sharded ok')
''')


@pytest.mark.skipif('emulated' not in NATIVE_BACKENDS, reason='no C++ compiler here')
def test_sharded_over_two_host_devices():
  env = dict(os.environ, XLA_FLAGS='--xla_force_host_platform_device_count=2',
             JAX_PLATFORMS='cpu')
  result = subprocess.run([sys.executable, '-c', SHARDED_SCRIPT], capture_output=True,
                          text=True, timeout=300, env=env)
  assert result.returncode == 0 and 'sharded ok' in result.stdout, result.stderr[-3000:]


def test_environment_variable_forces_the_xla_path(monkeypatch):
  monkeypatch.setenv(native_conv.BACKEND_ENV, 'xla')
  x, kernel, _ = _operands(SHAPES[0])
  jaxpr = str(jax.make_jaxpr(native_conv.conv2d)(x, kernel))
  assert 'ffi_call' not in jaxpr and 'conv_general_dilated' in jaxpr
  np.testing.assert_array_equal(native_conv.conv2d(x, kernel), native_conv.xla_conv2d(x, kernel))


def test_missing_compiler_falls_back_to_xla_with_one_logged_line(monkeypatch, tmp_path, caplog):
  monkeypatch.setenv('CXX', str(tmp_path / 'no-such-compiler'))
  monkeypatch.setenv(native_conv.CACHE_ENV, str(tmp_path / 'cache'))
  native_conv._load.cache_clear()
  native_conv._resolve.cache_clear()
  try:
    with caplog.at_level(logging.INFO, logger=native_conv.__name__):
      assert native_conv.resolve_backend('emulated') == 'xla'
      assert native_conv.resolve_backend('emulated') == 'xla'
  finally:
    native_conv._load.cache_clear()
    native_conv._resolve.cache_clear()
  lines = [r.getMessage() for r in caplog.records if r.name == native_conv.__name__]
  assert len(lines) == 1 and 'no C++ compiler' in lines[0], lines


def test_amx_is_chosen_exactly_where_the_cpu_has_it():
  with open('/proc/cpuinfo') as cpuinfo:
    has_amx = any(line.startswith('flags') and {'amx_tile', 'amx_bf16'} <= set(line.split())
                  for line in cpuinfo)
  # Where the CPU has AMX, only a missing compiler or a kernel refusing tile data could stop it.
  expected = 'amx' if has_amx and 'emulated' in NATIVE_BACKENDS else 'xla'
  assert native_conv.resolve_backend('auto') == expected


@pytest.mark.skipif('emulated' not in NATIVE_BACKENDS, reason='no C++ compiler here')
def test_the_amx_build_compiles_everywhere():
  # Machines without AMX cannot run it, but they can compile it (and load it: nothing runs a
  # tile instruction before the first call).
  library = ctypes.CDLL(str(native_conv._build('amx')))
  assert library.goalnet_tile_conv_uses_amx() == 1


def test_unsupported_kernels_are_rejected():
  x = jnp.zeros((1, 4, 4, 8))
  with pytest.raises(ValueError, match='1x1/3x3'):
    native_conv.conv2d(x, jnp.zeros((5, 5, 8, 8)))
  with pytest.raises(ValueError, match='weight_grad'):
    native_conv.conv2d(x, jnp.zeros((3, 3, 8, 8)), weight_grad='im2col')


# ----------------------------------------------------------------------- the model's convolutions

@needs_native
def test_bf16_model_convolutions_route_to_the_native_path(monkeypatch):
  import flax.linen as nn

  from goalnet_jax import layers
  monkeypatch.setenv(native_conv.BACKEND_ENV, NATIVE_BACKENDS[0])
  assert isinstance(layers.conv(8, 3, dtype=jnp.bfloat16), layers.NativeConv)
  assert isinstance(layers.conv(8, 1, dtype=jnp.bfloat16), layers.NativeConv)
  for kept in (layers.conv(8, 3), layers.conv(8, 3, dtype=jnp.bfloat16, dilation=2),
               layers.conv(8, 2, dtype=jnp.bfloat16, strides=2),
               layers.conv(8, 7, dtype=jnp.bfloat16, groups=8)):
    assert type(kept) is nn.Conv
  monkeypatch.setenv(native_conv.BACKEND_ENV, 'xla')
  assert type(layers.conv(8, 3, dtype=jnp.bfloat16)) is nn.Conv


@needs_native
def test_native_conv_module_is_a_drop_in_for_nn_conv(monkeypatch):
  from goalnet_jax import layers
  monkeypatch.setenv(native_conv.BACKEND_ENV, NATIVE_BACKENDS[0])
  x = jax.random.normal(jax.random.key(0), (2, 1, 6, 10, 24))  # two leading batch axes
  native = layers.conv(40, 3, dtype=jnp.bfloat16, bias_value=0.5)
  monkeypatch.setenv(native_conv.BACKEND_ENV, 'xla')
  reference = layers.conv(40, 3, dtype=jnp.bfloat16, bias_value=0.5)
  variables = native.init(jax.random.key(1), x)
  reference_variables = reference.init(jax.random.key(1), x)
  jax.tree.map(np.testing.assert_array_equal, variables, reference_variables)
  out = native.apply(variables, x)
  assert out.shape == (2, 1, 6, 10, 40) and out.dtype == jnp.bfloat16
  kernel = variables['params']['kernel']
  expected = _reference_conv(_bf16(x[:, 0]), _bf16(kernel)) + 0.5
  # One bf16 rounding of the result, on top of the float32 summation bound.
  bound = (2 * 9 * 24 * UNIT_ROUNDOFF * _reference_conv(jnp.abs(_bf16(x[:, 0])), jnp.abs(
      _bf16(kernel))) + np.abs(expected) * 2.0 ** -8)
  _assert_within(out[:, 0], expected, bound, 'NativeConv')
