"""The spatial correlation of a dense bundle adjustment's residuals, and the covariance it inflates.

The covariance of :mod:`dtvsfm_jax.wba.covariance` takes the weighted residuals
``z_i = sqrt(w_i) r_i`` as independent. A dense flow's errors are not: a patch of DIS, a
local homography or a network's receptive field moves many neighbouring pixels alike.
For a residual field that is stationary with correlation ``rho(delta)`` (between
``z(p)`` and ``z(p + delta)``, both components pooled), and Jacobian rows that vary
slowly over the correlation length, the estimator's covariance
``S^{-1} J^T W Cov(r) W J S^{-1}`` is ``A sigma^2 S^{-1}`` with the correlation area::

    A = sum_delta rho(delta)          (pixels; 1 for independent residuals)

(the number of pixels that count as one independent observation). The estimate, on the
pixel grid of each direction, from the residuals at the solution:

* ``R(delta) = sum_p z(p) . z(p + delta)`` and ``M(delta)`` the number of such pairs of
  observed pixels, both by FFT (zero-padded, so nothing wraps around);
* ``rho(delta) = (R(delta) / M(delta)) / (R(0) / M(0))``, the directions pooled (their
  ``R`` and ``M`` summed);
* ``A`` the sum of ``rho`` over the lags with ``|delta|_inf <= radius`` that have a pair,
  clipped to ``[1, (2 radius + 1)^2]``.

The window makes ``A`` a lower bound where the errors are correlated farther than
``radius``. The estimate's noise grows with the window and shrinks with the image: for
independent residuals about ``(2 radius + 1) / sqrt(n)`` for ``n`` observed pixels (at
radius 16, eight fields of white noise gave 1.06 +- 0.04 at 640x480 and 1.07 +- 0.13 at
192x144); for correlated ones more (a 64x48 field of noise smoothed by 1.5 px, true area
28, gave 1 to 48 at radius 16 and 22 to 34 at radius 6). :func:`inflate` scales the
covariance by ``A`` (standard deviations by ``sqrt(A)``); ``sigma^2`` stays the variance
of one residual.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dtvsfm_jax.wba.covariance import PoseUncertainty


def _lag_window(values: jax.Array, radius: int) -> jax.Array:
    """The ``(2 radius + 1, 2 radius + 1)`` lags ``[-radius, radius]^2`` of a circular correlation, centred."""
    return jnp.roll(values, (radius, radius), axis=(0, 1))[:2 * radius + 1, :2 * radius + 1]


def _correlation_sums(z: jax.Array, observed: jax.Array, radius: int) -> tuple[jax.Array, jax.Array]:
    """``(R, M)`` over the lag window of one field: ``z`` ``(H, W, C)`` (zero where not observed), ``observed`` ``(H, W)``."""
    height, width = observed.shape
    shape = (height + radius, width + radius)  # zero padding: lags up to radius do not wrap

    def autocorrelation(image):
        spectrum = jnp.fft.rfft2(image, s=shape)
        return jnp.fft.irfft2(spectrum * jnp.conj(spectrum), s=shape)

    products = sum(autocorrelation(z[..., c]) for c in range(z.shape[-1]))
    pairs = autocorrelation(observed.astype(z.dtype))
    return _lag_window(products, radius), jnp.round(_lag_window(pairs, radius))


def correlation_area(fields, radius: int) -> jax.Array:
    """``A`` of the module docstring, pooled over ``fields``, each ``(z (H, W, C), observed (H, W))``.

    ``z`` holds the weighted residuals ``sqrt(w) r`` of a direction's pixel grid and
    ``observed`` is True where the pixel has a residual (positive weight, in front). 1
    where no pixel is observed or ``radius`` is 0. No gradient flows through it.
    """
    if radius <= 0:
        return jnp.ones((), jnp.result_type(float))
    sums = [_correlation_sums(*jax.lax.stop_gradient((jnp.where(observed[..., None], z, 0.0), observed)), radius)
            for z, observed in fields]
    products = sum(s[0] for s in sums)
    pairs = sum(s[1] for s in sums)
    centre = products[radius, radius] / jnp.maximum(pairs[radius, radius], 1.0)
    mean_products = jnp.where(pairs > 0, products / jnp.maximum(pairs, 1.0), 0.0)
    area = jnp.sum(mean_products) / jnp.where(centre > 0, centre, 1.0)
    defined = (centre > 0) & jnp.isfinite(area)
    return jnp.where(defined, jnp.clip(area, 1.0, (2 * radius + 1) ** 2), 1.0)


def inflate(uncertainty: PoseUncertainty, area: jax.Array) -> PoseUncertainty:
    """``uncertainty`` with its covariances scaled by ``area`` and its standard deviations by ``sqrt(area)``."""
    root = jnp.sqrt(area)
    return uncertainty._replace(
        covariance=area * uncertainty.covariance, direction_covariance=area * uncertainty.direction_covariance,
        rotation_std_deg=root * uncertainty.rotation_std_deg,
        translation_direction_std_deg=root * uncertainty.translation_direction_std_deg,
        log_focal_std=root * uncertainty.log_focal_std, correlation_area=area * uncertainty.correlation_area)
