"""The refinement rounds' depth source (dtvsfm_jax.pipeline.refinement_depth)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.depth.network import DepthNetConfig
from dtvsfm_jax.depth.predict import DEFAULT_CHECKPOINT, DepthModel, predict_depth, predict_source_depth
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.flow.base import FlowPrediction
from dtvsfm_jax.metrics.pose import pose_error
from dtvsfm_jax.pipeline import PipelineConfig, TwoViewSfM
from dtvsfm_jax.pipeline.config import RefinementConfig
from dtvsfm_jax.pipeline.refinement_depth import DepthNetworkInputs, network_depths
from dtvsfm_jax.train.depth import init_params

#: A tiny network with the WBA-depth input (the same as tests/test_depth_network.py's).
TINY_NETWORK = DepthNetConfig(encoder_channels=(8, 12), decoder_channels=(8, 12), attention_level=1,
                              attention_channels=8, num_depths=8, use_wba_depth=True)


@pytest.fixture(scope="module")
def tiny_model():
    """Random weights, none zero, so that every input reaches the output."""
    shapes = jax.eval_shape(lambda: init_params(TINY_NETWORK, 24, 32, seed=0))
    rng = np.random.default_rng(3)
    return DepthModel(TINY_NETWORK, jax.tree.map(lambda s: jnp.asarray(0.2 * rng.standard_normal(s.shape), s.dtype),
                                                 shapes))


def test_network_depths_are_those_of_predict_depth_in_the_unit_of_t(tiny_model):
    """Both views' depths equal the entry points' for a pose with ||t|| = 3 and WBA depths in the unit of that t."""
    pair = render_pair(5, SceneConfig(width=37, height=29))
    T = pair.T_0to1.copy()
    T[:3, 3] *= 3.0 / np.linalg.norm(T[:3, 3])
    wba_r = np.where(np.arange(37)[None, :] > 10, 3.0 * pair.depth_r, 0.0).astype(np.float32)  # unit ||t|| = 3
    wba_s = np.where(np.arange(29)[:, None] > 5, 3.0 * pair.depth_s, 0.0).astype(np.float32)
    weight_r, weight_s = (np.where(wba > 0, 0.7, 0.0).astype(np.float32) for wba in (wba_r, wba_s))
    inputs = DepthNetworkInputs(TINY_NETWORK, tiny_model.params, jnp.asarray(pair.image_r), jnp.asarray(pair.image_s))
    depth_r, depth_s = jax.jit(network_depths)(
        inputs, jnp.asarray(T, jnp.float32), jnp.asarray(pair.K, jnp.float32),
        jnp.asarray(pair.K, jnp.float32), (jnp.asarray(wba_r), jnp.asarray(weight_r)),
        (jnp.asarray(wba_s), jnp.asarray(weight_s)))
    arguments = (tiny_model, pair.image_r, pair.image_s, pair.K, pair.K, T)
    np.testing.assert_allclose(depth_r, predict_depth(*arguments, wba_r, weight_r), rtol=1e-4)
    np.testing.assert_allclose(depth_s, predict_source_depth(*arguments, wba_s, weight_s), rtol=1e-4)
    assert np.abs(np.asarray(depth_r) - np.asarray(depth_s)).max() > 1e-2  # two views, two depths


def test_an_unknown_refinement_depth_is_refused():
    with pytest.raises(InputError, match="refinement depth must be one of"):
        RefinementConfig(depth="stereo")


def test_pipeline_refinement_with_the_network_depth_downweights_confident_outliers():
    """The shipped network as the refinement's depth: 30% confident outliers, 3 rounds cut the pose error by 70%."""
    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip(f"shipped depth checkpoint {DEFAULT_CHECKPOINT} is absent; train it with `dtvsfm train depth`")
    pair = render_pair(3, SceneConfig(width=96, height=72))
    rng = np.random.default_rng(0)
    outliers = rng.uniform(size=pair.valid_r.shape) < 0.3
    kick = rng.uniform(5, 15, outliers.shape + (1,)) * rng.choice([-1, 1], outliers.shape + (2,))
    flow_r2s = pair.flow_r2s + rng.normal(0, 0.2, pair.flow_r2s.shape) + np.where(outliers[..., None], kick, 0.0)
    flow = FlowPrediction(flow_r2s.astype(np.float32), pair.flow_s2r, pair.valid_r.astype(np.float32),
                          pair.valid_s.astype(np.float32))
    errors = {}
    for rounds in (0, 3):
        config = PipelineConfig(refinement=RefinementConfig(iterations=rounds, depth="network", rbf_sigma=1.0),
                                use_backward_flow=False)
        result = TwoViewSfM(config, flow_backend=lambda image_r, image_s: flow).run(
            pair.image_r, pair.image_s, pair.K, pair.K)
        errors[rounds] = pose_error(result.T_0to1, pair.T_0to1, sign_ambiguous=False)
    assert errors[3].pose < 0.3 * errors[0].pose and errors[3].pose < 1.5, errors


def test_network_depths_gradient_matches_finite_differences(tiny_model, x64):
    """d/ds of a loss on both views' depths, with the network's weights scaled by s, against central differences."""
    pair = render_pair(5, SceneConfig(width=37, height=29))
    params64 = jax.tree.map(lambda p: jnp.asarray(p, jnp.float64), tiny_model.params)
    images = jnp.asarray(pair.image_r, jnp.float64), jnp.asarray(pair.image_s, jnp.float64)
    K, T = jnp.asarray(pair.K, jnp.float64), jnp.asarray(pair.T_0to1, jnp.float64)
    weight = jnp.linspace(0.0, 1.0, pair.depth_r.size).reshape(pair.depth_r.shape)
    wba_r = jnp.asarray(pair.depth_r, jnp.float64), weight
    wba_s = jnp.asarray(pair.depth_s, jnp.float64), weight[::-1]

    def loss(scale):
        inputs = DepthNetworkInputs(TINY_NETWORK, jax.tree.map(lambda p: scale * p, params64), *images)
        depth_r, depth_s = network_depths(inputs, T, K, K, wba_r, wba_s)
        return jnp.mean(jnp.log(depth_r)) + jnp.mean(jnp.log(depth_s)) ** 2

    step = 1e-5
    numeric = (loss(1.0 + step) - loss(1.0 - step)) / (2 * step)
    analytic = jax.grad(loss)(1.0)
    assert abs(float(analytic)) > 1e-3
    np.testing.assert_allclose(float(analytic), float(numeric), rtol=1e-5)
