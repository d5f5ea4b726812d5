"""LightGlue with the reference's adaptive depth and width: early stopping and point pruning.

The reference (``LightGlue._forward`` with its defaults ``depth_confidence=0.95``,
``width_confidence=0.99``; on the CPU it prunes at any number of keypoints) decides
after each layer ``i`` but the last, with ``tau_i = 0.8 + 0.1 exp(-4 i / 9)``
(:func:`confidence_threshold`), the token confidences ``c`` of layer ``i``
(:class:`~.lightglue_network.TokenConfidence`) and the matchabilities ``sigmoid(z)`` of
layer ``i``'s assignment head:

* **early stopping** (depth): stop once more than 95 % of the ``M + N`` keypoints are
  confident, ``1 - #{c < tau_i} / (M + N) > 0.95``, counting over the keypoints still in
  play (a pruned keypoint counts as confident); the assignment is then layer ``i``'s head;
* **point pruning** (width): otherwise a keypoint leaves the later layers of both images
  where it is confident and unmatchable, i.e. it stays where ``sigmoid(z) > 0.01`` or
  ``c <= tau_i``.

A keypoint that was pruned has no match. Pruning needs a keypoint to be confident as
well as unmatchable: on the 640x480 ScanNet pairs most of the 2048 keypoints per image
stay to the end, and nearly all of the saving is early stopping (README).

The sets then change size from layer to layer, so each layer runs as a compiled program
on sets padded to a size of :data:`BUCKETS` with masks of the valid keypoints
(:mod:`.lightglue_network`'s blocks and head take them): padding changes no valid entry,
so the result is that of the unpadded sets, and a program is compiled once per pair of
bucket sizes, not per keypoint count. The decisions are taken on the host between
layers, from the confidences the layer's program returns.

:func:`adaptive_lightglue_matches` is the entry point; its result holds the matches in
the indices of the input keypoints, the layers run and the keypoints left.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dtvsfm_jax.buckets import round_up
from dtvsfm_jax.features.lightglue_network import (LAYERS, CrossBlock, LightGlue, MatchAssignment, SelfBlock,
                                                   TokenConfidence, mutual_matches)

#: Stop where more than this fraction of the keypoints is confident (``depth_confidence``).
STOP_FRACTION = 0.95
#: Prune a confident keypoint whose matchability is at most this (``1 - width_confidence``).
PRUNE_MATCHABILITY = 0.01
#: The padded set sizes; larger sets are padded to a multiple of the last. Coarse, because
#: a new pair of sizes costs a compilation (0.6 to 1.1 s for a layer's program on this
#: 2-core CPU, against 0.2 s to run it at 2048 keypoints each): most sets of a 640x480
#: ScanNet pair keep more than 1536 of their 2048 keypoints until LightGlue stops.
BUCKETS = (128, 256, 512, 1024, 1536, 2048)


def confidence_threshold(layer: int) -> float:
    """``tau_i = 0.8 + 0.1 exp(-4 i / LAYERS)``, the reference's ``confidence_threshold``."""
    return 0.8 + 0.1 * math.exp(-4.0 * layer / LAYERS)


def bucket_size(count: int) -> int:
    """The smallest of :data:`BUCKETS` that holds ``count`` keypoints (a multiple of the last beyond it)."""
    for size in BUCKETS:
        if size >= count:
            return size
    return round_up(count, BUCKETS[-1])


class AdaptiveMatches(NamedTuple):
    """LightGlue's matches with adaptive depth and width.

    ``match`` ``(M,)``: the matched keypoint of image 1 of each keypoint of image 0, ``-1``
    where none; ``probability`` ``(M,)`` the match probability (0 where none);
    ``layers`` the number of layers run (the reference's ``stop``); ``layers0`` ``(M,)``,
    ``layers1`` ``(N,)``: the number of layers each keypoint took part in (the
    reference's ``prune0`` / ``prune1``; ``layers`` for those never pruned).
    """

    match: np.ndarray
    probability: np.ndarray
    layers: int
    layers0: np.ndarray
    layers1: np.ndarray


def _layer_parameters(params: dict, layer: int) -> dict:
    return {"self": params[f"self_attn_{layer}"], "cross": params[f"cross_attn_{layer}"]}


def _transformer_layer(layer_params, x0, x1, encoding0, encoding1, valid0, valid1):
    self_block = SelfBlock()
    y0 = self_block.apply({"params": layer_params["self"]}, x0, encoding0, valid0)
    y1 = self_block.apply({"params": layer_params["self"]}, x1, encoding1, valid1)
    return CrossBlock().apply({"params": layer_params["cross"]}, y0, y1, valid0, valid1)


def _inner_layer(layer_params, head_params, x0, x1, encoding0, encoding1, valid0, valid1):
    """A layer before the last: the new states and, per image, the token confidences and matchabilities."""
    x0, x1 = _transformer_layer(layer_params, x0, x1, encoding0, encoding1, valid0, valid1)
    token, assignment = TokenConfidence(), MatchAssignment()

    def decisions(x):
        return (token.apply({"params": head_params["token"]}, x),
                assignment.apply({"params": head_params["assignment"]}, x, method=MatchAssignment.matchable))

    return x0, x1, decisions(x0), decisions(x1)


