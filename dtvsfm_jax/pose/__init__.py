"""Relative pose from pixel correspondences.

* :mod:`.essential`: essential-matrix geometry (pose to ``E``, normalised pixels, Sampson
  distances, the 8-point solver, the decomposition of ``E`` with its cheirality test);
* :mod:`.host_estimator`: OpenCV's estimators (with the USAC fallback after OpenCV 5's
  ``solvePoly`` assertion) and poselib's LO-RANSAC, on the host;
* :mod:`.ransac`: a jit- and vmap-compatible RANSAC in JAX, the batched path's;
* :mod:`.plane_parallax`: the JAX RANSAC's plane-and-parallax hypotheses;
* :mod:`.polish`: the pose polished on the MSAC cost of the correspondences;
* :mod:`.calibrated_fundamental`: fundamental matrices with the cameras' degrees of
  freedom (known intrinsics, one unknown shared focal length), the classical flow's
  epipolar fits.
"""
