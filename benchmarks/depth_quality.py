"""Depth quality on held-out synthetic pairs: the WBA depth, the plain depth network and the completion network.

Usage::

    python benchmarks/depth_quality.py --json PATH [--quick] [--pairs N]
        [--checkpoint CKPT] [--completion-checkpoint CKPT]

For each held-out pair (seeds ``HELD_OUT_SEED_START + i``, disjoint from the depth
training seeds ``0..`` and validation seeds ``1e6..``; the scene of the completion
checkpoint's training configuration, 192x144 for the shipped one) the pipeline
``TwoViewSfM(PipelineConfig())`` (classical flow, the WBA depth as its output) estimates
the pose and the WBA depth, and the reference-view depth of each method is compared
with the ground truth:

* ``wba``: the pipeline's WBA depth ``depth_r`` (pixels where it is 0 are unobserved and
  left out; ``coverage`` says how many remain);
* ``network_estimated_pose`` / ``network_gt_pose``: the plain pose-conditioned network
  (``--checkpoint``, the shipped ``depth_small``) fed the estimated / true pose;
* ``completed_estimated_pose``: the completion network (``--completion-checkpoint``, the
  shipped ``depth_completion``) fed the estimated pose and the WBA depth with its weight
  ``mask_r * confidence_r``, what ``--depth-source completed`` returns;
* ``completed_gt_pose``: the same network fed the true pose (translation normalised to
  ``||t|| = 1``) and the same WBA inputs.

Each method is scored over all pixels with a ground-truth depth (``all``), over the
WBA-observed pixels only (``wba_pixels``, the like-for-like comparison with ``wba``), and
over the pixels that the source view sees (``covisible``, the ground truth's ``valid_r``)
and those it does not (``not_covisible``: occluded in the source view or outside it,
where two views carry no depth evidence and a network has only its prior; up to
``1 - min_overlap`` of a pair's pixels, by the scene's ``min_overlap``). A subset in which a
method predicts no pixel is left out of that method's mean.

Metrics (:mod:`dtvsfm_jax.metrics.depth`): DeMoN's L1-inv, sc-inv and L1-rel, per pair
and then averaged over pairs (and, in ``*_median_over_pairs``, their median over pairs:
one pair whose pose went wrong can dominate a mean). ``demon`` is DeMoN's protocol: the ground truth divided by
``||t_gt||``, the prediction (for ``||t|| = 1``) left as it is, so L1-inv and L1-rel also
measure the scale error of the translation; ``median_scaled`` first scales the
prediction by ``median(z*) / median(z)`` (scale-invariant). The pipeline's pose errors
(DeMoN's rotation and signed translation-angle errors, degrees) are reported too. Pairs
on which the pipeline failed are counted in ``pipeline_failures`` and left out of every
method but ``network_gt_pose``.

Timing, all in this process on the same pairs: each network's first call (JIT
compilation) is reported apart (``*_compile_ms``), ``*_median_ms`` is the median of the
remaining calls; ``pipeline_first_ms`` and ``pipeline_median_ms`` likewise for the
pipeline run.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from dtvsfm_jax.checkpoints.store import load_metadata
from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.depth.predict import COMPLETION_CHECKPOINT, DEFAULT_CHECKPOINT, load_depth_model, predict_depth
from dtvsfm_jax.metrics.depth import demon_depth_errors, demon_motion_errors, median_scaled_depth_errors
from dtvsfm_jax.pipeline.config import PipelineConfig
from dtvsfm_jax.pipeline.two_view import TwoViewSfM

#: First render seed of the held-out pairs (depth training uses 0.., validation 1e6..).
HELD_OUT_SEED_START = 2_000_000
#: Pair counts of a full and a quick run.
FULL_PAIRS, QUICK_PAIRS = 16, 2
METHODS = ("wba", "network_estimated_pose", "network_gt_pose", "completed_estimated_pose", "completed_gt_pose")
PIXEL_SETS = ("all", "wba_pixels", "covisible", "not_covisible")
METRICS = ("l1_inv", "sc_inv", "l1_rel")


def _timed(times: list, function, *args):
    started = time.perf_counter()
    value = function(*args)
    times.append(1e3 * (time.perf_counter() - started))
    return value


def _errors_json(depth_pred, depth_gt, t_gt) -> dict:
    demon = demon_depth_errors(depth_pred, depth_gt, t_gt)
    scaled = median_scaled_depth_errors(depth_pred, depth_gt)
    return {"demon": {m: getattr(demon, m) for m in METRICS},
            "median_scaled": {m: getattr(scaled, m) for m in METRICS},
            "coverage": demon.n_valid / depth_gt.size}


def _mean_over_pairs(records: list[dict]) -> dict:
    if not records:
        return {"pairs": 0}
    summary = {"pairs": len(records), "coverage": float(np.mean([r["coverage"] for r in records]))}
    for protocol in ("demon", "median_scaled"):
        summary[protocol] = {m: float(np.mean([r[protocol][m] for r in records])) for m in METRICS}
        summary[f"{protocol}_median_over_pairs"] = {m: float(np.median([r[protocol][m] for r in records]))
                                                    for m in METRICS}
    return summary


def _unit_translation(T: np.ndarray) -> np.ndarray:
    T = np.array(T, dtype=np.float64, copy=True)
    T[:3, 3] /= np.linalg.norm(T[:3, 3])
    return T


def _timing(times: list) -> dict:
    return {"compile_ms": times[0] if times else None,
            "median_ms": float(np.median(times[1:])) if len(times) > 1 else None}


def run(num_pairs: int, checkpoint: Path, completion_checkpoint: Path) -> dict:
    network, completion = load_depth_model(checkpoint), load_depth_model(completion_checkpoint)
    scene = load_metadata(completion_checkpoint)["config"]["scene"]
    config = SceneConfig(width=scene["width"], height=scene["height"])
    pipeline = TwoViewSfM(PipelineConfig())
    per_pair, failures = [], []
    times = {"network": [], "completion": [], "pipeline": []}
    for index in range(num_pairs):
        seed = HELD_OUT_SEED_START + index
        pair = render_pair(seed, config)
        t_gt = pair.T_0to1[:3, 3]
        views = (pair.image_r, pair.image_s, pair.K, pair.K)
        depths = {"network_gt_pose": _timed(times["network"], predict_depth, network, *views, pair.T_0to1)}
        result = _timed(times["pipeline"], pipeline.run, *views)
        record = {"seed": seed}
        if result.failed:
            failures.append({"seed": seed, "reason": result.failure_reason})
        else:
            wba = (result.depth_r, result.mask_r * result.confidence_r)
            depths.update({
                "wba": result.depth_r,
                "network_estimated_pose": _timed(times["network"], predict_depth, network, *views, result.T_0to1),
                "completed_estimated_pose": _timed(times["completion"], predict_depth, completion, *views,
                                                   result.T_0to1, *wba),
                "completed_gt_pose": _timed(times["completion"], predict_depth, completion, *views,
                                            _unit_translation(pair.T_0to1), *wba),
            })
            motion = demon_motion_errors(result.T_0to1, pair.T_0to1)
            record.update({"rotation_error_deg": float(motion.rotation),
                           "translation_angle_error_deg": float(motion.translation_angle),
                           "wba_status": str(result.flags.get("wba_status"))})
        covisible = np.asarray(pair.valid_r, bool)
        subsets = {"all": True, "covisible": covisible, "not_covisible": ~covisible}
        if not result.failed:
            subsets["wba_pixels"] = result.depth_r > 0
        for method, depth in depths.items():
            record[method] = {}
            for pixels, mask in subsets.items():
                errors = _errors_json(np.where(mask, depth, 0.0), pair.depth_r, t_gt)
                if errors["coverage"] > 0:  # a subset without a predicted pixel is left out, not scored inf
                    record[method][pixels] = errors
        per_pair.append(record)
    summary = {method: {pixels: _mean_over_pairs([r[method][pixels] for r in per_pair
                                                   if method in r and pixels in r[method]])
                        for pixels in PIXEL_SETS}
               for method in METHODS}
    estimated = [r for r in per_pair if "rotation_error_deg" in r]
    return {
        "pairs": num_pairs,
        "image_size": [config.width, config.height],
        "seeds": [HELD_OUT_SEED_START, HELD_OUT_SEED_START + num_pairs - 1],
        "checkpoint": str(checkpoint),
        "completion_checkpoint": str(completion_checkpoint),
        "methods": summary,
        "pose_errors_deg": {
            "rotation_mean": float(np.mean([r["rotation_error_deg"] for r in estimated])) if estimated else None,
            "translation_angle_mean": (float(np.mean([r["translation_angle_error_deg"] for r in estimated]))
                                       if estimated else None),
        },
        "pipeline_failures": failures,
        "timings_ms": {name: _timing(values) for name, values in times.items()},
        "per_pair": per_pair,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", required=True, help="file to write the results to")
    parser.add_argument("--quick", action="store_true", help=f"{QUICK_PAIRS} pairs instead of {FULL_PAIRS}")
    parser.add_argument("--pairs", type=int, default=None, help="number of held-out pairs (overrides --quick)")
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT, help="plain depth checkpoint")
    parser.add_argument("--completion-checkpoint", type=Path, default=COMPLETION_CHECKPOINT,
                        help="completion depth checkpoint")
    args = parser.parse_args(argv)
    num_pairs = args.pairs if args.pairs is not None else (QUICK_PAIRS if args.quick else FULL_PAIRS)
    if num_pairs < 1:
        parser.error("--pairs must be at least 1")
    results = {"command": shlex.join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]), "quick": args.quick,
               **run(num_pairs, args.checkpoint, args.completion_checkpoint)}
    text = json.dumps(results, indent=2)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
