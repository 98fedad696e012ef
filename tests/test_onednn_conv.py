"""oneDNN convolutions (goalnet_jax.onednn_conv) against XLA's, and the routing around them.

float32: the forward pass, dx, dW and db equal XLA's to 1e-5 relative (only the summation order
differs). bfloat16: both paths multiply the same bf16-rounded operands exactly in float32;
oneDNN also rounds the incoming output gradient to bf16 (as ``torch.autocast`` does), so each
gradient is compared with XLA's float32 gradient of the bf16-rounded operands and a bf16-rounded
cotangent, to the float32 summation bound: a relative error of ``terms * 2**-23`` of the sum of
absolute products (``_bound``).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goalnet_jax import layers, onednn_conv

# CI installs the oneDNN wheels: there, a binding that does not load fails these tests.
requires_onednn = pytest.mark.skipif(
    not onednn_conv.active() and os.environ.get('CI') != 'true',
    reason='oneDNN convolutions do not load here (see the log)')
# oneDNN 3.2 has bf16 convolutions only with AVX-512 (BF16 or AMX units, or its AVX-512
# emulation); an AVX2-only CPU has none, and test_bfloat16_falls_back_to_xla checks that instead.
requires_bf16_kernels = pytest.mark.skipif(
    onednn_conv.active() and not onednn_conv.dtype_supported(bf16=True),
    reason='oneDNN has no bf16 convolutions on this CPU: test_bfloat16_falls_back_to_xla runs')

# (x shape, kernel shape, spec): every kind of convolution GoalNet has.
CASES = {
    '3x3': ((2, 12, 16, 8), (3, 3, 8, 16), onednn_conv.Spec(padding=((1, 1), (1, 1)))),
    '3x3 odd channels': ((1, 8, 8, 65), (3, 3, 65, 33), onednn_conv.Spec(padding=((1, 1),) * 2)),
    '1x1': ((2, 12, 16, 8), (1, 1, 8, 5), onednn_conv.Spec()),
    '2x2 stride 2': ((2, 12, 16, 8), (2, 2, 8, 8), onednn_conv.Spec(strides=(2, 2))),
    '2x2 stride 2, odd size': ((2, 11, 13, 8), (2, 2, 8, 8), onednn_conv.Spec(strides=(2, 2))),
    '4x4 stride 4 (stem)': ((2, 16, 16, 3), (4, 4, 3, 8), onednn_conv.Spec(strides=(4, 4))),
    '3x3 dilation 18 on 3x4 (ASPP)': ((2, 3, 4, 16), (3, 3, 16, 16),
                                      onednn_conv.Spec(padding=((18, 18),) * 2,
                                                       dilation=(18, 18))),
    '7x7 depthwise': ((2, 12, 16, 8), (7, 7, 1, 8),
                      onednn_conv.Spec(padding=((3, 3),) * 2, groups=8)),
}


def _operands(case: str, seed: int = 0):
  x_shape, kernel_shape, spec = CASES[case]
  rng = np.random.default_rng(seed)
  x = jnp.asarray(rng.normal(size=x_shape), jnp.float32)
  kernel = jnp.asarray(rng.normal(size=kernel_shape) * 0.1, jnp.float32)
  bias = jnp.asarray(rng.normal(size=kernel_shape[-1]), jnp.float32)
  out_shape = jax.eval_shape(lambda a, b: onednn_conv.xla_conv2d(a, b, None, spec), x,
                             kernel).shape
  cotangent = jnp.asarray(rng.normal(size=out_shape), jnp.float32)
  return x, kernel, bias, cotangent, spec


def _value_and_grads(conv, x, kernel, bias, cotangent):
  loss = lambda x, k, b: jnp.sum(conv(x, k, b) * cotangent)
  return jax.jit(conv)(x, kernel, bias), jax.jit(jax.grad(loss, (0, 1, 2)))(x, kernel, bias)


def _bound(reference_abs: jax.Array, terms: int) -> jax.Array:
  return terms * 2.0**-23 * reference_abs + 1e-30


def _bf16(a):
  return a.astype(jnp.bfloat16).astype(jnp.float32)


@requires_onednn
@pytest.mark.parametrize('case', list(CASES))
def test_float32_matches_xla(case):
  x, kernel, bias, cotangent, spec = _operands(case)
  assert onednn_conv.supports(x.shape, kernel.shape, spec, bf16=False)
  ours = _value_and_grads(lambda *a: onednn_conv.conv2d(*a, spec), x, kernel, bias, cotangent)
  theirs = _value_and_grads(lambda *a: onednn_conv.xla_conv2d(*a, spec), x, kernel, bias,
                            cotangent)
  for name, a, b in zip(('y', 'dx', 'dW', 'db'), (ours[0], *ours[1]), (theirs[0], *theirs[1])):
    assert a.shape == b.shape and a.dtype == b.dtype == jnp.float32, name
    scale = float(jnp.max(jnp.abs(b)))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-5 * scale, err_msg=name)


@requires_onednn
@requires_bf16_kernels
@pytest.mark.parametrize('case', list(CASES))
def test_bfloat16_within_the_summation_bound(case):
  x, kernel, bias, cotangent, spec = _operands(case)
  assert onednn_conv.supports(x.shape, kernel.shape, spec, bf16=True)
  y, (dx, dk, db) = _value_and_grads(
      lambda *a: onednn_conv.conv2d(*a, spec, compute_dtype=jnp.bfloat16), x, kernel, bias,
      cotangent)
  xb, kb, ctb = _bf16(x), _bf16(kernel), _bf16(cotangent)
  exact = lambda a, b: jax.lax.conv_general_dilated(
      a, b, spec.strides, spec.padding, rhs_dilation=spec.dilation,
      dimension_numbers=onednn_conv.DIMENSIONS, feature_group_count=spec.groups,
      precision=jax.lax.Precision.HIGHEST)
  y_ref, vjp = jax.vjp(exact, xb, kb)
  dx_ref, dk_ref = vjp(ctb)
  y_abs, vjp_abs = jax.vjp(exact, jnp.abs(xb), jnp.abs(kb))
  dx_abs, dk_abs = vjp_abs(jnp.abs(ctb))
  kh, kw, cin, cout = kernel.shape
  n, oh, ow = cotangent.shape[:3]
  checks = (('y', y, y_ref + bias, y_abs, kh * kw * cin),
            ('dx', dx, dx_ref, dx_abs, kh * kw * cout),
            ('dW', dk, dk_ref, dk_abs, n * oh * ow),
            ('db', db, jnp.sum(ctb, (0, 1, 2)), jnp.sum(jnp.abs(ctb), (0, 1, 2)), n * oh * ow))
  for name, got, want, magnitude, terms in checks:
    assert got.dtype == jnp.float32, name
    assert bool(jnp.all(jnp.abs(got - want) <= _bound(magnitude, terms) + 1e-6 * jnp.abs(want)
                        )), name


@requires_onednn
@requires_bf16_kernels
@pytest.mark.parametrize('case', ['3x3', '2x2 stride 2', '7x7 depthwise'])
def test_bfloat16_result_is_the_float32_result_rounded_once(case):
  """``out_dtype=bfloat16``: oneDNN rounds its float32 sum once, so y (and dx) are the float32
  path's values to within one bf16 rounding (half an ulp, plus float32 summation noise)."""
  x, kernel, bias, cotangent, spec = _operands(case)
  assert onednn_conv.supports(x.shape, kernel.shape, spec, bf16=True, bf16_out=True)
  x16 = x.astype(jnp.bfloat16)
  conv = lambda out: lambda x, k, b: onednn_conv.conv2d(x, k, b, spec,
                                                         compute_dtype=jnp.bfloat16,
                                                         out_dtype=out)
  (y16, (dx16, dk16, _)), (y32, (dx32, dk32, _)) = (
      _value_and_grads(conv(out), x16, kernel, bias, cotangent)
      for out in (jnp.bfloat16, jnp.float32))
  assert y16.dtype == dx16.dtype == jnp.bfloat16 and dk16.dtype == jnp.float32
  for name, got, want in (('y', y16, y32), ('dx', dx16, dx32)):
    want = want.astype(jnp.float32)
    np.testing.assert_allclose(got.astype(jnp.float32), want, rtol=2.0**-8,
                               atol=1e-5 * float(jnp.max(jnp.abs(want))), err_msg=name)
  np.testing.assert_allclose(dk16, dk32, rtol=1e-5, atol=1e-5 * float(jnp.max(jnp.abs(dk32))))


