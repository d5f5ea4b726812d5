"""Quality of every flow backend: synthetic EPE and sparsification, ScanNet epipolar error.

Usage::

    python benchmarks/flow_quality.py --json PATH [--quick] [--backends classical,classical_asift_seeds,learned]

``classical_asift_seeds`` is the classical backend with ``learned_seeds=False``: its seeds
from ASIFT matches alone, without the ALIKED + LightGlue matches of the default.
``classical_static_lightglue`` is the classical backend with ``learned_adaptive=False``:
LightGlue without early stopping and point pruning, all nine layers on every keypoint.
``classical_calibrated`` is the classical backend given each pair's known intrinsics, as the
pipeline runs it: its dense passes fit the essential matrix of those intrinsics instead of
a free fundamental matrix (:func:`dtvsfm_jax.pipeline.initial_pose.flow_epipolar_fit`);
the others see the images alone.

Synthetic (held-out seeds ``HELD_OUT_SEED_START + i``, disjoint from the flow training
and validation seeds; scene size as in the flow training configuration unless
``--synthetic-size`` says otherwise), both directions of every pair, over the pixels
whose ground truth is visible in the other view:

* ``epe_all``: mean end-point error; ``epe_confident``: mean EPE where confidence >= 0.1;
* sparsification: for each fraction ``x`` of ``SPARSIFICATION_FRACTIONS``, the mean EPE of
  the ``x`` most confident pixels (``sparsification_auc``, the area under that curve
  over ``x`` in ``[0, 1]`` by the trapezoid rule) and of the ``x`` pixels with the lowest
  true EPE (``oracle_auc``, the best any confidence could do); averaged over the
  direction-pairs. Lower is better; equal values mean a perfect ranking.

ScanNet sample (``../shared/data/scannet_sample`` beside the repository, 640x480, ``K``
scaled from 1296x968, ground-truth ``T_0to1``), the reference-to-source flow: the
Sampson distance in pixels of ``(p, p + Y_rs(p))`` under the ground-truth essential
matrix, pooled over all pairs:

* ``sampson_median_all``: median over all pixels;
* ``sampson_median_confident``: median over pixels with confidence >= 0.1;
* ``frac_confident``: fraction of all pixels with confidence >= 0.1;
* ``frac_confident_under_1px``: fraction of the confident pixels within 1 px.

Timing: the first call of each backend (JIT compilation, feature set-up) is reported
apart; ``median_ms`` is the median over the remaining calls. All backends run in this
process on the same pairs. A backend that cannot be built is reported with
``{"unavailable": REASON}``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from dtvsfm_jax.data.images import read_image
from dtvsfm_jax.data.pairs_file import read_pairs, resize_with_intrinsics
from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.pose.essential import essential_from_pose, normalise_pixels, sampson_error_px
from dtvsfm_jax.flow import make_flow_backend
from dtvsfm_jax.flow.classical import ClassicalFlowConfig
from dtvsfm_jax.geometry import pixel_grid
from dtvsfm_jax.pipeline import PipelineConfig
from dtvsfm_jax.pipeline.initial_pose import flow_epipolar_fit

#: Confidence at or above which a pixel counts as confident (the issue's threshold).
CONFIDENCE_THRESHOLD = 0.1
#: First render seed of the held-out synthetic pairs (training uses 0.., validation 1e6..).
HELD_OUT_SEED_START = 2_000_000
#: Fractions of the most confident pixels at which the sparsification curve is sampled.
SPARSIFICATION_FRACTIONS = np.round(np.linspace(0.05, 1.0, 20), 2)
#: Protocol resolution of the ScanNet pairs.
SCANNET_SIZE = (640, 480)
#: Default location of the ScanNet sample, relative to the repository root.
SCANNET_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "scannet_sample"
#: Pair counts of a full and a quick run.
FULL = {"synthetic_pairs": 8, "scannet_pairs": 15}
QUICK = {"synthetic_pairs": 2, "scannet_pairs": 1}


def sparsification_curve(epe: np.ndarray, confidence: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean EPE of the most confident ``x`` of pixels, and of the ``x`` with the lowest EPE."""
    by_confidence = epe[np.argsort(-confidence, kind="stable")]
    by_error = np.sort(epe)
    counts = np.maximum(np.round(SPARSIFICATION_FRACTIONS * len(epe)).astype(int), 1)
    mean_of_first = lambda values: np.cumsum(values)[counts - 1] / counts  # noqa: E731
    return mean_of_first(by_confidence), mean_of_first(by_error)


