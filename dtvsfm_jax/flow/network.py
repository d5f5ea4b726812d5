"""A Flax (linen) dense flow network with a probabilistic uncertainty decoder, after PDC-Net.

Architecture, for a reference image ``I_r`` and a source image ``I_s``:

1. Feature pyramid. One shared encoder: a stem of stride 2 (``stem_channels``), then
   levels ``l = 1..L`` of stride ``2^(l+1)`` with ``pyramid_channels[l-1]`` channels
   (each block: two 3x3 convolutions, the first with stride 2). With ``decode_stem``
   the stem's features are a decoded level too (stride 2), otherwise they are not
   matched on. Images are padded at
   the bottom and right (edge values) to a multiple of ``2^(L+1)`` and every output is
   cropped back, so any size works and pixel coordinates are unchanged.
2. Global correlation at the coarsest level. With L2-normalised features ``f``,
   ``C(p, q) = <f_r(p), f_s(q)>`` over every source position ``q``; a softmax with a learned
   temperature ``tau`` gives the match distribution ``P(q | p) = softmax_q(tau C(p, q))``,
   whose mean is the initial flow ``E[q] - p`` and whose per-axis standard deviation and
   peak correlation are cues for the decoder.
3. Coarse-to-fine refinement. At each level (coarsest first) the source features are
   warped by the current flow (bilinear, zero outside the image), a local correlation
   over displacements ``[-d, d]^2`` is taken, and a decoder predicts a residual flow.
   The next finer level starts from the flow upsampled by 2 (bilinear, half-pixel
   centres: a pixel ``j`` of a level of stride ``s`` covers input pixels
   ``[j s, (j+1) s)``) with its values doubled.
4. Uncertainty decoder. At each level a separate head reads the local correlation, the
   flow decoder's features and the upsampled previous mixture logits, and predicts the
   three logits of :mod:`dtvsfm_jax.flow.mixture` (the predicted variance and the two
   weights of the Laplace mixture).

Flows inside a level are in that level's pixels; every returned flow is in input
pixels, ``(dx, dy)``, at the input resolution: ``p_s = p_r + flow(p_r)``, pixel
``(i, j)`` centred at ``(x, y) = (j, i)``. As in PDC-Net the finest decoded level has
stride 4 by default; ``decode_stem`` adds a last refinement at stride 2, on the stem's
features. The finest level's flow and logits are upsampled bilinearly to the input
resolution.

Both directions are one batched call: :meth:`FlowNetwork.__call__` encodes ``I_r`` and
``I_s`` once and decodes the stacked pairs ``(r, s)`` and ``(s, r)``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from dtvsfm_jax.flow.mixture import NUM_MIXTURE_LOGITS, MixtureConfig, confidence, mixture_from_logits
from dtvsfm_jax.geometry import bilinear_sample, pixel_grid

#: Slope of the leaky ReLU used after every hidden convolution.
LEAKY_SLOPE = 0.1
#: Initial softmax temperature of the global correlation (features are unit vectors).
INITIAL_TEMPERATURE = 10.0
#: Floor under the standard deviation of the global match distribution before its log.
MIN_MATCH_STD = 1e-3


@dataclasses.dataclass(frozen=True)
class FlowNetConfig:
    """Sizes of the network and the constraints of its predictive mixture.

    Attributes:
      stem_channels: channels of the stride-2 stem.
      pyramid_channels: channels of the pyramid levels, finest (stride 4) first; the
        number of entries is the number of levels ``L``.
      decoder_channels: hidden channels of each level's flow decoder.
      uncertainty_channels: hidden channels of each level's uncertainty decoder.
      local_radius: ``d`` of the local correlation (``(2d + 1)^2`` displacements).
      mixture: constraints of the Laplace mixture and the confidence radius.
      decode_stem: also refine at stride 2 on the stem's features (the finest level).
    """

    stem_channels: int = 16
    pyramid_channels: tuple[int, ...] = (24, 32)
    decoder_channels: tuple[int, ...] = (48, 32, 24)
    uncertainty_channels: tuple[int, ...] = (24, 16)
    local_radius: int = 3
    mixture: MixtureConfig = MixtureConfig()
    decode_stem: bool = False

    @classmethod
    def from_dict(cls, values: dict) -> FlowNetConfig:
        """Inverse of :func:`dataclasses.asdict` (after a JSON round trip: lists become tuples)."""
        values = dict(values)
        mixture = MixtureConfig(**values.pop("mixture"))
        return cls(mixture=mixture, **{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})

    @property
    def stride(self) -> int:
        """Stride of the coarsest level; inputs are padded to a multiple of it."""
        return 2 ** (len(self.pyramid_channels) + 1)


class FlowEstimate(NamedTuple):
    """Flow and mixture logits at the input resolution, batch first."""

    flow: jnp.ndarray  # (N, H, W, 2) pixels, (dx, dy)
    logits: jnp.ndarray  # (N, H, W, 3), see dtvsfm_jax.flow.mixture


def _conv(channels: int, strides: int = 1, name: str | None = None) -> nn.Conv:
    return nn.Conv(channels, (3, 3), strides=(strides, strides), padding="SAME", name=name)


def _upsample(x: jnp.ndarray, height: int, width: int) -> jnp.ndarray:
    """Bilinear resize of ``(N, h, w, C)`` to ``(N, height, width, C)`` with half-pixel centres."""
    return jax.image.resize(x, (x.shape[0], height, width, x.shape[3]), method="bilinear")


def warp_features(features_s: jnp.ndarray, flow: jnp.ndarray) -> jnp.ndarray:
    """``features_s(p + flow(p))`` for a batch ``(N, h, w, C)``, zero where the sample leaves the map."""
    grid = pixel_grid(flow.shape[1], flow.shape[2], flow.dtype)
    values, inside = jax.vmap(bilinear_sample)(features_s, grid + flow)
    return values * inside[..., None].astype(values.dtype)


def local_correlation(features_r: jnp.ndarray, features_s_warped: jnp.ndarray, radius: int) -> jnp.ndarray:
    """``corr(p, delta) = mean_c f_r(p) f_s(p + delta)`` for ``delta`` in ``[-d, d]^2``: ``(N, h, w, (2d+1)^2)``."""
    height, width = features_r.shape[1:3]
    padded = jnp.pad(features_s_warped, ((0, 0), (radius, radius), (radius, radius), (0, 0)))
    costs = [jnp.mean(features_r * padded[:, dy:dy + height, dx:dx + width], axis=-1)
             for dy in range(2 * radius + 1) for dx in range(2 * radius + 1)]
    return jnp.stack(costs, axis=-1)


def global_match(features_r: jnp.ndarray, features_s: jnp.ndarray, temperature: jnp.ndarray):
    """Soft-argmax flow of the global correlation and its cues.

    Returns ``(flow (N, h, w, 2), cues (N, h, w, 3))`` with cues ``(log std_x, log std_y,
    max_q C(p, q))`` of the match distribution ``softmax_q(temperature * C(p, q))``.
    """
    n, height, width, channels = features_r.shape
    unit_r = features_r / jnp.sqrt(jnp.sum(features_r**2, axis=-1, keepdims=True) + 1e-6)
    unit_s = features_s / jnp.sqrt(jnp.sum(features_s**2, axis=-1, keepdims=True) + 1e-6)
    correlation = jnp.einsum("npc,nqc->npq", unit_r.reshape(n, -1, channels), unit_s.reshape(n, -1, channels))
    probabilities = jax.nn.softmax(temperature * correlation, axis=-1)
    grid = pixel_grid(height, width, features_r.dtype).reshape(-1, 2)
    mean = probabilities @ grid
    second_moment = probabilities @ grid**2
    std = jnp.sqrt(jnp.maximum(second_moment - mean**2, 0.0) + MIN_MATCH_STD**2)
    flow = (mean - grid).reshape(n, height, width, 2)
    cues = jnp.concatenate([jnp.log(std), jnp.max(correlation, axis=-1, keepdims=True)], axis=-1)
    return flow, cues.reshape(n, height, width, 3)


class FeaturePyramid(nn.Module):
    """Shared encoder: the feature maps of the stride-2 stem and of every level, finest first."""

    stem_channels: int
    channels: tuple[int, ...]

    @nn.compact
    def __call__(self, images: jnp.ndarray) -> list[jnp.ndarray]:
        x = images - 0.5
        levels = []
        for index, channels in enumerate((self.stem_channels,) + self.channels):
            x = nn.leaky_relu(_conv(channels, strides=2)(x), LEAKY_SLOPE)
            x = nn.leaky_relu(_conv(channels)(x), LEAKY_SLOPE)
            levels.append(x)
        return levels


class LevelDecoder(nn.Module):
    """One refinement level: residual flow and mixture logits from the local cost."""

    decoder_channels: tuple[int, ...]
    uncertainty_channels: tuple[int, ...]

    @nn.compact
    def __call__(self, cost, features_r, flow, previous_logits):
        x = jnp.concatenate([cost, features_r, flow, previous_logits], axis=-1)
        for channels in self.decoder_channels:
            x = nn.leaky_relu(_conv(channels)(x), LEAKY_SLOPE)
        residual = _conv(2, name="flow_out")(x)
        u = jnp.concatenate([cost, x, previous_logits], axis=-1)
        for channels in self.uncertainty_channels:
            u = nn.leaky_relu(_conv(channels)(u), LEAKY_SLOPE)
        logits = previous_logits + _conv(NUM_MIXTURE_LOGITS, name="logits_out")(u)
        return flow + residual, logits


class FlowNetwork(nn.Module):
    """Bidirectional flow with mixture logits; see the module docstring."""

    config: FlowNetConfig = FlowNetConfig()

    @nn.compact
    def __call__(self, images_r: jnp.ndarray, images_s: jnp.ndarray, all_levels: bool = False):
        """Predict ``r -> s`` and ``s -> r`` for ``(B, H, W, 3)`` image batches.

        Returns one :class:`FlowEstimate` with batch ``2B`` (the first ``B`` entries are
        ``r -> s``, the last ``B`` are ``s -> r``), or with ``all_levels`` a list of them,
        one per decoded level, coarsest first, each upsampled to the input resolution.
        """
        config = self.config
        batch, height, width = images_r.shape[:3]
        stride = config.stride
        pad = ((0, 0), (0, -height % stride), (0, -width % stride), (0, 0))
        images = jnp.pad(jnp.concatenate([images_r, images_s], axis=0), pad, mode="edge")
        padded_height, padded_width = images.shape[1:3]

        pyramid = FeaturePyramid(config.stem_channels, config.pyramid_channels, name="pyramid")(images)
        # Level l of the decoded list has stride 2^(l + first_level + 1), finest first; the
        # decoders are named by level of the encoder (decoder_0 at stride 4) and decoder_stem.
        first_level = 0 if config.decode_stem else 1
        pyramid = pyramid[first_level:]
        # Pairs (r, s) then (s, r): swap the two halves of the batch for the source side.
        pyramid_s = [jnp.concatenate([f[batch:], f[:batch]], axis=0) for f in pyramid]

        log_temperature = self.param("log_temperature", lambda key: jnp.log(jnp.asarray(INITIAL_TEMPERATURE, jnp.float32)))
        flow, global_cues = global_match(pyramid[-1], pyramid_s[-1], jnp.exp(log_temperature))
        logits = jnp.zeros(flow.shape[:3] + (NUM_MIXTURE_LOGITS,), flow.dtype)

        estimates = []
        num_levels = len(pyramid)
        for level in reversed(range(num_levels)):
            features_r, features_s = pyramid[level], pyramid_s[level]
            if level < num_levels - 1:
                h, w = features_r.shape[1:3]
                flow = 2.0 * _upsample(flow, h, w)
                logits = _upsample(logits, h, w)
            cost = nn.leaky_relu(
                local_correlation(features_r, warp_features(features_s, flow), config.local_radius), LEAKY_SLOPE)
            if level == num_levels - 1:
                cost = jnp.concatenate([cost, global_cues], axis=-1)
            stride_exponent = level + first_level + 1
            name = "decoder_stem" if stride_exponent == 1 else f"decoder_{stride_exponent - 2}"
            flow, logits = LevelDecoder(config.decoder_channels, config.uncertainty_channels,
                                        name=name)(cost, features_r, flow, logits)
            if all_levels or level == 0:
                scale = 2.0 ** stride_exponent
                estimates.append(FlowEstimate(
                    flow=scale * _upsample(flow, padded_height, padded_width)[:, :height, :width],
                    logits=_upsample(logits, padded_height, padded_width)[:, :height, :width],
                ))
        return estimates if all_levels else estimates[-1]


def split_directions(estimate: FlowEstimate) -> tuple[FlowEstimate, FlowEstimate]:
    """``(r -> s, s -> r)`` halves of a batch returned by :class:`FlowNetwork`."""
    batch = estimate.flow.shape[0] // 2
    return (FlowEstimate(estimate.flow[:batch], estimate.logits[:batch]),
            FlowEstimate(estimate.flow[batch:], estimate.logits[batch:]))


def predict_flow_and_confidence(config: FlowNetConfig, params, images_r: jnp.ndarray, images_s: jnp.ndarray):
    """Flow and confidence ``P(|y - mu|_inf < R)`` of both directions, batched like :class:`FlowNetwork`.

    Returns ``(flow (2B, H, W, 2), confidence (2B, H, W))``, ``r -> s`` first.
    """
    estimate = FlowNetwork(config).apply(params, images_r, images_s)
    mixture = mixture_from_logits(estimate.logits, config.mixture)
    return estimate.flow, confidence(mixture, config.mixture.radius)
