"""The JAX essential-matrix RANSAC against OpenCV's estimators: accuracy and time per estimate.

``python benchmarks/ransac_compare.py --json PATH [--quick] [--scannet DIR]``

Estimators, all run in this process on the same correspondences:

* ``jax_ransac``: :func:`dtvsfm_jax.pose.ransac.estimate_essential_ransac` (jitted,
  ``RansacConfig()`` defaults: 4096 8-point hypotheses, LO on the best 16, Levenberg-
  Marquardt on the Sampson error), key ``jax.random.key(i)`` for sample ``i``;
* ``opencv_ransac``: :func:`dtvsfm_jax.pose.host_estimator.estimate_relative_pose_opencv` with
  ``method="ransac"`` (the pipeline's default; the USAC_MAGSAC fallback where it raises);
* ``opencv_usac_magsac`` and ``opencv_usac_accurate``: the same with those methods;
* ``poselib``: where the optional package is installed.

All use a 1.0 px threshold and confidence 0.99; OpenCV's generator is seeded before each
estimate.

Data:

(a) synthetic: :func:`dtvsfm_jax.data.synthetic_correspondences.make_correspondences`
    (640x480, f = 500 px, 5-15 degree rotation, 0.5 px noise, 50% uniform outliers),
    seeds ``0..n-1``;
(b) the ScanNet sample (``../shared/data/scannet_sample`` beside the repository, or
    ``--scannet``), resized to 640x480 with ``K`` scaled, SIFT (4096 keypoints) with the
    0.8 ratio test (:func:`dtvsfm_jax.evaluation.sift_baseline.ratio_test_matches`). The
    JAX estimator gets the matches padded with weight-0 entries to one length (the
    largest count rounded up to a power of two), so one compilation serves every pair;
    the OpenCV estimators drop those entries. Skipped with a message where the folder is absent.

Accuracy: rotation and translation-direction errors in degrees (the SuperGlue protocol of
:mod:`dtvsfm_jax.metrics.pose`, translation sign folded), their medians, and AUC@5/10/20
(percent) of ``max(e_R, e_t)``. Time: milliseconds per estimate, the median over the
samples; every estimator runs once on the first sample of each dataset before timing
(the JAX one compiles: that first call's time is ``compile_ms``), then they take turns
sample by sample. ``--quick``: 6
synthetic scenes and 4 ScanNet pairs, a run under a minute.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from dtvsfm_jax.data.images import read_image
from dtvsfm_jax.data.pairs_file import read_pairs, resize_with_intrinsics
from dtvsfm_jax.data.synthetic_correspondences import CorrespondenceSceneConfig, make_correspondences
from dtvsfm_jax.pose.estimator_config import EssentialEstimatorConfig
from dtvsfm_jax.pose.host_estimator import estimate_relative_pose_opencv
from dtvsfm_jax.evaluation.sift_baseline import SIFT_FEATURES, SIFT_RATIO, ratio_test_matches
from dtvsfm_jax.metrics.pose import DEFAULT_THRESHOLDS_DEG, pose_auc, pose_error
from dtvsfm_jax.pose.ransac import RansacConfig, estimate_essential_ransac

#: Image size of the ScanNet-1500 protocol.
SCANNET_SIZE = (640, 480)
#: Seed of OpenCV's random generator before each estimate.
OPENCV_SEED = 0
THRESHOLD_PX = 1.0
CONFIDENCE = 0.99


def _default_scannet() -> Path:
    return Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "scannet_sample"


def _opencv_estimator(method: str):
    config = EssentialEstimatorConfig(method=method, threshold_px=THRESHOLD_PX, confidence=CONFIDENCE)

    def estimate(points_r, points_s, K_r, K_s, weights, index):
        cv2.setRNGSeed(OPENCV_SEED)
        result = estimate_relative_pose_opencv(points_r, points_s, K_r, K_s, weights=weights, config=config)
        return result.T_0to1, result.success, {"fallback_used": result.fallback_used, "num_inliers": result.num_inliers}

    return estimate


def _jax_estimator(config: RansacConfig):
    def estimate(points_r, points_s, K_r, K_s, weights, index):
        result = estimate_essential_ransac(jnp.asarray(points_r, jnp.float32), jnp.asarray(points_s, jnp.float32),
                                           jnp.asarray(K_r, jnp.float32), jnp.asarray(K_s, jnp.float32),
                                           jax.random.key(index), jnp.asarray(weights, jnp.float32), config)
        result = jax.block_until_ready(result)
        return np.asarray(result.T_0to1, np.float64), bool(result.success), {"num_inliers": int(result.num_inliers)}

    return estimate


def estimators(ransac_config: RansacConfig) -> dict:
    """Name -> ``estimate(points_r, points_s, K_r, K_s, weights, index) -> (T, success, extra)``."""
    table = {"jax_ransac": _jax_estimator(ransac_config)}
    for method in ("ransac", "usac_magsac", "usac_accurate"):
        table[f"opencv_{method}"] = _opencv_estimator(method)
    try:
        import poselib  # noqa: F401
    except ImportError:
        print("poselib not installed: its row is skipped", file=sys.stderr)
    else:
        table["poselib"] = _opencv_estimator("poselib")
    return table


def run_dataset(samples: list[dict], table: dict) -> dict:
    """Every estimator on every sample; returns per-method summaries and per-sample rows.

    Each estimator first runs once on the first sample (the JAX one compiles); then the
    estimators take turns sample by sample, so that a change of load on a shared machine
    falls on all of them alike.
    """
    def call(name, index):
        sample = samples[index]
        start = time.perf_counter()
        T, success, extra = table[name](sample["points_r"], sample["points_s"], sample["K_r"], sample["K_s"],
                                        sample["weights"], index)
        return 1e3 * (time.perf_counter() - start), T, success, extra

    warmup_ms = {name: call(name, 0)[0] for name in table}
    rows = {name: [] for name in table}
    for index, sample in enumerate(samples):
        for name in table:
            time_ms, T, success, extra = call(name, index)
            error = pose_error(T, sample["T_0to1"])
            rows[name].append({"sample": sample["name"], "success": bool(success),
                               "rotation_error_deg": float(error.rotation),
                               "translation_error_deg": float(error.translation),
                               "pose_error_deg": float(error.pose), "time_ms": time_ms, **extra})
    results = {}
    for name in table:
        method_rows = rows[name]
        auc = 100.0 * pose_auc([row["pose_error_deg"] for row in method_rows], DEFAULT_THRESHOLDS_DEG)
        column = lambda key: [row[key] for row in method_rows]
        results[name] = {
            "median_rotation_error_deg": float(np.median(column("rotation_error_deg"))),
            "median_translation_error_deg": float(np.median(column("translation_error_deg"))),
            "mean_rotation_error_deg": float(np.mean(column("rotation_error_deg"))),
            "mean_translation_error_deg": float(np.mean(column("translation_error_deg"))),
            **{f"auc_{int(tau)}": float(a) for tau, a in zip(DEFAULT_THRESHOLDS_DEG, auc)},
            "success_rate": float(np.mean(column("success"))),
            "median_time_ms": float(np.median(column("time_ms"))),
            ("compile_ms" if name == "jax_ransac" else "warmup_ms"): warmup_ms[name],
            "samples": method_rows,
        }
    return results


def synthetic_samples(count: int, config: CorrespondenceSceneConfig) -> list[dict]:
    samples = []
    for seed in range(count):
        scene = make_correspondences(seed, config)
        samples.append({"name": f"seed_{seed}", "points_r": scene.points_r, "points_s": scene.points_s,
                        "K_r": scene.K_r, "K_s": scene.K_s, "T_0to1": scene.T_0to1,
                        "weights": np.ones(len(scene.points_r))})
    return samples


def scannet_samples(root: Path, limit: int | None) -> list[dict]:
    """SIFT matches of each pair, padded with weight-0 entries to one length for all pairs
    (the largest match count rounded up to a power of two), so that the JAX estimator
    compiles once."""
    matches = []
    for record in read_pairs(root / "pairs_with_gt.txt")[:limit]:
        image_r, K_r = resize_with_intrinsics(read_image(root / record.name0), record.K0, SCANNET_SIZE)
        image_s, K_s = resize_with_intrinsics(read_image(root / record.name1), record.K1, SCANNET_SIZE)
        points_r, points_s = ratio_test_matches(image_r, image_s, SIFT_FEATURES, SIFT_RATIO)
        matches.append((record, K_r, K_s, points_r, points_s))
    length = int(2 ** np.ceil(np.log2(max(8, max(len(m[3]) for m in matches)))))
    samples = []
    for record, K_r, K_s, points_r, points_s in matches:
        count = len(points_r)
        padded_r, padded_s, weights = np.zeros((length, 2)), np.zeros((length, 2)), np.zeros(length)
        padded_r[:count], padded_s[:count], weights[:count] = points_r, points_s, 1.0
        samples.append({"name": f"{record.name0} {record.name1}", "points_r": padded_r, "points_s": padded_s,
                        "K_r": K_r, "K_s": K_s, "T_0to1": record.T_0to1, "weights": weights, "num_matches": count})
    return samples


def _print_table(title: str, results: dict) -> None:
    print(f"\n{title}")
    print(f"{'method':22s} {'med e_R':>8s} {'med e_t':>8s} {'AUC@5':>6s} {'AUC@10':>6s} {'AUC@20':>6s} {'ok':>5s} {'ms':>8s}")
    for name, r in results.items():
        print(f"{name:22s} {r['median_rotation_error_deg']:8.3f} {r['median_translation_error_deg']:8.3f} "
              f"{r['auc_5']:6.1f} {r['auc_10']:6.1f} {r['auc_20']:6.1f} {r['success_rate']:5.2f} {r['median_time_ms']:8.1f}")
    if "jax_ransac" in results:
        print(f"jax_ransac compile (first call): {results['jax_ransac']['compile_ms']:.0f} ms")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, help="where to write the results")
    parser.add_argument("--quick", action="store_true", help="few samples, under a minute")
    parser.add_argument("--scannet", type=Path, default=_default_scannet(), help="ScanNet sample folder")
    parser.add_argument("--synthetic-scenes", type=int, default=None)
    args = parser.parse_args(argv)

    ransac_config = RansacConfig(threshold_px=THRESHOLD_PX, confidence=CONFIDENCE)
    scene_config = CorrespondenceSceneConfig(num_points=500, outlier_ratio=0.5, noise_px=0.5)
    num_scenes = args.synthetic_scenes or (6 if args.quick else 30)
    table = estimators(ransac_config)

    output = {
        "command": " ".join([Path(sys.argv[0]).name] + (sys.argv[1:] if argv is None else list(argv))),
        "config": {"ransac_jax": {k: getattr(ransac_config, k) for k in ransac_config.__dataclass_fields__},
                   "threshold_px": THRESHOLD_PX, "confidence": CONFIDENCE,
                   "synthetic": {k: getattr(scene_config, k) for k in scene_config.__dataclass_fields__},
                   "synthetic_scenes": num_scenes, "scannet_size": list(SCANNET_SIZE),
                   "sift_features": SIFT_FEATURES, "sift_ratio": SIFT_RATIO,
                   "jax_backend": jax.default_backend(), "opencv": cv2.__version__},
        "synthetic": run_dataset(synthetic_samples(num_scenes, scene_config), table),
    }
    _print_table(f"(a) synthetic: {num_scenes} scenes, {scene_config.num_points} correspondences, "
                 f"{100 * scene_config.outlier_ratio:.0f}% outliers, {scene_config.noise_px} px noise", output["synthetic"])

    if args.scannet.is_dir():
        samples = scannet_samples(args.scannet, 4 if args.quick else None)
        output["scannet"] = run_dataset(samples, table)
        output["scannet_num_matches"] = [s["num_matches"] for s in samples]
        _print_table(f"(b) ScanNet sample: {len(samples)} pairs at 640x480, SIFT + ratio test "
                     f"(median {int(np.median(output['scannet_num_matches']))} matches)", output["scannet"])
    else:
        message = f"ScanNet sample not found at {args.scannet}: part (b) skipped"
        print(message)
        output["scannet"] = None
        output["scannet_skipped"] = message

    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(output, indent=2))
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
