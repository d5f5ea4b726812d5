"""Pinhole camera geometry: projection, back-projection, induced flow, warping.

Conventions (the project's, restated in the README):

* Pixel ``(i, j)`` (row, column) has its centre at ``(x, y) = (j, i)``, OpenCV's
  convention; pixel coordinates are stored in ``(x, y)`` order.
* ``K`` is a 3x3 pinhole matrix without distortion; depth is the ``z`` coordinate
  along the optical axis, not the ray length.
* ``T = [R | t]`` (4x4) maps reference-camera points to source-camera points,
  ``X_s = R X_r + t`` (``T_0to1`` of the SuperGlue pairs files).
* Flow ``Y_{r->s}`` is ``(H, W, 2)`` in pixels, ``(dx, dy)``: ``p_s = p_r + Y(p_r)``.

The induced flow is the paper's Eq. 2::

    p_s ~ K_s (R Z_r(p_r) K_r^{-1} [p_r; 1] + t),    Y_ind(p_r) = p_s - p_r.

Every function is pure ``jax.numpy``: jit, vmap and grad safe, float32 or float64.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

#: Smallest depth (camera z) treated as "in front of the camera". Points closer than
#: this are flagged invalid and their projection is computed with a guarded divisor so
#: that neither values nor gradients become NaN.
MIN_DEPTH = 1e-4


def pixel_grid(height: int, width: int, dtype=jnp.float32) -> jnp.ndarray:
    """Pixel-centre coordinates ``(H, W, 2)`` in ``(x, y)`` order: ``grid[i, j] = (j, i)``."""
    ys, xs = jnp.meshgrid(jnp.arange(height, dtype=dtype), jnp.arange(width, dtype=dtype), indexing="ij")
    return jnp.stack([xs, ys], axis=-1)


def backproject(K: jnp.ndarray, pixels: jnp.ndarray, depth: jnp.ndarray) -> jnp.ndarray:
    """3D points ``X = depth * K^{-1} [x, y, 1]`` for pixels ``(..., 2)`` and depths ``(...)``."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    skew = K[0, 1]
    y_n = (pixels[..., 1] - cy) / fy
    x_n = (pixels[..., 0] - cx - skew * y_n) / fx
    return jnp.stack([x_n * depth, y_n * depth, depth], axis=-1)


def project(K: jnp.ndarray, points: jnp.ndarray, min_depth: float = MIN_DEPTH):
    """Project camera-frame points ``(..., 3)``; returns ``(pixels (..., 2), in_front (...))``.

    Points with ``z <= min_depth`` are reported by ``in_front = False``; their pixel is
    computed with the divisor replaced by 1 (the "double where" guard), so it is finite
    and its gradient is finite too. Callers must mask them out.
    """
    z = points[..., 2]
    in_front = z > min_depth
    z_safe = jnp.where(in_front, z, jnp.ones_like(z))
    x_n = points[..., 0] / z_safe
    y_n = points[..., 1] / z_safe
    u = K[0, 0] * x_n + K[0, 1] * y_n + K[0, 2]
    v = K[1, 1] * y_n + K[1, 2]
    return jnp.stack([u, v], axis=-1), in_front


def transform_points(T: jnp.ndarray, points: jnp.ndarray) -> jnp.ndarray:
    """Apply a 4x4 rigid transform to points ``(..., 3)``: ``R X + t``."""
    return points @ T[:3, :3].T + T[:3, 3]


def in_image(pixels: jnp.ndarray, height: int, width: int) -> jnp.ndarray:
    """True where a pixel position lies inside an image of that size.

    With pixel centres at integer coordinates the image covers
    ``[-0.5, W - 0.5) x [-0.5, H - 0.5)``.
    """
    x, y = pixels[..., 0], pixels[..., 1]
    return (x >= -0.5) & (x < width - 0.5) & (y >= -0.5) & (y < height - 0.5)


def induced_targets(T: jnp.ndarray, K_r: jnp.ndarray, K_s: jnp.ndarray, pixels: jnp.ndarray, depth: jnp.ndarray,
                    source_size: tuple[int, int], min_depth: float = MIN_DEPTH):
    """Where reference ``pixels`` ``(..., 2)`` at ``depth`` ``(...)`` land in the source image (Eq. 2).

    ``pi(K_s (R z K_r^{-1} [p; 1] + t))`` for ``T = [R | t]`` (reference to source).

    Returns:
      ``(targets (..., 2), valid (...))`` where ``valid`` is False for a depth at or below
      ``min_depth``, a point behind the source camera, or a target outside the source
      image of size ``source_size = (H_s, W_s)``.
    """
    targets, in_front = project(K_s, transform_points(T, backproject(K_r, pixels, depth)), min_depth)
    return targets, in_front & (depth > min_depth) & in_image(targets, *source_size)


