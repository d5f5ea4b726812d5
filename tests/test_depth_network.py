"""Tests of the epipolar sampling, the depth network and its prediction entry point."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.depth.epipolar import (epipolar_positions, inverse_depth_hypotheses, level_intrinsics,
                                       sample_epipolar_features)
from dtvsfm_jax.depth.network import DepthNetConfig, DepthNetwork, EpipolarAttention, normalised_convolution
from dtvsfm_jax.depth.predict import (DEFAULT_CHECKPOINT, DepthModel, load_depth_model, predict_depth,
                                      predict_source_depth)
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.geometry import backproject, induced_flow, pixel_grid, project, transform_points
from dtvsfm_jax.metrics.depth import depth_errors
from dtvsfm_jax.train.depth import init_params

#: The tiny network of the tests (also that of tests/test_train_depth.py, so compilations are shared).
TINY_NETWORK = DepthNetConfig(encoder_channels=(8, 12), decoder_channels=(8, 12), attention_level=1,
                              attention_channels=8, num_depths=8, use_wba_depth=True)


@pytest.fixture(scope="module")
def pair():
    return render_pair(3, SceneConfig(width=32, height=24))


def test_hypotheses_are_evenly_spaced_in_inverse_depth():
    depths = np.asarray(inverse_depth_hypotheses(5, 2.0, 50.0))
    np.testing.assert_allclose(1.0 / depths, np.linspace(1.0 / 50.0, 1.0 / 2.0, 5), rtol=1e-6)
    np.testing.assert_allclose(depths[[0, -1]], [50.0, 2.0], rtol=1e-6)


def test_sample_at_true_depth_lands_where_induced_flow_sends_the_pixel(pair):
    T, K = jnp.asarray(pair.T_0to1, jnp.float32), jnp.asarray(pair.K, jnp.float32)
    depth = jnp.asarray(pair.depth_r)
    grid = pixel_grid(*depth.shape)
    positions, in_front = epipolar_positions(T, K, K, grid, depth[..., None])
    flow, valid = induced_flow(T, K, K, depth)
    np.testing.assert_allclose(positions[..., 0, :], grid + flow, atol=1e-3)
    np.testing.assert_allclose(positions[..., 0, :], grid + pair.flow_r2s, atol=1e-3)
    assert bool(jnp.all(in_front[..., 0] | ~valid))


@pytest.mark.parametrize("stride", [1, 2, 4])
def test_feature_level_samples_land_at_the_induced_position_of_the_level_pixel_centre(pair, stride):
    """Sampling a map holding its own level coordinates returns the projected centre, per hypothesis."""
    T, K = jnp.asarray(pair.T_0to1, jnp.float32), jnp.asarray(pair.K, jnp.float32)
    h, w = 24 // stride, 32 // stride
    depths = inverse_depth_hypotheses(6, 3.0, 30.0)
    coordinates = pixel_grid(h, w)
    samples, valid = sample_epipolar_features(coordinates, T, K, K, depths, stride, (h, w))
    # Level pixel j has its centre at input coordinate s j + (s - 1) / 2.
    centres = stride * pixel_grid(h, w) + (stride - 1) / 2.0
    points = transform_points(T, backproject(K, centres[:, :, None, :], jnp.broadcast_to(depths, (h, w, 6))))
    expected, in_front = project(K, points)
    expected_level = (expected - (stride - 1) / 2.0) / stride
    upper = jnp.array([w - 1, h - 1])
    inside = ((expected_level >= 0) & (expected_level <= upper)).all(-1) & in_front
    on_border = (jnp.minimum(jnp.abs(expected_level), jnp.abs(expected_level - upper)) < 1e-3).any(-1)
    np.testing.assert_array_equal(np.asarray(valid)[~on_border], np.asarray(inside)[~on_border])
    assert int(valid.sum()) > valid.size // 2
    np.testing.assert_allclose(np.asarray(samples)[np.asarray(valid)], np.asarray(expected_level)[np.asarray(valid)],
                               atol=2e-3)


def test_level_intrinsics_map_input_pixels_to_level_pixels():
    K = jnp.array([[50.0, 0.0, 15.5], [0.0, 50.0, 11.5], [0.0, 0.0, 1.0]])
    K4 = level_intrinsics(K, 4)
    point = jnp.array([0.3, -0.2, 2.0])
    (x, y), _ = project(K, point)
    (x4, y4), _ = project(K4, point)
    np.testing.assert_allclose([x4, y4], [(x - 1.5) / 4, (y - 1.5) / 4], rtol=1e-6)


def test_attention_without_valid_samples_falls_back_to_uniform_weights():
    config = TINY_NETWORK
    features = jax.random.normal(jax.random.PRNGKey(0), (1, 6, 8, 5))
    K = jnp.array([[[10.0, 0.0, 7.5], [0.0, 10.0, 5.5], [0.0, 0.0, 1.0]]])
    T_behind = jnp.eye(4).at[2, 3].set(-1000.0)[None]  # every hypothesis lands behind the source camera
    attention = EpipolarAttention(config)
    params = jax.jit(attention.init)(jax.random.PRNGKey(1), features, features, K, K, T_behind)
    output, rho_hat, visible = jax.jit(attention.apply)(params, features, features, K, K, T_behind)
    depths = inverse_depth_hypotheses(config.num_depths, config.min_depth, config.max_depth)
    np.testing.assert_allclose(rho_hat, np.full((1, 6, 8), float(jnp.mean(1.0 / depths))), rtol=1e-5)
    np.testing.assert_array_equal(visible, 0.0)
    assert bool(jnp.all(jnp.isfinite(output)))


#: An odd image size (not a multiple of any stride).
ODD_HEIGHT, ODD_WIDTH = 29, 37


@pytest.fixture(scope="module")
def wba_model():
    """The tiny network with the WBA-depth input and random weights (none zero, so every path counts).

    The parameter structure comes from tracing the initialisation only (compiling it is slow).
    """
    shapes = jax.eval_shape(lambda: init_params(TINY_NETWORK, 24, 32, seed=0))
    rng = np.random.default_rng(3)
    params = jax.tree.map(lambda s: jnp.asarray(0.2 * rng.standard_normal(s.shape), s.dtype), shapes)
    return DepthModel(TINY_NETWORK, params)


@pytest.fixture(scope="module")
def odd_pair():
    return render_pair(5, SceneConfig(width=ODD_WIDTH, height=ODD_HEIGHT))


def _partly_unknown(depth):
    """A WBA-like depth and weight: the ground truth with unknown pixels (0 and NaN), weights in (0, 1]."""
    wba = np.array(depth, copy=True)
    wba[:5] = 0.0
    wba[6, 6] = np.nan
    weight = np.where(np.isfinite(wba) & (wba > 0), np.linspace(0.1, 1.0, wba.size).reshape(wba.shape), 0.0)
    weight[-3:] = 1.0  # the WBA's most trusted pixels
    return wba, weight


def test_odd_sizes_give_positive_finite_depth_in_range(wba_model, odd_pair):
    config = wba_model.config
    depth = predict_depth(wba_model, odd_pair.image_r, odd_pair.image_s, odd_pair.K, odd_pair.K, odd_pair.T_0to1,
                          *_partly_unknown(odd_pair.depth_r))
    assert depth.shape == (ODD_HEIGHT, ODD_WIDTH) and depth.dtype == np.float32
    assert np.all(np.isfinite(depth))
    assert depth.min() >= config.min_depth * (1 - 1e-5) and depth.max() <= config.max_depth * (1 + 1e-5)
    assert depth.std() > 0.0


def test_predict_depth_normalises_the_translation_and_the_wba_depth(wba_model, odd_pair):
    """Scaling t and the WBA depth together changes nothing: both are divided by ||t||."""
    wba, weight = _partly_unknown(odd_pair.depth_r)
    T_scaled = odd_pair.T_0to1.copy()
    T_scaled[:3, 3] *= 3.0
    arguments = (wba_model, odd_pair.image_r, odd_pair.image_s, odd_pair.K, odd_pair.K)
    depth = predict_depth(*arguments, odd_pair.T_0to1, wba, weight)
    np.testing.assert_allclose(predict_depth(*arguments, T_scaled, 3.0 * wba, weight), depth, rtol=1e-4)
    assert np.abs(predict_depth(*arguments, T_scaled, wba, weight) - depth).max() > 1e-3  # the WBA input matters
    assert np.abs(predict_depth(*arguments, odd_pair.T_0to1, wba, 0.5 * weight) - depth).max() > 1e-3  # so does w
    with pytest.raises(InputError, match="zero translation"):
        predict_depth(*arguments, np.eye(4), wba, weight)
    with pytest.raises(InputError, match="pass wba_depth and wba_weight"):
        predict_depth(*arguments, odd_pair.T_0to1, wba)
    with pytest.raises(InputError, match=r"wba_weight must lie in \[0, 1\]"):
        predict_depth(*arguments, odd_pair.T_0to1, wba, 2.0 * weight)
    with pytest.raises(InputError, match="wba_weight must be"):
        predict_depth(*arguments, odd_pair.T_0to1, wba, weight[1:])


def test_normalised_convolution_is_the_weighted_block_mean_and_the_mean_weight():
    u = jnp.array([[[0.2, 0.4, 0.9, 0.1], [0.6, 0.8, 0.3, 0.5]]])
    weight = jnp.array([[[1.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.0, 0.0]]])
    blocks = np.asarray(normalised_convolution(u, weight, 2))
    assert blocks.shape == (1, 1, 2, 2)
    np.testing.assert_allclose(blocks[0, 0, 0], [(0.2 + 0.5 * 0.6 + 0.5 * 0.8) / 2.0, 2.0 / 4], rtol=1e-6)
    np.testing.assert_allclose(blocks[0, 0, 1], [0.0, 0.0])  # no observation: no depth, no support


def test_the_gate_passes_the_wba_depth_on_observed_pixels_and_nothing_else(wba_model, odd_pair):
    """Gate saturated open: observed pixels return the WBA depth; shut: so do the pixels of weight one, and the
    others move off it; open or shut, unobserved pixels are the same."""
    wba, weight = _partly_unknown(odd_pair.depth_r)
    wba = np.clip(np.nan_to_num(wba), 0.0, wba_model.config.max_depth)
    network = DepthNetwork(wba_model.config)
    T = odd_pair.T_0to1.copy()
    T[:3, 3] /= np.linalg.norm(T[:3, 3])
    inputs = [jnp.asarray(x, jnp.float32)[None]
              for x in (odd_pair.image_r, odd_pair.image_s, odd_pair.K, odd_pair.K, T, wba, weight)]

    def depth_with_gate_bias(bias):
        params = jax.tree.map(lambda x: x, wba_model.params)
        gate = params["params"]["head_gate"]
        params["params"]["head_gate"] = {"kernel": jnp.zeros_like(gate["kernel"]), "bias": jnp.full_like(gate["bias"],
                                                                                                      bias)}
        return np.asarray(network.apply(params, *inputs)[0])

    open_, shut = depth_with_gate_bias(40.0), depth_with_gate_bias(-40.0)
    observed = weight > 0
    np.testing.assert_allclose(open_[observed], np.maximum(wba[observed], wba_model.config.min_depth), rtol=1e-4)
    np.testing.assert_array_equal(open_[~observed], shut[~observed])
    trusted = weight == 1.0
    assert trusted.sum() >= 2 * ODD_WIDTH
    np.testing.assert_allclose(shut[trusted], np.maximum(wba[trusted], wba_model.config.min_depth), rtol=1e-4)
    assert np.abs(shut[observed & ~trusted] - wba[observed & ~trusted]).max() > 1e-2  # shut, partly the network's


@pytest.fixture(scope="module")
def shipped_model():
    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip(f"shipped depth checkpoint {DEFAULT_CHECKPOINT} is absent; train it with `dtvsfm train depth`")
    return load_depth_model()


def test_swapping_images_and_inverting_the_pose_gives_the_source_depth(shipped_model):
    """The swapped call predicts the source view's depth (loosely), and only with T inverted."""
    config = SceneConfig(width=96, height=72)
    pair = render_pair(3_000_001, config)
    norm = np.linalg.norm(pair.T_0to1[:3, 3])
    depth_s = predict_source_depth(shipped_model, pair.image_r, pair.image_s, pair.K, pair.K, pair.T_0to1)
    wrong = predict_depth(shipped_model, pair.image_s, pair.image_r, pair.K, pair.K, pair.T_0to1)
    errors = depth_errors(depth_s, pair.depth_s / norm)
    errors_wrong = depth_errors(wrong, pair.depth_s / norm)
    assert errors.l1_rel < 0.35 and errors.sc_inv < 0.45, errors
    assert errors.l1_rel < 0.75 * errors_wrong.l1_rel, (errors, errors_wrong)
