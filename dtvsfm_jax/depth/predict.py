"""Depth of one view from an image pair and a relative pose: the depth stage of the pipeline.

Scale. Two-view geometry fixes depth only up to the scale of the translation. The
network works in units of the baseline: :func:`predict_depth` divides the translation of
``T_0to1`` by its length (and any given WBA depth by the same length) and returns depth
for ``||t|| = 1`` (the project's ``"unit_translation"`` convention, that of
:class:`dtvsfm_jax.pipeline.result.TwoViewResult`); multiply by ``||t||`` to get depth in
the units of the given translation. Training (:mod:`dtvsfm_jax.train.depth`) divides the
ground-truth depth by ``||t||`` the same way.

The source view. Swapping the images (and the intrinsics) and inverting the pose gives
the depth of the source image: ``T_1to0 = T_0to1^{-1}`` has the same translation length,
so the two depth maps share one unit (:func:`predict_source_depth`).

Typical use::

    model = load_depth_model()                      # the shipped checkpoint
    depth_r = predict_depth(model, image_r, image_s, K_r, K_s, T_0to1)
    depth_s = predict_source_depth(model, image_r, image_s, K_r, K_s, T_0to1)
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dtvsfm_jax.checkpoints.shipped import shipped_checkpoint
from dtvsfm_jax.checkpoints.store import load_checkpoint, load_metadata
from dtvsfm_jax.depth.network import DepthNetConfig, DepthNetwork
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.validation import check_image_pair, check_intrinsics
from solvers.lie import se3_inverse

#: The checkpoint shipped with the package (it may be missing in a source tree).
DEFAULT_CHECKPOINT = shipped_checkpoint("depth_small")
#: The shipped completion network (``use_wba_depth``), trained on the pipeline's WBA output at 192x144.
COMPLETION_CHECKPOINT = shipped_checkpoint("depth_completion")
#: The shipped checkpoint of each network depth source of the pipeline.
SHIPPED_DEPTH_MODELS = {"network": DEFAULT_CHECKPOINT, "completed": COMPLETION_CHECKPOINT}


@dataclasses.dataclass(frozen=True, eq=False)
class DepthModel:
    """A depth network's configuration and parameters (what :func:`predict_depth` needs)."""

    config: DepthNetConfig
    params: Any


def load_depth_model(path=DEFAULT_CHECKPOINT) -> DepthModel:
    """The parameters of a depth checkpoint written by :func:`dtvsfm_jax.train.depth.train_depth`.

    InputError naming the file when it is missing, not a depth checkpoint, or does not
    match the configuration recorded in its sidecar.
    """
    metadata = load_metadata(path)
    if metadata.get("model") != "depth":
        raise InputError(f"{path}: not a depth checkpoint (model {metadata.get('model')!r})")
    config = DepthNetConfig.from_dict(metadata["config"]["network"])
    image = jnp.zeros((1, 32, 32, 3), jnp.float32)  # parameters fit any size; only their shapes are traced
    target = jax.eval_shape(
        lambda: DepthNetwork(config).init(jax.random.PRNGKey(0), image, image, jnp.eye(3)[None], jnp.eye(3)[None],
                                          jnp.eye(4)[None], jnp.ones(image.shape[:3]), jnp.ones(image.shape[:3])))
    params = load_checkpoint(path, {"params": target})["params"]
    return DepthModel(config=config, params=jax.tree.map(jnp.asarray, params))


@functools.lru_cache(maxsize=8)
def _jitted_apply(config: DepthNetConfig):
    network = DepthNetwork(config)
    def apply(params, image_r, image_s, K_r, K_s, T, wba_depth, wba_weight):
        batched = (None, None) if wba_depth is None else (wba_depth[None], wba_weight[None])
        return network.apply(params, image_r[None], image_s[None], K_r[None], K_s[None], T[None], *batched)[0]

    return jax.jit(apply)


