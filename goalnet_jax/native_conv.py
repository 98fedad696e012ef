"""Stride-1 'SAME' 3x3 and 1x1 convolutions on Intel AMX tiles, through ``jax.ffi``.

``conv2d(x, kernel, bias)`` is an NHWC convolution with bfloat16 inputs and weights, float32
accumulation and a float32 result, differentiable (``jax.custom_vjp``) and usable under ``jit``,
``grad`` and ``vmap``. XLA:CPU runs bf16 dots on the AMX matrix units but not its convolutions;
this module runs them as implicit GEMMs on AMX tiles (``csrc/tile_conv.cc``):

* forward: 16-pixel x 32-channel A tiles loaded straight from the zero-padded NHWC input (rows
  of the padded width flattened, so a tile never depends on the image width), weights packed
  per tap in bf16 pairs, 2x2 blocks of 16x16 float32 accumulator tiles;
* input gradient: the same kernel on the output gradient, with the weights flipped and their
  in/out channels swapped;
* weight gradient: a GEMM over pixels on the same tiles (``weight_grad='native'``), or XLA dots
  with bf16 operands and float32 accumulation, one per tap (``weight_grad='dot'``);
* bias gradient: XLA's (the bias is added outside the custom call).

The incoming output gradient is rounded to bfloat16 before both backward products, as
``torch.autocast`` does. Channel counts are padded inside the call to 32 (inputs) and 16
(outputs), so every channel count runs natively; the padding is work: 1 output channel costs as
much as 16, 33 input channels as much as 64.

Backends (argument ``backend`` or environment variable ``GOALNET_NATIVE_CONV``):

* ``'auto'`` (default): ``'amx'`` where it works, else ``'xla'``;
* ``'amx'``: needs Linux on x86-64, ``amx_tile`` and ``amx_bf16`` in /proc/cpuinfo, a C++17
  compiler (``$CXX`` or ``c++``) and the kernel's permission for tile data
  (``arch_prctl(ARCH_REQ_XCOMP_PERM)``, asked once per process);
* ``'emulated'``: the same kernel with the tile instructions emulated in C++: slow, for testing
  the kernel on machines without AMX;
* ``'xla'``: ``lax.conv_general_dilated`` with the same bf16 inputs and float32 accumulation.

A backend that cannot be used falls back to ``'xla'`` with one logged line saying why; nothing
here raises because a machine lacks AMX or a compiler.

The library is compiled lazily, on first use, into ``$GOALNET_NATIVE_CACHE`` (default
``~/.cache/goalnet_jax``) under a name keyed by the hash of the source, the compiler flags, the
compiler's version and jaxlib's version. Not at ``pip install`` time, because: the package stays
pure Python (one wheel for every machine, ``pip install -e .`` unchanged and unable to fail on
a compiler); the build happens on the machine that runs it, after its CPU check, so no machine
compiles what it cannot run; and an edited source or a new jaxlib (whose FFI headers the library
is built against) rebuilds by itself. The first call pays about 10 s of compilation.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import pathlib
import platform
import shutil
import subprocess
import tempfile
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np

logger = logging.getLogger(__name__)

BACKENDS = ('auto', 'amx', 'emulated', 'xla')
WEIGHT_GRADS = ('native', 'dot')
BACKEND_ENV = 'GOALNET_NATIVE_CONV'
CACHE_ENV = 'GOALNET_NATIVE_CACHE'
KERNEL_SIZES = (1, 3)
SOURCE = pathlib.Path(__file__).with_name('csrc') / 'tile_conv.cc'

# Tile geometry of csrc/tile_conv.cc.
IN_CHANNEL_MULTIPLE = 32   # K of one A-tile row (32 bf16 = 64 bytes)
OUT_CHANNEL_MULTIPLE = 16  # columns of one float32 accumulator tile
PIXEL_BLOCK = 32           # output pixels per step (two 16-row A tiles)

COMPILE_FLAGS = ('-std=c++17', '-O3', '-shared', '-fPIC')
BACKEND_FLAGS = {
    'amx': ('-march=sapphirerapids', '-DGOALNET_TILE_AMX=1'),
    # Built and run on this machine only (the cache key holds the CPU flags): -march=native
    # gives the emulation hardware FMAs and vectors.
    'emulated': ('-march=native', '-DGOALNET_TILE_AMX=0'),
}
FORWARD_TARGET = 'goalnet_tile_conv_forward_{}'
WEIGHT_GRAD_TARGET = 'goalnet_tile_conv_weight_grad_{}'


class Unavailable(Exception):
  """A native backend cannot run here; the message says why."""


def _round_up(value: int, multiple: int) -> int:
  return -(-value // multiple) * multiple


def _cpu_flags() -> set[str]:
  try:
    with open('/proc/cpuinfo') as cpuinfo:
      for line in cpuinfo:
        if line.startswith('flags'):
          return set(line.split(':', 1)[1].split())
  except OSError:
    pass
  return set()


def _compiler() -> str:
  compiler = os.environ.get('CXX', 'c++')
  path = shutil.which(compiler)
  if path is None:
    raise Unavailable(f'no C++ compiler ({compiler!r} not on PATH; set CXX)')
  return path


def _cache_dir() -> pathlib.Path:
  default = pathlib.Path(os.environ.get('XDG_CACHE_HOME', pathlib.Path.home() / '.cache'))
  return pathlib.Path(os.environ.get(CACHE_ENV, default / 'goalnet_jax'))


def _build(backend: str) -> pathlib.Path:
  """The compiled library of ``backend``, built into the cache unless already there."""
  compiler = _compiler()
  include = jax.ffi.include_dir()
  flags = (*COMPILE_FLAGS, *BACKEND_FLAGS[backend])
  try:
    version = subprocess.run([compiler, '--version'], capture_output=True, text=True).stdout
  except OSError as error:
    raise Unavailable(f'cannot run the C++ compiler {compiler}: {error}') from error
  key = hashlib.sha256()
  for part in (SOURCE.read_bytes(), ' '.join(flags).encode(), version.encode(),
               jaxlib.__version__.encode(), ' '.join(sorted(_cpu_flags())).encode()):
    key.update(part)
  library = _cache_dir() / f'tile_conv_{backend}_{key.hexdigest()[:16]}.so'
  if library.exists():
    return library
  try:
    library.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=library.parent) as scratch:
      built = pathlib.Path(scratch) / library.name
      result = subprocess.run([compiler, *flags, '-I', include, str(SOURCE), '-o', str(built)],
                              capture_output=True, text=True)
      if result.returncode != 0:
        last = (result.stderr.strip().splitlines() or ['(no output)'])[-1]
        raise Unavailable(f'compiling {SOURCE.name} failed: {last}')
      os.replace(built, library)  # atomic: concurrent first uses never load a partial file
  except OSError as error:
    raise Unavailable(f'cannot build into {library.parent}: {error}') from error
  return library


def _check_amx_cpu() -> None:
  if platform.system() != 'Linux' or platform.machine() not in ('x86_64', 'AMD64'):
    raise Unavailable(f'AMX needs Linux on x86-64, this is {platform.system()} '
                      f'{platform.machine()}')
  missing = {'amx_tile', 'amx_bf16'} - _cpu_flags()
  if missing:
    raise Unavailable(f'this CPU has no {" / ".join(sorted(missing))} (/proc/cpuinfo flags)')


@functools.cache
def _load(backend: str) -> None:
  """Build, load and register ``backend``'s FFI targets; raises ``Unavailable``."""
  if backend == 'amx':
    _check_amx_cpu()
  path = _build(backend)
  try:
    library = ctypes.CDLL(str(path))
  except OSError as error:
    raise Unavailable(f'cannot load {path}: {error}') from error
  refused = library.goalnet_tile_conv_prepare()
  if refused:
    raise Unavailable(f'Linux refused AMX tile data (arch_prctl: {os.strerror(refused)})')
  jax.ffi.register_ffi_target(FORWARD_TARGET.format(backend),
                              jax.ffi.pycapsule(library.GoalnetTileConvForward), platform='cpu')
  jax.ffi.register_ffi_target(WEIGHT_GRAD_TARGET.format(backend),
                              jax.ffi.pycapsule(library.GoalnetTileConvWeightGrad),
                              platform='cpu')