def _assignment(assignment_params, x0, x1, valid0, valid1):
    """``(match, valid, probability)`` of the padded sets (:func:`~.lightglue_network.mutual_matches`)."""
    scores, _, _ = MatchAssignment().apply({"params": assignment_params}, x0, x1, valid0, valid1)
    return mutual_matches(scores)


def _encode(params, points, descriptors, size):
    return LightGlue().apply({"params": params}, points, descriptors, size, method=LightGlue.encode)


@functools.lru_cache(maxsize=None)
def _programs(compiler_options: tuple) -> dict:
    """The jitted programs, compiled with ``compiler_options`` (a tuple of items)."""
    jit = functools.partial(jax.jit, compiler_options=dict(compiler_options))
    return {"encode": jit(_encode), "inner": jit(_inner_layer), "last": jit(_transformer_layer),
            "assignment": jit(_assignment)}


def _padded(array: np.ndarray, size: int) -> np.ndarray:
    return np.concatenate([array, np.zeros((size - len(array),) + array.shape[1:], array.dtype)])


def _valid(count: int, size: int) -> np.ndarray:
    return np.arange(size) < count


def adaptive_lightglue_matches(params: dict, points0, descriptors0, points1, descriptors1, size,
                               compiler_options: dict | None = None) -> AdaptiveMatches:
    """LightGlue's matches of two keypoint sets with early stopping and point pruning (module docstring).

    Args:
      params: LightGlue's ``params`` (every head: :meth:`LightGlue.every_variable`).
      points0, points1: ``(M, 2)``, ``(N, 2)`` keypoints ``(x, y)`` in pixels.
      descriptors0, descriptors1: ``(M, 128)``, ``(N, 128)`` ALIKED descriptors.
      size: the images' ``(W, H)``.
      compiler_options: XLA compiler options of the layers' programs.
    """
    points0, points1 = np.asarray(points0, np.float32), np.asarray(points1, np.float32)
    m, n = len(points0), len(points1)
    programs = _programs(tuple(sorted((compiler_options or {}).items())))
    size = np.asarray(size, np.float32)

    layers0, layers1 = np.zeros(m, np.int64), np.zeros(n, np.int64)

    def none(layers):
        return AdaptiveMatches(np.full(m, -1), np.zeros(m, np.float32), layers, layers0, layers1)

    if m == 0 or n == 0:
        return none(0)
    x0, encoding0 = jax.device_get(programs["encode"](params, points0, np.asarray(descriptors0, np.float32), size))
    x1, encoding1 = jax.device_get(programs["encode"](params, points1, np.asarray(descriptors1, np.float32), size))
    index0, index1 = np.arange(m), np.arange(n)
    for layer in range(LAYERS):
        k0, k1 = len(index0), len(index1)
        if k0 == 0 or k1 == 0:
            return none(layer)
        layers0[index0] += 1
        layers1[index1] += 1
        b0, b1 = bucket_size(k0), bucket_size(k1)
        padded = (_padded(x0, b0), _padded(x1, b1), tuple(_padded(e, b0) for e in encoding0),
                  tuple(_padded(e, b1) for e in encoding1), _valid(k0, b0), _valid(k1, b1))
        if layer == LAYERS - 1:
            x0, x1 = jax.device_get(programs["last"](_layer_parameters(params, layer), *padded))
            x0, x1 = x0[:k0], x1[:k1]
            break
        heads = {"token": params[f"token_confidence_{layer}"], "assignment": params[f"log_assignment_{layer}"]}
        x0, x1, (confidence0, matchable0), (confidence1, matchable1) = jax.device_get(
            programs["inner"](_layer_parameters(params, layer), heads, *padded))
        x0, x1 = x0[:k0], x1[:k1]
        confidence0, confidence1 = confidence0[:k0], confidence1[:k1]
        threshold = confidence_threshold(layer)
        unsettled = int(np.sum(confidence0 < threshold) + np.sum(confidence1 < threshold))
        if 1.0 - unsettled / (m + n) > STOP_FRACTION:
            break
        keep0 = (matchable0[:k0] > PRUNE_MATCHABILITY) | (confidence0 <= threshold)
        keep1 = (matchable1[:k1] > PRUNE_MATCHABILITY) | (confidence1 <= threshold)
        x0, encoding0, index0 = x0[keep0], tuple(e[keep0] for e in encoding0), index0[keep0]
        x1, encoding1, index1 = x1[keep1], tuple(e[keep1] for e in encoding1), index1[keep1]
    k0, k1 = len(index0), len(index1)
    b0, b1 = bucket_size(k0), bucket_size(k1)
    local, valid, probability = jax.device_get(programs["assignment"](
        params[f"log_assignment_{layer}"], _padded(x0, b0), _padded(x1, b1), _valid(k0, b0), _valid(k1, b1)))
    valid = valid[:k0]
    match, matched_probability = np.full(m, -1), np.zeros(m, np.float32)
    match[index0[valid]] = index1[local[:k0][valid]]
    matched_probability[index0[valid]] = probability[:k0][valid]
    return AdaptiveMatches(match, matched_probability, layer + 1, layers0, layers1)
