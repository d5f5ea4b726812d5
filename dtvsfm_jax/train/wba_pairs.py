"""The pipeline's own bundle-adjustment output on synthetic pairs: the depth-completion training data.

The completion network (:mod:`dtvsfm_jax.depth.network` with ``use_wba_depth``) is
trained on what the pipeline really gives it, not on a simulation: for every pair of a
:class:`~dtvsfm_jax.train.pair_pool.PairPool`, :func:`pipeline_wba_pool` runs
``TwoViewSfM(pipeline_config)`` with the ground-truth intrinsics and keeps

- the estimated pose ``T_0to1`` (``||t|| = 1``; the ground truth where the pair failed),
- the WBA depth of both views (the result's ``depth_r`` / ``depth_s``, in the unit of the
  estimated ``t``; 0 where unobserved, and everywhere on a failed pair),
- the WBA weight of both views, ``w = mask * confidence`` of the result (the weight of the
  first bundle adjustment; 0 where unobserved).

A failed pair thus teaches the network to predict without any WBA evidence, as it must
when the pipeline returns one.

Each pair's output is cached as ``<cache_dir>/<key>/<seed>.npz``, where ``key`` hashes the
scene and pipeline configurations, so an interrupted run resumes where it stopped and a
changed configuration never reads stale files.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import NamedTuple

import numpy as np
from tqdm import tqdm

from dtvsfm_jax.data.synthetic import SceneConfig
from dtvsfm_jax.pipeline.config import PipelineConfig
from dtvsfm_jax.train.pair_pool import PairPool, flip_pair, mirror_pose


class WBAPool(NamedTuple):
    """The pipeline's output on the pairs of ``pairs`` (same order; views on the second axis)."""

    pairs: PairPool
    T_est: np.ndarray  # (N, 4, 4) float32 estimated pose, ||t|| = 1 (ground truth, unit t, where failed)
    depth: np.ndarray  # (N, 2, H, W) float32 WBA depth in the unit of T_est's t; 0 = unobserved
    weight: np.ndarray  # (N, 2, H, W) float32 WBA weight mask * confidence; 0 = unobserved
    failed: np.ndarray  # (N,) bool


def cache_key(scene: SceneConfig, pipeline_config: PipelineConfig) -> str:
    """A short hash of both configurations (the cache's sub-directory)."""
    text = json.dumps([dataclasses.asdict(scene), repr(pipeline_config)], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _unit_pose(T: np.ndarray) -> np.ndarray:
    T = np.array(T, dtype=np.float32, copy=True)
    T[:3, 3] /= np.linalg.norm(T[:3, 3])
    return T


def pipeline_wba_pair(pairs: PairPool, index: int, sfm) -> dict:
    """Pair ``index``'s arrays (the fields of :class:`WBAPool` without the pair axis) from the pipeline ``sfm``."""
    image_r, image_s = pairs.images[index]
    K = pairs.K[index].astype(np.float64)
    result = sfm.run(image_r, image_s, K, K)
    if result.failed:
        zeros = np.zeros(pairs.depths.shape[1:], np.float32)
        return {"T_est": _unit_pose(pairs.T_0to1[index]), "depth": zeros, "weight": zeros, "failed": np.bool_(True)}
    weight = np.stack([result.mask_r * result.confidence_r, result.mask_s * result.confidence_s])
    depth = np.stack([result.depth_r, result.depth_s])
    weight = np.where(depth > 0, weight, 0.0)
    return {"T_est": _unit_pose(result.T_0to1), "depth": depth.astype(np.float32),
            "weight": weight.astype(np.float32), "failed": np.bool_(False)}


def pipeline_wba_pool(pairs: PairPool, seeds, scene: SceneConfig, cache_dir, pipeline_config=None,
                      progress: bool = True, description: str = "pipeline on pairs") -> WBAPool:
    """The :class:`WBAPool` of ``pairs`` (rendered from ``seeds`` with ``scene``), computed or read from the cache.

    ``seeds`` and ``scene`` name the cache entries; they must be those ``pairs`` was
    rendered from (:func:`~.pair_pool.render_pool`).
    """
    from dtvsfm_jax.pipeline.two_view import TwoViewSfM

    pipeline_config = PipelineConfig() if pipeline_config is None else pipeline_config
    directory = Path(cache_dir) / cache_key(scene, pipeline_config)
    directory.mkdir(parents=True, exist_ok=True)
    sfm = None
    records = []
    seeds = list(seeds)
    if len(seeds) != pairs.images.shape[0]:
        raise ValueError(f"{len(seeds)} seeds for {pairs.images.shape[0]} pairs")
    for index, seed in enumerate(tqdm(seeds, desc=description, disable=not progress)):
        path = directory / f"{int(seed)}.npz"
        if not path.exists():
            sfm = TwoViewSfM(pipeline_config) if sfm is None else sfm
            record = pipeline_wba_pair(pairs, index, sfm)
            partial = path.with_suffix(".partial.npz")
            np.savez(partial, **record)
            partial.replace(path)
        else:
            with np.load(path) as stored:
                record = {k: stored[k] for k in stored.files}
        records.append(record)
    return WBAPool(pairs, *(np.stack([r[k] for r in records]) for k in ("T_est", "depth", "weight", "failed")))


def flip_wba_pair(pool: WBAPool, index: int, flip_x: bool, flip_y: bool):
    """``(pair, T_est, depth, weight)`` of pair ``index`` mirrored like :func:`~.pair_pool.flip_pair`."""
    pair = flip_pair(pool.pairs, index, flip_x, flip_y)
    T, depth, weight = pool.T_est[index].copy(), pool.depth[index], pool.weight[index]
    for flip, axis in ((flip_x, 0), (flip_y, 1)):
        if flip:
            depth, weight = np.flip(depth, axis=2 - axis), np.flip(weight, axis=2 - axis)
            T = mirror_pose(T, axis)
    return pair, T, np.ascontiguousarray(depth), np.ascontiguousarray(weight)
