"""Correspondences from dense flow: the grid sample for RANSAC, and the dense mask.

The paper's mask (Sec. III-B) keeps a pixel when its confidence is at least ``gamma``
*and* it is an inlier of the RANSAC essential matrix::

    m(p) = [c(p) >= gamma] * [d_sampson(p, p + Y(p); E)^2 < tau^2]

RANSAC itself runs on a sample drawn from a ``rows x cols`` grid of cells
(:class:`~dtvsfm_jax.pipeline.config.SampleConfig`): in each cell, among the pixels with
``c >= gamma`` whose flow is finite and whose target lies inside the other image, those at
or above the cell's ``cell_quantile`` of confidence are kept and at most
``samples_per_cell`` of them drawn uniformly at random. The grid spreads the sample over
the image, so a textured corner cannot dominate the estimate; the quantile keeps only the
best pixels of each cell. Two implementations draw the same sample distribution from the
same cells (:func:`cell_index`): :func:`sample_grid_correspondences` on the host (numpy,
variable size, for the host RANSAC) and :func:`sample_grid_jax` in JAX (static shapes,
zero-weight padding, for the JAX RANSAC under jit and vmap).

Pixel ``(i, j)`` has its centre at ``(x, y) = (j, i)``; flow is ``(dx, dy)``.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from dtvsfm_jax.pose.essential import essential_from_pose, normalise_pixels, sampson_error_px
from dtvsfm_jax.geometry import in_image, pixel_grid
from dtvsfm_jax.pipeline.config import MASK_MODES, SampleConfig


def cell_index(height: int, width: int, grid_cells: tuple[int, int]) -> np.ndarray:
    """``(H, W)`` int: the grid cell ``row * cols + col`` of every pixel.

    Cell edges are ``linspace(0, H, rows + 1)`` and ``linspace(0, W, cols + 1)`` rounded
    down, so the cells differ in size by at most one pixel.
    """
    rows, cols = grid_cells
    row_edges = np.linspace(0, height, rows + 1).astype(int)
    col_edges = np.linspace(0, width, cols + 1).astype(int)
    cell_row = np.searchsorted(row_edges, np.arange(height), side="right") - 1
    cell_col = np.searchsorted(col_edges, np.arange(width), side="right") - 1
    return cell_row[:, None] * cols + cell_col[None, :]


def _usable(flow, confidence, gamma: float, xp):
    """``(grid (H W, 2), targets (H W, 2), usable (H W,))``: confident, finite, target inside."""
    height, width = confidence.shape
    grid = xp.asarray(pixel_grid(height, width, flow.dtype)).reshape(-1, 2)
    finite = xp.all(xp.isfinite(flow), axis=-1).reshape(-1)
    targets = grid + xp.where(finite[:, None], flow.reshape(-1, 2), 0.0)
    inside = xp.asarray(in_image(targets, height, width))
    return grid, targets, (confidence.reshape(-1) >= gamma) & finite & inside


def sample_grid_correspondences(flow: np.ndarray, confidence: np.ndarray, gamma: float, sampling: SampleConfig,
                                rng: np.random.Generator):
    """Draw confident correspondences cell by cell (module docstring), on the host.

    Args:
      flow: ``(H, W, 2)`` flow from this image to the other (same size).
      confidence: ``(H, W)`` in ``[0, 1]``.
      gamma: the confidence threshold.
      sampling: grid, per-cell quantile and per-cell count.
      rng: the random draw within each cell.

    Returns:
      ``(points_from (M, 2), points_to (M, 2), confidence (M,))`` float32, ``M`` at most
      ``rows * cols * samples_per_cell``.
    """
    flow = np.asarray(flow, dtype=np.float32)
    confidence = np.asarray(confidence, dtype=np.float32)
    grid, targets, usable = _usable(flow, confidence, gamma, np)
    conf = confidence.reshape(-1)
    cells = cell_index(*confidence.shape, sampling.grid_cells).reshape(-1)
    chosen = []
    for cell in range(sampling.grid_cells[0] * sampling.grid_cells[1]):
        index = np.nonzero(usable & (cells == cell))[0]
        if index.size == 0:
            continue
        index = index[conf[index] >= np.quantile(conf[index], sampling.cell_quantile)]
        if index.size > sampling.samples_per_cell:
            index = rng.choice(index, size=sampling.samples_per_cell, replace=False)
        chosen.append(np.sort(index))
    index = np.concatenate(chosen) if chosen else np.zeros(0, dtype=int)
    return grid[index], targets[index], conf[index]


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


def sample_grid_jax(flow: jnp.ndarray, confidence: jnp.ndarray, gamma: float, sampling: SampleConfig,
                    key: jnp.ndarray):
    """The grid sample of the module docstring in pure JAX, with static shapes (jit, vmap, sharding).

    Each cell's quantile is that of its usable pixels' confidences (``nanquantile`` over
    the cell, linear interpolation as numpy's); ``samples_per_cell`` of the pixels at or
    above it are drawn uniformly at random by ``key`` (the top of uniform priorities). A
    cell with fewer eligible pixels pads its share with zero-weight entries.

    Returns:
      ``(points_from (C k, 2), points_to (C k, 2), weights (C k,))`` with ``C = rows * cols``,
      ``k = min(samples_per_cell, H W)`` and ``weights`` the confidence of a drawn pixel,
      0 for padding.
    """
    height, width = confidence.shape
    grid, targets, usable = _usable(flow, confidence, gamma, jnp)
    conf = confidence.reshape(-1)
    cells = jnp.asarray(cell_index(height, width, sampling.grid_cells).reshape(-1))
    count = min(sampling.samples_per_cell, height * width)
    num_cells = sampling.grid_cells[0] * sampling.grid_cells[1]

    def pick(cell, cell_key):
        in_cell = usable & (cells == cell)
        threshold = jnp.nanquantile(jnp.where(in_cell, conf, jnp.nan), sampling.cell_quantile)
        eligible = in_cell & (conf >= threshold)
        priority = jnp.where(eligible, jax.random.uniform(cell_key, conf.shape, conf.dtype), -1.0)
        best, index = jax.lax.top_k(priority, count)
        return index, best >= 0.0

    index, valid = jax.vmap(pick)(jnp.arange(num_cells), jax.random.split(key, num_cells))
    index, valid = index.reshape(-1), valid.reshape(-1)
    return grid[index], targets[index], jnp.where(valid, conf[index], 0.0)