def resolve_backend(requested: str | None = None) -> str:
  """The backend that runs for ``requested`` (None: ``$GOALNET_NATIVE_CONV`` or ``'auto'``)."""
  return _resolve(requested or os.environ.get(BACKEND_ENV, 'auto'))


@functools.cache
def _resolve(requested: str) -> str:
  if requested not in BACKENDS:
    raise ValueError(f'{BACKEND_ENV} / backend must be one of {BACKENDS}, got {requested!r}')
  if requested == 'xla':
    return 'xla'
  native = 'amx' if requested == 'auto' else requested
  try:
    _load(native)
  except Exception as error:  # noqa: BLE001 -- a missing fast path must never stop the model
    reason = error if isinstance(error, Unavailable) else f'{type(error).__name__}: {error}'
    log = logger.info if requested == 'auto' else logger.warning
    log('native convolution %r unavailable, using XLA convolutions: %s', native, reason)
    return 'xla'
  return native


def available() -> bool:
  """Whether ``conv2d`` runs natively here: a native backend resolves and JAX runs on the CPU
  (the custom calls are CPU-only; a model on an accelerator keeps XLA's convolutions)."""
  return jax.default_backend() == 'cpu' and resolve_backend() != 'xla'


class _Config(NamedTuple):
  """The static (non-differentiable) part of a native convolution call."""
  backend: str
  threads: int
  weight_grad: str
  x_dtype: np.dtype
  kernel_dtype: np.dtype