@requires_onednn
@requires_bf16_kernels
def test_gradients_come_back_in_the_operands_dtypes():
  x, kernel, bias, cotangent, spec = _operands('3x3')
  x16, k16 = x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16)
  loss = lambda *a: jnp.sum(onednn_conv.conv2d(*a, spec, compute_dtype=jnp.bfloat16) * cotangent)
  dx, dk, db = jax.jit(jax.grad(loss, (0, 1, 2)))(x16, k16, bias)
  assert (dx.dtype, dk.dtype, db.dtype) == (jnp.bfloat16, jnp.bfloat16, jnp.float32)


@requires_onednn
def test_vmap_over_images_and_over_kernels():
  x, kernel, bias, _, spec = _operands('3x3')
  xs = jnp.stack([x, 2 * x, -x])
  kernels = jnp.stack([kernel, -kernel, 0.5 * kernel])
  for in_axes, args in (((0, None), (xs, kernel)), ((0, 0), (xs, kernels)),
                        ((None, 0), (x, kernels))):
    ours = jax.jit(jax.vmap(lambda a, k: onednn_conv.conv2d(a, k, bias, spec), in_axes))(*args)
    theirs = jax.vmap(lambda a, k: onednn_conv.xla_conv2d(a, k, bias, spec), in_axes)(*args)
    np.testing.assert_allclose(ours, theirs, atol=1e-5 * float(jnp.max(jnp.abs(theirs))))
  # Per-example weight gradients: vmap of grad with a shared kernel.
  per_example = lambda conv: jax.vmap(jax.grad(lambda k, a: jnp.sum(conv(a, k, bias, spec)**2)),
                                      (None, 0))(kernel, xs)
  ours, theirs = jax.jit(lambda: per_example(onednn_conv.conv2d))(), per_example(
      onednn_conv.xla_conv2d)
  np.testing.assert_allclose(ours, theirs, atol=1e-5 * float(jnp.max(jnp.abs(theirs))))


