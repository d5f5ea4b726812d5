"""Evaluation over the pairs of a SuperGlue pairs file (ScanNet-1500, YFCC100M protocol).

For every :class:`~dtvsfm_jax.evaluation.pair_samples.PairSample` the estimator is run
once (timed) and its ``T_0to1`` scored against the ground truth with
:func:`dtvsfm_jax.metrics.pose.pose_error`: rotation error, translation-direction error
with the sign folded (``min(e, 180 - e)``, SuperGlue's ``compute_pose_error``), and the
pose error, their maximum. A pair whose estimate failed counts with all three errors at
:data:`~dtvsfm_jax.metrics.pose.FAILED_ERROR_DEG` (180 degrees), as the protocol does:
it stays in ``N`` and lies above every threshold. Over the pairs:
AUC@5/10/20 (SuperGlue's exact ``pose_auc``) and mAP@5/10/20 (PDC-Net's), both in percent
as the paper's tables print them.

Depth, when the samples carry a ground-truth reference depth: DeMoN's L1-inv, sc-inv and
L1-rel of the estimate's reference-view depth ``depth_r`` after median scaling
(:func:`dtvsfm_jax.metrics.depth.median_scaled_depth_errors`: the prediction is
multiplied by ``median(z*) / median(z)`` over the pixels valid in both, because a
two-view depth is known only up to the scale of ``t``), averaged over the pairs
(:mod:`.depth_summary`). An estimator without dense depth gives no depth summary.

:meth:`PairsEvaluation.to_json` has exactly the keys ``auc@5``, ``auc@10``, ``auc@20``,
``map@5``, ``map@10``, ``map@20``, ``n_pairs``, ``n_failed``, ``n_ambiguous`` (pairs that
succeeded with the pipeline's flag ``pose_ambiguous``), ``per_pair`` and, with ground-truth
depth, ``depth``; each ``per_pair`` entry gives ``name0``, ``name1``, the estimated
``T_0to1`` (4x4), ``rotation_error_deg``, ``translation_error_deg``, ``pose_error_deg``,
``time_ms``, ``failed``, ``failure_reason``, the estimator's predicted ``rotation_std_deg`` and
``translation_direction_std_deg`` (:mod:`dtvsfm_jax.wba.covariance`), the focal lengths of
the estimate ``focal_r``, ``focal_s`` (pixels of the evaluated images; estimated where the
calibration is unknown), ``pose_ambiguous``, ``pose_rival_cost_ratio``,
``focal_profile_determined``, ``residual_correlation_area``, ``learned_seeds``,
``learned_matches``, ``learned_layers`` and ``epipolar_fit`` (the estimate's flags of
those names: whether the classical flow's seeds included ALIKED + LightGlue matches, how
many, after how many of its layers LightGlue stopped, and the epipolar geometry the flow
fitted: "essential", "shared_focal" or "fundamental"), null where the estimator
gives none, and, with ground-truth depth, ``depth``.
Times are wall times of the whole estimator call, the first including jit compilation.
"""

from __future__ import annotations

import dataclasses
from typing import Iterable

import numpy as np
import tqdm

from dtvsfm_jax.evaluation.depth_summary import DepthSummary, depth_errors_json, summarise_depth_errors
from dtvsfm_jax.evaluation.pair_samples import PairSample
from dtvsfm_jax.evaluation.two_view_estimate import TimedEstimate, TwoViewEstimator, run_timed
from dtvsfm_jax.metrics.depth import DepthErrors, median_scaled_depth_errors
from dtvsfm_jax.metrics.pose import DEFAULT_THRESHOLDS_DEG, FAILED_ERROR_DEG, pose_auc, pose_error, pose_map

#: Factor from the [0, 1] AUC and mAP to the percent of the tables and the JSON.
PERCENT = 100.0


@dataclasses.dataclass(frozen=True, eq=False)
class PairOutcome:
    """One evaluated pair: the estimate, its errors (degrees) and the call's wall time (ms)."""

    name0: str
    name1: str
    T_0to1: np.ndarray
    rotation_error: float
    translation_error: float
    pose_error: float
    time_ms: float
    failed: bool
    failure_reason: str | None
    depth: DepthErrors | None = None
    rotation_std_deg: float | None = None
    translation_direction_std_deg: float | None = None
    focal_r: float | None = None
    focal_s: float | None = None
    pose_ambiguous: bool | None = None
    pose_rival_cost_ratio: float | None = None
    focal_profile_determined: bool | None = None
    residual_correlation_area: float | None = None
    learned_seeds: str | None = None
    learned_matches: int | None = None
    learned_layers: int | None = None
    epipolar_fit: str | None = None

    def to_json(self) -> dict:
        entry = {"name0": self.name0, "name1": self.name1, "T_0to1": np.asarray(self.T_0to1, np.float64).tolist(),
                 "rotation_error_deg": self.rotation_error, "translation_error_deg": self.translation_error,
                 "pose_error_deg": self.pose_error, "time_ms": self.time_ms, "failed": self.failed,
                 "failure_reason": self.failure_reason, "rotation_std_deg": self.rotation_std_deg,
                 "translation_direction_std_deg": self.translation_direction_std_deg, "focal_r": self.focal_r,
                 "focal_s": self.focal_s, "pose_ambiguous": self.pose_ambiguous,
                 "pose_rival_cost_ratio": self.pose_rival_cost_ratio,
                 "focal_profile_determined": self.focal_profile_determined,
                 "residual_correlation_area": self.residual_correlation_area,
                 "learned_seeds": self.learned_seeds, "learned_matches": self.learned_matches,
                 "learned_layers": self.learned_layers, "epipolar_fit": self.epipolar_fit}
        if self.depth is not None:
            entry["depth"] = depth_errors_json(self.depth)
        return entry