def _pose(T_0to1) -> np.ndarray:
    """``T_0to1`` as a float64 4x4 array; InputError when it is not a finite 4x4 matrix."""
    T = np.asarray(T_0to1, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"T_0to1 must be a finite 4x4 matrix, got shape {T.shape}")
    return T


def _wba_inputs(wba_depth, wba_weight, shape, norm: float):
    """The completion network's ``(depth / norm, weight)`` float32, 0 where unknown; InputError on bad input."""
    if wba_depth is None or wba_weight is None:
        raise InputError("this depth network completes the WBA depth; pass wba_depth and wba_weight")
    depth, weight = (np.asarray(x, dtype=np.float32) for x in (wba_depth, wba_weight))
    for name, x in (("wba_depth", depth), ("wba_weight", weight)):
        if x.shape != shape:
            raise InputError(f"{name} must be {shape}, got shape {x.shape}")
    known = np.isfinite(depth) & (depth > 0) & np.isfinite(weight) & (weight > 0)
    if np.any(weight[np.isfinite(weight)] > 1.0 + 1e-6) or np.any(weight[np.isfinite(weight)] < 0.0):
        raise InputError("wba_weight must lie in [0, 1] (the WBA weight mask * confidence)")
    return np.where(known, depth / norm, 0.0).astype(np.float32), np.where(known, weight, 0.0).astype(np.float32)


def predict_depth(model_state: DepthModel, image_r, image_s, K_r, K_s, T_0to1, wba_depth=None,
                  wba_weight=None) -> np.ndarray:
    """Depth ``(H, W)`` float32 of the reference image, in units of ``||t|| = 1``.

    Args:
      model_state: from :func:`load_depth_model`.
      image_r, image_s: ``(H, W, 3)`` RGB in ``[0, 1]``, the same size.
      K_r, K_s: ``(3, 3)`` intrinsics with positive focal lengths.
      T_0to1: ``(4, 4)`` reference-to-source pose (``X_s = R X_r + t``); any non-zero
        ``||t||``, normalised here.
      wba_depth, wba_weight: ``(H, W)`` reference depth from the bundle adjustment, in the
        unit of the given ``t`` (0, NaN or inf = unknown), and its weight in ``[0, 1]``
        (the result's ``mask_r * confidence_r``); used only by a completion network
        (``use_wba_depth``), and then required.

    Returns:
      Positive, finite depth (z) in ``[min_depth, max_depth]`` of the network's config.
    """
    image_r, image_s = check_image_pair(image_r, image_s)
    K_r, K_s = check_intrinsics(K_r, "K_r"), check_intrinsics(K_s, "K_s")
    T = _pose(T_0to1).copy()
    norm = float(np.linalg.norm(T[:3, 3]))
    if not norm > 0.0:
        raise InputError("T_0to1 has a zero translation: two-view depth is undefined without a baseline")
    T[:3, 3] /= norm
    config = model_state.config
    wba = (None, None)
    if config.use_wba_depth:
        wba = _wba_inputs(wba_depth, wba_weight, image_r.shape[:2], norm)
    depth = _jitted_apply(config)(model_state.params, image_r, image_s, K_r.astype(np.float32),
                                  K_s.astype(np.float32), T.astype(np.float32), *wba)
    return np.asarray(depth, dtype=np.float32)


def predict_source_depth(model_state: DepthModel, image_r, image_s, K_r, K_s, T_0to1, wba_depth_s=None,
                         wba_weight_s=None) -> np.ndarray:
    """Depth ``(H, W)`` of the *source* image, in units of ``||t|| = 1``: the swapped call.

    ``predict_depth(model_state, image_s, image_r, K_s, K_r, T_0to1^{-1}, wba_depth_s, wba_weight_s)``;
    ``wba_depth_s`` is the source view's WBA depth in the unit of the given ``t``.
    """
    T_1to0 = np.asarray(se3_inverse(jnp.asarray(_pose(T_0to1))))
    return predict_depth(model_state, image_s, image_r, K_s, K_r, T_1to0, wba_depth_s, wba_weight_s)