@requires_onednn
def test_layer_routes_to_onednn_and_equals_the_xla_layer():
  """``layers.Conv`` compiles to the oneDNN custom calls and matches its XLA path, parameters
  and all (the tree of ``nn.Conv``: kernel and bias)."""
  x = jnp.asarray(np.random.default_rng(1).normal(size=(2, 3, 12, 16, 8)), jnp.float32)
  layer = layers.conv(16, 3, bias_value=0.5)
  variables = layer.init(jax.random.key(0), x)
  assert jax.tree.map(jnp.shape, variables) == {'params': {'kernel': (3, 3, 8, 16),
                                                           'bias': (16,)}}
  loss = lambda v, x: jnp.sum(jnp.sin(layer.apply(v, x)))
  grads = jax.jit(jax.value_and_grad(loss, (0, 1)))
  hlo = grads.lower(variables, x).compile().as_text()
  assert hlo.count('GoalnetOnednnConv') == 3  # forward, backward data, backward weights
  # Without the input gradient XLA drops the backward-data call.
  params_only = jax.jit(jax.grad(loss)).lower(variables, x).compile().as_text()
  assert params_only.count('GoalnetOnednnConvBackwardData') == 0
  ours = grads(variables, x)
  with onednn_conv.route('xla'):
    xla_grads = jax.jit(jax.value_and_grad(loss, (0, 1)))
    xla_hlo = xla_grads.lower(variables, x).compile().as_text()
    theirs = xla_grads(variables, x)
  assert 'GoalnetOnednnConv' not in xla_hlo
  for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(theirs)):
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-5 * float(jnp.max(jnp.abs(b))))


