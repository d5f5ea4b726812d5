"""A Flax (linen) depth network conditioned on the relative pose, after MVS2D.

Architecture, for a reference image ``I_r``, a source image ``I_s``, intrinsics and the
pose ``T = [R | t]`` (``X_s = R X_r + t``) with ``||t|| = 1``:

1. Encoder. One shared 2D encoder; level ``l = 1..L`` has stride ``2^l`` and
   ``encoder_channels[l-1]`` channels (two 3x3 convolutions, the first with stride 2).
   Images are padded at the bottom and right (edge values) to a multiple of ``2^L`` and
   the output is cropped back, so any size works and pixel coordinates are unchanged.
2. Epipolar attention at level ``a = attention_level`` (stride ``s = 2^a``). For each
   reference feature pixel ``p`` the source features are sampled bilinearly at the ``D``
   hypotheses ``z_k`` of :mod:`dtvsfm_jax.depth.epipolar` (inverse-depth spacing over
   ``[min_depth, max_depth]``). Query and keys share one projection ``W`` and are unit
   vectors, ``q = n(W f_r(p))``, ``k_k = n(W f_s(p_s,k))`` with ``n(x) = x / ||x||``, so
   that the attention logits are a correlation cost volume from the start (the encoder
   is shared); values are ``v_k = W_v f_s(p_s,k) + e_k`` (``e_k`` a learned embedding of
   hypothesis ``k``); ``tau`` is a learned temperature::

       a_k = softmax_k(tau <q, k_k> over the valid samples),
       o(p) = sum_k a_k v_k,    rho_hat(p) = sum_k a_k / z_k.

   Samples behind the source camera or outside its feature map get zero weight; a pixel
   with no valid sample gets uniform weights (its ``visible`` fraction, a feature, is 0).
3. Decoder. From the coarsest level up, bilinear upsampling by 2 (half-pixel centres),
   concatenation with the encoder features of the level (and, at level ``a``, with
   ``o``, the normalised ``rho_hat`` and the visible fraction), two 3x3 convolutions; at
   input resolution the features are concatenated with ``I_r`` (and the optional WBA
   depth channels) and a head predicts a residual logit ``r``.
4. Output, positive by construction (inverse-depth parameterisation)::

       u = sigmoid(logit(u_hat) + r),   u_hat = (rho_hat - rho_far) / (rho_near - rho_far),
       depth = 1 / (rho_far + u (rho_near - rho_far))   in [min_depth, max_depth],

   with ``u_hat`` upsampled to input resolution, so the attention's estimate is the
   starting point and the decoder refines it.

Depth completion (``use_wba_depth``). The network then also takes the WBA depth
``z_wba`` of the reference view and its per-pixel weight ``w`` in ``[0, 1]`` (the
bundle adjustment's ``mask * confidence``; 0 where the WBA did not observe the pixel)
and completes it:

- Inputs. ``u_wba = (1/z_wba - rho_far) / (rho_near - rho_far)`` clipped to ``[0, 1]``
  and ``w`` (both 0 where unobserved) enter the head at input resolution. At every
  decoder level ``l`` (stride ``2^l``) the decoder also sees their normalised
  convolution over ``2^l x 2^l`` blocks, ``W_l = mean(w)`` and
  ``U_l = sum(w u_wba) / sum(w)`` (0 where the block holds no observation): a coarse
  dense WBA inverse depth with its support, which carries the observed depth into the
  holes; where a hole is wider than the coarsest block, the epipolar attention's
  estimate is all the decoder has.
- Output, a gated residual on the normalised inverse depth::

      u = g u_wba + (1 - g) u_net,    g = [w > 0] (w + (1 - w) sigmoid(gamma)),

  ``u_net`` being the plain network's output above (the decoder's dense estimate) and
  ``gamma`` a second head whose bias starts at :data:`INITIAL_GATE_LOGIT`. The gate is
  at least the WBA weight: a pixel the WBA observed with weight one keeps the WBA depth
  exactly, and the network can move a pixel away from it only in proportion to
  ``1 - w``, as far as training shows the WBA there to be wrong (low weights, occlusion
  edges). Where the WBA did not observe a pixel, the output is the network's.

Scale: depths (hypotheses, output, WBA input) are in the unit of ``||t||``; the network
expects ``||t|| = 1`` (:mod:`dtvsfm_jax.depth.predict` normalises the pose).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from dtvsfm_jax.depth.epipolar import inverse_depth_hypotheses, sample_epipolar_features
from dtvsfm_jax.errors import InputError

#: Slope of the leaky ReLU used after every hidden convolution.
LEAKY_SLOPE = 0.1
#: Bound keeping the normalised inverse depth away from 0 and 1 before its logit.
LOGIT_MARGIN = 1e-4
#: Initial softmax temperature of the attention (queries and keys are unit vectors).
INITIAL_TEMPERATURE = 10.0
#: Floor under the squared norm before normalising a feature vector.
NORM_FLOOR = 1e-12
#: Attention logit of an invalid sample (finite, so a pixel with none valid stays finite).
MASKED_LOGIT = -1e9
#: Initial gate logit of the completion output (sigmoid(3) = 0.95: observed pixels start near the WBA depth).
INITIAL_GATE_LOGIT = 3.0


@dataclasses.dataclass(frozen=True)
class DepthNetConfig:
    """Sizes of the depth network and its depth range.

    Attributes:
      encoder_channels: channels of the encoder levels, finest (stride 2) first; the
        number of entries is the number of levels ``L``.
      decoder_channels: channels of the decoder at each level, same order; the last
        entry doubles as the width of the input-resolution head.
      attention_level: level ``a`` (1-based, stride ``2^a``) of the epipolar attention.
      attention_channels: width ``C`` of queries, keys and values.
      num_depths: number ``D`` of depth hypotheses.
      min_depth, max_depth: hypothesis and output range, in units of ``||t||``.
      use_wba_depth: complete the WBA depth (module docstring): take the WBA depth and
        its weight as inputs.
    """

    encoder_channels: tuple[int, ...] = (16, 24, 32)
    decoder_channels: tuple[int, ...] = (16, 24, 32)
    attention_level: int = 2
    attention_channels: int = 32
    num_depths: int = 32
    min_depth: float = 2.0
    max_depth: float = 50.0
    use_wba_depth: bool = False

    def __post_init__(self):
        checks = [
            (len(self.encoder_channels) >= 1 and min(self.encoder_channels) >= 1,
             "encoder_channels must be a non-empty tuple of positive sizes"),
            (len(self.decoder_channels) == len(self.encoder_channels) and min(self.decoder_channels) >= 1,
             "decoder_channels must have one positive size per encoder level"),
            (1 <= self.attention_level <= len(self.encoder_channels),
             "attention_level must name an encoder level (1-based)"),
            (self.attention_channels >= 1, "attention_channels must be positive"),
            (self.num_depths >= 2, "num_depths must be at least 2"),
            (0.0 < self.min_depth < self.max_depth, "depth range must satisfy 0 < min_depth < max_depth"),
        ]
        for ok, message in checks:
            if not ok:
                raise InputError(f"invalid DepthNetConfig: {message} (got {self})")

    @classmethod
    def from_dict(cls, values: dict) -> DepthNetConfig:
        """Inverse of :func:`dataclasses.asdict` (after a JSON round trip: lists become tuples)."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})

    @property
    def num_levels(self) -> int:
        return len(self.encoder_channels)

    @property
    def inverse_depth_range(self) -> tuple[float, float]:
        """``(rho_far, rho_near) = (1 / max_depth, 1 / min_depth)``."""
        return 1.0 / self.max_depth, 1.0 / self.min_depth


