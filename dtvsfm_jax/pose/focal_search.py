"""The starting focal length of a pair by a one-dimensional search over the essential-matrix fit.

For a candidate focal length ``f`` (square pixels, principal point ``c``), the essential
matrix RANSAC at ``K(f)`` followed by the MSAC polish
(:func:`dtvsfm_jax.pose.host_estimator.estimate_and_polish`, OpenCV's generator seeded before
each call) gives a pose and its truncated cost
``C(f) = sum_i min(d_i(f)^2, tau^2)`` over the correspondences (``d_i`` the Sampson
distance in pixels). Only at the true ``f`` can one essential matrix explain every
correct correspondence (the fundamental matrix has two more degrees of freedom, which
the constraint ``sigma_1 = sigma_2`` of ``K^T F K`` removes), so ``C`` is least there; the
search takes the ``f`` of least ``C`` over a geometric grid of :data:`SEARCH_POINTS` values
spanning ``SEARCH_RANGE * max(W, H)`` (fields of view along the longer side from about
20 to 103 degrees) and any extra candidates given inside that range (Bougnoux's estimates,
:mod:`dtvsfm_jax.pose.focal_from_fundamental`), then the vertex of the parabola through
``C(log f)`` at the best grid point and its neighbours (one more candidate; the grid's
step is 8.4%). A least cost at either end of the grid brackets no minimum: the profile
then says nothing about ``f`` (it falls on and on, towards a wide or a narrow field of
view), and the search returns the ``fallback`` focal length (the size prior) with its
pose instead, ``bracketed = False``.

Why not Bougnoux's formula alone: it is exact for a noise-free ``F``, but on the dense
flow of indoor scenes the fundamental-matrix RANSAC fits a poorly constrained ``F`` (a
dominant plane leaves it nearly degenerate, and the formula is sensitive to errors in
``F`` and to the principal point), while the essential-matrix RANSAC at each candidate
uses the five-point solver, which a plane does not defeat. The profile is that of the
essential matrix alone; where ``config.homography_hypotheses`` is set, the dominant
plane's poses compete with it only at the chosen focal length
(:mod:`dtvsfm_jax.pose.homography_hypotheses`), so that the profile stays one smooth
function of ``f``. The search is no guarantee
either: where the rotation is small the profile ``C(f)`` is flat and noise decides its
minimum; the bundle adjustment then refines the start
(:mod:`dtvsfm_jax.wba.calibration`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dtvsfm_jax.pose.estimator_config import EssentialEstimatorConfig
from dtvsfm_jax.pose.host_estimator import estimate_and_polish, with_plane_hypotheses

#: The searched focal lengths, in units of the longer image side.
SEARCH_RANGE = (0.4, 2.8)
SEARCH_POINTS = 25


@dataclasses.dataclass(frozen=True)
class FocalSearch:
    """:func:`search_focal`'s result: the focal length of least cost, its polished pose and inliers, the profile.

    ``success`` False where no candidate gave a pose (``T`` the identity, ``focal`` NaN);
    ``bracketed`` False where the least cost lay at an end of the grid and the fallback
    was returned; ``candidates`` and ``costs`` the searched focal lengths (pixels) and
    their MSAC costs (``inf`` where the RANSAC failed); ``hypothesis``, ``rival_cost_ratio``
    and ``rival_rotation_deg`` the chosen pose's, as
    :class:`~dtvsfm_jax.pose.host_estimator.PolishedEstimate` has them (at the chosen focal
    length).
    """

    focal: float
    T_0to1: np.ndarray
    inlier_mask: np.ndarray
    success: bool
    bracketed: bool
    method: str
    candidates: np.ndarray
    costs: np.ndarray
    hypothesis: str = "essential"
    rival_cost_ratio: float = float("inf")
    rival_rotation_deg: float = float("nan")


def search_focal(points_r, points_s, principal, image_size: tuple[int, int], config: EssentialEstimatorConfig,
                 polish_iterations: int, fallback: float, seed: int = 0, extra_candidates=()) -> FocalSearch:
    """The focal length of least MSAC cost (module docstring) for correspondences ``(N, 2)``.

    ``principal`` the principal point ``(c_x, c_y)`` of both images; ``config`` the
    essential-matrix estimator; ``polish_iterations`` of the MSAC polish at each candidate;
    ``fallback`` the focal length (pixels) returned where no minimum is bracketed.
    """
    width, height = image_size
    low, high = (bound * max(width, height) for bound in SEARCH_RANGE)
    grid = np.geomspace(low, high, SEARCH_POINTS)
    extra = [f for f in extra_candidates if np.isfinite(f) and low <= f <= high]
    tried = {}  # focal length -> PolishedEstimate
    profile_config = dataclasses.replace(config, homography_hypotheses=False)

    def intrinsics(focal: float) -> np.ndarray:
        return np.array([[focal, 0.0, principal[0]], [0.0, focal, principal[1]], [0.0, 0.0, 1.0]])

    def evaluate(focal: float) -> float:
        K = intrinsics(focal)
        tried[focal] = estimate_and_polish(points_r, points_s, K, K, profile_config, polish_iterations, seed)
        return tried[focal].cost

    grid_costs = np.array([evaluate(float(f)) for f in grid])
    for focal in extra:
        evaluate(float(focal))
    k = int(np.argmin(grid_costs))
    bracketed = 0 < k < SEARCH_POINTS - 1
    if bracketed and np.all(np.isfinite(grid_costs[k - 1:k + 2])):
        y = grid_costs[k - 1:k + 2]
        step = np.log(grid[1] / grid[0])  # uniform in log f
        curvature = y[0] - 2.0 * y[1] + y[2]
        if curvature > 0:
            evaluate(float(grid[k] * np.exp(-step * (y[2] - y[0]) / (2.0 * curvature))))
    if not bracketed:
        evaluate(float(fallback))
    candidates = np.array(sorted(tried))
    costs = np.array([tried[f].cost for f in candidates])
    best = float(candidates[np.argmin(costs)]) if bracketed else float(fallback)
    chosen = tried[best]
    if config.homography_hypotheses:
        chosen = with_plane_hypotheses(chosen, points_r, points_s, intrinsics(best), intrinsics(best), config,
                                       polish_iterations, seed)
    if not np.isfinite(chosen.cost):
        return FocalSearch(float("nan"), np.eye(4), np.zeros(len(points_r), bool), False, bracketed,
                           chosen.estimate.method, candidates, costs, chosen.hypothesis)
    return FocalSearch(best, chosen.T, chosen.inliers, True, bracketed, chosen.estimate.method, candidates, costs,
                       chosen.hypothesis, chosen.rival_cost_ratio, chosen.rival_rotation_deg)
