"""Evaluation metrics of the published benchmarks (NumPy: evaluation code, not traced).

* :mod:`.pose`: rotation / translation angle errors, SuperGlue's pose error and AUC,
  PDC-Net's mAP (ScanNet-1500, YFCC100M).
* :mod:`.depth`: DeMoN's depth errors (L1-inv, sc-inv, L1-rel) with its scale handling,
  median scaling, and DeMoN's motion errors.
* :mod:`.trajectory`: Umeyama Sim(3) / SE(3) alignment and ATE RMSE (KITTI, TUM RGB-D).
"""

from dtvsfm_jax.metrics.depth import (
    DepthErrors,
    MotionErrors,
    demon_depth_errors,
    demon_motion_errors,
    depth_errors,
    median_scale,
    median_scaled_depth_errors,
    valid_depth_mask,
)
from dtvsfm_jax.metrics.pose import (
    DEFAULT_THRESHOLDS_DEG,
    FAILED_ERROR_DEG,
    PoseError,
    pose_accuracy,
    pose_auc,
    pose_error,
    pose_map,
    rotation_angle_error,
    rotation_translation,
    translation_angle_error,
)
from dtvsfm_jax.metrics.trajectory import (
    Similarity,
    TrajectoryError,
    absolute_trajectory_error,
    umeyama_alignment,
)

__all__ = [
    "DEFAULT_THRESHOLDS_DEG",
    "FAILED_ERROR_DEG",
    "DepthErrors",
    "MotionErrors",
    "PoseError",
    "Similarity",
    "TrajectoryError",
    "absolute_trajectory_error",
    "demon_depth_errors",
    "demon_motion_errors",
    "depth_errors",
    "median_scale",
    "median_scaled_depth_errors",
    "pose_accuracy",
    "pose_auc",
    "pose_error",
    "pose_map",
    "rotation_angle_error",
    "rotation_translation",
    "translation_angle_error",
    "umeyama_alignment",
    "valid_depth_mask",
]