def _conv(channels: int, strides: int = 1, name: str | None = None) -> nn.Conv:
    return nn.Conv(channels, (3, 3), strides=(strides, strides), padding="SAME", name=name)


def _activate(x: jnp.ndarray) -> jnp.ndarray:
    return nn.leaky_relu(x, LEAKY_SLOPE)


def _resize(x: jnp.ndarray, height: int, width: int) -> jnp.ndarray:
    """Bilinear resize of ``(B, h, w, C)`` with half-pixel centres."""
    return jax.image.resize(x, (x.shape[0], height, width, x.shape[-1]), method="bilinear")


def _unit_vectors(x: jnp.ndarray) -> jnp.ndarray:
    """``x / ||x||`` along the last axis; the floor keeps the value and gradient finite at 0."""
    return x * jax.lax.rsqrt(jnp.maximum(jnp.sum(x * x, axis=-1, keepdims=True), NORM_FLOOR))


def normalised_inverse_depth(depth: jnp.ndarray, config: DepthNetConfig):
    """``((1/z - rho_far) / (rho_near - rho_far)`` clipped to [0, 1], valid mask)``; 0 where invalid."""
    rho_far, rho_near = config.inverse_depth_range
    valid = jnp.isfinite(depth) & (depth > 0)
    inverse = 1.0 / jnp.where(valid, depth, 1.0)
    u = jnp.clip((inverse - rho_far) / (rho_near - rho_far), 0.0, 1.0)
    return jnp.where(valid, u, 0.0), valid.astype(depth.dtype)


