"""Sampling a feature map at sub-pixel positions with zero padding (PyTorch's ``grid_sample``).

Positions ``(u, v)`` are in the map's own pixels, pixel ``(i, j)`` centred at
``(u, v) = (j, i)``. A sample is a weighted sum of map values at integer taps around it;
taps outside the map contribute zero (``padding_mode="zeros"``), so samples near the
border fade towards zero instead of being clamped. Modes, with ``t = u - floor(u)``:

* ``nearest``: the tap ``round(u)``, rounding halves to even (``nearbyint``);
* ``bilinear``: taps ``floor(u) + {0, 1}`` with weights ``1 - t, t``;
* ``bicubic``: taps ``floor(u) + {-1, 0, 1, 2}`` with Keys' cubic convolution weights,
  ``A = -0.75``: ``W(d) = (A + 2)|d|^3 - (A + 3)|d|^2 + 1`` for ``|d| <= 1`` and
  ``A|d|^3 - 5A|d|^2 + 8A|d| - 4A`` for ``1 < |d| < 2``.

The two axes are separable: the sample is ``sum_a sum_b w_a(v) w_b(u) map[v_a, u_b]``.
"""

from __future__ import annotations

import jax.numpy as jnp

#: Keys' cubic convolution parameter used by PyTorch.
CUBIC_A = -0.75


def _cubic_weights(t: jnp.ndarray) -> jnp.ndarray:
    """``(..., 4)`` weights of the taps ``floor(u) - 1 .. floor(u) + 2`` for the fraction ``t``."""
    a = CUBIC_A

    def near(d):  # |d| <= 1
        return ((a + 2) * d - (a + 3)) * d * d + 1

    def far(d):  # 1 < |d| < 2
        return ((a * d - 5 * a) * d + 8 * a) * d - 4 * a

    return jnp.stack([far(t + 1), near(t), near(1 - t), far(2 - t)], axis=-1)


def _taps_and_weights(u: jnp.ndarray, mode: str) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Integer taps ``(..., k)`` and their weights ``(..., k)`` along one axis."""
    if mode == "nearest":
        return jnp.round(u).astype(jnp.int32)[..., None], jnp.ones(u.shape + (1,), u.dtype)
    base = jnp.floor(u)
    t = u - base
    if mode == "bilinear":
        return base.astype(jnp.int32)[..., None] + jnp.arange(2), jnp.stack([1 - t, t], axis=-1)
    if mode == "bicubic":
        return base.astype(jnp.int32)[..., None] + jnp.arange(-1, 3), _cubic_weights(t)
    raise ValueError(f"unknown sampling mode {mode!r} (nearest, bilinear, bicubic)")


def sample_zero_padded(feature_map: jnp.ndarray, u: jnp.ndarray, v: jnp.ndarray, mode: str) -> jnp.ndarray:
    """``feature_map`` ``(H, W, C)`` sampled at ``(u, v)`` ``(N,)`` map pixels: ``(N, C)`` (module docstring)."""
    height, width = feature_map.shape[:2]
    columns, column_weights = _taps_and_weights(u, mode)  # (N, k)
    rows, row_weights = _taps_and_weights(v, mode)
    column_weights = jnp.where((columns >= 0) & (columns < width), column_weights, 0)
    row_weights = jnp.where((rows >= 0) & (rows < height), row_weights, 0)
    values = feature_map[jnp.clip(rows, 0, height - 1)[:, :, None], jnp.clip(columns, 0, width - 1)[:, None, :]]
    weights = row_weights[:, :, None] * column_weights[:, None, :]  # (N, k, k)
    return jnp.einsum("nab,nabc->nc", weights, values)