# ------------------------------------------------------------------------------------ layouts

class _Geometry(NamedTuple):
  size: int            # kernel size (1 or 3)
  height: int
  width: int
  padded_width: int    # width + size - 1: the row pitch of the flattened input
  flat_pixels: int     # output pixels computed on the padded-width grid, a PIXEL_BLOCK multiple
  rows: int            # padded input rows (each padded_width pixels)


def _geometry(size: int, height: int, width: int) -> _Geometry:
  padded_width = width + size - 1
  flat_pixels = _round_up(height * padded_width, PIXEL_BLOCK)
  # The last tile at the last tap reads flat_pixels - 1 + (size - 1) * (padded_width + 1).
  needed = flat_pixels + (size - 1) * (padded_width + 1)
  return _Geometry(size, height, width, padded_width, flat_pixels,
                   -(-needed // padded_width))


def _input_rows(x: jax.Array, g: _Geometry) -> jax.Array:
  """bf16 (N, H, W, C) -> (N, rows * padded_width, C rounded up to 32), zero padded."""
  pad = (g.size - 1) // 2
  channels = _round_up(x.shape[-1], IN_CHANNEL_MULTIPLE)
  padded = jnp.pad(x, ((0, 0), (pad, g.rows - g.height - pad), (pad, pad),
                       (0, channels - x.shape[-1])))
  return padded.reshape(x.shape[0], g.rows * g.padded_width, channels)


def _pack_weights(kernel: jax.Array) -> jax.Array:
  """bf16 (k, k, C, O) -> (k*k, C/32, O/16, 16, 32): B tiles of input-channel pairs."""
  size, _, in_channels, out_channels = kernel.shape
  cp = _round_up(in_channels, IN_CHANNEL_MULTIPLE)
  op = _round_up(out_channels, OUT_CHANNEL_MULTIPLE)
  padded = jnp.pad(kernel, ((0, 0), (0, 0), (0, cp - in_channels), (0, op - out_channels)))
  tiles = padded.reshape(size * size, cp // 32, 16, 2, op // 16, 16)
  return tiles.transpose(0, 1, 4, 2, 5, 3).reshape(size * size, cp // 32, op // 16, 16, 32)


def _output_grad_pairs(dy: jax.Array, g: _Geometry) -> jax.Array:
  """bf16 (N, H, W, O) -> (N, flat_pixels / 2, O rounded up to 16, 2): pixel pairs on the
  padded-width grid, zero at the columns past the image."""
  n, _, _, out_channels = dy.shape
  op = _round_up(out_channels, OUT_CHANNEL_MULTIPLE)
  grid = jnp.pad(dy, ((0, 0), (0, 0), (0, g.padded_width - g.width), (0, op - out_channels)))
  flat = grid.reshape(n, g.height * g.padded_width, op)
  flat = jnp.pad(flat, ((0, 0), (0, g.flat_pixels - flat.shape[1]), (0, 0)))
  return flat.reshape(n, g.flat_pixels // 2, 2, op).transpose(0, 1, 3, 2)


# ----------------------------------------------------------------------------------- FFI calls

def _result_type(shape: tuple[int, ...], data: jax.Array):
  """A float32 result on the data operand's mesh, varying over the manual (shard_map) axes
  that operand varies over, unsharded within them."""
  aval = jax.typeof(data)
  sharding = aval.sharding.update(spec=jax.sharding.PartitionSpec(*[None] * len(shape)))
  return aval.update(shape=shape, dtype=jnp.float32, sharding=sharding)


def _forward_call(rows: jax.Array, packed: jax.Array, g: _Geometry, out_channels: int,
                  config: _Config) -> jax.Array:
  out_type = _result_type((rows.shape[0], g.height, g.width, out_channels), rows)
  call = jax.ffi.ffi_call(FORWARD_TARGET.format(config.backend), out_type,
                          vmap_method='expand_dims')
  return call(rows, packed, kernel=np.int64(g.size), threads=np.int64(config.threads))


def _weight_grad(rows: jax.Array, dy: jax.Array, g: _Geometry, in_channels: int,
                 config: _Config) -> jax.Array:
  """float32 (k, k, C, O) weight gradient from the padded input rows and bf16 dy."""
  out_channels = dy.shape[-1]
  if config.weight_grad == 'dot':
    image = rows.reshape(rows.shape[0], g.rows, g.padded_width, rows.shape[-1])
    taps = [jnp.einsum('nhwc,nhwo->co',
                       image[:, ty:ty + g.height, tx:tx + g.width, :in_channels], dy,
                       preferred_element_type=jnp.float32)
            for ty in range(g.size) for tx in range(g.size)]
    return jnp.stack(taps).reshape(g.size, g.size, in_channels, out_channels)
  pairs = _output_grad_pairs(dy, g)
  channels = rows.shape[-1]
  out_type = _result_type((g.size * g.size, channels, pairs.shape[2]), pairs)
  call = jax.ffi.ffi_call(WEIGHT_GRAD_TARGET.format(config.backend), out_type,
                          vmap_method='expand_dims')
  grad = call(rows.transpose(0, 2, 1), pairs, kernel=np.int64(g.size),
              width=np.int64(g.width), threads=np.int64(config.threads))
  return grad.reshape(g.size, g.size, channels, -1)[:, :, :in_channels, :out_channels]


def _native_forward(x: jax.Array, kernel: jax.Array, config: _Config):
  xb, wb = x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16)
  g = _geometry(kernel.shape[0], x.shape[1], x.shape[2])
  rows = _input_rows(xb, g)
  out = _forward_call(rows, _pack_weights(wb), g, kernel.shape[-1], config)
  return out, (rows, wb)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _native_conv(x: jax.Array, kernel: jax.Array, config: _Config) -> jax.Array:
  return _native_forward(x, kernel, config)[0]


def _native_conv_bwd(config: _Config, residuals, cotangent: jax.Array):
  rows, wb = residuals
  size, _, in_channels, _ = wb.shape
  height, width = cotangent.shape[1:3]
  g = _geometry(size, height, width)
  dy = cotangent.astype(jnp.bfloat16)
  # dx[p] = sum_t dy[p - off_t] W[t]^T: the forward kernel with the taps reversed.
  flipped = wb[::-1, ::-1].transpose(0, 1, 3, 2)
  dx = _forward_call(_input_rows(dy, g), _pack_weights(flipped), g, in_channels, config)
  dw = _weight_grad(rows, dy, g, in_channels, config)
  return dx.astype(config.x_dtype), dw.astype(config.kernel_dtype)


_native_conv.defvjp(_native_forward, _native_conv_bwd)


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


def xla_conv2d(x: jax.Array, kernel: jax.Array) -> jax.Array:
  """The reference path: XLA's convolution with the same bf16 inputs, float32 accumulation."""
  return jax.lax.conv_general_dilated(
      x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16), (1, 1), 'SAME',
      dimension_numbers=('NHWC', 'HWIO', 'NHWC'), preferred_element_type=jnp.float32)


def conv2d(x: jax.Array, kernel: jax.Array, bias: jax.Array | None = None, *,
           backend: str | None = None, threads: int = 0,
           weight_grad: str = 'native') -> jax.Array:
  """Stride-1 'SAME' convolution of NHWC ``x`` with HWIO ``kernel`` (1x1 or 3x3), float32 out.

  ``x`` and ``kernel`` are rounded to bfloat16; products accumulate in float32. ``threads``:
  workers on XLA's intra-op pool (0: all of them). ``weight_grad``: ``'native'`` (AMX tiles) or
  ``'dot'`` (XLA dots). Gradients come back in the dtypes of ``x`` and ``kernel``.
  """
  if weight_grad not in WEIGHT_GRADS:
    raise ValueError(f'weight_grad must be one of {WEIGHT_GRADS}, got {weight_grad!r}')
  size = kernel.shape[0]
  if (x.ndim != 4 or kernel.ndim != 4 or kernel.shape[1] != size or size not in KERNEL_SIZES
      or kernel.shape[2] != x.shape[-1]):
    raise ValueError(f'conv2d takes NHWC x and a square 1x1/3x3 HWIO kernel with matching '
                     f'channels, got x {x.shape} and kernel {kernel.shape}')
  resolved = resolve_backend(backend)
  if resolved == 'xla':
    out = xla_conv2d(x, kernel)
  else:
    config = _Config(resolved, int(threads), weight_grad, np.dtype(x.dtype),
                     np.dtype(kernel.dtype))
    out = _native_conv(*_vary_alike(x, kernel), config)
  return out if bias is None else out + bias.astype(jnp.float32)
