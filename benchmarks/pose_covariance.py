"""Is the WBA's pose covariance calibrated? Synthetic pairs with known flow noise, and the ScanNet sample.

``python benchmarks/pose_covariance.py --json PATH [--quick] [--pairs N] [--size W H] [--noise PX]
[--noise-blur-px B] [--scannet DIR]``

Synthetic (:func:`dtvsfm_jax.data.synthetic.render_pair`, seeds from
:data:`SYNTHETIC_SEED0`): the true flow of both directions plus noise drawn exactly as
the covariance's model assumes (:mod:`dtvsfm_jax.wba.covariance`): site weights
``w ~ U(0.3, 1)`` (0 where the pixel is not seen by the other view) and noise
``N(0, sigma^2 / w)`` per flow component. The WBA (:data:`SOLVER`: converged, float32 as
the pipeline runs it) starts from the true pose moved by :data:`START_PERTURBATION` with
depths triangulated there. Per pair the rotation error vector ``e_R = log(R R_true^T)``
and the translation-direction error ``e_t = P_u (u_true - u)`` (in the tangent plane at
the estimate ``u``) are compared with the predicted ``Cov_w`` and ``Cov_dir``:

* ``rotation_within_2sigma``: the fraction of pairs with ``e_R^T Cov_w^{-1} e_R`` below the
  chi-square quantile (3 degrees of freedom) of probability 0.9545, the content of a
  one-dimensional 2-sigma interval; a calibrated covariance gives about 0.95.
  ``translation_direction_within_2sigma`` likewise in 2 dimensions.
* ``rotation_error_below_2_std``: the fraction with ``|e_R| <= 2 rotation_std_deg``, and
  ``expected_rotation_error_below_2_std`` the same fraction under the predicted Gaussians
  (Monte Carlo per pair): their agreement is the calibration of the reported number.
* ``converged``: the same figures over the pairs whose solve met the tolerance test
  (``Status.CONVERGED``). The covariance describes the curvature at a minimum; a solve that
  ran out of iterations short of one is further off than its covariance says.
* ``spearman_rotation`` / ``spearman_translation``: Spearman's rank correlation of the
  predicted standard deviation with the true error over the pairs.
* ``median_correlation_area``: the residuals' correlation area the covariance was
  inflated by (:mod:`dtvsfm_jax.wba.residual_correlation`; 1 for independent residuals).

Three synthetic cases run on the same pairs: ``synthetic``, the noise as above;
``synthetic_correlated``, the noise of each component smoothed by a Gaussian of
``--noise-blur-px`` pixels and scaled back to the same per-pixel variance (correlation
area ``4 pi B^2``), with the covariance as the WBA reports it; and
``synthetic_correlated_uncorrected``, the same with ``WBAConfig.correlation_radius_px = 0``
(the covariance of independent residuals).

ScanNet (with ``--scannet DIR``, the 15-pair sample at 640x480; the classical flow takes
about 11 s a pair): the whole pipeline at its defaults; per pair the predicted standard
deviations and the true errors, Spearman's correlation of the two over the successful
pairs (rotation, translation direction, and ``max`` of the two against the pose error),
the 2-sigma fractions (the flow's errors are neither independent nor Gaussian there), the
median ratio of the true error to the predicted standard deviation, and the same
Spearman correlations and ratios for the standard deviations of the independent model
(``_independent``: the reported ones over ``sqrt(A)``, ``A`` the pair's correlation area).
Timings are wall-clock medians after compilation, on whatever machine runs this.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from functools import partial
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from dtvsfm_jax.data.pairs_file import read_pairs
from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.evaluation.pair_samples import iter_pair_samples
from dtvsfm_jax.geometry import pixel_grid, triangulate_depth
from dtvsfm_jax.metrics.pose import pose_error
from dtvsfm_jax.pipeline import PipelineConfig, TwoViewSfM
from dtvsfm_jax.wba import WBA_SOLVER, WBAConfig, solve_wba_dense
from solvers import LoopMode, Status
from solvers.compilation import jit as solver_jit
from solvers.lie import se3_exp, se3_inverse, so3_log

#: Seeds of the synthetic pairs (disjoint from the other benchmarks' and the networks' training seeds).
SYNTHETIC_SEED0 = 5_000_000
#: The start: the true pose moved by this tangent vector ``(v, w)`` with a random sign per entry.
START_PERTURBATION = np.array([0.02, 0.02, 0.02, 0.005, 0.005, 0.005])
#: Converged solves: the WBA's damping schedule, up to 60 iterations, stopped by the tolerance test.
SOLVER = dataclasses.replace(WBA_SOLVER, max_iterations=60, mode=LoopMode.TOLERANCE, rtol=1e-8)
#: Probability content of a one-dimensional 2-sigma interval.
TWO_SIGMA = 0.9545
MONTE_CARLO_DRAWS = 4000


@partial(solver_jit, static_argnames=("radius",))
def _solve(T_init, flow_r, flow_s, weight_r, weight_s, K, radius: int):
    height, width = weight_r.shape
    grid = pixel_grid(height, width, flow_r.dtype).reshape(-1, 2)
    depth_r = triangulate_depth(T_init, K, K, grid, grid + flow_r.reshape(-1, 2)).reshape(height, width)
    depth_s = triangulate_depth(se3_inverse(T_init), K, K, grid, grid + flow_s.reshape(-1, 2)).reshape(height, width)
    return solve_wba_dense(T_init, flow_r, flow_s, weight_r, weight_s, K, K, depth_r, depth_s,
                           config=WBAConfig(solver=SOLVER, correlation_radius_px=radius))


def _unit_noise(rng, shape, blur_px: float):
    """``N(0, 1)`` per pixel and component, smoothed by a Gaussian of ``blur_px`` and rescaled to unit variance."""
    noise = rng.normal(size=shape).astype(np.float32)
    if blur_px <= 0:
        return noise
    smooth = np.stack([cv2.GaussianBlur(noise[..., c], (0, 0), blur_px) for c in range(shape[-1])], axis=-1)
    return smooth / smooth.std()


def _noisy_pair(seed: int, size: tuple[int, int], noise_px: float, blur_px: float = 0.0):
    """``(inputs of _solve, T_true)`` of one synthetic pair (module docstring)."""
    pair = render_pair(seed, SceneConfig(width=size[0], height=size[1]))
    rng = np.random.default_rng(seed)

    def direction(flow, valid):
        weight = rng.uniform(0.3, 1.0, valid.shape) * valid
        scale = noise_px / np.sqrt(np.where(weight > 0, weight, 1.0))
        noisy = flow + scale[..., None] * _unit_noise(rng, flow.shape, blur_px)
        return noisy.astype(np.float32), weight.astype(np.float32)

    flow_r, weight_r = direction(pair.flow_r2s, pair.valid_r)
    flow_s, weight_s = direction(pair.flow_s2r, pair.valid_s)
    T_true = np.asarray(pair.T_0to1, np.float64)
    T_true[:3, 3] /= np.linalg.norm(T_true[:3, 3])
    delta = START_PERTURBATION * rng.choice([-1.0, 1.0], 6)
    T_init = np.asarray(se3_exp(jnp.asarray(delta)), np.float64) @ T_true
    inputs = tuple(jnp.asarray(a, jnp.float32) for a in (T_init, flow_r, flow_s, weight_r, weight_s, pair.K))
    return inputs, T_true


def _direction_error(T, T_true):
    """``e_t = P_u (u_true - u)`` ``(3,)`` with ``u`` the estimated unit direction."""
    u, u_true = T[:3, 3] / np.linalg.norm(T[:3, 3]), T_true[:3, 3] / np.linalg.norm(T_true[:3, 3])
    return (np.eye(3) - np.outer(u, u)) @ (u_true - u)


def _mahalanobis_sq(error, covariance, rank):
    """``e^T C^+ e`` with the pseudo-inverse of rank ``rank`` (the direction covariance has rank 2)."""
    return float(error @ np.linalg.pinv(covariance, hermitian=True, rcond=1e-9) @ error) if rank else 0.0


def _expected_fraction_below(covariance, threshold, rng):
    """``P(|e| <= threshold)`` for ``e ~ N(0, covariance)``, by Monte Carlo."""
    draws = rng.multivariate_normal(np.zeros(len(covariance)), covariance, MONTE_CARLO_DRAWS, method="eigh")
    return float(np.mean(np.linalg.norm(draws, axis=1) <= threshold))


def _spearman(predicted, errors):
    rho = stats.spearmanr(predicted, errors).statistic
    return None if not np.isfinite(rho) else float(rho)


def _calibration(rows: list[dict]) -> dict:
    """The calibration figures of the module docstring over ``rows`` (None where empty)."""
    fraction = lambda values: float(np.mean(values)) if values else None  # noqa: E731
    return {
        "rotation_within_2sigma": fraction([r["rotation_mahalanobis_sq"] <= stats.chi2.ppf(TWO_SIGMA, 3) for r in rows]),
        "translation_direction_within_2sigma": fraction(
            [r["translation_mahalanobis_sq"] <= stats.chi2.ppf(TWO_SIGMA, 2) for r in rows]),
        "rotation_error_below_2_std": fraction([r["rotation_error_deg"] <= 2 * r["rotation_std_deg"] for r in rows]),
        "expected_rotation_error_below_2_std": fraction([r["expected_rotation_below_2_std"] for r in rows]),
        "translation_error_below_2_std": fraction(
            [r["translation_direction_error_deg"] <= 2 * r["translation_direction_std_deg"] for r in rows]),
        "mean_rotation_mahalanobis_sq": fraction([r["rotation_mahalanobis_sq"] for r in rows]),
        "median_rotation_mahalanobis_sq": float(np.median([r["rotation_mahalanobis_sq"] for r in rows])) if rows else None,
        "median_residual_std_px": float(np.median([r["residual_std_px"] for r in rows])) if rows else None,
        "median_correlation_area": float(np.median([r["correlation_area"] for r in rows])) if rows else None,
        "spearman_rotation": _spearman([r["rotation_std_deg"] for r in rows], [r["rotation_error_deg"] for r in rows]),
        "spearman_translation": _spearman([r["translation_direction_std_deg"] for r in rows],
                                          [r["translation_direction_error_deg"] for r in rows]),
    }


def run_synthetic(count: int, size: tuple[int, int], noise_px: float, blur_px: float = 0.0,
                  radius: int = WBAConfig().correlation_radius_px) -> dict:
    rng = np.random.default_rng(0)
    rows, times = [], []
    for k in range(count):
        inputs, T_true = _noisy_pair(SYNTHETIC_SEED0 + k, size, noise_px, blur_px)
        start = time.perf_counter()
        result = jax.block_until_ready(_solve(*inputs, radius=radius))
        times.append(1000.0 * (time.perf_counter() - start))
        T = np.asarray(result.T, np.float64)
        u = jax.device_get(result.uncertainty)
        cov = np.asarray(u.covariance, np.float64)
        e_R = np.asarray(so3_log(jnp.asarray(T[:3, :3] @ T_true[:3, :3].T)))
        e_t = _direction_error(T, T_true)
        cov_dir = np.asarray(u.direction_covariance, np.float64)
        sigma_R = np.deg2rad(float(u.rotation_std_deg))
        rows.append({
            "seed": SYNTHETIC_SEED0 + k, "ok": bool(u.ok), "status": int(result.status),
            "residual_std_px": float(np.sqrt(u.residual_variance)), "correlation_area": float(u.correlation_area),
            "rotation_error_deg": float(np.rad2deg(np.linalg.norm(e_R))),
            "translation_direction_error_deg": float(np.rad2deg(np.linalg.norm(e_t))),
            "rotation_std_deg": float(u.rotation_std_deg),
            "translation_direction_std_deg": float(u.translation_direction_std_deg),
            "rotation_mahalanobis_sq": _mahalanobis_sq(e_R, cov[3:6, 3:6], 3),
            "translation_mahalanobis_sq": _mahalanobis_sq(e_t, cov_dir, 2),
            "expected_rotation_below_2_std": _expected_fraction_below(cov[3:6, 3:6], 2 * sigma_R, rng),
        })
        print(f"synthetic {k}: e_R {rows[-1]['rotation_error_deg']:.4f} deg (std {rows[-1]['rotation_std_deg']:.4f}), "
              f"e_t {rows[-1]['translation_direction_error_deg']:.4f} deg "
              f"(std {rows[-1]['translation_direction_std_deg']:.4f})", file=sys.stderr)
    ok = [row for row in rows if row["ok"]]
    converged = [row for row in ok if row["status"] == Status.CONVERGED]
    return {
        "n_pairs": count, "n_ok": len(ok), "size": list(size), "noise_px": noise_px, "noise_blur_px": blur_px,
        "correlation_radius_px": radius, **_calibration(ok),
        "converged": {"n_pairs": len(converged), **_calibration(converged)},
        "median_solve_ms_after_compile": float(np.median(times[1:])) if len(times) > 1 else None,
        "per_pair": rows,
    }


def run_scannet(folder: Path, limit: int | None) -> dict:
    records = read_pairs(folder / "pairs_with_gt.txt")[:limit]
    pipeline = TwoViewSfM(PipelineConfig())
    rows = []
    for sample in iter_pair_samples(records, folder, resize=(640, 480)):
        result = pipeline.run(sample.image_r, sample.image_s, sample.K_r, sample.K_s)
        row = {"name0": sample.name0, "name1": sample.name1, "failed": result.failed,
               "covariance_ok": bool(result.flags.get("covariance_ok", False))}
        if not result.failed:
            errors = pose_error(result.T_0to1, sample.T_0to1)
            row.update(rotation_error_deg=float(errors.rotation), translation_error_deg=float(errors.translation),
                       pose_error_deg=float(errors.pose), rotation_std_deg=result.rotation_std_deg,
                       translation_direction_std_deg=result.translation_direction_std_deg,
                       residual_std_px=result.residual_std_px,
                       correlation_area=result.flags.get("residual_correlation_area"))
            root = np.sqrt(row["correlation_area"])  # the standard deviations of the independent model
            row.update(rotation_std_deg_independent=row["rotation_std_deg"] / root,
                       translation_direction_std_deg_independent=row["translation_direction_std_deg"] / root)
        rows.append(row)
        print(f"scannet {sample.name0}: {row}", file=sys.stderr)
    ok = [row for row in rows if not row["failed"] and row["covariance_ok"]]

    def column(key):
        return [row[key] for row in ok]

    def median_ratio(error_key, std_key):
        return float(np.median([r[error_key] / r[std_key] for r in ok])) if ok else None

    return {
        "n_pairs": len(rows), "n_used": len(ok),
        "spearman_rotation": _spearman(column("rotation_std_deg"), column("rotation_error_deg")),
        "spearman_rotation_independent": _spearman(column("rotation_std_deg_independent"),
                                                   column("rotation_error_deg")),
        "spearman_translation_independent": _spearman(column("translation_direction_std_deg_independent"),
                                                      column("translation_error_deg")),
        "spearman_translation": _spearman(column("translation_direction_std_deg"), column("translation_error_deg")),
        "spearman_pose": _spearman([max(r["rotation_std_deg"], r["translation_direction_std_deg"]) for r in ok],
                                   column("pose_error_deg")),
        "rotation_error_below_2_std": float(np.mean([r["rotation_error_deg"] <= 2 * r["rotation_std_deg"]
                                                     for r in ok])) if ok else None,
        "translation_error_below_2_std": float(np.mean([r["translation_error_deg"]
                                                        <= 2 * r["translation_direction_std_deg"] for r in ok]))
        if ok else None,
        "median_rotation_error_over_std": median_ratio("rotation_error_deg", "rotation_std_deg"),
        "median_translation_error_over_std": median_ratio("translation_error_deg", "translation_direction_std_deg"),
        "median_rotation_error_over_std_independent": median_ratio("rotation_error_deg", "rotation_std_deg_independent"),
        "median_translation_error_over_std_independent": median_ratio("translation_error_deg",
                                                                      "translation_direction_std_deg_independent"),
        "median_correlation_area": float(np.median(column("correlation_area"))) if ok else None,
        "per_pair": rows,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", required=True, help="output JSON path")
    parser.add_argument("--quick", action="store_true", help="10 synthetic pairs and 3 ScanNet pairs")
    parser.add_argument("--pairs", type=int, default=50, help="synthetic pairs (default: %(default)s)")
    parser.add_argument("--size", nargs=2, type=int, default=[192, 144], metavar=("W", "H"))
    parser.add_argument("--noise", type=float, default=0.5, help="flow noise sigma at weight one, px")
    parser.add_argument("--noise-blur-px", type=float, default=1.5,
                        help="Gaussian smoothing of the correlated cases' noise, px (default: %(default)s)")
    parser.add_argument("--scannet", type=Path, help="the ScanNet sample folder (omitted: no ScanNet part)")
    args = parser.parse_args()
    count, size = (10, tuple(args.size)) if args.quick else (args.pairs, tuple(args.size))
    report = {"command": "python " + " ".join(sys.argv), "synthetic": run_synthetic(count, size, args.noise),
              "synthetic_correlated": run_synthetic(count, size, args.noise, args.noise_blur_px),
              "synthetic_correlated_uncorrected": run_synthetic(count, size, args.noise, args.noise_blur_px, radius=0)}
    if args.scannet is not None:
        if not (args.scannet / "pairs_with_gt.txt").is_file():
            raise SystemExit(f"--scannet {args.scannet}: no pairs_with_gt.txt there")
        report["scannet"] = run_scannet(args.scannet, 3 if args.quick else None)
    summary = {name: {k: v for k, v in part.items() if k != "per_pair"} for name, part in report.items()
               if isinstance(part, dict)}
    print(json.dumps(summary, indent=2))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
