"""Correspondences from dense flow: the grid sample for RANSAC, and the dense mask.

The paper's mask (Sec. III-B) keeps a pixel when its confidence is at least ``gamma``
*and* it is an inlier of the RANSAC essential matrix::

    m(p) = [c(p) >= gamma] * [d_sampson(p, p + Y(p); E)^2 < tau^2]

RANSAC itself runs on a sample drawn from a ``rows x cols`` grid of cells: in each cell,
among the pixels with ``c >= gamma`` whose flow target lies inside the other image, those
at or above the cell's ``quantile`` of confidence are kept and at most ``per_cell`` of them
drawn at random. The grid spreads the sample over the image, so a textured corner cannot
dominate the estimate; the quantile keeps only the best pixels of each cell.

Pixel ``(i, j)`` has its centre at ``(x, y) = (j, i)``; flow is ``(dx, dy)``.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from dtvsfm_jax.pose.essential import essential_from_pose, normalise_pixels, sampson_error_px
from dtvsfm_jax.geometry import in_image, pixel_grid


def sample_grid_correspondences(flow: np.ndarray, confidence: np.ndarray, gamma: float, grid_cells: tuple[int, int],
                                quantile: float, per_cell: int, rng: np.random.Generator):
    """Draw confident correspondences cell by cell (module docstring).

    Args:
      flow: ``(H, W, 2)`` flow from this image to the other (same size).
      confidence: ``(H, W)`` in ``[0, 1]``.

    Returns:
      ``(points_from (M, 2), points_to (M, 2), confidence (M,))`` float32, ``M`` at most
      ``rows * cols * per_cell``.
    """
    flow = np.asarray(flow, dtype=np.float32)
    confidence = np.asarray(confidence, dtype=np.float32)
    height, width = confidence.shape
    grid = np.asarray(pixel_grid(height, width))
    targets = grid + flow
    usable = (confidence >= gamma) & np.asarray(in_image(targets, height, width)) & np.all(np.isfinite(flow), axis=-1)
    rows, cols = grid_cells
    row_edges = np.linspace(0, height, rows + 1).astype(int)
    col_edges = np.linspace(0, width, cols + 1).astype(int)
    chosen = []
    for r in range(rows):
        for c in range(cols):
            rows_in, cols_in = np.nonzero(usable[row_edges[r]:row_edges[r + 1], col_edges[c]:col_edges[c + 1]])
            index = (rows_in + row_edges[r]) * width + cols_in + col_edges[c]
            if index.size == 0:
                continue
            cell_conf = confidence.ravel()[index]
            index = index[cell_conf >= np.quantile(cell_conf, quantile)]
            if index.size > per_cell:
                index = rng.choice(index, size=per_cell, replace=False)
            chosen.append(np.sort(index))
    index = np.concatenate(chosen) if chosen else np.zeros(0, dtype=int)
    return (grid.reshape(-1, 2)[index], targets.reshape(-1, 2)[index], confidence.ravel()[index])


@partial(jax.jit, static_argnames="threshold_px")
def epipolar_inliers(flow_r2s: jnp.ndarray, T: jnp.ndarray, K_r: jnp.ndarray, K_s: jnp.ndarray,
                     threshold_px: float) -> jnp.ndarray:
    """``(H, W)`` bool: the correspondence ``(p, p + Y(p))`` has Sampson distance < threshold.

    ``T`` maps reference to source; for the backward flow pass ``T^{-1}`` and swap the
    intrinsics. Non-finite flow is never an inlier.
    """
    height, width = flow_r2s.shape[:2]
    grid = pixel_grid(height, width, flow_r2s.dtype).reshape(-1, 2)
    finite = jnp.all(jnp.isfinite(flow_r2s), axis=-1).reshape(-1)
    targets = grid + jnp.where(finite[:, None], flow_r2s.reshape(-1, 2), 0.0)
    T = T.astype(flow_r2s.dtype)
    E = essential_from_pose(T[:3, :3], T[:3, 3])
    error_sq = sampson_error_px(E, normalise_pixels(K_r, grid), normalise_pixels(K_s, targets), K_r, K_s)
    return ((error_sq < threshold_px**2) & finite).reshape(height, width)


#: The masks of the paper's ablation (its Table V): which pixels enter the bundle adjustment.
MASK_MODES = ("confidence_and_ransac", "confidence", "ransac")


def confident_inlier_mask(confidence: jnp.ndarray, inliers: jnp.ndarray, gamma: float,
                          mode: str = "confidence_and_ransac") -> jnp.ndarray:
    """The pixel mask as float ``(H, W)``.

    ``"confidence_and_ransac"`` is the paper's ``m = [c >= gamma and RANSAC inlier]``;
    the ablation's variants keep only one of the two conditions (``"confidence"``:
    ``[c >= gamma]``, ``"ransac"``: ``[RANSAC inlier]``). The weight is ``w = m c`` in
    every mode.
    """
    if mode not in MASK_MODES:
        raise ValueError(f"mask mode must be one of {MASK_MODES}, got {mode!r}")
    keep = {"confidence_and_ransac": (confidence >= gamma) & inliers, "confidence": confidence >= gamma,
            "ransac": inliers}[mode]
    return keep.astype(confidence.dtype)


def sample_grid_top_k(flow: jnp.ndarray, confidence: jnp.ndarray, gamma: float, grid_cells: tuple[int, int],
                      per_cell: int, key: jnp.ndarray):
    """The grid sample in pure JAX with static shapes (for jit, vmap and sharding).

    In every cell the ``per_cell`` usable pixels (``c >= gamma``, finite flow, target inside
    the image) of highest confidence are taken, ties broken at random by ``key``; the
    most-confident selection plays the role of the host sampler's per-cell quantile. A
    cell with fewer usable pixels pads its share with zero-weight entries.

    Returns:
      ``(points_from (C k, 2), points_to (C k, 2), weights (C k,))`` with ``C = rows * cols``
      and ``weights`` the confidence of a drawn pixel, 0 for padding.
    """
    height, width = confidence.shape
    rows, cols = grid_cells
    grid = pixel_grid(height, width, flow.dtype).reshape(-1, 2)
    finite = jnp.all(jnp.isfinite(flow), axis=-1).reshape(-1)
    targets = grid + jnp.where(finite[:, None], flow.reshape(-1, 2), 0.0)
    conf = confidence.reshape(-1)
    usable = (conf >= gamma) & finite & in_image(targets, height, width)
    cell_row = (jnp.arange(height) * rows) // height
    cell_col = (jnp.arange(width) * cols) // width
    cell_id = (cell_row[:, None] * cols + cell_col[None, :]).reshape(-1)
    jitter = 1e-3 * jax.random.uniform(key, conf.shape, conf.dtype)
    count = min(per_cell, height * width)

    def pick(cell):
        score = jnp.where(usable & (cell_id == cell), conf + jitter, -jnp.inf)
        best, index = jax.lax.top_k(score, count)
        return index, jnp.isfinite(best)

    index, valid = jax.vmap(pick)(jnp.arange(rows * cols))
    index, valid = index.reshape(-1), valid.reshape(-1)
    return grid[index], targets[index], jnp.where(valid, conf[index], 0.0)