def area_under(curve: np.ndarray) -> float:
    """Trapezoid area of a curve sampled at ``SPARSIFICATION_FRACTIONS`` (held flat down to 0)."""
    x = np.concatenate([[0.0], SPARSIFICATION_FRACTIONS])
    y = np.concatenate([curve[:1], curve])
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(x)))


class CalibratedClassicalFlow:
    """``classical_calibrated`` (module docstring): the classical flow with the essential-matrix fit of ``K``."""

    takes_intrinsics = True

    def __init__(self):
        self.flow = make_flow_backend("classical")

    def __call__(self, image_r, image_s, K_r, K_s):
        return self.flow(image_r, image_s, epipolar_fit=flow_epipolar_fit(K_r, K_s, PipelineConfig()))


def timed(backend, image_r, image_s, K_r, K_s):
    start = time.perf_counter()
    prediction = (backend(image_r, image_s, K_r, K_s) if getattr(backend, "takes_intrinsics", False)
                  else backend(image_r, image_s))
    return prediction, 1000.0 * (time.perf_counter() - start)


def synthetic_quality(backend, pairs) -> tuple[dict, list[float], list[dict]]:
    """EPE and sparsification over both directions of the rendered pairs."""
    epe_all, epe_confident, aucs, oracle_aucs, times, per_pair = [], [], [], [], [], []
    for seed, pair in pairs:
        prediction, ms = timed(backend, pair.image_r, pair.image_s, pair.K, pair.K)
        times.append(ms)
        for flow, truth, valid, confidence in ((prediction.flow_r2s, pair.flow_r2s, pair.valid_r, prediction.confidence_r),
                                               (prediction.flow_s2r, pair.flow_s2r, pair.valid_s, prediction.confidence_s)):
            epe = np.linalg.norm(flow - np.asarray(truth), axis=-1)[np.asarray(valid)]
            confidence = confidence[np.asarray(valid)]
            curve, oracle = sparsification_curve(epe, confidence)
            epe_all.append(epe)
            epe_confident.append(epe[confidence >= CONFIDENCE_THRESHOLD])
            aucs.append(area_under(curve))
            oracle_aucs.append(area_under(oracle))
        per_pair.append({"seed": seed, "epe_r2s": float(epe_all[-2].mean()), "auc_r2s": aucs[-2], "ms": ms})
    confident = np.concatenate(epe_confident)
    summary = {
        "epe_all": float(np.concatenate(epe_all).mean()),
        "epe_confident": float(confident.mean()) if confident.size else None,
        "sparsification_auc": float(np.mean(aucs)),
        "oracle_auc": float(np.mean(oracle_aucs)),
    }
    return summary, times, per_pair


def ground_truth_sampson_px(record_K_r, record_K_s, T_0to1, flow_r2s: np.ndarray) -> np.ndarray:
    """Sampson distance (pixels) of ``(p, p + flow(p))`` under ``E = [t]_x R`` of the true pose."""
    height, width = flow_r2s.shape[:2]
    p_r = np.asarray(pixel_grid(height, width)).reshape(-1, 2)
    p_s = p_r + flow_r2s.reshape(-1, 2)
    K_r, K_s = jnp.asarray(record_K_r, jnp.float32), jnp.asarray(record_K_s, jnp.float32)
    E = essential_from_pose(jnp.asarray(T_0to1[:3, :3], jnp.float32), jnp.asarray(T_0to1[:3, 3], jnp.float32))
    E = E / jnp.linalg.norm(E)
    squared = sampson_error_px(E, normalise_pixels(K_r, jnp.asarray(p_r)), normalise_pixels(K_s, jnp.asarray(p_s)), K_r, K_s)
    return np.sqrt(np.asarray(squared)).reshape(height, width)


def scannet_quality(backend, pairs) -> tuple[dict, list[float], list[dict]]:
    """Epipolar error of the reference-to-source flow under the true pose, pooled over pairs."""
    errors_all, errors_confident, fractions, times, per_pair = [], [], [], [], []
    for name, image_r, image_s, K_r, K_s, T in pairs:
        prediction, ms = timed(backend, image_r, image_s, K_r, K_s)
        times.append(ms)
        error = ground_truth_sampson_px(K_r, K_s, T, prediction.flow_r2s)
        confident = prediction.confidence_r >= CONFIDENCE_THRESHOLD
        errors_all.append(error.ravel())
        errors_confident.append(error[confident])
        fractions.append(float(confident.mean()))
        per_pair.append({"pair": name, "frac_confident": fractions[-1], "ms": ms, "status": prediction.status,
                         "sampson_median_confident": float(np.median(error[confident])) if confident.any() else None})
    confident = np.concatenate(errors_confident)
    summary = {
        "sampson_median_all": float(np.median(np.concatenate(errors_all))),
        "sampson_median_confident": float(np.median(confident)) if confident.size else None,
        "frac_confident": float(np.mean(fractions)),
        "frac_confident_under_1px": float(np.mean(confident < 1.0)) if confident.size else None,
    }
    return summary, times, per_pair


