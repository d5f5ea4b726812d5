"""The residuals' correlation area and the covariance it inflates (dtvsfm_jax.wba.residual_correlation)."""

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from dtvsfm_jax.wba import WBAConfig
from dtvsfm_jax.wba.covariance import pose_uncertainty
from dtvsfm_jax.wba.residual_correlation import correlation_area, inflate

RADIUS = 16


def blurred_noise(rng, shape, blur_px):
    """Two-channel white noise smoothed by a Gaussian of ``blur_px``: correlation area ``4 pi blur_px^2``."""
    noise = rng.normal(size=shape + (2,)).astype(np.float32)
    if blur_px == 0:
        return noise
    return np.stack([cv2.GaussianBlur(noise[..., c], (0, 0), blur_px) for c in range(2)], axis=-1)


def area(z, observed):
    return float(correlation_area([(jnp.asarray(z), jnp.asarray(observed))], RADIUS))


def test_white_noise_has_area_one_and_smoothed_noise_four_pi_sigma_squared():
    rng = np.random.default_rng(0)
    shape = (144, 192)
    everywhere = np.ones(shape, bool)
    # independent residuals: 1 up to the estimate's noise (about 0.15 per field here), averaged over 4 fields
    white = [area(blurred_noise(rng, shape, 0.0), everywhere) for _ in range(4)]
    assert min(white) >= 1.0 and np.mean(white) == pytest.approx(1.0, abs=0.25)
    for blur_px in (1.0, 2.0):  # the autocorrelation is a Gaussian of std sqrt(2) blur_px
        expected = 4.0 * np.pi * blur_px**2
        assert area(blurred_noise(rng, shape, blur_px), everywhere) == pytest.approx(expected, rel=0.15)


def test_unobserved_pixels_and_their_values_do_not_count():
    rng = np.random.default_rng(1)
    shape = (144, 192)
    z = blurred_noise(rng, shape, 2.0)
    observed = rng.uniform(size=shape) < 0.5
    garbage = np.where(observed[..., None], z, 1e3)  # unobserved values are ignored
    assert area(garbage, observed) == pytest.approx(area(z, np.ones(shape, bool)), rel=0.15)
    # two fields pool their sums: the same field twice gives its own area
    fields = [(jnp.asarray(z), jnp.ones(shape, bool))] * 2
    assert float(correlation_area(fields, RADIUS)) == pytest.approx(area(z, np.ones(shape, bool)), rel=1e-5)


def test_no_observed_pixel_or_radius_zero_gives_one_and_the_area_is_bounded():
    shape = (48, 64)
    z = np.ones(shape + (2,), np.float32)
    assert area(z, np.zeros(shape, bool)) == 1.0
    assert float(correlation_area([(jnp.asarray(z), jnp.ones(shape, bool))], 0)) == 1.0
    # a constant field is correlated at every lag: the window's size bounds it
    assert area(z, np.ones(shape, bool)) == pytest.approx((2 * RADIUS + 1) ** 2)


def test_inflate_scales_the_covariances_by_the_area_and_the_stds_by_its_root():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(7, 7))
    S = jnp.asarray(A @ A.T + 7 * np.eye(7), jnp.float32)
    T = jnp.eye(4).at[:3, 3].set(jnp.array([1.0, 0.0, 0.0]))
    plain = pose_uncertainty(S, jnp.asarray(50.0), jnp.asarray(1000), T)
    assert float(plain.correlation_area) == 1.0
    inflated = inflate(plain, jnp.asarray(9.0))
    np.testing.assert_allclose(inflated.covariance, 9.0 * plain.covariance, rtol=1e-6)
    np.testing.assert_allclose(inflated.direction_covariance, 9.0 * plain.direction_covariance, rtol=1e-6)
    for name in ("rotation_std_deg", "translation_direction_std_deg", "log_focal_std"):
        np.testing.assert_allclose(getattr(inflated, name), 3.0 * getattr(plain, name), rtol=1e-6)
    assert float(inflated.residual_variance) == float(plain.residual_variance)
    assert float(inflated.correlation_area) == 9.0


def test_the_radius_must_be_a_non_negative_integer():
    for radius in (-1, 1.5):
        with pytest.raises(ValueError, match="correlation_radius_px must be a non-negative integer"):
            WBAConfig(correlation_radius_px=radius)
    assert WBAConfig(correlation_radius_px=0).correlation_radius_px == 0
