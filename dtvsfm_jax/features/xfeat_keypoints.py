"""XFeat's sparse keypoints and descriptors, and its mutual-nearest-neighbour matcher, in JAX.

From the network outputs of :class:`~dtvsfm_jax.features.xfeat_network.XFeatNetwork` on an
image of ``H x W`` pixels (multiples of 32), as the reference ``detectAndCompute``:

1. Keypoint heatmap ``K`` at full resolution: a softmax over the 65 logits of each 8x8
   cell, the "no keypoint" bin dropped, channel ``8 r + c`` put back at pixel ``(r, c)``
   of its cell.
2. Non-maximum suppression: pixel ``p`` is a keypoint candidate where ``K(p)`` equals
   the maximum of ``K`` over its 5x5 neighbourhood and exceeds ``threshold``.
3. Score ``K(p) * R(p)``, with ``K`` sampled at the nearest pixel and ``R``, the
   reliability heatmap (stride 8), sampled bilinearly; the ``top_k`` best candidates are kept, ``valid`` where the score is
   positive (fewer candidates than ``top_k`` leave invalid slots).
4. Descriptor: the 64-channel features, L2-normalised per cell, sampled bicubically at
   the keypoint and L2-normalised again (``x / max(|x|, 1e-12)``).

Samples follow the reference's coordinate map: a keypoint at image pixel ``(x, y)``
samples a map of ``w x h`` cells at ``(x w / (W - 1) - 1/2, y h / (H - 1) - 1/2)``
(its ``grid_sample`` with ``align_corners=False`` on coordinates normalised by
``W - 1``), with zero padding (:mod:`.zero_padded_sampling`). On the last column
(``x = W - 1``) the nearest sample of ``K`` falls outside the heatmap (``W - 1/2`` rounds
to ``W``), so the reference, and this port, never keep a keypoint on the last column or
row.

Matching: keypoint ``a`` of one image and ``b`` of the other match where each is the
other's nearest neighbour by cosine similarity of descriptors (invalid slots excluded).

Keypoints are ``(x, y)`` pixels, pixel ``(i, j)`` centred at ``(x, y) = (j, i)``; every
array has a fixed size (``top_k``), so that detection and matching jit and vmap.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dtvsfm_jax.features.xfeat_network import STRIDE, XFeatNetwork
from dtvsfm_jax.features.zero_padded_sampling import sample_zero_padded

#: The reference's defaults: keypoints kept, heatmap threshold, NMS window, normalisation floor.
TOP_K = 4096
DETECTION_THRESHOLD = 0.05
NMS_WINDOW = 5
NORMALISE_EPSILON = 1e-12


class XFeatKeypoints(NamedTuple):
    """Keypoints of a batch of images, best first; slots with ``valid`` False are padding."""

    points: jax.Array  # (B, K, 2) float32, (x, y) pixels
    scores: jax.Array  # (B, K)
    descriptors: jax.Array  # (B, K, 64), unit norm
    valid: jax.Array  # (B, K) bool


def l2_normalised(x: jax.Array, axis: int = -1) -> jax.Array:
    """``x / max(|x|, 1e-12)`` along ``axis`` (PyTorch's ``F.normalize``)."""
    return x / jnp.maximum(jnp.linalg.norm(x, axis=axis, keepdims=True), NORMALISE_EPSILON)


def keypoint_heatmap(logits: jax.Array) -> jax.Array:
    """``(B, h, w, 65)`` cell logits to the ``(B, 8h, 8w)`` full-resolution keypoint heatmap."""
    batch, height, width, _ = logits.shape
    cells = jax.nn.softmax(logits, axis=-1)[..., :STRIDE * STRIDE]
    cells = cells.reshape(batch, height, width, STRIDE, STRIDE)
    return cells.transpose(0, 1, 3, 2, 4).reshape(batch, height * STRIDE, width * STRIDE)


def local_maxima(heatmap: jax.Array, threshold: float, window: int = NMS_WINDOW) -> jax.Array:
    """``(B, H, W)`` bool: equal to the maximum of its ``window`` x ``window`` neighbourhood and above ``threshold``."""
    pad = window // 2
    neighbourhood_max = jax.lax.reduce_window(heatmap, -jnp.inf, jax.lax.max, (1, window, window), (1, 1, 1),
                                              ((0, 0), (pad, pad), (pad, pad)))
    return (heatmap == neighbourhood_max) & (heatmap > threshold)


def sample_at_keypoints(feature_map: jax.Array, points: jax.Array, image_size: tuple[int, int],
                        mode: str) -> jax.Array:
    """``(h, w, C)`` map sampled at ``(K, 2)`` image pixels by the reference's coordinate map (module docstring)."""
    image_height, image_width = image_size
    map_height, map_width = feature_map.shape[:2]
    u = points[:, 0] * (map_width / (image_width - 1)) - 0.5
    v = points[:, 1] * (map_height / (image_height - 1)) - 0.5
    return sample_zero_padded(feature_map, u, v, mode)


def keypoints_from_outputs(feats: jax.Array, logits: jax.Array, reliability: jax.Array,
                           top_k: int = TOP_K, threshold: float = DETECTION_THRESHOLD) -> XFeatKeypoints:
    """Steps 1-4 of the module docstring on network outputs ``(B, h, w, .)``."""
    heatmap = keypoint_heatmap(logits)
    candidates = local_maxima(heatmap, threshold)
    image_size = heatmap.shape[1:]
    rows, columns = jnp.meshgrid(jnp.arange(image_size[0]), jnp.arange(image_size[1]), indexing="ij")
    pixels = jnp.stack([columns.ravel(), rows.ravel()], axis=-1).astype(jnp.float32)
    normalised_feats = l2_normalised(feats)

    def one_image(heat, is_candidate, reliability_map, feature_map):
        reliability_at = sample_at_keypoints(reliability_map, pixels, image_size, "bilinear")[:, 0]
        heat_at = sample_at_keypoints(heat[..., None], pixels, image_size, "nearest")[:, 0]
        score = jnp.where(is_candidate.ravel(), heat_at * reliability_at, -jnp.inf)
        best, index = jax.lax.top_k(score, top_k)
        points = pixels[index]
        descriptors = l2_normalised(sample_at_keypoints(feature_map, points, image_size, "bicubic"))
        return points, best, descriptors, best > 0

    return XFeatKeypoints(*jax.vmap(one_image)(heatmap, candidates, reliability, normalised_feats))


def detect_keypoints(variables: dict, images: jax.Array, top_k: int = TOP_K,
                     threshold: float = DETECTION_THRESHOLD) -> XFeatKeypoints:
    """XFeat keypoints of ``images`` ``(B, H, W, C)`` (sides multiples of 32; module docstring)."""
    feats, logits, reliability = XFeatNetwork().apply(variables, images)
    return keypoints_from_outputs(feats, logits, reliability, top_k, threshold)


def mutual_nearest_neighbours(descriptors_a: jax.Array, valid_a: jax.Array, descriptors_b: jax.Array,
                              valid_b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(match_ab (Ka,), mutual (Ka,))``: ``a`` matches ``b = match_ab[a]`` where ``mutual[a]``."""
    similarity = descriptors_a @ descriptors_b.T
    similarity = jnp.where(valid_a[:, None] & valid_b[None, :], similarity, -jnp.inf)
    match_ab = jnp.argmax(similarity, axis=1)
    match_ba = jnp.argmax(similarity, axis=0)
    mutual = (match_ba[match_ab] == jnp.arange(len(match_ab))) & valid_a & valid_b[match_ab]
    return match_ab, mutual