def load_scannet(directory: Path, count: int):
    records = read_pairs(directory / "pairs_with_gt.txt")[:count]
    pairs = []
    for record in records:
        image_r, K_r = resize_with_intrinsics(read_image(directory / record.name0), record.K0, SCANNET_SIZE)
        image_s, K_s = resize_with_intrinsics(read_image(directory / record.name1), record.K1, SCANNET_SIZE)
        pairs.append((f"{record.name0} {record.name1}", image_r, image_s, K_r, K_s, record.T_0to1))
    return pairs


def build_backend(name: str):
    """A registered backend by name, or ``classical_asift_seeds``, ``classical_static_lightglue`` or
    ``classical_calibrated`` (module docstring)."""
    if name == "classical_asift_seeds":
        return make_flow_backend("classical", config=ClassicalFlowConfig(learned_seeds=False))
    if name == "classical_static_lightglue":
        return make_flow_backend("classical", config=ClassicalFlowConfig(learned_adaptive=False))
    if name == "classical_calibrated":
        return CalibratedClassicalFlow()
    return make_flow_backend(name)


def default_scene() -> SceneConfig:
    """The scene size the flow network is trained at (its training configuration)."""
    from dtvsfm_jax.train.flow import FlowTrainConfig

    return FlowTrainConfig().scene


def timing(times: list[float]) -> dict:
    return {"first_call_ms": times[0], "median_ms": float(np.median(times[1:])) if len(times) > 1 else None,
            "calls": len(times)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, type=Path, help="where to write the results")
    parser.add_argument("--quick", action="store_true", help=f"fewer pairs ({QUICK})")
    parser.add_argument("--backends", default="classical,classical_asift_seeds,learned",
                        help="comma-separated backend names")
    parser.add_argument("--synthetic-size", default=None, help="WxH of the synthetic pairs (default: flow training size)")
    parser.add_argument("--scannet-dir", type=Path, default=SCANNET_DIR)
    args = parser.parse_args(argv)
    counts = QUICK if args.quick else FULL
    scene = default_scene()
    if args.synthetic_size:
        width, height = (int(v) for v in args.synthetic_size.lower().split("x"))
        scene = SceneConfig(width=width, height=height)
    synthetic = [(HELD_OUT_SEED_START + i, render_pair(HELD_OUT_SEED_START + i, scene))
                 for i in range(counts["synthetic_pairs"])]
    scannet = load_scannet(args.scannet_dir, counts["scannet_pairs"]) if args.scannet_dir.is_dir() else []

    results = {"backends": {}, "details": {}}
    for name in args.backends.split(","):
        try:
            backend = build_backend(name)
        except Exception as error:  # a backend that cannot load is a result, reported with its reason
            results["backends"][name] = {"unavailable": f"{type(error).__name__}: {error}"}
            print(f"{name}: unavailable ({type(error).__name__}: {error})")
            continue
        synthetic_summary, synthetic_times, synthetic_pairs = synthetic_quality(backend, synthetic)
        entry = {"synthetic": synthetic_summary}
        details = {"synthetic_timing": timing(synthetic_times), "synthetic_pairs": synthetic_pairs}
        if scannet:
            scannet_summary, scannet_times, scannet_pairs = scannet_quality(backend, scannet)
            entry["scannet_sample"] = scannet_summary
            details.update({"scannet_timing": timing(scannet_times), "scannet_pairs": scannet_pairs})
        else:
            entry["scannet_sample"] = {"unavailable": f"{args.scannet_dir} not found"}
        results["backends"][name] = entry
        results["details"][name] = details
        print(f"{name}: synthetic {json.dumps(entry['synthetic'])}")
        print(f"{name}: scannet_sample {json.dumps(entry['scannet_sample'])}")
        print(f"{name}: timing synthetic {json.dumps(details['synthetic_timing'])}"
              + (f" scannet {json.dumps(details['scannet_timing'])}" if scannet else ""))
    results["command"] = " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv if argv is not None else sys.argv[1:])])
    results["config"] = {"synthetic_size": [scene.width, scene.height], "synthetic_seeds": [s for s, _ in synthetic],
                         "scannet_size": list(SCANNET_SIZE), "scannet_pairs": len(scannet),
                         "confidence_threshold": CONFIDENCE_THRESHOLD,
                         "sparsification_fractions": SPARSIFICATION_FRACTIONS.tolist()}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
