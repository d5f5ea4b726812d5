"""The pose covariance at the WBA's solution: the marginal of the dense system, gauge-free, calibrated."""

import dataclasses

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from test_wba import CONVERGE, SMALL, dense_matrix, linear_problem, run, scene
from dtvsfm_jax.wba import solve_wba_dense, wba_prior
from solvers import Status, gauss_newton_system
from solvers.lie import so3_log


def test_covariance_is_the_marginal_of_the_dense_gauss_newton_system(x64):
    s = scene(**SMALL, noise=0.05)
    result = run(s, CONVERGE)
    assert int(result.status) == Status.CONVERGED and bool(result.uncertainty.ok)
    problem, x, data = linear_problem(s, result.T, result.depth_r, result.depth_s, "autodiff")
    data = data._replace(prior=wba_prior(s["weight_r"], s["weight_s"], s["K"], s["K"], CONVERGE))
    system, _ = gauss_newton_system(problem, x, data)
    H, _ = dense_matrix(system)
    # every site is observed: n = 2 * 12 * 16 sites, n - P + 1 degrees of freedom
    n = 2 * 12 * 16
    residuals = [jax.vmap(fn, in_axes=(None, 0, 0, None))(x.globals, d, site, c)
                 for fn, d, site, c in zip(problem.residual_fns, x.locals, data.sites, data.shared)]
    data_cost = sum(0.5 * jnp.sum(w * jnp.sum(r * r, axis=-1)) for w, r in zip(data.weights, residuals))
    sigma_sq = 2.0 * data_cost / (n - 6 + 1)
    np.testing.assert_allclose(result.uncertainty.residual_variance, sigma_sq, rtol=1e-8)
    # the dense solve scales it by the residuals' correlation area (1 for these independent residuals, up to noise)
    area = float(result.uncertainty.correlation_area)
    assert 1.0 <= area < 2.0
    np.testing.assert_allclose(result.uncertainty.covariance, area * sigma_sq * jnp.linalg.inv(H)[:6, :6], rtol=1e-6,
                               atol=1e-12)


def test_closed_form_and_autodiff_give_the_same_covariance(x64):
    s = scene(**SMALL, noise=0.1)
    closed = run(s, CONVERGE)
    autodiff = run(s, dataclasses.replace(CONVERGE, jacobian="autodiff"))
    for a, b in zip(closed.uncertainty, autodiff.uncertainty):
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-14)


def test_standard_deviations_depend_neither_on_the_gauge_prior_nor_on_the_weights_scale(x64):
    s = scene(**SMALL, noise=0.1)
    base = run(s, CONVERGE).uncertainty
    stiff = run(s, dataclasses.replace(CONVERGE, gauge_weight=100.0)).uncertainty
    scaled = run(s, CONVERGE, weight_r=10.0 * s["weight_r"], weight_s=10.0 * s["weight_s"]).uncertainty
    for other in (stiff, scaled):
        np.testing.assert_allclose(other.rotation_std_deg, base.rotation_std_deg, rtol=1e-6)
        np.testing.assert_allclose(other.translation_direction_std_deg, base.translation_direction_std_deg, rtol=1e-6)
    # the gauge prior adds variance along t only: the |t| direction differs, the rest does not
    assert not np.allclose(stiff.covariance[:3, :3], base.covariance[:3, :3], rtol=1e-3)
    np.testing.assert_allclose(scaled.residual_variance, 10.0 * base.residual_variance, rtol=1e-8)


