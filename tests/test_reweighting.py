"""The confidence re-weighting (dtvsfm_jax.reweighting): pose loss, features, network, gradient through the WBA."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from dtvsfm_jax.data.synthetic import SceneConfig
from dtvsfm_jax.reweighting import NUM_FEATURES, ConfidenceReweighting, pose_loss, reweighting_features
from dtvsfm_jax.reweighting.features import FLOW_SCALE_PX, forward_backward_error, local_flow_variance
from dtvsfm_jax.reweighting.network import INITIAL_LOGIT
from dtvsfm_jax.reweighting.pose_loss import SMOOTHING_DEG
from dtvsfm_jax.reweighting.structured_outliers import moving_object_pairs
from dtvsfm_jax.reweighting.training import make_batch, make_train_step
from dtvsfm_jax.wba import WBA_SOLVER, WBAConfig
from solvers import LoopMode
from solvers.lie import se3_exp, so3_exp


@pytest.fixture
def x64():
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", previous)


def _charbonnier(e):
    return np.sqrt(e**2 + SMOOTHING_DEG**2) - SMOOTHING_DEG


def _pose(xi):
    return se3_exp(jnp.asarray(xi, jnp.float64))


def test_pose_loss_values(x64):
    loss = jax.jit(pose_loss)
    T_gt = _pose([0.3, -0.2, 0.9, 0.05, -0.1, 0.2])
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    turned = T_gt.at[:3, :3].set(so3_exp(jnp.asarray(axis * np.deg2rad(3.0))) @ T_gt[:3, :3])
    np.testing.assert_allclose(loss(turned, T_gt), _charbonnier(3.0), rtol=1e-9, atol=1e-9)
    # Translation turned by 10 degrees about an axis perpendicular to it, rotation unchanged.
    t = T_gt[:3, 3]
    perpendicular = jnp.cross(t, jnp.array([0.0, 1.0, 0.0]))
    perpendicular = perpendicular / jnp.linalg.norm(perpendicular)
    moved = T_gt.at[:3, 3].set(2.5 * so3_exp(perpendicular * np.deg2rad(10.0)) @ t)
    np.testing.assert_allclose(loss(moved, T_gt), _charbonnier(10.0), rtol=1e-9)
    # Opposite translation: 180 degrees.
    np.testing.assert_allclose(loss(T_gt.at[:3, 3].set(-t), T_gt), _charbonnier(180.0), rtol=1e-9)


def test_pose_loss_is_zero_at_the_true_pose_with_a_finite_zero_gradient(x64):
    T_gt = _pose([0.3, -0.2, 0.9, 0.05, -0.1, 0.2])
    assert float(jax.jit(pose_loss)(T_gt, T_gt)) < 1e-12
    grad_matrix = jax.jit(jax.grad(pose_loss))(T_gt, T_gt)
    grad_tangent = jax.jit(jax.grad(lambda xi: pose_loss(se3_exp(xi) @ T_gt, T_gt)))(jnp.zeros(6))
    for g in (grad_matrix, grad_tangent):
        assert np.all(np.isfinite(g))
        np.testing.assert_allclose(g, 0.0, atol=1e-9)
    # Also the identity pose (so3_log and the cross product at exactly zero).
    eye = jnp.eye(4).at[2, 3].set(1.0)
    assert np.all(np.isfinite(jax.jit(jax.grad(pose_loss))(eye, eye)))


def test_pose_loss_gradient_matches_finite_differences(x64):
    T_gt = _pose([0.3, -0.2, 0.9, 0.05, -0.1, 0.2])
    xi0 = jnp.array([0.02, 0.01, -0.03, 0.01, -0.02, 0.015])
    f = jax.jit(lambda xi: pose_loss(se3_exp(xi) @ T_gt, T_gt))
    grad = jax.jit(jax.grad(f))(xi0)
    h = 1e-6
    numeric = np.array([(f(xi0 + h * e) - f(xi0 - h * e)) / (2 * h) for e in np.eye(6)])
    np.testing.assert_allclose(grad, numeric, rtol=1e-5, atol=1e-6)


def test_features_of_consistent_and_inconsistent_flow():
    height, width = 6, 8
    flow = jnp.zeros((height, width, 2)).at[..., 0].set(2.0)  # everything moves 2 px right
    back = -flow
    error, inside = jax.jit(forward_backward_error)(flow, back)
    np.testing.assert_array_equal(np.asarray(inside)[:, :width - 2], True)
    np.testing.assert_array_equal(np.asarray(inside)[:, width - 2:], False)
    np.testing.assert_allclose(error, 0.0, atol=1e-6)
    error_bad, _ = jax.jit(forward_backward_error)(flow, back.at[..., 1].set(1.5))
    np.testing.assert_allclose(np.asarray(error_bad)[:, :width - 2], 1.5, rtol=1e-6)
    # A vertical step of 3 px in the x flow: variance 0 away from it; next to it the window holds
    # {2, 2, 5} (one third across the step): variance 3^2 (1/3)(2/3) = 2.
    step = flow.at[:, 4:, 0].set(5.0)
    variance = np.asarray(jax.jit(local_flow_variance)(step))
    np.testing.assert_allclose(variance[:, :3], 0.0, atol=1e-6)
    np.testing.assert_allclose(variance[:, 3], 9.0 * (1 / 3) * (2 / 3), rtol=1e-5)
    image = jnp.full((height, width, 3), 0.5)
    features = jax.jit(reweighting_features)(image, step, -step, jnp.ones((height, width)).at[0, 0].set(jnp.nan))
    assert features.shape == (height, width, NUM_FEATURES)
    assert np.all(np.isfinite(features))
    expected_confidence = np.ones((height, width))
    expected_confidence[0, 0] = 0.0  # NaN confidence -> 0
    np.testing.assert_array_equal(features[..., 5], expected_confidence)
    flow_x = np.asarray(step)[..., 0]
    mean_x = np.sum(expected_confidence * flow_x) / np.sum(expected_confidence)
    np.testing.assert_allclose(features[..., 3], (flow_x - mean_x) / FLOW_SCALE_PX, rtol=1e-5)
    # Forward-backward: columns 0-1 land on the 2 px part (consistent), 2-3 on the 5 px part
    # (|2 - 5| = 3 px), 4-7 leave the image (0).
    expected_fb = np.zeros((height, width))
    expected_fb[:, 2:4] = np.log1p(3.0)
    np.testing.assert_allclose(features[..., 6], expected_fb, atol=1e-6)
    np.testing.assert_array_equal(features[..., 7], np.arange(width)[None, :].repeat(height, 0) < 4)


def test_untrained_network_is_a_constant_factor():
    model = ConfidenceReweighting(hidden_channels=(4,))
    features = jax.random.normal(jax.random.key(0), (2, 5, 7, NUM_FEATURES))
    params = jax.jit(model.init)(jax.random.key(1), features)
    out = jax.jit(model.apply)(params, features)
    np.testing.assert_allclose(out, jax.nn.sigmoid(INITIAL_LOGIT), rtol=1e-6)


@pytest.fixture(scope="module")
def trained_step():
    """One compiled training step (float64, implicit adjoint) on two 32x24 moving-object pairs.

    The implicit adjoint is exact at a minimum: seeds 3 and 12 are pairs whose WBA
    converges (in 14 and 11 LM iterations; most moving-object pairs at this size need
    more than 30). Returns the loss and gradient at the initial parameters, the losses a small step
    along the normalised gradient either way, and the loss after one Adam step.
    """
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        pairs = moving_object_pairs([3, 12], SceneConfig(width=32, height=24))
        T_init = np.stack([p.T_0to1 for p in pairs])
        batch = make_batch(pairs, T_init, dtype=jnp.float64)
        model = ConfidenceReweighting(hidden_channels=(8,))
        params = model.init(jax.random.key(0), batch.features_r[:1])
        params = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64), params)
        optimizer = optax.adam(1e-2)
        config = WBAConfig(solver=dataclasses.replace(WBA_SOLVER, max_iterations=30, mode=LoopMode.TOLERANCE))
        step = make_train_step(model, optimizer, config)
        opt_state = optimizer.init(params)
        new_params, _, loss0, grads = step(params, opt_state, batch)
        flat = jnp.concatenate([g.ravel() for g in jax.tree_util.tree_leaves(grads)])
        norm = jnp.linalg.norm(flat)
        h = 1e-4
        shifted = lambda s: jax.tree_util.tree_map(lambda p, g: p + s * h * g / norm, params, grads)  # noqa: E731
        loss_plus = step(shifted(1.0), opt_state, batch)[2]
        loss_minus = step(shifted(-1.0), opt_state, batch)[2]
        loss1 = step(new_params, opt_state, batch)[2]
        yield {"loss0": float(loss0), "grads": grads, "norm": float(norm), "h": h, "loss_plus": float(loss_plus),
               "loss_minus": float(loss_minus), "loss1": float(loss1)}
    finally:
        jax.config.update("jax_enable_x64", previous)


def test_gradient_through_the_wba_is_finite_nonzero_and_matches_finite_differences(trained_step):
    r = trained_step
    assert r["loss0"] > 0.5  # the moving object pulls the pose away from the truth
    leaves = jax.tree_util.tree_leaves(r["grads"])
    assert all(np.all(np.isfinite(g)) for g in leaves)
    assert r["norm"] > 1e-3
    directional = (r["loss_plus"] - r["loss_minus"]) / (2 * r["h"])
    np.testing.assert_allclose(directional, r["norm"], rtol=1e-3)


def test_one_optimiser_step_lowers_the_loss(trained_step):
    assert trained_step["loss1"] < trained_step["loss0"]