def induced_flow(T: jnp.ndarray, K_r: jnp.ndarray, K_s: jnp.ndarray, depth_r: jnp.ndarray,
                 source_size: tuple[int, int] | None = None, min_depth: float = MIN_DEPTH):
    """Flow induced by pose ``T`` (reference to source) and reference depth (Eq. 2).

    Args:
      T: ``(4, 4)`` reference-to-source transform.
      K_r, K_s: ``(3, 3)`` intrinsics of the reference and source images.
      depth_r: ``(H, W)`` reference depth (z).
      source_size: ``(H_s, W_s)`` of the source image for the validity mask; defaults
        to the reference size.

    Returns:
      ``(flow (H, W, 2), valid (H, W))``: :func:`induced_targets` of the pixel grid,
      minus the grid.
    """
    height, width = depth_r.shape
    grid = pixel_grid(height, width, depth_r.dtype)
    targets, valid = induced_targets(T, K_r, K_s, grid, depth_r,
                                     source_size if source_size is not None else (height, width), min_depth)
    return targets - grid, valid


def triangulate_depth(T: jnp.ndarray, K_a: jnp.ndarray, K_b: jnp.ndarray, pixels_a: jnp.ndarray,
                      pixels_b: jnp.ndarray, min_depth: float = MIN_DEPTH, max_depth: float = 1e4,
                      fallback: float = 1.0) -> jnp.ndarray:
    """Depth in camera ``a`` of each correspondence ``pixels_a <-> pixels_b`` under a known pose.

    ``T`` maps camera ``a`` to camera ``b``. With the ray ``x = K_a^{-1} [p_a; 1]``,
    ``a = K_b R x`` and ``b = K_b t``, the projection of depth ``Z`` is
    ``(Z a_xy + b_xy) / (Z a_z + b_z)``; setting it to ``q = p_b`` gives two equations
    linear in ``Z``, ``Z (a_xy - q a_z) = q b_z - b_xy``, solved in the least-squares sense::

        Z = sum((a_xy - q a_z) * (q b_z - b_xy)) / sum((a_xy - q a_z)^2)

    (the algebraic error, which equals the reprojection error's minimiser when ``q`` lies
    on the epipolar line). A negative or non-finite ``Z`` (the pair disagrees with ``T``),
    or a pair without parallax, gives ``fallback``; the rest is clipped to
    ``[min_depth, max_depth]`` in the unit of ``t``. ``pixels_*`` are ``(..., 2)``; the
    result has shape ``(...)``.
    """
    rays = backproject(K_a, pixels_a, jnp.ones(pixels_a.shape[:-1], pixels_a.dtype))
    a = rays @ (K_b @ T[:3, :3]).T
    b = K_b @ T[:3, 3]
    u = a[..., :2] - pixels_b * a[..., 2:3]
    v = pixels_b * b[2] - b[:2]
    denominator = jnp.sum(u * u, axis=-1)
    has_parallax = denominator > 0
    depth = jnp.sum(u * v, axis=-1) / jnp.where(has_parallax, denominator, 1.0)
    ok = has_parallax & jnp.isfinite(depth) & (depth > 0)
    return jnp.where(ok, jnp.clip(depth, min_depth, max_depth), fallback)


def scale_intrinsics(K, old_size: tuple[int, int], new_size: tuple[int, int]):
    """Intrinsics after resizing an image from ``(W, H)`` to ``(W', H')``.

    Row 0 of ``K`` scales by ``W'/W`` and row 1 by ``H'/H`` (the pairs-file rule). Works
    on numpy or JAX arrays and returns the same kind.
    """
    (w, h), (w_new, h_new) = old_size, new_size
    scale = np.array([[w_new / w], [h_new / h], [1.0]], dtype=K.dtype)
    return K * scale


def bilinear_sample(image: jnp.ndarray, pixels: jnp.ndarray):
    """Sample ``image`` ``(H, W, C)`` or ``(H, W)`` at ``pixels`` ``(..., 2)`` (x, y), bilinearly.

    Returns ``(values (..., C) or (...), inside (...))``; ``inside`` is False where any of
    the sample lies outside ``[0, W-1] x [0, H-1]`` (such values are clamped to the border
    and must be masked by the caller). Differentiable with respect to the image and to
    the sample positions.
    """
    height, width = image.shape[:2]
    x, y = pixels[..., 0], pixels[..., 1]
    x0f, y0f = jnp.floor(x), jnp.floor(y)
    ax, ay = x - x0f, y - y0f
    inside = (x >= 0) & (y >= 0) & (x <= width - 1) & (y <= height - 1)
    x0 = jnp.clip(x0f.astype(jnp.int32), 0, width - 1)
    y0 = jnp.clip(y0f.astype(jnp.int32), 0, height - 1)
    x1 = jnp.clip(x0 + 1, 0, width - 1)
    y1 = jnp.clip(y0 + 1, 0, height - 1)
    if image.ndim == 3:
        ax, ay = ax[..., None], ay[..., None]
    top = image[y0, x0] * (1 - ax) + image[y0, x1] * ax
    bottom = image[y1, x0] * (1 - ax) + image[y1, x1] * ax
    return top * (1 - ay) + bottom * ay, inside


def warp_image(image_s: jnp.ndarray, flow_r2s: jnp.ndarray):
    """Warp the source image into the reference frame: ``out(p) = I_s(p + Y(p))``.

    Returns ``(warped (H, W, C), inside (H, W))``.
    """
    height, width = flow_r2s.shape[:2]
    return bilinear_sample(image_s, pixel_grid(height, width, flow_r2s.dtype) + flow_r2s)
