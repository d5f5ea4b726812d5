"""Write a :class:`~dtvsfm_jax.pipeline.TwoViewResult` to a folder.

Files (``run`` and ``demo`` write the same set)::

    pose.json            R, t, T_0to1 (4x4), scale convention, flags, timings, history, the pose
                         covariance and its standard deviations, the calibration mode and K_r, K_s
    depth_r.npy/.png     reference depth (float32, unit of t; 0 = unknown) and a colour map
    depth_s.npy/.png     source depth, likewise
    confidence_r.png     flow confidences (grey, white = 1)
    confidence_s.png
    mask_r.png           the confident-inlier masks
    flow_r2s.png         forward flow on the HSV colour wheel
    points_r.ply         coloured point cloud of the reference view (binary PLY, unit of t)

A failed result writes ``pose.json`` only (with ``failed`` and ``failure_reason``). No
file is ever written with a NaN in it: a non-finite value is an error.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from dtvsfm_jax.geometry import backproject, pixel_grid
from dtvsfm_jax.visualisation import colourise_confidence, colourise_depth, colourise_flow


def _write_png(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"could not write {path}")


#: One vertex of the point cloud: float32 position, uint8 colour (little-endian).
PLY_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def write_ply(path: Path, points: np.ndarray, colours: np.ndarray) -> None:
    """Binary little-endian PLY with float32 ``x y z`` and uint8 ``red green blue``."""
    vertex = np.empty(len(points), dtype=PLY_VERTEX)
    for k, name in enumerate("xyz"):
        vertex[name] = points[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        vertex[name] = colours[:, k]
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(points)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with open(path, "wb") as handle:
        handle.write(header.encode("ascii"))
        handle.write(vertex.tobytes())


def read_ply_vertices(path: Path) -> np.ndarray:
    """The vertex records of a file written by :func:`write_ply` (a structured array)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    return np.frombuffer(data[end:], dtype=PLY_VERTEX)


def write_result(out_dir, result, image_r: np.ndarray, extra_json: dict | None = None) -> Path:
    """Write every output file of ``result`` into ``out_dir`` (created); returns ``pose.json``'s path.

    The point cloud is back-projected with the result's ``K_r`` (estimated where the focal
    length was unknown).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = result.to_json()
    if extra_json:
        summary.update(extra_json)
    pose_path = out / "pose.json"
    if not result.failed:
        arrays = {"depth_r": result.depth_r, "depth_s": result.depth_s, "T_0to1": result.T_0to1}
        for name, array in arrays.items():
            if not np.all(np.isfinite(array)):
                raise FloatingPointError(f"{name} has non-finite values; refusing to write it")
        np.save(out / "depth_r.npy", result.depth_r.astype(np.float32))
        np.save(out / "depth_s.npy", result.depth_s.astype(np.float32))
        _write_png(out / "depth_r.png", colourise_depth(result.depth_r))
        _write_png(out / "depth_s.png", colourise_depth(result.depth_s))
        _write_png(out / "confidence_r.png", colourise_confidence(result.confidence_r))
        _write_png(out / "confidence_s.png", colourise_confidence(result.confidence_s))
        _write_png(out / "mask_r.png", colourise_confidence(result.mask_r))
        _write_png(out / "flow_r2s.png", colourise_flow(result.flow_r2s))
        height, width = result.depth_r.shape
        valid = result.depth_r > 0
        points = np.asarray(backproject(np.asarray(result.K_r, np.float32), np.asarray(pixel_grid(height, width)),
                                        np.asarray(result.depth_r, np.float32)))[valid]
        colours = (255 * np.clip(image_r, 0, 1)).astype(np.uint8)[valid]
        write_ply(out / "points_r.ply", points, colours)
    pose_path.write_text(json.dumps(summary, indent=2, allow_nan=False))
    return pose_path
