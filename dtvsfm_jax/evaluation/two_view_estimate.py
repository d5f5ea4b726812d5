"""What an evaluated two-view estimator is, and one timed call of it.

An estimator is any callable ``estimator(image_r, image_s, K_r, K_s)`` whose result has
the attributes of :class:`TwoViewEstimate`: the pipeline's ``TwoViewSfM(config).run``
(its :class:`~dtvsfm_jax.pipeline.TwoViewResult`) and the classical peer of
:mod:`dtvsfm_jax.evaluation.sift_baseline` both are. ``T_0to1`` maps reference-camera
points to source-camera points with ``||t|| = 1``; the depth maps are in the unit of
``t`` (0 = unknown), or None for an estimator that gives no dense depth. Optional
attributes, read where present (None otherwise): the predicted ``rotation_std_deg`` and
``translation_direction_std_deg`` of the pipeline's pose covariance, and its intrinsics
``K_r``, ``K_s`` (estimated where the focal lengths are unknown).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Protocol

import numpy as np


class TwoViewEstimate(Protocol):
    """The attributes an evaluation reads from an estimator's result."""

    T_0to1: np.ndarray
    depth_r: np.ndarray | None
    depth_s: np.ndarray | None
    failed: bool
    failure_reason: str | None


#: ``estimator(image_r, image_s, K_r, K_s) -> TwoViewEstimate``.
TwoViewEstimator = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], TwoViewEstimate]


@dataclasses.dataclass(frozen=True)
class TimedEstimate:
    """An estimator's result and the wall time of the call, in milliseconds."""

    estimate: TwoViewEstimate
    time_ms: float


def run_timed(estimator: TwoViewEstimator, image_r, image_s, K_r, K_s) -> TimedEstimate:
    """Call ``estimator`` once and measure its wall time (``time.perf_counter``)."""
    start = time.perf_counter()
    estimate = estimator(image_r, image_s, K_r, K_s)
    return TimedEstimate(estimate=estimate, time_ms=1000.0 * (time.perf_counter() - start))
