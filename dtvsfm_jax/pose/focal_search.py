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

Whether the profile determines the focal length: its contrast (:func:`profile_contrast`)
is the smaller relative rise of the cost from the chosen ``f`` to ``f * CONTRAST_RATIO``
and to ``f / CONTRAST_RATIO`` (20% either way; the profile linearly interpolated in
``log f``, clamped at the grid's ends), and the search counts the focal length as
``determined`` where the minimum is bracketed and the contrast is at least
:data:`MIN_CONTRAST`. A rise of 10% is one no flat profile reached on the ScanNet sample's
640x480 classical flow, where every bracketed profile's contrast was either at least 0.25
or at most 0.05 (``benchmarks/self_calibration.py``): the three flat ones' focal lengths
were 28 to 73% off, the four sharp ones' 2 to 22% (of the two pairs with no bracketed
minimum, one ended 34% off, the other 1.4%). That was the flow of a free fundamental
matrix; on the calibrated flow (:mod:`dtvsfm_jax.pose.calibrated_fundamental`, the pipeline's default
where one shared focal length is unknown) the flow agrees with its own focal length, and the
profile is sharp around it whether that is right or not (README, "Unknown focal length").
The bundle adjustment's own test of the focal
(``WBAResult.focal_observed``: the prior's share of its information) does not see a flat
profile: it takes the flow's errors for independent per-pixel noise, while the errors of a
dense flow are correlated over whole regions. On those pairs, bundle adjustments started
at focal lengths 20% apart ended at focal lengths as far apart, with final costs within 4%
of each other, each with a predicted standard deviation of the focal under 1 px.

What a flat profile does not say: with independent errors (the true flow plus Gaussian
noise) the many pixels of a dense flow average the noise out, and the bundle adjustment
recovers the focal length from a flat profile too; the flag is evidence about real flow,
whose errors are not independent.

The same search gives the classical flow its epipolar geometry where one shared focal
length is unknown (:func:`dtvsfm_jax.pose.calibrated_fundamental.shared_focal_fundamental`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dtvsfm_jax.pose.estimator_config import EssentialEstimatorConfig
from dtvsfm_jax.pose.host_estimator import estimate_and_polish, with_plane_hypotheses

#: The searched focal lengths, in units of the longer image side.
SEARCH_RANGE = (0.4, 2.8)
SEARCH_POINTS = 25
#: The factor either side of the chosen focal length at which the profile's contrast is read.
CONTRAST_RATIO = 1.2
#: The least contrast of a profile that determines the focal length (module docstring).
MIN_CONTRAST = 0.1


@dataclasses.dataclass(frozen=True)
class FocalSearch:
    """:func:`search_focal`'s result: the focal length of least cost, its polished pose and inliers, the profile.

    ``success`` False where no candidate gave a pose (``T`` the identity, ``focal`` NaN);
    ``bracketed`` False where the least cost lay at an end of the grid and the fallback
    was returned; ``candidates`` and ``costs`` the searched focal lengths (pixels) and
    their MSAC costs (``inf`` where the RANSAC failed); ``contrast`` the profile's
    :func:`profile_contrast` at the chosen focal length (0 where the search brackets no
    minimum) and ``determined`` whether it is bracketed with a contrast of at least
    :data:`MIN_CONTRAST` (module docstring); ``hypothesis``, ``rival_cost_ratio``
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
    contrast: float
    determined: bool
    hypothesis: str = "essential"
    rival_cost_ratio: float = float("inf")
    rival_rotation_deg: float = float("nan")


def profile_contrast(candidates: np.ndarray, costs: np.ndarray, focal: float) -> float:
    """``min(C(f r) / C(f) - 1, C(f / r) / C(f) - 1)``, ``r = CONTRAST_RATIO``, of a cost profile at ``focal``.

    ``C`` interpolates the finite costs linearly in ``log f`` and is constant beyond the
    searched candidates' ends; 0 where ``C(f)`` is not positive or fewer than two costs
    are finite.
    """
    finite = np.isfinite(costs)
    if finite.sum() < 2:
        return 0.0
    log_f, values = np.log(candidates[finite]), costs[finite]
    order = np.argsort(log_f)
    cost = lambda f: float(np.interp(np.log(f), log_f[order], values[order]))  # noqa: E731
    at = cost(focal)
    if not at > 0:
        return 0.0
    return min(cost(focal * CONTRAST_RATIO), cost(focal / CONTRAST_RATIO)) / at - 1.0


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
    contrast = profile_contrast(candidates, costs, best) if bracketed else 0.0
    determined = bracketed and contrast >= MIN_CONTRAST
    if not np.isfinite(chosen.cost):
        return FocalSearch(float("nan"), np.eye(4), np.zeros(len(points_r), bool), False, bracketed,
                           chosen.estimate.method, candidates, costs, contrast, False, chosen.hypothesis)
    return FocalSearch(best, chosen.T, chosen.inliers, True, bracketed, chosen.estimate.method, candidates, costs,
                       contrast, determined, chosen.hypothesis, chosen.rival_cost_ratio, chosen.rival_rotation_deg)
