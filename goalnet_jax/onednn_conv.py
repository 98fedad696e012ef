"""GoalNet's convolutions on oneDNN (what PyTorch runs on a CPU), through ``jax.ffi``.

XLA:CPU's convolutions reach 60-110 GFLOP/s on the machines this project runs on; oneDNN's
reach 1.4-2.6x that in float32 and 3-5x in bfloat16, because oneDNN picks, on the machine it
runs on, AMX, AVX512-BF16, AVX-512 or AVX2 code (docs/performance.md has the measurements).
``conv2d`` runs one NHWC x HWIO convolution (any kernel size, stride, padding, dilation and
group count) on oneDNN's forward, backward-data and backward-weights primitives
(``csrc/onednn_conv.cc``): float32, or bfloat16 inputs and weights with float32 accumulation and
a float32 result. It is a ``jax.custom_vjp`` and works under ``jit``, ``grad``, ``vmap`` (one
call per batched element, ``vmap_method='sequential'``) and ``shard_map``. The C++ side checks
every operand's dtype and shape itself and refuses anything else by name.

Which path runs (``$GOALNET_CONV``, read once per process, or ``route(...)``):

* ``auto`` (default): oneDNN where it loads, JAX runs on the CPU, and the process has one
  device (a custom call has no sharding rule: under a jit sharded over several devices XLA
  would gather every operand onto each device, so several devices keep XLA's convolutions,
  which it partitions; ``shard_map`` programs may force ``onednn``);
* ``onednn``: oneDNN wherever it loads and the program runs on the CPU;
* ``xla``: XLA's own convolutions everywhere.

``route`` is a ``jax.make_user_context``: its value is part of every jit cache key, so a
function jitted outside ``route('xla')`` and called inside it is traced again, and a compiled
program never mixes routes.

Reproducibility: how each convolution runs on oneDNN (threads, and float32 kernels for a large
bf16 weight gradient except on AMD Zen 5, where oneDNN's bf16 ones measured faster) is a fixed
rule of its shape and the CPU kind, never a timing (``csrc/onednn_conv.cc``),
with ``threads()`` OpenMP threads; so two processes on the same machine, with the same thread
count, compute the same bits. Across CPU kinds oneDNN picks other kernels, which sum in another
order.

Nothing here raises because a machine lacks the wheel, a compiler or a supported CPU: the
library that cannot be built or loaded (tried once per process), a dtype oneDNN has no kernels
for on this CPU (bf16 without AVX-512), or a shape it has none for, leaves XLA's convolution in
place with one logged line per process saying why. ``goalnet_jax.export`` traces with
``route('xla')``, so an exported file holds only XLA convolutions and runs anywhere.

oneDNN comes from the PyPI wheels ``onednn-cpu-gomp`` (``libdnnl.so.3``) and
``onednn-devel-cpu-gomp`` (headers), dependencies of this package on x86-64 Linux; elsewhere set
``$GOALNET_ONEDNN_ROOT`` to a oneDNN 3 install (``lib/libdnnl.so.3``, ``include/``). The binding
is compiled on first use with the system C++ compiler (``$CXX`` or ``c++``, about 10 s) into
``$GOALNET_NATIVE_CACHE`` (default ``~/.cache/goalnet_jax``), under a name keyed by the source,
the flags, the compiler, jaxlib and oneDNN, so an edited source or a new jaxlib rebuilds by
itself; the package stays pure Python and ``pip install`` cannot fail on a compiler.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import importlib.metadata
import logging
import os
import pathlib
import shutil
import subprocess
import tempfile
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np

logger = logging.getLogger(__name__)

ROUTES = ('auto', 'onednn', 'xla')
ROUTE_ENV = 'GOALNET_CONV'
ROOT_ENV = 'GOALNET_ONEDNN_ROOT'
CACHE_ENV = 'GOALNET_NATIVE_CACHE'
SOURCE = pathlib.Path(__file__).with_name('csrc') / 'onednn_conv.cc'
LIBRARY_WHEEL, HEADERS_WHEEL = 'onednn-cpu-gomp', 'onednn-devel-cpu-gomp'
COMPILE_FLAGS = ('-std=c++17', '-O2', '-shared', '-fPIC', '-fopenmp')
TARGETS = {'forward': 'GoalnetOnednnConvForward',
           'backward_data': 'GoalnetOnednnConvBackwardData',
           'backward_weights': 'GoalnetOnednnConvBackwardWeights'}
DIMENSIONS = ('NHWC', 'HWIO', 'NHWC')


class Unavailable(Exception):
  """oneDNN cannot run here; the message says why."""


class Spec(NamedTuple):
  """The static part of one convolution: what ``lax.conv_general_dilated`` is told."""
  strides: tuple[int, int] = (1, 1)
  padding: tuple[tuple[int, int], tuple[int, int]] = ((0, 0), (0, 0))
  dilation: tuple[int, int] = (1, 1)
  groups: int = 1


# ------------------------------------------------------------------------ build and load

def _root_paths() -> tuple[pathlib.Path, pathlib.Path] | None:
  root = os.environ.get(ROOT_ENV)
  if not root:
    return None
  library, include = pathlib.Path(root) / 'lib' / 'libdnnl.so.3', pathlib.Path(root) / 'include'
  if not library.exists() or not (include / 'oneapi' / 'dnnl' / 'dnnl.hpp').exists():
    raise Unavailable(f'${ROOT_ENV}={root} holds no lib/libdnnl.so.3 and include/oneapi/dnnl')
  return library, include


def _wheel_file(wheel: str, suffix: str) -> pathlib.Path:
  try:
    files = importlib.metadata.distribution(wheel).files or []
  except importlib.metadata.PackageNotFoundError:
    raise Unavailable(f'the {wheel} wheel is not installed (pip install {wheel}, or set '
                      f'${ROOT_ENV})') from None
  for file in files:
    if str(file).endswith(suffix):
      return pathlib.Path(file.locate()).resolve()
  raise Unavailable(f'the {wheel} wheel has no {suffix}')


def library_paths() -> tuple[pathlib.Path, pathlib.Path]:
  """``(libdnnl.so.3, include directory)``: ``$GOALNET_ONEDNN_ROOT``'s, else the wheels'."""
  found = _root_paths()
  if found:
    return found
  library = _wheel_file(LIBRARY_WHEEL, 'libdnnl.so.3')
  header = _wheel_file(HEADERS_WHEEL, 'oneapi/dnnl/dnnl.hpp')
  return library, header.parents[2]


def _cache_dir() -> pathlib.Path:
  default = pathlib.Path(os.environ.get('XDG_CACHE_HOME', pathlib.Path.home() / '.cache'))
  return pathlib.Path(os.environ.get(CACHE_ENV, default / 'goalnet_jax'))


def _compiler() -> tuple[str, str]:
  compiler = shutil.which(os.environ.get('CXX', 'c++'))
  if compiler is None:
    raise Unavailable(f'no C++ compiler ({os.environ.get("CXX", "c++")!r} not on PATH; set CXX)')
  try:
    version = subprocess.run([compiler, '--version'], capture_output=True, text=True).stdout
  except OSError as error:
    raise Unavailable(f'cannot run the C++ compiler {compiler}: {error}') from error
  return compiler, version


def _build() -> pathlib.Path:
  """The compiled binding, built into the cache unless already there."""
  library, include = library_paths()
  compiler, version = _compiler()
  command = [compiler, *COMPILE_FLAGS, '-I', jax.ffi.include_dir(), '-I', str(include),
             str(SOURCE), str(library), f'-Wl,-rpath,{library.parent}']
  key = hashlib.sha256()
  for part in (SOURCE.read_bytes(), ' '.join(command).encode(), version.encode(),
               jaxlib.__version__.encode(), str(library.stat().st_size).encode()):
    key.update(part)
  built = _cache_dir() / f'onednn_conv_{key.hexdigest()[:16]}.so'
  if built.exists():
    return built
  try:
    built.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=built.parent) as scratch:
      scratch_file = pathlib.Path(scratch) / built.name
      result = subprocess.run([*command, '-o', str(scratch_file)], capture_output=True,
                              text=True)
      if result.returncode != 0:
        errors = [line for line in result.stderr.splitlines() if 'error' in line]
        raise Unavailable(f'compiling {SOURCE.name} failed: '
                          f'{(errors or result.stderr.strip().splitlines() or ["?"])[0]}')
      os.replace(scratch_file, built)  # atomic: concurrent first uses never load a partial file
  except OSError as error:
    raise Unavailable(f'cannot build into {built.parent}: {error}') from error
  return built


@functools.cache
def _load() -> ctypes.CDLL | Unavailable:
  """The binding, built, loaded and registered with XLA:CPU, or why not: tried once per
  process (a failed build is not retried at every call)."""
  try:
    path = _build()
    try:
      library = ctypes.CDLL(str(path))
    except OSError as error:
      raise Unavailable(f'cannot load {path}: {error}') from error
  except Unavailable as error:
    return error
  except Exception as error:  # noqa: BLE001 -- a missing fast path must never stop the model
    return Unavailable(f'{type(error).__name__}: {error}')
  library.goalnet_onednn_conv_prepare.restype = ctypes.c_int
  library.goalnet_onednn_conv_prepare.argtypes = (ctypes.POINTER(ctypes.c_int64),
                                                  ctypes.c_char_p, ctypes.c_int64)
  for target in TARGETS.values():
    jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(library, target)),
                                platform='cpu')
  return library


def _library() -> ctypes.CDLL:
  """The loaded binding; raises ``Unavailable`` (the same one every time)."""
  loaded = _load()
  if isinstance(loaded, Unavailable):
    raise loaded
  return loaded


def version() -> str:
  """The version of the oneDNN library the binding runs on; raises ``Unavailable``."""
  out = ctypes.create_string_buffer(32)
  _library().goalnet_onednn_version(out, ctypes.c_int64(len(out)))
  return out.value.decode()


# --------------------------------------------------------------------------------- routing

@functools.cache
def threads() -> int:
  """OpenMP threads for a large convolution: ``$OMP_NUM_THREADS`` when set, else the CPUs this
  process may run on. Read once, so that every primitive of the process is built alike."""
  requested = os.environ.get('OMP_NUM_THREADS', '').split(',')[0].strip()
  if requested.isdigit() and int(requested) > 0:
    return int(requested)
  return len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count() or 1


@functools.cache
def _loads(route_name: str) -> bool:
  loaded = _load()
  if isinstance(loaded, Unavailable):
    (logger.info if route_name == 'auto' else logger.warning)(
        'oneDNN convolutions unavailable, using XLA convolutions: %s', loaded)
    return False
  return True


def _checked(name: str, where: str) -> str:
  if name not in ROUTES:
    raise ValueError(f'{where} must be one of {ROUTES}, got {name!r}')
  return name


@functools.cache
def environment_route() -> str:
  """``$GOALNET_CONV`` (default ``'auto'``), read once per process."""
  return _checked(os.environ.get(ROUTE_ENV, 'auto'), ROUTE_ENV)


# The innermost ``route(...)``'s name, or None; a jit cache key, thread-local.
_route_context = jax.make_user_context(default_value=None)


def requested_route() -> str:
  """``'auto'``, ``'onednn'`` or ``'xla'``: the innermost ``route`` context, else
  ``environment_route()``."""
  return _route_context.value or environment_route()


def route(name: str):
  """A context in which convolutions take the path ``name`` (one of ``ROUTES``); jitted
  functions called inside are traced and compiled for it."""
  return _route_context(_checked(name, 'route'))


def active() -> bool:
  """Whether convolutions traced now go to oneDNN (before the per-shape check)."""
  name = requested_route()
  if name == 'xla' or jax.default_backend() != 'cpu':
    return False
  if name == 'auto' and jax.device_count() > 1:
    return False
  return _loads(name)


def _problem(x_shape: Sequence[int], kernel_shape: Sequence[int], spec: Spec,
             bf16: bool, bf16_out: bool = False) -> tuple[int, ...]:
  n, h, w, c = x_shape
  kh, kw, _, o = kernel_shape
  (pt, pb), (pl, pr) = spec.padding
  out_h, out_w = jax.eval_shape(
      lambda a, b: jax.lax.conv_general_dilated(a, b, spec.strides, spec.padding,
                                                rhs_dilation=spec.dilation,
                                                dimension_numbers=DIMENSIONS,
                                                feature_group_count=spec.groups),
      jax.ShapeDtypeStruct(tuple(x_shape), jnp.float32),
      jax.ShapeDtypeStruct(tuple(kernel_shape), jnp.float32)).shape[1:3]
  return (n, h, w, c, o, kh, kw, out_h, out_w, *spec.strides, pt, pb, pl, pr, *spec.dilation,
          spec.groups, int(bf16), int(bf16 and bf16_out), threads())


@functools.cache
def prepare(problem: tuple[int, ...]) -> tuple[bool, str]:
  """Builds oneDNN's three primitives for ``problem`` (``_problem``'s tuple): ``(True, the
  kernels chosen)``, or ``(False, why not)``."""
  info = ctypes.create_string_buffer(1024)
  status = _library().goalnet_onednn_conv_prepare((ctypes.c_int64 * len(problem))(*problem),
                                                  info, ctypes.c_int64(len(info)))
  return status == 0, info.value.decode(errors='replace')


# A tiny problem of each dtype: where oneDNN has no kernel for it, it has none for any shape.
_PROBE = ((1, 4, 4, 8), (3, 3, 8, 8), Spec(padding=((1, 1), (1, 1))))


@functools.cache
def dtype_supported(bf16: bool) -> bool:
  """Whether oneDNN has convolutions of this dtype on this CPU (bf16 needs AVX-512 BF16 or
  AMX units, or oneDNN's AVX-512 emulation); logs one line per process when not."""
  ok, why = prepare(_problem(*_PROBE, bf16=bf16, bf16_out=bf16))
  if not ok:
    logger.warning('oneDNN has no %s convolutions on this CPU (%s); they run on XLA',
                   'bfloat16' if bf16 else 'float32', why)
  return ok


# dnnl_cpu_isa_avx512_core_bf16 (oneapi/dnnl/dnnl_types.h). oneDNN's ISA values are bit sets
# that contain the ISAs below them, so every ISA with bf16 instructions (AMX included) has all
# of these bits.
_ISA_AVX512_CORE_BF16 = 0xe7


@functools.cache
def native_bf16() -> bool:
  """Whether oneDNN runs bf16 on the CPU's own bf16 instructions (AVX512-BF16, which AMX CPUs
  also have): its effective ISA, which ``$ONEDNN_MAX_CPU_ISA`` can lower. False where the
  binding does not load, and on AVX-512 CPUs without them, where oneDNN emulates bf16."""
  loaded = _load()
  if isinstance(loaded, Unavailable):
    return False
  # The binding links libdnnl, so the handle finds oneDNN's own C API too.
  return loaded.dnnl_get_effective_cpu_isa() & _ISA_AVX512_CORE_BF16 == _ISA_AVX512_CORE_BF16


_unsupported_shapes: set[tuple[int, ...]] = set()


def supports(x_shape: Sequence[int], kernel_shape: Sequence[int], spec: Spec,
             bf16: bool, bf16_out: bool = False) -> bool:
  """Whether ``conv2d`` of these shapes (bf16 inputs, a bf16 result) runs on oneDNN when
  traced now (not for symbolic shapes, as ``jax.export`` traces with). The first shape of the
  process that oneDNN refuses is logged; later ones go to the debug log."""
  if not all(isinstance(d, int) for d in (*x_shape, *kernel_shape)):
    return False
  if not (active() and dtype_supported(bf16)):
    return False
  problem = _problem(x_shape, kernel_shape, spec, bf16, bf16_out)
  ok, why = prepare(problem)
  if not ok and problem not in _unsupported_shapes:
    (logger.debug if _unsupported_shapes else logger.warning)(
        'oneDNN has no convolution for %s, using XLA\'s (further such shapes are logged at '
        'debug level): %s', problem, why)
    _unsupported_shapes.add(problem)
  return ok


# ---------------------------------------------------------------------------------- the op

def _result(shape: Sequence[int], like: jax.Array, dtype=jnp.float32) -> jax.ShapeDtypeStruct:
  """A ``dtype`` result on ``like``'s mesh, varying over the manual (shard_map) axes ``like``
  varies over, unsharded within them."""
  aval = jax.typeof(like)
  sharding = aval.sharding.update(spec=jax.sharding.PartitionSpec(*[None] * len(shape)))
  return aval.update(shape=tuple(shape), dtype=dtype, sharding=sharding)


def _attributes(spec: Spec) -> dict[str, np.int64]:
  (pt, pb), (pl, pr) = spec.padding
  values = dict(stride_h=spec.strides[0], stride_w=spec.strides[1], pad_top=pt, pad_bottom=pb,
                pad_left=pl, pad_right=pr, dilation_h=spec.dilation[0],
                dilation_w=spec.dilation[1], groups=spec.groups, threads=threads())
  return {name: np.int64(value) for name, value in values.items()}


def _call(target: str, results, *operands: jax.Array, spec: Spec):
  call = jax.ffi.ffi_call(TARGETS[target], results, vmap_method='sequential')
  return call(*operands, **_attributes(spec))


class _Static(NamedTuple):
  spec: Spec
  compute: np.dtype  # float32 or bfloat16: what x, kernel and the output gradient are cast to
  out: np.dtype      # the result's dtype (and the input gradient's, as oneDNN writes it)
  x_dtype: np.dtype
  kernel_dtype: np.dtype
  bias_dtype: np.dtype


def _forward(x, kernel, bias, static: _Static):
  xc, kc = x.astype(static.compute), kernel.astype(static.compute)
  out_shape = jax.eval_shape(
      lambda a, b: jax.lax.conv_general_dilated(
          a, b, static.spec.strides, static.spec.padding, rhs_dilation=static.spec.dilation,
          dimension_numbers=DIMENSIONS, feature_group_count=static.spec.groups), xc, kc).shape
  y = _call('forward', _result(out_shape, xc, static.out), xc, kc, bias.astype(jnp.float32),
            spec=static.spec)
  return y, (xc, kc)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _conv(x, kernel, bias, static: _Static):
  return _forward(x, kernel, bias, static)[0]


def _backward(static: _Static, residuals, cotangent):
  xc, kc = residuals
  dy = cotangent.astype(static.compute)
  dx = _call('backward_data', _result(xc.shape, dy, static.out), dy, kc, spec=static.spec)
  dw, db = _call('backward_weights', (_result(kc.shape, dy), _result(cotangent.shape[-1:], dy)),
                 xc, dy, spec=static.spec)
  return (dx.astype(static.x_dtype), dw.astype(static.kernel_dtype),
          db.astype(static.bias_dtype))


_conv.defvjp(lambda x, kernel, bias, static: _forward(x, kernel, bias, static), _backward)


def _vary_alike(*arrays: jax.Array) -> list[jax.Array]:
  """``arrays`` made to vary over the same manual (shard_map) axes.

  Inside ``shard_map`` a replicated kernel applied to a per-device batch gets a per-device
  gradient; a custom VJP must return it in the kernel's own type, so the kernel is first cast
  to varying, and the transpose of that cast sums the per-device gradients.
  """
  axes = [jax.typeof(a).manual_axis_type.varying for a in arrays]
  union = frozenset().union(*axes)
  return [a if own == union else jax.lax.pcast(a, tuple(sorted(union - own)), to='varying')
          for a, own in zip(arrays, axes)]


def conv2d(x: jax.Array, kernel: jax.Array, bias: jax.Array | None = None,
           spec: Spec = Spec(), *, compute_dtype=jnp.float32, out_dtype=jnp.float32
           ) -> jax.Array:
  """NHWC ``x`` convolved with HWIO ``kernel`` on oneDNN, plus ``bias``.

  ``x`` and ``kernel`` are cast to ``compute_dtype`` (float32 or bfloat16); products and the
  bias accumulate in float32, rounded once to ``out_dtype`` (float32, or bfloat16 with bf16
  operands: half the bytes for the layers after it). Gradients come back in the dtypes of
  ``x``, ``kernel`` and ``bias``. Call it where ``supports(...)`` holds (``layers.Conv``
  does); oneDNN's error otherwise.
  """
  compute, out = np.dtype(compute_dtype), np.dtype(out_dtype)
  if compute not in (np.dtype(jnp.float32), np.dtype(jnp.bfloat16)):
    raise ValueError(f'compute_dtype must be float32 or bfloat16, got {compute}')
  if out not in (np.dtype(jnp.float32), compute):
    raise ValueError(f'out_dtype must be float32 or compute_dtype, got {out}')
  if x.ndim != 4 or kernel.ndim != 4 or kernel.shape[2] * spec.groups != x.shape[-1]:
    raise ValueError(f'conv2d takes NHWC x and an HWIO kernel with C/groups input channels, '
                     f'got x {x.shape}, kernel {kernel.shape}, groups {spec.groups}')
  _library()  # registers the targets (raises Unavailable where the binding cannot load)
  if bias is None:
    bias = jnp.zeros(kernel.shape[-1], jnp.float32)
  static = _Static(spec, compute, out, np.dtype(x.dtype), np.dtype(kernel.dtype),
                   np.dtype(bias.dtype))
  return _conv(*_vary_alike(x, kernel, bias), static)


def xla_conv2d(x: jax.Array, kernel: jax.Array, bias: jax.Array | None = None,
               spec: Spec = Spec(), *, compute_dtype=jnp.float32) -> jax.Array:
  """The same convolution on XLA (for tests and benchmarks): ``compute_dtype`` operands,
  float32 accumulation and result."""
  y = jax.lax.conv_general_dilated(
      x.astype(compute_dtype), kernel.astype(compute_dtype), spec.strides, spec.padding,
      rhs_dilation=spec.dilation, dimension_numbers=DIMENSIONS,
      feature_group_count=spec.groups, preferred_element_type=jnp.float32)
  return y if bias is None else y + bias.astype(jnp.float32)