@dataclasses.dataclass(frozen=True, eq=False)
class PairsEvaluation:
    """Every pair's outcome and the summaries: ``auc``, ``map`` in percent at ``thresholds``."""

    pairs: tuple[PairOutcome, ...]
    thresholds: tuple[float, ...]
    auc: np.ndarray
    map: np.ndarray
    depth: DepthSummary | None

    @property
    def n_pairs(self) -> int:
        return len(self.pairs)

    @property
    def n_failed(self) -> int:
        return sum(outcome.failed for outcome in self.pairs)

    @property
    def n_ambiguous(self) -> int:
        """Pairs that succeeded with the flag ``pose_ambiguous``."""
        return sum(bool(outcome.pose_ambiguous) and not outcome.failed for outcome in self.pairs)

    @property
    def pose_errors(self) -> np.ndarray:
        return np.array([outcome.pose_error for outcome in self.pairs])

    @property
    def times_ms(self) -> np.ndarray:
        return np.array([outcome.time_ms for outcome in self.pairs])

    def to_json(self) -> dict:
        summary = {}
        for tau, auc in zip(self.thresholds, self.auc):
            summary[f"auc@{tau:g}"] = float(auc)
        for tau, value in zip(self.thresholds, self.map):
            summary[f"map@{tau:g}"] = float(value)
        summary.update(n_pairs=self.n_pairs, n_failed=self.n_failed, n_ambiguous=self.n_ambiguous,
                       per_pair=[outcome.to_json() for outcome in self.pairs])
        if self.depth is not None:
            summary["depth"] = self.depth.to_json()
        return summary


def _focal(K) -> float | None:
    return None if K is None else float(K[0, 0])


def score_pair(sample: PairSample, timed: TimedEstimate) -> PairOutcome:
    """Errors of one estimate against the sample's ground truth (see the module docstring)."""
    estimate = timed.estimate
    if estimate.failed:
        rotation = translation = pose = FAILED_ERROR_DEG
    else:
        errors = pose_error(estimate.T_0to1, sample.T_0to1)
        rotation, translation, pose = float(errors.rotation), float(errors.translation), float(errors.pose)
    flags = getattr(estimate, "flags", None) or {}
    depth = None
    if sample.depth_r is not None and estimate.depth_r is not None:
        depth = median_scaled_depth_errors(estimate.depth_r, sample.depth_r)
    return PairOutcome(name0=sample.name0, name1=sample.name1, T_0to1=np.asarray(estimate.T_0to1, np.float64),
                       rotation_error=rotation, translation_error=translation, pose_error=pose,
                       time_ms=timed.time_ms, failed=bool(estimate.failed), failure_reason=estimate.failure_reason,
                       depth=depth, rotation_std_deg=getattr(estimate, "rotation_std_deg", None),
                       translation_direction_std_deg=getattr(estimate, "translation_direction_std_deg", None),
                       focal_r=_focal(getattr(estimate, "K_r", None)), focal_s=_focal(getattr(estimate, "K_s", None)),
                       pose_ambiguous=flags.get("pose_ambiguous"),
                       pose_rival_cost_ratio=flags.get("pose_rival_cost_ratio"),
                       focal_profile_determined=flags.get("focal_profile_determined"),
                       residual_correlation_area=flags.get("residual_correlation_area"),
                       learned_seeds=flags.get("learned_seeds"), learned_matches=flags.get("learned_matches"),
                       learned_layers=flags.get("learned_layers"), epipolar_fit=flags.get("epipolar_fit"))


def summarise_pairs(outcomes: Iterable[PairOutcome],
                    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS_DEG) -> PairsEvaluation:
    """AUC, mAP and the depth summary of scored pairs."""
    outcomes = tuple(outcomes)
    errors = [outcome.pose_error for outcome in outcomes]
    depths = [outcome.depth for outcome in outcomes if outcome.depth is not None]
    return PairsEvaluation(pairs=outcomes, thresholds=tuple(thresholds), auc=PERCENT * pose_auc(errors, thresholds),
                           map=PERCENT * pose_map(errors, thresholds),
                           depth=summarise_depth_errors(depths) if depths else None)


def evaluate_pairs(samples: Iterable[PairSample], estimator: TwoViewEstimator, total: int | None = None,
                   progress: bool = True, description: str = "pairs",
                   thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS_DEG) -> PairsEvaluation:
    """Run ``estimator`` on every sample, with a tqdm progress bar, and score the pairs.

    ``total`` is the number of samples, for the progress bar.
    """
    bar = tqdm.tqdm(samples, total=total, desc=description, unit="pair", disable=not progress)
    outcomes = [score_pair(sample, run_timed(estimator, sample.image_r, sample.image_s, sample.K_r, sample.K_s))
                for sample in bar]
    return summarise_pairs(outcomes, thresholds)
