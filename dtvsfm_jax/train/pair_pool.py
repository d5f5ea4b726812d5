"""The rendered synthetic pairs every training loop draws its batches from, and their flip.

A :class:`PairPool` holds pairs rendered once per run by
:func:`dtvsfm_jax.data.synthetic.render_pair`. :func:`flip_pair` mirrors a pair's
images, depths and visibility masks and adjusts the camera so that the geometry stays
consistent: with ``S = diag(-1, 1, 1, 1)`` (x flip) ``T' = S T S``,
``c_x' = W - 1 - c_x`` and the skew changes sign (likewise for y).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from tqdm import tqdm

from dtvsfm_jax.data.synthetic import SceneConfig, render_pair


class PairPool(NamedTuple):
    """Rendered pairs stacked on the first axis; views on the second (0 = r, 1 = s)."""

    images: np.ndarray  # (N, 2, H, W, 3) float32
    depths: np.ndarray  # (N, 2, H, W) float32
    visible: np.ndarray  # (N, 2, H, W) bool: seen by the other camera (not occluded)
    K: np.ndarray  # (N, 3, 3) float32
    T_0to1: np.ndarray  # (N, 4, 4) float32


def render_pool(seeds, scene: SceneConfig, progress: bool = True, description: str = "render") -> PairPool:
    """Render the pairs of ``seeds`` into a :class:`PairPool`."""
    pairs = [render_pair(int(seed), scene) for seed in tqdm(seeds, desc=description, disable=not progress)]
    return PairPool(
        images=np.stack([np.stack([p.image_r, p.image_s]) for p in pairs]).astype(np.float32),
        depths=np.stack([np.stack([p.depth_r, p.depth_s]) for p in pairs]).astype(np.float32),
        visible=np.stack([np.stack([p.valid_r, p.valid_s]) for p in pairs]),
        K=np.stack([p.K for p in pairs]).astype(np.float32),
        T_0to1=np.stack([p.T_0to1 for p in pairs]).astype(np.float32),
    )


def mirror_pose(T: np.ndarray, axis: int) -> np.ndarray:
    """``S T S`` with ``S = diag(...)`` holding -1 at ``axis`` (0 = x, 1 = y): the pose of both cameras mirrored."""
    S = np.ones(4, np.float32)
    S[axis] = -1.0
    return S[:, None] * T * S[None, :]


def flip_pair(pool: PairPool, index: int, flip_x: bool, flip_y: bool) -> PairPool:
    """Pair ``index`` of ``pool`` (no batch axis), mirrored left-right and/or up-down."""
    images, depths, visible = pool.images[index], pool.depths[index], pool.visible[index]
    K, T = pool.K[index].copy(), pool.T_0to1[index].copy()
    height, width = depths.shape[1:]
    for flip, axis, size in ((flip_x, 0, width), (flip_y, 1, height)):
        if not flip:
            continue
        pixel_axis = 2 - axis  # x runs along array axis 2 of (view, H, W), y along axis 1
        images = np.flip(images, axis=pixel_axis)
        depths = np.flip(depths, axis=pixel_axis)
        visible = np.flip(visible, axis=pixel_axis)
        T = mirror_pose(T, axis)
        K[axis, 2] = size - 1 - K[axis, 2]
        K[0, 1] = -K[0, 1]
    return PairPool(np.ascontiguousarray(images), np.ascontiguousarray(depths), np.ascontiguousarray(visible), K, T)
