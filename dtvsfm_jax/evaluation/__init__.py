"""Benchmark evaluations of two-view estimators, in the published protocols.

* :mod:`.pair_samples`: the image pairs of a SuperGlue pairs file, loaded and resized with
  their intrinsics, ground-truth pose and (optionally) reference-view depth.
* :mod:`.two_view_estimate`: what an evaluated estimator returns, and timing one call.
* :mod:`.pairs`: the pairs-file evaluation (pose AUC / mAP, failures at 180 degrees,
  median-scaled depth errors), as ``dtvsfm eval pairs`` reports it.
* :mod:`.demon`: the DeMoN test-set evaluation (its depth and motion errors).
* :mod:`.sequences`: two-view poses of consecutive frames chained into a trajectory, the
  scale between pairs recovered from their depth maps, and its ATE.
* :mod:`.sift_baseline`: the classical peer, SIFT matches + essential-matrix RANSAC.
* :mod:`.xfeat_baseline`: the learned sparse peer, XFeat matches + the same estimator.
* :mod:`.plots`: the cumulative pose-error curve as a PNG.
"""