SHARDED_SCRIPT = textwrap.dedent('''
    import jax, jax.numpy as jnp, numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    from goalnet_jax import onednn_conv
    assert jax.device_count() == 2
    spec = onednn_conv.Spec(padding=((1, 1), (1, 1)))
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(4, 5, 6, 24)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 3, 24, 16)), jnp.float32)
    weights = jnp.asarray(rng.normal(size=(4, 5, 6, 16)), jnp.float32)
    loss = lambda conv: lambda x, k: jnp.sum(conv(x, k, None, spec) * weights)
    expected = jax.jit(jax.value_and_grad(loss(onednn_conv.xla_conv2d), argnums=(0, 1)))(x, k)
    mesh = Mesh(np.array(jax.devices()), ('data',))
    xs = jax.device_put(x, NamedSharding(mesh, P('data')))
    grad = jax.jit(jax.value_and_grad(loss(onednn_conv.conv2d), argnums=(0, 1)))
    assert 'GoalnetOnednnConv' in grad.lower(xs, k).compile().as_text()
    sharded = grad(xs, k)
    def per_device(x, k, weights):
      value, (dx, dk) = jax.value_and_grad(
          lambda x, k: jnp.sum(onednn_conv.conv2d(x, k, None, spec) * weights),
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


@requires_onednn
def test_sharded_over_two_host_devices():
  """A batch sharded over two devices, under jit (XLA gathers the custom call's operands) and
  inside shard_map (per-device batches, the kernel gradient summed over devices), gives the
  one-device value and gradients. Two devices keep XLA's convolutions unless forced."""
  env = dict(os.environ, XLA_FLAGS='--xla_force_host_platform_device_count=2',
             JAX_PLATFORMS='cpu', GOALNET_CONV='onednn')
  result = subprocess.run([sys.executable, '-c', SHARDED_SCRIPT], capture_output=True,
                          text=True, timeout=300, env=env)
  assert result.returncode == 0 and 'sharded ok' in result.stdout, result.stderr[-3000:]
  env['GOALNET_CONV'] = 'auto'
  auto = subprocess.run([sys.executable, '-c', 'from goalnet_jax import onednn_conv; '
                         'print(onednn_conv.active())'], capture_output=True, text=True,
                        timeout=300, env=env)
  assert auto.stdout.split()[-1] == 'False', auto.stderr[-3000:]


def test_route_xla_context_and_env_choice(monkeypatch):
  x = jnp.ones((1, 4, 4, 2))
  layer = layers.conv(3, 3)
  variables = layer.init(jax.random.key(0), x)
  with onednn_conv.route('xla'):
    assert not onednn_conv.active()
    hlo = jax.jit(layer.apply).lower(variables, x).compile().as_text()
  assert 'GoalnetOnednnConv' not in hlo
  # $GOALNET_CONV is read once per process: a later change does not move routes under jit.
  monkeypatch.setenv(onednn_conv.ROUTE_ENV, 'xla')
  assert onednn_conv.requested_route() == onednn_conv.environment_route()
  with pytest.raises(ValueError, match='route must be one of'):
    with onednn_conv.route('gpu'):
      pass
  code = 'from goalnet_jax import onednn_conv; print(onednn_conv.requested_route())'
  for value, expected in (('xla', 'xla'), ('fast', 'GOALNET_CONV must be one of')):
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         env=dict(os.environ, GOALNET_CONV=value))
    assert expected in out.stdout + out.stderr, out.stderr[-2000:]


@requires_onednn
def test_the_route_is_part_of_what_is_compiled():
  """A function jitted outside ``route('xla')`` and called inside it is traced and compiled
  again for XLA's convolutions (and back), so one compiled program never mixes routes."""
  x = jnp.asarray(np.random.default_rng(3).normal(size=(2, 8, 8, 4)), jnp.float32)
  layer = layers.conv(8, 3)
  variables = layer.init(jax.random.key(0), x)
  traced = []

  @jax.jit
  def apply(v, x):
    traced.append(onednn_conv.requested_route())
    return layer.apply(v, x)

  onednn = apply(variables, x)
  with onednn_conv.route('xla'):
    xla = apply(variables, x)
    assert 'GoalnetOnednnConv' not in apply.lower(variables, x).as_text()
  again = apply(variables, x)
  assert 'GoalnetOnednnConv' in apply.lower(variables, x).as_text()
  assert traced[0] != 'xla' and traced[1] == 'xla' and len(traced) == 2  # the last: a hit
  np.testing.assert_allclose(onednn, xla, rtol=0, atol=1e-5 * float(jnp.max(jnp.abs(xla))))
  np.testing.assert_array_equal(onednn, again)


@requires_onednn
def test_the_custom_calls_refuse_other_dtypes_and_shapes():
  """The C++ side checks every operand itself (the Python wrapper is not the only guard): an
  f16 result, a w of another dtype than x, or shapes that are not one convolution are refused
  with an error naming them, before anything is written."""
  onednn_conv.conv2d(jnp.ones((1, 4, 4, 2)), jnp.ones((3, 3, 2, 4)))  # registers the targets
  attributes = onednn_conv._attributes(onednn_conv.Spec(padding=((1, 1), (1, 1))))
  x, w, b = jnp.ones((1, 4, 4, 2)), jnp.ones((3, 3, 2, 4)), jnp.ones(4)
  result = lambda *shape, dtype=jnp.float32: jax.ShapeDtypeStruct(shape, dtype)
  bf16 = lambda a: a.astype(jnp.bfloat16)
  cases = {
      'y must be f32, got f16': (x, w, b, result(1, 4, 4, 4, dtype=jnp.float16)),
      'y must be f32 or bf16, got f16': (bf16(x), bf16(w), b,
                                         result(1, 4, 4, 4, dtype=jnp.float16)),
      'w must be bf16, got f32': (bf16(x), w, b, result(1, 4, 4, 4)),
      'x must be f32 or bf16, got f16': (x.astype(jnp.float16), w, b, result(1, 4, 4, 4)),
      'bias must be f32, got bf16': (x, w, bf16(b), result(1, 4, 4, 4)),
      'shapes are not one convolution (groups 1): x (1, 4, 4, 2), w (3, 3, 2, 4), '
      'bias (4), y (1, 4, 5, 4)': (x, w, b, result(1, 4, 5, 4)),
      'shapes are not one convolution (groups 1): x (1, 4, 4, 2), w (3, 3, 3, 4)':
          (x, jnp.ones((3, 3, 3, 4)), b, result(1, 4, 4, 4)),
      'ranks must be x 4, w 4, bias 1, y 4': (x, w, jnp.ones((1, 4)), result(1, 4, 4, 4)),
  }
  for message, (*operands, out) in cases.items():
    call = jax.ffi.ffi_call(onednn_conv.TARGETS['forward'], out)
    with pytest.raises(Exception, match=re.escape(f'onednn_conv forward: {message}')):
      jax.block_until_ready(jax.jit(lambda *a: call(*a, **attributes))(*operands))
  backward_data = jax.ffi.ffi_call(onednn_conv.TARGETS['backward_data'],
                                   result(1, 4, 4, 2, dtype=jnp.float16))
  with pytest.raises(Exception, match='onednn_conv backward data: dx must be f32, got f16'):
    jax.block_until_ready(backward_data(jnp.ones((1, 4, 4, 4)), w, **attributes))
  backward_weights = jax.ffi.ffi_call(onednn_conv.TARGETS['backward_weights'],
                                      (result(3, 3, 2, 4), result(5)))
  with pytest.raises(Exception, match='onednn_conv backward weights: shapes are not one'):
    jax.block_until_ready(backward_weights(x, jnp.ones((1, 4, 4, 4)), **attributes))


BF16_FALLBACK_SCRIPT = textwrap.dedent('''
    import logging, jax, jax.numpy as jnp, numpy as np
    logging.basicConfig(level=logging.INFO, format='%(name)s: %(message)s')
    from goalnet_jax import layers, onednn_conv
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 12, 16, 8)), jnp.float32)
    for size, features in ((3, 16), (1, 5), (3, 8), (2, 4)):
      layer = layers.conv(features, size, dtype=jnp.bfloat16)
      v = layer.init(jax.random.key(0), x)
      loss = lambda v, x: jnp.sum(layer.apply(v, x).astype(jnp.float32) ** 2)
      grad = jax.jit(jax.grad(loss))
      assert 'GoalnetOnednnConv' not in grad.lower(v, x).as_text()
      with onednn_conv.route('xla'):
        expected = jax.jit(jax.grad(loss))(v, x)
      for a, b in zip(jax.tree.leaves(grad(v, x)), jax.tree.leaves(expected)):
        np.testing.assert_array_equal(a, b)
    print('fallback ok')