def test_monte_carlo_errors_match_the_predicted_covariance(x64):
    """Noise ``N(0, sigma^2 / w)`` on the true flow: the errors' Mahalanobis distances average their dimension."""
    s = scene(height=24, width=32, noise=0.0)
    sigma, draws = 0.02, 24
    rng = np.random.default_rng(0)
    noise = sigma * rng.normal(size=(draws, 2, 24, 32, 2))
    noise = noise / np.sqrt(np.stack([s["weight_r"], s["weight_s"]]))[None, :, :, :, None]
    solve = jax.jit(jax.vmap(lambda n_r, n_s: solve_wba_dense(s["T_init"], s["flow_r"] + n_r, s["flow_s"] + n_s,
                                                              s["weight_r"], s["weight_s"], s["K"], s["K"],
                                                              config=CONVERGE)))
    result = solve(jnp.asarray(noise[:, 0]), jnp.asarray(noise[:, 1]))
    assert bool(jnp.all(result.uncertainty.ok))
    np.testing.assert_allclose(result.uncertainty.residual_variance, sigma**2, rtol=0.1)
    rotation = jax.vmap(lambda T: so3_log(T[:3, :3] @ s["T"][:3, :3].T))(result.T)
    covariance = result.uncertainty.covariance[:, 3:6, 3:6]
    mahalanobis = jnp.einsum("bi,bi->b", rotation, jnp.linalg.solve(covariance, rotation[..., None])[..., 0])
    # chi-square with 3 degrees of freedom: mean 3, standard error of the mean sqrt(6 / 24) = 0.5
    assert 1.5 < float(jnp.mean(mahalanobis)) < 4.5
    predicted = np.mean(np.asarray(result.uncertainty.rotation_std_deg) ** 2)
    measured = np.mean(np.rad2deg(np.linalg.norm(np.asarray(rotation), axis=-1)) ** 2)
    assert 0.5 < measured / predicted < 2.0


def test_correlated_noise_inflates_the_covariance_by_its_correlation_area_and_keeps_it_calibrated(x64):
    """Noise smoothed over 1.5 px (correlation area 4 pi 1.5^2 = 28 px): the independent model's covariance is
    tens of times too small, the inflated one matches the errors."""
    height, width, sigma, draws, blur = 48, 64, 0.05, 24, 1.5
    s = scene(height=height, width=width, noise=0.0)
    rng = np.random.default_rng(1)
    white = rng.normal(size=(draws, 2, height, width, 2)).astype(np.float32)
    smooth = np.stack([[np.stack([cv2.GaussianBlur(white[k, d, ..., c], (0, 0), blur) for c in range(2)], axis=-1)
                        for d in range(2)] for k in range(draws)])
    noise = sigma * smooth / smooth.std() / np.sqrt(np.stack([s["weight_r"], s["weight_s"]]))[None, :, :, :, None]

    def mahalanobis(config):
        solve = jax.jit(jax.vmap(lambda n_r, n_s: solve_wba_dense(
            s["T_init"], s["flow_r"] + n_r, s["flow_s"] + n_s, s["weight_r"], s["weight_s"], s["K"], s["K"],
            config=config)))
        result = solve(jnp.asarray(noise[:, 0], jnp.float64), jnp.asarray(noise[:, 1], jnp.float64))
        assert bool(jnp.all(result.uncertainty.ok))
        rotation = jax.vmap(lambda T: so3_log(T[:3, :3] @ s["T"][:3, :3].T))(result.T)
        covariance = result.uncertainty.covariance[:, 3:6, 3:6]
        values = jnp.einsum("bi,bi->b", rotation, jnp.linalg.solve(covariance, rotation[..., None])[..., 0])
        return float(jnp.mean(values)), np.asarray(result.uncertainty.correlation_area)

    independent, ones = mahalanobis(dataclasses.replace(CONVERGE, correlation_radius_px=0))
    # a window of 6 px holds the correlation (std sqrt(2) 1.5 px) and, on a grid this small, estimates it with less
    # noise than the default 16 px
    inflated, areas = mahalanobis(dataclasses.replace(CONVERGE, correlation_radius_px=6))
    assert np.all(ones == 1.0) and 0.6 * 4 * np.pi * blur**2 < np.median(areas) < 1.4 * 4 * np.pi * blur**2
    assert independent > 20.0  # chi-square with 3 degrees of freedom has mean 3
    assert 1.5 < inflated < 6.0
