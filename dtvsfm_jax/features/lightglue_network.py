"""LightGlue (Lindenberger, Sarlin, Pollefeys, ICCV 2023) for ALIKED features, as a Flax (linen) module.

Inputs: keypoints ``(M, 2)`` / ``(N, 2)`` in pixels and ALIKED descriptors ``(M, 128)`` /
``(N, 128)`` of two images, and each image's size ``(W, H)``. :class:`LightGlue` runs the
steps below as the reference ``LightGlue._forward`` with early stopping and point pruning
off (every layer on every keypoint, so shapes are static); the reference's adaptive depth
and width, which need the per-layer confidences and heads of
:meth:`LightGlue.every_variable`, are in :mod:`.lightglue_adaptive`. The attention blocks
and the assignment take optional masks of valid keypoints (padding), so that a padded set
gives the unpadded result on its valid entries.

1. Keypoints normalised per image, ``(p - (W, H) / 2) / (max(W, H) / 2)``; descriptors
   projected to ``d = 256`` (``input_proj``).
2. Rotary position encoding: ``phi = W_r p`` (``(32,)`` per keypoint), each of
   ``cos phi`` and ``sin phi`` repeated element-wise to the head size 64; a vector ``q``
   of a head is rotated as ``q cos + rot(q) sin``, ``rot`` mapping each pair
   ``(a, b)`` to ``(-b, a)``.
3. Nine layers of a self block on each image, then a cross block on both. Self block:
   ``x + ffn([x, out(attention(rotate(q), rotate(k), v))])`` over 4 heads, ``q, k, v``
   from one linear map whose 768 outputs are ordered (head, channel, q/k/v);
   ``attention = softmax(q k^T / sqrt(64)) v``. Cross block: shared projections
   ``a = W_qk x``, ``v = W_v x`` of both images, ``sim = a_0 a_1^T / sqrt(64)``,
   messages ``softmax_rows(sim) v_1`` to image 0 and ``softmax_rows(sim^T) v_0`` to
   image 1; ``x + ffn([x, out(m)])``. ``ffn``: linear 512, layer norm, GELU (erf),
   linear 256.
4. Assignment (the last layer's head): ``s = f_0 f_1^T / sqrt(d)`` with ``f = W x``
   (``final_proj``), matchability ``z = w^T x + b``; log scores
   ``log softmax_rows(s) + log softmax_columns(s) + log sigmoid(z_0) + log sigmoid(z_1)^T``.
   Every layer has such a head; layers 0 to 7 also have a token confidence
   ``sigmoid(w^T x + b)`` (:class:`TokenConfidence`), both used by the adaptive path only.
5. Matches (:func:`mutual_matches`): ``i`` and ``j`` match where each is the other's
   best entry and ``exp(score) > 0.1``.

Variables come from :mod:`dtvsfm_jax.features.aliked_lightglue_weights`; the module has
no training of its own here.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

DESCRIPTOR_DIM = 256
HEADS = 4
HEAD_DIM = DESCRIPTOR_DIM // HEADS
LAYERS = 9
#: Threshold on the match probability ``exp(score)`` (the reference's ``filter_threshold``).
MATCH_THRESHOLD = 0.1
LAYER_NORM_EPSILON = 1e-5


def normalise_keypoints(points: jax.Array, size: jax.Array) -> jax.Array:
    """``(p - size / 2) / (max(size) / 2)`` for keypoints ``(K, 2)`` of an image of ``size = (W, H)``."""
    size = jnp.asarray(size, points.dtype)
    return (points - size / 2) / (jnp.max(size) / 2)


def _rotate_pairs(x: jax.Array) -> jax.Array:
    """Each pair ``(a, b)`` of the last axis to ``(-b, a)``."""
    pairs = x.reshape(*x.shape[:-1], -1, 2)
    return jnp.stack([-pairs[..., 1], pairs[..., 0]], axis=-1).reshape(x.shape)


def _rotary(x: jax.Array, encoding: tuple[jax.Array, jax.Array]) -> jax.Array:
    cosines, sines = encoding
    return x * cosines + _rotate_pairs(x) * sines


def _masked(logits: jax.Array, valid: jax.Array | None, axis: int) -> jax.Array:
    """``logits`` with the entries of invalid keypoints along ``axis`` (``-1`` or ``-2``) at ``-inf``."""
    if valid is None:
        return logits
    return jnp.where(valid[:, None] if axis == -2 else valid, logits, -jnp.inf)


class FeedForward(nn.Module):
    """``linear(2d -> 2d)``, layer norm, GELU (erf), ``linear(2d -> d)`` of ``[x, message]``."""

    @nn.compact
    def __call__(self, x: jax.Array, message: jax.Array) -> jax.Array:
        y = nn.Dense(2 * DESCRIPTOR_DIM, name="ffn_0")(jnp.concatenate([x, message], axis=-1))
        y = nn.LayerNorm(epsilon=LAYER_NORM_EPSILON, name="ffn_1")(y)
        return nn.Dense(DESCRIPTOR_DIM, name="ffn_3")(nn.gelu(y, approximate=False))


class SelfBlock(nn.Module):
    """Self-attention with rotary encoding, then the feed-forward update (step 3)."""

    @nn.compact
    def __call__(self, x: jax.Array, encoding: tuple[jax.Array, jax.Array], valid: jax.Array | None = None) -> jax.Array:
        qkv = nn.Dense(3 * DESCRIPTOR_DIM, name="Wqkv")(x).reshape(x.shape[0], HEADS, HEAD_DIM, 3)
        q, k, v = (jnp.moveaxis(qkv[..., index], 1, 0) for index in range(3))  # (heads, K, 64)
        q, k = _rotary(q, encoding), _rotary(k, encoding)
        logits = _masked(jnp.einsum("hid,hjd->hij", q, k) / math.sqrt(HEAD_DIM), valid, -1)
        attention = jax.nn.softmax(logits, axis=-1)
        context = jnp.einsum("hij,hjd->ihd", attention, v).reshape(x.shape[0], DESCRIPTOR_DIM)
        return x + FeedForward(name="ffn")(x, nn.Dense(DESCRIPTOR_DIM, name="out_proj")(context))


class CrossBlock(nn.Module):
    """Bidirectional cross-attention with shared query/key projections (step 3)."""

    @nn.compact
    def __call__(self, x0: jax.Array, x1: jax.Array, valid0: jax.Array | None = None,
                 valid1: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
        to_qk, to_v = nn.Dense(DESCRIPTOR_DIM, name="to_qk"), nn.Dense(DESCRIPTOR_DIM, name="to_v")
        to_out, ffn = nn.Dense(DESCRIPTOR_DIM, name="to_out"), FeedForward(name="ffn")

        def heads(y):
            return jnp.moveaxis(y.reshape(y.shape[0], HEADS, HEAD_DIM), 1, 0)  # (heads, K, 64)

        scale = HEAD_DIM ** -0.25
        qk0, qk1 = heads(to_qk(x0)) * scale, heads(to_qk(x1)) * scale
        v0, v1 = heads(to_v(x0)), heads(to_v(x1))
        similarity = jnp.einsum("hid,hjd->hij", qk0, qk1)
        to_0 = jax.nn.softmax(_masked(similarity, valid1, -1), axis=-1)
        to_1 = jax.nn.softmax(_masked(similarity, valid0, -2), axis=-2)
        m0 = jnp.einsum("hij,hjd->ihd", to_0, v1).reshape(x0.shape[0], -1)
        m1 = jnp.einsum("hji,hjd->ihd", to_1, v0).reshape(x1.shape[0], -1)
        return x0 + ffn(x0, to_out(m0)), x1 + ffn(x1, to_out(m1))


class MatchAssignment(nn.Module):
    """The log assignment scores ``(M, N)`` and the matchability logits (step 4).

    With masks, the softmaxes run over valid keypoints only and every entry of an invalid
    row or column is ``-inf``.
    """

    def setup(self):
        self.final_proj = nn.Dense(DESCRIPTOR_DIM)
        self.matchability = nn.Dense(1)

    def __call__(self, x0: jax.Array, x1: jax.Array, valid0: jax.Array | None = None,
                 valid1: jax.Array | None = None) -> tuple[jax.Array, jax.Array, jax.Array]:
        scale = DESCRIPTOR_DIM ** -0.25
        similarity = (self.final_proj(x0) * scale) @ (self.final_proj(x1) * scale).T
        z0, z1 = self.matchability(x0)[:, 0], self.matchability(x1)[:, 0]
        scores = (jax.nn.log_softmax(_masked(similarity, valid1, -1), axis=1)
                  + jax.nn.log_softmax(_masked(similarity, valid0, -2), axis=0)
                  + jax.nn.log_sigmoid(z0)[:, None] + jax.nn.log_sigmoid(z1)[None, :])
        if valid0 is not None:
            scores = jnp.where(valid0[:, None] & valid1[None, :], scores, -jnp.inf)
        return scores, z0, z1

    def matchable(self, x: jax.Array) -> jax.Array:
        """``sigmoid(z)`` per keypoint ``(K,)``: the probability that it has a match (the reference's ``get_matchability``)."""
        return jax.nn.sigmoid(self.matchability(x)[:, 0])


class TokenConfidence(nn.Module):
    """``sigmoid(w^T x + b)`` per keypoint ``(K,)``: how settled its state is after a layer (adaptive path)."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return jax.nn.sigmoid(nn.Dense(1, name="token")(x)[:, 0])


class LightGlue(nn.Module):
    """``(keypoints0, descriptors0, size0, keypoints1, descriptors1, size1) -> log scores (M, N)`` (module docstring).

    Submodules ``input_proj``, ``posenc``, ``self_attn_i``, ``cross_attn_i``,
    ``log_assignment_i`` (``i < LAYERS``) and ``token_confidence_i`` (``i < LAYERS - 1``).
    """

    def setup(self):
        self.input_proj = nn.Dense(DESCRIPTOR_DIM)
        self.posenc = nn.Dense(HEAD_DIM // 2, use_bias=False)
        self.self_attn = [SelfBlock() for _ in range(LAYERS)]
        self.cross_attn = [CrossBlock() for _ in range(LAYERS)]
        self.log_assignment = [MatchAssignment() for _ in range(LAYERS)]
        self.token_confidence = [TokenConfidence() for _ in range(LAYERS - 1)]

    def encode(self, points: jax.Array, descriptors: jax.Array, size: jax.Array):
        """``(x (K, 256), (cos, sin) (K, 64) each)``: projected descriptors and rotary encoding (steps 1-2)."""
        phase = self.posenc(normalise_keypoints(points, size))
        return self.input_proj(descriptors), (jnp.repeat(jnp.cos(phase), 2, axis=-1),
                                              jnp.repeat(jnp.sin(phase), 2, axis=-1))

    def __call__(self, points0, descriptors0, size0, points1, descriptors1, size1) -> jax.Array:
        x0, encoding0 = self.encode(points0, descriptors0, size0)
        x1, encoding1 = self.encode(points1, descriptors1, size1)
        for layer in range(LAYERS):
            x0, x1 = self.cross_attn[layer](self.self_attn[layer](x0, encoding0), self.self_attn[layer](x1, encoding1))
        scores, _, _ = self.log_assignment[LAYERS - 1](x0, x1)
        return scores

    def every_variable(self, points, descriptors, size):
        """Calls every submodule once on one image's keypoints, so that ``init`` with this method
        creates every variable of the checkpoint, the adaptive path's heads included."""
        x, encoding = self.encode(points, descriptors, size)
        outputs = []
        for layer in range(LAYERS):
            x, _ = self.cross_attn[layer](self.self_attn[layer](x, encoding), x)
            outputs.append(self.log_assignment[layer](x, x)[0])
            if layer < LAYERS - 1:
                outputs.append(self.token_confidence[layer](x))
        return outputs


def mutual_matches(scores: jax.Array, threshold: float = MATCH_THRESHOLD) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(match (M,), valid (M,), probability (M,))`` from log scores ``(M, N)`` (step 5).

    ``match[i]`` is the best ``j`` of row ``i``; ``valid[i]`` where ``i`` is also the best
    of column ``j`` and ``exp(scores[i, j]) > threshold``.
    """
    best_of_row = jnp.argmax(scores, axis=1)
    best_of_column = jnp.argmax(scores, axis=0)
    mutual = best_of_column[best_of_row] == jnp.arange(scores.shape[0])
    probability = jnp.where(mutual, jnp.exp(jnp.max(scores, axis=1)), 0.0)
    return best_of_row, mutual & (probability > threshold), probability
