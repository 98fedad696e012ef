"""Heatmap renderers and readers (SPEC §3), pure JAX.

Points are ``(x, y) = (column, row)`` in heatmap pixels; stacks of maps are ``(N, H, W, T)``.
Every function is jit/vmap/grad-friendly: the canvas size and the window size are static, the
points may be traced.

Two placement modes:
  * ``'official'``: the map is centred on the point rounded half to even (numpy's ``round``),
    which is what the authors' template cutting amounts to; reproduces their maps exactly.
  * ``'subpixel'``: the map is centred on the exact point (smooth in the point).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

MODES = ('official', 'subpixel')
# The authors' target sigma (4) and window (31) are in cells of the scale-0.25 canvas.
AUTHORS_SCALE = 0.25


def _check_mode(mode: str) -> None:
  if mode not in MODES:
    raise ValueError(f'mode must be one of {MODES}, got {mode!r}')


def _centres(points: jax.Array, mode: str) -> jax.Array:
  """``(N, T, 2)`` float32 centres of the maps for ``points``."""
  _check_mode(mode)
  points = jnp.asarray(points, jnp.float32)
  # jnp.round rounds half to even, like numpy (60.5 -> 60, 47.5 -> 48).
  return jnp.round(points) if mode == 'official' else points


def _offsets(centres: jax.Array, height: int, width: int) -> tuple[jax.Array, jax.Array]:
  """Column offsets ``(N, 1, W, T)`` and row offsets ``(N, H, 1, T)`` from the centres."""
  cols = jnp.arange(width, dtype=jnp.float32)
  rows = jnp.arange(height, dtype=jnp.float32)
  dx = cols[None, :, None] - centres[:, None, :, 0]  # (N, W, T)
  dy = rows[None, :, None] - centres[:, None, :, 1]  # (N, H, T)
  return dx[:, None, :, :], dy[:, :, None, :]


def distance_maps(points: jax.Array, height: int, width: int, side: int, *,
                  mode: str = 'official') -> jax.Array:
  """Observed-step input maps: distance to the point, scaled by the template's half diagonal.

  Args:
    points: ``(N, T, 2)`` points ``(x, y)`` in heatmap pixels.
    height, width: canvas size ``(H, W)``.
    side: side ``S`` of the authors' template, ``geometry.template_side(scale)``.
    mode: ``'official'`` (centre rounded half to even) or ``'subpixel'``.

  Returns:
    ``(N, H, W, T)`` float32, value ``||(j, i) - c|| / D * 2`` with ``D = sqrt(2) * (S // 2)``.
  """
  dx, dy = _offsets(_centres(points, mode), height, width)
  half_diagonal = math.sqrt(2.0) * (side // 2)
  return jnp.sqrt(dx * dx + dy * dy) * (2.0 / half_diagonal)


def gaussian_maps(points: jax.Array, height: int, width: int, *, sigma: float = 4.0,
                  kernel_size: int = 31, mode: str = 'official') -> jax.Array:
  """Ground-truth future maps: a Gaussian kernel that sums to 1, cut to a square window.

  The window is ``kernel_size`` pixels wide around the rounded point and the map is zero
  outside it (and outside the canvas: a kernel at the border is clipped, not renormalised).
  In ``'subpixel'`` mode the Gaussian is centred on the exact point and normalised over the
  same window, so both modes agree on integer points.

  Args:
    points: ``(N, T, 2)`` points ``(x, y)`` in heatmap pixels.
    height, width: canvas size ``(H, W)``.
    sigma: standard deviation in pixels.
    kernel_size: odd window side.
    mode: ``'official'`` or ``'subpixel'``.

  Returns:
    ``(N, H, W, T)`` float32 maps.
  """
  if kernel_size % 2 != 1:
    raise ValueError(f'kernel_size must be odd, got {kernel_size}')
  centres = _centres(points, mode)
  window = jnp.round(jnp.asarray(points, jnp.float32))
  half = kernel_size // 2

  def profile(size: int, axis: int) -> jax.Array:
    """Normalised 1-D Gaussian along one axis, ``(N, size, T)``, zero outside the window."""
    coords = jnp.arange(size, dtype=jnp.float32)[None, :, None]
    centre = centres[:, None, :, axis]
    inside = jnp.abs(coords - window[:, None, :, axis]) <= half
    values = jnp.where(inside, jnp.exp(-0.5 * ((coords - centre) / sigma) ** 2), 0.0)
    # The full window's sum, also for windows that stick out of the canvas.
    taps = jnp.arange(-half, half + 1, dtype=jnp.float32)[None, :, None]
    window_taps = window[:, None, :, axis] + taps - centre
    norm = jnp.sum(jnp.exp(-0.5 * (window_taps / sigma) ** 2), axis=1, keepdims=True)
    return values / norm

  gx = profile(width, 0)  # (N, W, T)
  gy = profile(height, 1)  # (N, H, T)
  return gy[:, :, None, :] * gx[:, None, :, :]


def target_size(sigma: float, kernel_size: int, scale: float, *, physical: bool
                ) -> tuple[float, int]:
  """Gaussian-target sigma and window side (in cells of the canvas at ``scale``).

  With ``physical``, ``sigma`` and ``kernel_size`` are read as cells of the authors'
  scale-0.25 canvas and scaled by ``scale / 0.25``, so the target covers the same original
  pixels at every scale (sigma 4 = 16 px; at scale 1/16 sigma 1 cell and a 7-cell window).
  The window becomes the nearest odd side, at least 1. Without ``physical`` both are returned
  as given (the authors' behaviour at any scale).
  """
  if kernel_size % 2 != 1:
    raise ValueError(f'kernel_size must be odd, got {kernel_size}')
  if not sigma > 0:
    raise ValueError(f'sigma must be positive, got {sigma}')
  if not physical:
    return float(sigma), int(kernel_size)
  factor = scale / AUTHORS_SCALE
  return float(sigma) * factor, max(1, 2 * round((kernel_size * factor - 1) / 2) + 1)


def soft_argmax(logits: jax.Array) -> jax.Array:
  """Spatial soft-argmax: expected ``(x, y)`` under the softmax over all pixels of a channel.

  Args:
    logits: ``(N, H, W, C)``.

  Returns:
    ``(N, C, 2)`` float32 ``(x, y)`` with x the column index and y the row index.
  """
  n, h, w, c = logits.shape
  probs = jax.nn.softmax(logits.astype(jnp.float32).reshape(n, h * w, c), axis=1)
  probs = probs.reshape(n, h, w, c)
  x = jnp.einsum('nhwc,w->nc', probs, jnp.arange(w, dtype=jnp.float32))
  y = jnp.einsum('nhwc,h->nc', probs, jnp.arange(h, dtype=jnp.float32))
  return jnp.stack([x, y], axis=-1)


def avg_pool(x: jax.Array, factor: int) -> jax.Array:
  """Average pool ``(N, H, W, C)`` by ``factor`` (window = stride, remainders dropped)."""
  if factor == 1:
    return x
  return jax.lax.reduce_window(x, 0.0, jax.lax.add, (1, factor, factor, 1),
                               (1, factor, factor, 1), 'VALID') / (factor * factor)


def pool_pyramid(goal_map: jax.Array, levels: int = 6) -> list[jax.Array]:
  """The goal map at every encoder level.

  Args:
    goal_map: ``(N, H, W, 1)`` full-resolution map.
    levels: number of levels.

  Returns:
    ``levels`` arrays ``(N, H / 2^i, W / 2^i, 1)``, average pools by 1, 2, ..., 2^(levels-1).
  """
  return [avg_pool(goal_map, 2 ** i) for i in range(levels)]
