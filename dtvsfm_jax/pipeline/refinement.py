"""Iterative refinement through the induced flow (the paper's Sec. III-C).

After a bundle adjustment has produced ``(T, Z_r, Z_s)``, the induced flow
``Y_ind = induced_flow(T, Z_r)`` (Eq. 2; ``T^{-1}`` and ``Z_s`` backwards) tells which
predicted correspondences agree with the current geometry. The next bundle adjustment
uses, for every pixel,

    w'(p) = w(p) * exp(-|Y(p) - Y_ind(p)|^2 / (2 sigma^2)) * [Y_ind(p) valid]
    Y'(p) = (1 - alpha) Y(p) + alpha Y_ind(p)              (alpha = 1/2 in the paper)

where ``Y`` and ``w = m * c`` are the *predicted* flow and the initial weight (of a
dense pixel or of an extra site such as a sparse match, :func:`refine_sites`): every
round re-weights the original evidence against the latest geometry (an iteratively
re-weighted least squares with a Gaussian kernel) instead of compounding the kernels of
earlier rounds. Pure JAX; jit, vmap and grad safe.
"""

from __future__ import annotations

import jax.numpy as jnp

from dtvsfm_jax.geometry import induced_targets


def rbf_reweight(weight: jnp.ndarray, flow: jnp.ndarray, flow_induced: jnp.ndarray, valid_induced: jnp.ndarray,
                 sigma: float) -> jnp.ndarray:
    """``w * exp(-|Y - Y_ind|^2 / (2 sigma^2))``, zero where the induced flow is invalid."""
    distance_sq = jnp.sum((flow - flow_induced) ** 2, axis=-1)
    kernel = jnp.exp(-distance_sq / (2.0 * sigma**2))
    return jnp.where(valid_induced, weight * kernel, 0.0)


def mix_flow(flow: jnp.ndarray, flow_induced: jnp.ndarray, alpha: float) -> jnp.ndarray:
    """``(1 - alpha) Y + alpha Y_ind``."""
    return (1.0 - alpha) * flow + alpha * flow_induced


def refine_sites(T: jnp.ndarray, K_from: jnp.ndarray, K_to: jnp.ndarray, pixels: jnp.ndarray, targets: jnp.ndarray,
                 weights: jnp.ndarray, depth: jnp.ndarray, to_size: tuple[int, int], sigma: float, alpha: float):
    """One direction of a refinement round on WBA sites: ``(mixed targets, re-weighted weights)``.

    Each site ``(pixel, predicted target, initial weight)`` is compared with the target
    its ``depth`` induces; the predicted flow ``Y = target - pixel`` and the induced flow
    differ by the same vector as the targets, so the module docstring's formulas apply to
    the targets unchanged. ``T`` maps the ``from`` camera to the ``to`` camera and
    ``depth`` is in the scale of ``T``'s translation.
    """
    induced, valid = induced_targets(T, K_from, K_to, pixels, depth, to_size)
    return mix_flow(targets, induced, alpha), rbf_reweight(weights, targets, induced, valid, sigma)