''')


@requires_onednn
def test_bfloat16_falls_back_to_xla_where_the_cpu_has_no_bf16_kernels():
  """On a CPU where oneDNN has no bf16 convolution (oneDNN 3.2 on AVX2 only), a bf16 model's
  convolutions are XLA's, bit for bit, and the process says so in one line for all shapes.
  Where the CPU has bf16 units (avx512_bf16, amx_bf16) oneDNN must not refuse."""
  if onednn_conv.dtype_supported(bf16=True):
    pytest.skip('oneDNN has bf16 convolutions on this CPU: the bf16 tests above run instead')
  with open('/proc/cpuinfo') as cpuinfo:
    flags = set(next((line.split(':', 1)[1].split() for line in cpuinfo
                      if line.startswith('flags')), []))
  assert not flags & {'avx512_bf16', 'amx_bf16'}, f'oneDNN refused bf16 on a CPU with {flags}'
  out = subprocess.run([sys.executable, '-c', BF16_FALLBACK_SCRIPT], capture_output=True,
                       text=True, timeout=300, env=dict(os.environ, GOALNET_CONV='onednn'))
  assert out.returncode == 0 and 'fallback ok' in out.stdout, out.stderr[-3000:]
  lines = [l for l in out.stderr.splitlines() if l.startswith('goalnet_jax.onednn_conv')]
  assert len(lines) == 1 and 'no bfloat16 convolutions on this CPU' in lines[0], lines


def test_missing_library_falls_back_to_xla_with_one_line():
  """Without the wheel (here: a root with nothing in it) the model runs on XLA and says why,
  once: the failed build is tried once per process, however often convolutions are traced."""
  code = '''
