"""XFeat's convolutional network (Potje et al., "XFeat: Accelerated Features for
Lightweight Image Matching", CVPR 2024) as a Flax (linen) module, for its pretrained weights.

Input: a batch of images ``(B, H, W, C)`` (NHWC, any channel count, any positive scale;
``H`` and ``W`` multiples of 32). Steps, exactly as the reference network:

1. Grey and normalised: ``x = mean_c(image)``, then instance normalisation
   ``(x - mean(x)) / sqrt(var(x) + 1e-5)`` per image (biased variance, no affine).
2. Backbone of ``BasicLayer`` = 3x3 (or 1x1) convolution without bias (zero padding of
   ``kernel // 2``), batch normalisation with the running statistics
   ``(y - mu) / sqrt(sigma^2 + 1e-5)`` (no affine), ReLU. Strides 1, 2, 4, 8, 16, 32 at
   the outputs of ``block1`` .. ``block5``; ``block2`` reads ``block1(x)`` plus
   ``skip1(x)`` (4x4 average pooling and a 1x1 convolution). The stride-16 and stride-32
   features are resized bilinearly (half-pixel centres, PyTorch's
   ``align_corners=False``) to the stride-8 grid and summed with it; ``block_fusion``
   gives the 64-channel dense descriptors ``feats`` at stride 8.
3. Heads at stride 8: ``heatmap_head`` (sigmoid) gives the reliability ``heatmap``;
   ``keypoint_head`` reads the *normalised image* unfolded into 8x8 cells (64 channels,
   channel ``8 r + c`` holds pixel ``(r, c)`` of the cell) and gives 65 logits per cell:
   64 for the positions of the cell and one "no keypoint" bin.

Outputs ``(feats (B, H/8, W/8, 64), keypoint_logits (B, H/8, W/8, 65),
heatmap (B, H/8, W/8, 1))``; descriptors are not normalised here. The module has no
trainable state of its own to learn: its ``params`` and ``batch_stats`` come from
:mod:`dtvsfm_jax.features.xfeat_weights`, and it always runs in inference mode.
The fine-matching MLP of XFeat* is not part of this module.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

#: Epsilon of PyTorch's instance and batch normalisation.
NORM_EPSILON = 1e-5
#: Output stride of the descriptors and heads.
STRIDE = 8
#: The image sides must be multiples of this (the coarsest backbone stride).
SIZE_MULTIPLE = 32

#: (input channels, output channels, stride, kernel) of each BasicLayer, per block.
BACKBONE = {
    "block1": ((1, 4, 1, 3), (4, 8, 2, 3), (8, 8, 1, 3), (8, 24, 2, 3)),
    "block2": ((24, 24, 1, 3), (24, 24, 1, 3)),
    "block3": ((24, 64, 2, 3), (64, 64, 1, 3), (64, 64, 1, 1)),
    "block4": ((64, 64, 2, 3), (64, 64, 1, 3), (64, 64, 1, 3)),
    "block5": ((64, 128, 2, 3), (128, 128, 1, 3), (128, 128, 1, 3), (128, 64, 1, 1)),
}


class BasicLayer(nn.Module):
    """Convolution (no bias, zero padding ``kernel // 2``), batch norm with running statistics, ReLU."""

    features: int
    kernel: int = 3
    stride: int = 1

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        pad = self.kernel // 2
        x = nn.Conv(self.features, (self.kernel, self.kernel), strides=self.stride,
                    padding=((pad, pad), (pad, pad)), use_bias=False, name="conv")(x)
        x = nn.BatchNorm(use_running_average=True, use_bias=False, use_scale=False,
                         epsilon=NORM_EPSILON, name="norm")(x)
        return nn.relu(x)


class LayerStack(nn.Module):
    """BasicLayers in order, named ``layer0``, ``layer1``, ... (the reference's ``blockN.i``)."""

    layers: Sequence[tuple[int, int, int, int]]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for index, (_, features, stride, kernel) in enumerate(self.layers):
            x = BasicLayer(features, kernel, stride, name=f"layer{index}")(x)
        return x


def instance_normalised_grey(images: jax.Array) -> jax.Array:
    """``(B, H, W, 1)``: the channel mean of ``images``, normalised per image to zero mean, unit variance."""
    grey = jnp.mean(images, axis=-1, keepdims=True)
    mean = jnp.mean(grey, axis=(1, 2), keepdims=True)
    variance = jnp.mean(jnp.square(grey - mean), axis=(1, 2), keepdims=True)
    return (grey - mean) / jnp.sqrt(variance + NORM_EPSILON)


def cells_as_channels(x: jax.Array, cell: int = STRIDE) -> jax.Array:
    """``(B, H, W, 1)`` to ``(B, H/cell, W/cell, cell^2)``, channel ``cell r + c`` = pixel ``(r, c)`` of the cell."""
    batch, height, width, _ = x.shape
    x = x.reshape(batch, height // cell, cell, width // cell, cell)
    return x.transpose(0, 1, 3, 2, 4).reshape(batch, height // cell, width // cell, cell * cell)


def resize_bilinear(x: jax.Array, height: int, width: int) -> jax.Array:
    """Bilinear resize of ``(B, h, w, C)`` with half-pixel centres and no antialiasing (upsampling here)."""
    return jax.image.resize(x, (x.shape[0], height, width, x.shape[3]), "bilinear", antialias=False)


class XFeatNetwork(nn.Module):
    """XFeat's backbone and heads (module docstring); ``__call__(images)`` -> ``(feats, logits, heatmap)``."""

    @nn.compact
    def __call__(self, images: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        batch, height, width, _ = images.shape
        if height % SIZE_MULTIPLE or width % SIZE_MULTIPLE:
            raise ValueError(f"XFeat needs sides that are multiples of {SIZE_MULTIPLE}, got {height}x{width}")
        x = instance_normalised_grey(images.astype(jnp.float32))
        skip = nn.avg_pool(x, (4, 4), strides=(4, 4))
        skip = nn.Conv(24, (1, 1), name="skip1")(skip)
        x1 = LayerStack(BACKBONE["block1"], name="block1")(x)
        x2 = LayerStack(BACKBONE["block2"], name="block2")(x1 + skip)
        x3 = LayerStack(BACKBONE["block3"], name="block3")(x2)
        x4 = LayerStack(BACKBONE["block4"], name="block4")(x3)
        x5 = LayerStack(BACKBONE["block5"], name="block5")(x4)
        grid_height, grid_width = x3.shape[1:3]
        fused = x3 + resize_bilinear(x4, grid_height, grid_width) + resize_bilinear(x5, grid_height, grid_width)
        feats = LayerStack(((64, 64, 1, 3), (64, 64, 1, 3)), name="block_fusion")(fused)
        feats = nn.Conv(64, (1, 1), name="fusion_out")(feats)

        heatmap = LayerStack(((64, 64, 1, 1), (64, 64, 1, 1)), name="heatmap_head")(feats)
        heatmap = nn.sigmoid(nn.Conv(1, (1, 1), name="heatmap_out")(heatmap))

        logits = LayerStack(((64, 64, 1, 1),) * 3, name="keypoint_head")(cells_as_channels(x))
        logits = nn.Conv(65, (1, 1), name="keypoint_out")(logits)
        return feats, logits, heatmap
