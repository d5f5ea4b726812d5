"""Dense flow under pre-warp hypotheses, refined by DIS and chosen per pixel.

For each homography hypothesis ``H`` (``p_b ~ H p_a``):

* pre-warp ``W(p) = I_b(H p)`` (``warpPerspective`` with ``WARP_INVERSE_MAP``);
* DIS, OpenCV's coarse-to-fine dense inverse search, finds the residual flow ``u`` from
  ``I_a`` to ``W``, small once the pre-warp is locally right;
* compose: ``Y(p) = H (p + u(p)) - p``, and the same from ``b`` to ``a`` with ``H^{-1}``.

Every hypothesis gives a candidate flow both ways. Each pixel takes the candidate with
the highest selection score, the confidence (:mod:`.confidence`, texture left out as it
does not depend on the candidate) box-averaged over ``selection_window`` so that
regions choose together rather than single pixels by chance. The forward-backward
factor of a candidate is measured against the backward candidate of the same
hypothesis.

The two directions are independent until the choice, so each direction's DIS runs, and
each side's score is taken, in a thread of its own (numpy and OpenCV release the GIL);
the result does not depend on it.
"""

from __future__ import annotations

import dataclasses
import itertools
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from dtvsfm_jax.flow import photometric
from dtvsfm_jax.flow.confidence import ConfidenceConfig, ConfidenceScorer

#: Largest condition number of a homography that is still used (and inverted).
MAX_HOMOGRAPHY_CONDITION = 1e8
#: Smallest |w| of a homogeneous image point before dividing (points near infinity).
MIN_HOMOGENEOUS_W = 1e-12


@dataclasses.dataclass(frozen=True)
class PrewarpRefinementConfig:
    """Options of pre-warped dense refinement.

    Attributes:
      dis_preset: OpenCV DIS preset (``cv2.DISOPTICAL_FLOW_PRESET_*``).
      selection_window: side of the window over which candidate scores are averaged.
    """

    dis_preset: int = cv2.DISOPTICAL_FLOW_PRESET_MEDIUM
    selection_window: int = 15


def apply_homography(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``H`` applied to pixel positions ``(..., 2)`` (float32 out).

    OpenCV's ``perspectiveTransform`` does the arithmetic in float64, several times faster
    than numpy. It writes 0 where ``|w| <= FLT_EPSILON`` (points near the line that ``H``
    sends to infinity); those few points are recomputed here with ``|w|`` floored at
    :data:`MIN_HOMOGENEOUS_W`, so that they land far outside the image.
    """
    points = np.ascontiguousarray(points, dtype=np.float32)
    mapped = cv2.perspectiveTransform(points.reshape(-1, 1, 2), np.asarray(H, np.float64)).reshape(points.shape)
    w = H[2, 0] * points[..., 0].astype(np.float64) + H[2, 1] * points[..., 1] + H[2, 2]
    near_infinity = np.abs(w) <= np.finfo(np.float32).eps
    if near_infinity.any():
        homogeneous = photometric.homogeneous_transform(H, points[near_infinity])
        w = homogeneous[..., 2:]
        w = np.where(np.abs(w) < MIN_HOMOGENEOUS_W, MIN_HOMOGENEOUS_W, w)
        mapped[near_infinity] = homogeneous[..., :2] / w
    return mapped


def usable_homographies(hypotheses: list[np.ndarray]) -> list[np.ndarray]:
    """The hypotheses that are finite and well enough conditioned to invert."""
    return [H for H in hypotheses if np.all(np.isfinite(H)) and np.linalg.cond(H) < MAX_HOMOGRAPHY_CONDITION]


class PrewarpRefinement:
    """Candidate flows under each hypothesis and the per-pixel choice among them."""

    def __init__(self, config: PrewarpRefinementConfig, confidence: ConfidenceConfig):
        self.config = config
        self.confidence = confidence
        self.dis = {side: cv2.DISOpticalFlow_create(config.dis_preset) for side in "rs"}

    def under_homography(self, side: str, gray_a: np.ndarray, gray_b: np.ndarray, H: np.ndarray) -> np.ndarray:
        """``Y(p) = H (p + u(p)) - p`` with ``u`` the DIS flow from ``a`` to ``b(H .)`` (``a`` is view ``side``)."""
        height, width = gray_a.shape
        prewarped = cv2.warpPerspective(gray_b, H, (width, height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                        borderMode=cv2.BORDER_REPLICATE)
        residual = self.dis[side].calc(gray_a, prewarped, None)
        grid = photometric.pixel_grid(height, width)
        return apply_homography(H, grid + residual) - grid

    def selection_score(self, scorer: ConfidenceScorer, flow_ab: np.ndarray, flow_ba: np.ndarray) -> np.ndarray:
        factors = scorer.factors(flow_ab, flow_ba)
        score = factors.forward_backward * factors.photometric * factors.epipolar * factors.visible
        window = (self.config.selection_window, self.config.selection_window)
        return cv2.blur(score, window)

    def candidates(self, pool: ThreadPoolExecutor, gray_r: np.ndarray, gray_s: np.ndarray,
                   hypotheses: list[np.ndarray]):
        """Candidate flow pairs ``(flow_r2s, flow_s2r)``, one per usable hypothesis (lazily), both ways at once."""
        for H in usable_homographies(hypotheses):
            forward = pool.submit(self.under_homography, "r", gray_r, gray_s, H)
            backward = pool.submit(self.under_homography, "s", gray_s, gray_r, np.linalg.inv(H))
            yield forward.result(), backward.result()

    def __call__(self, gray_r: np.ndarray, gray_s: np.ndarray, hypotheses: list[np.ndarray],
                 fundamental: np.ndarray | None = None,
                 initial: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The chosen ``(flow_r2s, flow_s2r)`` among the hypotheses' candidates and ``initial``.

        ``fundamental`` (``x_s^T F x_r = 0``) adds the epipolar factor to the score;
        ``initial`` is an earlier choice that competes as one more candidate pair.
        """
        height, width = gray_r.shape
        scorers = {"r": ConfidenceScorer(gray_r, gray_s, fundamental, self.confidence),
                   "s": ConfidenceScorer(gray_s, gray_r, None if fundamental is None else fundamental.T,
                                         self.confidence)}
        best_flow = {side: np.zeros((height, width, 2), np.float32) for side in "rs"}
        best_score = {side: np.full((height, width), -np.inf, np.float32) for side in "rs"}

        def keep_better(side: str, other: str, flow: dict) -> None:
            score = self.selection_score(scorers[side], flow[side], flow[other])
            better = score > best_score[side]
            best_score[side] = np.where(better, score, best_score[side])
            best_flow[side] = np.where(better[..., None], flow[side], best_flow[side])

        with ThreadPoolExecutor(max_workers=2) as pool:
            candidates = itertools.chain([initial] if initial is not None else [],
                                         self.candidates(pool, gray_r, gray_s, hypotheses))
            for flow_r2s, flow_s2r in candidates:
                flow = {"r": flow_r2s, "s": flow_s2r}
                both = [pool.submit(keep_better, side, other, flow) for side, other in (("r", "s"), ("s", "r"))]
                for done in both:
                    done.result()
        return best_flow["r"], best_flow["s"]