import logging, jax, jax.numpy as jnp
logging.basicConfig(level=logging.INFO, format='%(name)s: %(message)s')
from goalnet_jax import layers, onednn_conv
builds = []
build = onednn_conv._build
onednn_conv._build = lambda: builds.append(1) or build()
x = jnp.ones((1, 4, 4, 2))
for features in (3, 4, 5):
  layer = layers.conv(features, 3)
  v = layer.init(jax.random.key(0), x)
  float(layer.apply(v, x).sum())
for _ in range(2):
  try:
    onednn_conv.version()
  except onednn_conv.Unavailable:
    pass
print(len(builds), onednn_conv.active())
'''
  env = dict(os.environ, GOALNET_ONEDNN_ROOT='/nonexistent', GOALNET_CONV='onednn')
  out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True, text=True)
  assert out.returncode == 0, out.stderr[-2000:]
  assert out.stdout.split()[-2:] == ['1', 'False'], out.stdout
  lines = [l for l in out.stderr.splitlines() if 'oneDNN convolutions unavailable' in l]
  assert len(lines) == 1 and 'GOALNET_ONEDNN_ROOT' in lines[0], out.stderr[-2000:]


def test_unsupported_dtype_stays_on_xla():
  x = jnp.ones((1, 4, 4, 2), jnp.float16)
  layer = layers.conv(3, 3, dtype=jnp.float16)
  variables = layer.init(jax.random.key(0), x)
  assert 'GoalnetOnednnConv' not in jax.jit(layer.apply).lower(variables, x).as_text()
  assert layer.apply(variables, x).dtype == jnp.float32  # float16 operands, a float32 result


def test_conv2d_rejects_mismatched_operands():
  with pytest.raises(ValueError, match='HWIO kernel'):
    onednn_conv.conv2d(jnp.ones((1, 4, 4, 3)), jnp.ones((3, 3, 2, 4)))
  with pytest.raises(ValueError, match='compute_dtype'):
    onednn_conv.conv2d(jnp.ones((1, 4, 4, 2)), jnp.ones((3, 3, 2, 4)),
                       compute_dtype=jnp.float16)
  with pytest.raises(ValueError, match='out_dtype'):
    onednn_conv.conv2d(jnp.ones((1, 4, 4, 2)), jnp.ones((3, 3, 2, 4)),
                       out_dtype=jnp.bfloat16)


def cpu_family_and_vendor() -> tuple[int, str]:
  with open('/proc/cpuinfo') as cpuinfo:
    fields = dict(line.split(':', 1) for line in cpuinfo if ':' in line)
  return int(fields.get('cpu family\t', '0')), fields.get('vendor_id\t', '').strip()


@requires_onednn
def test_how_each_problem_runs_is_the_fixed_rule():
  """Small problems run on one thread, the others on threads(); a large bf16 weight gradient
  runs float32 kernels on float32 copies, except on AMD Zen 5 (family 26), where oneDNN's bf16
  kernels measured faster. The family comes from /proc/cpuinfo here, from cpuid in the binding."""
  spec = onednn_conv.Spec(padding=((1, 1), (1, 1)))
  small = onednn_conv._problem((1, 4, 4, 8), (3, 3, 8, 8), spec, bf16=False)
  ok, kernels = onednn_conv.prepare(small)
  assert ok and kernels.count('/1t') == 3 and '(float32)' not in kernels, kernels
  large_shapes = (8, 48, 64, 32), (3, 3, 32, 32), spec  # 2^28.8 FLOPs per direction
  ok, kernels = onednn_conv.prepare(onednn_conv._problem(*large_shapes, bf16=False))
  assert ok and kernels.count(f'/{onednn_conv.threads()}t') == 3, kernels
  assert '(float32)' not in kernels, kernels
  if not onednn_conv.dtype_supported(bf16=True):
    return  # no bf16 kernels: the bf16 rule never applies (the fallback test covers the rest)
  ok, kernels = onednn_conv.prepare(onednn_conv._problem(*large_shapes, bf16=True, bf16_out=True))
  family, vendor = cpu_family_and_vendor()
  zen5 = vendor == 'AuthenticAMD' and family == 26
  assert ok and kernels.endswith(' (float32)') != zen5, (family, vendor, kernels)
