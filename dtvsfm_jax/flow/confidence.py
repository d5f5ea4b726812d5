"""Per-pixel confidence of a dense flow from self-consistency, without ground truth.

For the flow ``Y_ab`` leaving image ``a`` (and ``Y_ba``, the flow back), each factor is in
``[0, 1]`` and the confidence is their product:

* forward-backward ``exp(-(e_fb / sigma_fb)^2)``, ``e_fb(p) = |Y_ab(p) + Y_ba(p + Y_ab(p))|``;
* photometric ``clip((NCC - ncc_min) / (1 - ncc_min), 0, 1)``, the zero-mean NCC between
  ``a`` around ``p`` and ``b`` around ``p + Y_ab(p)``;
* texture ``clip(std / texture_std, 0, 1)`` of ``a``'s window: NCC on a flat patch is
  no evidence;
* epipolar ``exp(-(d / sigma_epi)^2)``, ``d`` the Sampson distance of ``(p, p + Y_ab(p))``
  to a fundamental matrix ``F_ab`` (``x_b^T F_ab x_a = 0``), when one is known;
* visibility: 0 where ``p + Y_ab(p)`` leaves image ``b``.

Non-finite flow gets confidence 0.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from dtvsfm_jax.flow import photometric
from dtvsfm_jax.flow.sparse_matching import epipolar_lines, sampson_distance_to_lines


@dataclasses.dataclass(frozen=True)
class ConfidenceConfig:
    """Scales of the confidence factors.

    Attributes:
      ncc_window: side of the square window of NCC and texture (odd).
      ncc_min: NCC at which the photometric factor reaches zero.
      texture_std: grey-level standard deviation (in [0, 1] units) of a fully textured window.
      sigma_fb_px: scale of the forward-backward factor (pixels).
      sigma_epipolar_px: scale of the epipolar factor (pixels).
    """

    ncc_window: int = 7
    ncc_min: float = 0.3
    texture_std: float = 0.01
    sigma_fb_px: float = 1.5
    sigma_epipolar_px: float = 1.0


class ConfidenceFactors(NamedTuple):
    """The factors of the module docstring, each ``(H, W)`` float32 in ``[0, 1]``."""

    forward_backward: np.ndarray
    photometric: np.ndarray
    texture: np.ndarray
    epipolar: np.ndarray
    visible: np.ndarray

    def product(self) -> np.ndarray:
        return self.forward_backward * self.photometric * self.texture * self.epipolar * self.visible


class ConfidenceScorer:
    """The factors of flows leaving 8-bit grey image ``a`` towards ``b`` (module docstring).

    What does not depend on the flow is computed once, on construction: the float
    images, the window statistics of ``a`` (for NCC and the texture factor) and, with a
    fundamental matrix ``F_ab``, the epipolar line ``l(p) = F_ab (p, 1)`` of every pixel
    ``p`` of ``a`` (computed in float64, kept in float32, so the Sampson distances of the
    candidates are float32 arithmetic). :meth:`factors` then scores any number of candidate flows; the
    prewarp refinement scores dozens per image pair.
    """

    def __init__(self, gray_a: np.ndarray, gray_b: np.ndarray, fundamental_ab: np.ndarray | None,
                 config: ConfidenceConfig):
        self.config = config
        self.height, self.width = gray_a.shape
        self.a = gray_a.astype(np.float32) / 255.0
        self.b = gray_b.astype(np.float32) / 255.0
        self.statistics_a = photometric.local_statistics(self.a, config.ncc_window)
        self.texture = np.clip(np.sqrt(self.statistics_a[1]) / config.texture_std, 0.0, 1.0).astype(np.float32)
        self.grid = photometric.pixel_grid(self.height, self.width)
        self.fundamental = fundamental_ab
        self.lines = None if fundamental_ab is None else epipolar_lines(fundamental_ab, self.grid).astype(np.float32)

    def factors(self, flow_ab: np.ndarray, flow_ba: np.ndarray) -> ConfidenceFactors:
        """The factors of ``flow_ab`` (``(H, W, 2)``), with ``flow_ba`` the flow back; epipolar is 1 without ``F``."""
        config = self.config
        finite = np.isfinite(flow_ab[..., 0]) & np.isfinite(flow_ab[..., 1])
        flow_ab = flow_ab.astype(np.float32, copy=False)
        if not finite.all():
            flow_ab = np.where(finite[..., None], flow_ab, np.float32(0.0))
        target = self.grid + flow_ab
        ncc = photometric.normalised_cross_correlation(self.a, photometric.sample(self.b, target), config.ncc_window,
                                                       self.statistics_a)
        round_trip = photometric.round_trip_error(flow_ab, flow_ba)
        if self.lines is None:
            epipolar = np.ones((self.height, self.width), np.float32)
        else:
            distance = sampson_distance_to_lines(self.fundamental, self.lines, target)
            epipolar = np.exp(-np.square(distance / config.sigma_epipolar_px)).astype(np.float32)
        return ConfidenceFactors(
            forward_backward=np.nan_to_num(np.exp(-np.square(round_trip / config.sigma_fb_px)),
                                           nan=0.0).astype(np.float32),
            photometric=np.clip((ncc - config.ncc_min) / (1.0 - config.ncc_min), 0.0, 1.0).astype(np.float32),
            texture=self.texture,
            epipolar=np.nan_to_num(epipolar, nan=0.0),
            visible=(photometric.inside(target, self.height, self.width) & finite).astype(np.float32),
        )


def confidence_factors(gray_a: np.ndarray, gray_b: np.ndarray, flow_ab: np.ndarray, flow_ba: np.ndarray,
                       fundamental_ab: np.ndarray | None, config: ConfidenceConfig) -> ConfidenceFactors:
    """Factors for one flow leaving 8-bit grey image ``a`` (:class:`ConfidenceScorer` for many)."""
    return ConfidenceScorer(gray_a, gray_b, fundamental_ab, config).factors(flow_ab, flow_ba)