def normalised_convolution(u: jnp.ndarray, weight: jnp.ndarray, stride: int) -> jnp.ndarray:
    """``(B, h, w, 2)``: per ``stride x stride`` block ``sum(w u) / sum(w)`` (0 without weight) and ``mean(w)``.

    ``u`` and ``weight`` are ``(B, H, W)`` with ``H`` and ``W`` multiples of ``stride``.
    """
    batch, height, width = u.shape

    def block_sum(x):
        return x.reshape(batch, height // stride, stride, width // stride, stride).sum(axis=(2, 4))

    total = block_sum(weight)
    mean_u = block_sum(weight * u) / jnp.where(total > 0, total, 1.0)
    return jnp.stack([jnp.where(total > 0, mean_u, 0.0), total / stride**2], axis=-1)


class Encoder(nn.Module):
    """The shared encoder; returns the features of levels ``1..L`` (strides ``2, 4, ...``)."""

    channels: tuple[int, ...]

    @nn.compact
    def __call__(self, image: jnp.ndarray) -> list[jnp.ndarray]:
        features, x = [], image
        for level, width in enumerate(self.channels, start=1):
            x = _activate(_conv(width, strides=2, name=f"level{level}_down")(x))
            x = _activate(_conv(width, name=f"level{level}_conv")(x))
            features.append(x)
        return features


class EpipolarAttention(nn.Module):
    """Attention of each reference feature over its ``D`` epipolar source samples.

    Takes batched ``(B, h, w, C)`` features, ``(B, 3, 3)`` input-resolution intrinsics and
    ``(B, 4, 4)`` poses; returns ``(o (B, h, w, C), rho_hat (B, h, w), visible (B, h, w))``,
    see the module docstring.
    """

    config: DepthNetConfig

    @nn.compact
    def __call__(self, features_r, features_s, K_r, K_s, T):
        config = self.config
        stride = 2**config.attention_level
        depths = inverse_depth_hypotheses(config.num_depths, config.min_depth, config.max_depth, features_r.dtype)

        def sample(features_s_one, T_one, K_r_one, K_s_one):
            return sample_epipolar_features(features_s_one, T_one, K_r_one, K_s_one, depths, stride,
                                            features_r.shape[1:3])

        samples, valid = jax.vmap(sample)(features_s, T, K_r, K_s)
        width = config.attention_channels
        match_projection = nn.Dense(width, name="match_projection")
        query = _unit_vectors(match_projection(features_r))
        key = _unit_vectors(match_projection(samples))
        log_temperature = self.param("log_temperature", nn.initializers.constant(jnp.log(INITIAL_TEMPERATURE)), ())
        embedding = self.param("hypothesis_embedding", nn.initializers.normal(0.02), (config.num_depths, width))
        value = nn.Dense(width, name="value")(samples) + embedding
        logits = jnp.exp(log_temperature) * jnp.einsum("bhwc,bhwdc->bhwd", query, key)
        weights = jax.nn.softmax(jnp.where(valid, logits, MASKED_LOGIT), axis=-1)
        output = jnp.einsum("bhwd,bhwdc->bhwc", weights, value)
        rho_hat = weights @ (1.0 / depths)
        return output, rho_hat, valid.mean(axis=-1, dtype=features_r.dtype)


class DepthNetwork(nn.Module):
    """Reference-view depth ``(B, H, W)`` from ``(B, H, W, 3)`` images, ``(B, 3, 3)`` intrinsics and ``(B, 4, 4)`` poses.

    ``wba_depth`` and ``wba_weight`` ``(B, H, W)`` (0 = unobserved) are required when
    ``config.use_wba_depth`` and ignored otherwise. Depth is in units of ``||t||`` (the
    pose must have ``||t|| = 1``, and so must the WBA depth's unit).
    """

    config: DepthNetConfig

    @nn.compact
    def __call__(self, image_r, image_s, K_r, K_s, T, wba_depth=None, wba_weight=None):
        config = self.config
        batch, height, width = image_r.shape[:3]
        multiple = 2**config.num_levels
        pad = ((0, 0), (0, -height % multiple), (0, -width % multiple), (0, 0))
        images = jnp.pad(jnp.concatenate([image_r, image_s], axis=0), pad, mode="edge")
        padded_size = images.shape[1:3]
        encoded = Encoder(config.encoder_channels, name="encoder")(images)
        features_r = [f[:batch] for f in encoded]
        level_a = config.attention_level - 1
        output, rho_hat, visible = EpipolarAttention(config, name="attention")(
            features_r[level_a], encoded[level_a][batch:], K_r, K_s, T)
        rho_far, rho_near = config.inverse_depth_range
        u_hat = jnp.clip((rho_hat - rho_far) / (rho_near - rho_far), LOGIT_MARGIN, 1.0 - LOGIT_MARGIN)

        if config.use_wba_depth:
            if wba_depth is None or wba_weight is None:
                raise InputError("this depth network completes the WBA depth; pass wba_depth and wba_weight")
            u_wba, observed = normalised_inverse_depth(wba_depth, config)
            weight = jnp.where(observed > 0, jnp.clip(wba_weight, 0.0, 1.0), 0.0)
            padded_u, padded_weight = (jnp.pad(x, pad[:3]) for x in (u_wba, weight))

        x = None
        for level in range(config.num_levels, 0, -1):
            skip = features_r[level - 1]
            parts = [skip] if x is None else [skip, _resize(x, *skip.shape[1:3])]
            if level - 1 == level_a:
                parts += [output, u_hat[..., None], visible[..., None]]
            if config.use_wba_depth:
                parts.append(normalised_convolution(padded_u, padded_weight, 2**level))
            x = _activate(_conv(config.decoder_channels[level - 1], name=f"decoder{level}_a")(
                jnp.concatenate(parts, axis=-1)))
            x = _activate(_conv(config.decoder_channels[level - 1], name=f"decoder{level}_b")(x))

        parts = [_resize(x, *padded_size)[:, :height, :width], image_r]
        if config.use_wba_depth:
            parts += [u_wba[..., None], weight[..., None]]
        x = _activate(_conv(config.decoder_channels[0], name="head_conv")(jnp.concatenate(parts, axis=-1)))
        residual = nn.Conv(1, (3, 3), padding="SAME", kernel_init=nn.initializers.zeros, name="head_out")(x)[..., 0]
        # u_hat lives on the padded level grid: resize to the padded input, then crop.
        u_hat_full = jnp.clip(_resize(u_hat[..., None], *padded_size)[:, :height, :width, 0],
                              LOGIT_MARGIN, 1.0 - LOGIT_MARGIN)
        u = jax.nn.sigmoid(jnp.log(u_hat_full) - jnp.log1p(-u_hat_full) + residual)
        if config.use_wba_depth:
            gate_logit = nn.Conv(1, (3, 3), padding="SAME", kernel_init=nn.initializers.zeros,
                                 bias_init=nn.initializers.constant(INITIAL_GATE_LOGIT), name="head_gate")(x)[..., 0]
            gate = jnp.where(weight > 0, weight + (1.0 - weight) * jax.nn.sigmoid(gate_logit), 0.0)
            u = gate * u_wba + (1.0 - gate) * u
        return 1.0 / (rho_far + u * (rho_near - rho_far))
