"""The flow interface: FlowPrediction checks, the factory, and every backend's outputs on odd sizes."""

import numpy as np
import pytest

from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.flow import FLOW_BACKENDS, FlowBackend, FlowPrediction, SparseCorrespondences, make_flow_backend

ODD_SIZE = (63, 47)  # (W, H), neither a multiple of 8


def _prediction_arrays(height=5, width=7):
    rng = np.random.default_rng(0)
    return (rng.normal(size=(height, width, 2)), rng.normal(size=(height, width, 2)),
            rng.uniform(size=(height, width)), rng.uniform(size=(height, width)))


def test_prediction_stores_float32_and_keeps_values():
    arrays = _prediction_arrays()
    sparse = SparseCorrespondences(np.ones((3, 2)), 2 * np.ones((3, 2)), np.array([0.0, 0.5, 1.0]))
    prediction = FlowPrediction(*arrays, sparse=sparse)
    for stored, given in zip((prediction.flow_r2s, prediction.flow_s2r, prediction.confidence_r,
                              prediction.confidence_s), arrays):
        assert stored.dtype == np.float32
        np.testing.assert_allclose(stored, given, rtol=1e-6)
    assert prediction.shape == (5, 7)
    assert prediction.status == "ok"
    points_r, points_s, weights = prediction.sparse
    assert points_s.dtype == np.float32 and np.all(points_s == 2.0)
    np.testing.assert_array_equal(weights, [0.0, 0.5, 1.0])


@pytest.mark.parametrize("field, bad, message", [
    (0, np.zeros((5, 7, 3)), "flow_r2s"),
    (1, np.zeros((5, 6, 2)), "flow_s2r"),
    (2, np.zeros((7, 5)), "confidence_r"),
    (2, np.full((5, 7), 1.5), r"\[0, 1\]"),
    (3, np.full((5, 7), -0.1), r"\[0, 1\]"),
    (1, np.full((5, 7, 2), np.nan), "NaN"),
])
def test_prediction_rejects_bad_fields(field, bad, message):
    arrays = list(_prediction_arrays())
    arrays[field] = bad
    with pytest.raises(ValueError, match=message):
        FlowPrediction(*arrays)


def test_prediction_rejects_bad_sparse():
    arrays = _prediction_arrays()
    with pytest.raises(ValueError, match="non-negative"):
        FlowPrediction(*arrays, sparse=SparseCorrespondences(np.zeros((2, 2)), np.zeros((2, 2)), np.array([1.0, -1.0])))
    with pytest.raises(ValueError, match="points_s"):
        FlowPrediction(*arrays, sparse=SparseCorrespondences(np.zeros((2, 2)), np.zeros((3, 2)), np.ones(2)))


def test_factory_knows_both_backends_and_rejects_others():
    assert FLOW_BACKENDS["learned"] == ("dtvsfm_jax.flow.learned", "LearnedFlow")
    assert FLOW_BACKENDS["classical"] == ("dtvsfm_jax.flow.classical", "ClassicalFlow")
    with pytest.raises(InputError, match="unknown flow backend 'pdc'"):
        make_flow_backend("pdc")
    assert isinstance(make_flow_backend("classical"), FlowBackend)


def _backend_or_skip(name):
    try:
        return make_flow_backend(name)
    except (InputError, ImportError) as error:
        pytest.skip(f"flow backend {name!r} cannot be built here: {error}")


@pytest.mark.parametrize("name", sorted(FLOW_BACKENDS))
def test_backend_outputs_on_odd_size(name):
    backend = _backend_or_skip(name)
    width, height = ODD_SIZE
    pair = render_pair(3, SceneConfig(width=width, height=height))
    prediction = backend(pair.image_r, pair.image_s)
    assert prediction.shape == (height, width)
    for flow, confidence in ((prediction.flow_r2s, prediction.confidence_r),
                             (prediction.flow_s2r, prediction.confidence_s)):
        assert flow.shape == (height, width, 2) and flow.dtype == np.float32 and np.all(np.isfinite(flow))
        assert confidence.shape == (height, width) and confidence.dtype == np.float32
        assert confidence.min() >= 0.0 and confidence.max() <= 1.0
    if prediction.sparse is not None:
        points_r, points_s, weights = prediction.sparse
        for points in (points_r, points_s):
            assert np.all((points >= -0.5) & (points <= [width - 0.5, height - 0.5]))
        assert np.all(weights >= 0)


def test_classical_confidence_ranks_errors_on_odd_size():
    pair = render_pair(3, SceneConfig(width=ODD_SIZE[0], height=ODD_SIZE[1]))
    prediction = make_flow_backend("classical")(pair.image_r, pair.image_s)
    epe = np.linalg.norm(prediction.flow_r2s - pair.flow_r2s, axis=-1)
    confident = (prediction.confidence_r >= 0.1) & pair.valid_r
    assert confident.mean() > 0.1
    assert epe[confident].mean() < 0.8 * epe[pair.valid_r].mean()


def test_classical_confident_flow_stays_inside_the_other_image():
    pair = render_pair(3, SceneConfig(width=ODD_SIZE[0], height=ODD_SIZE[1]))
    prediction = make_flow_backend("classical")(pair.image_r, pair.image_s)
    height, width = prediction.shape
    ys, xs = np.mgrid[0:height, 0:width]
    for flow, confidence in ((prediction.flow_r2s, prediction.confidence_r),
                             (prediction.flow_s2r, prediction.confidence_s)):
        target_x, target_y = xs + flow[..., 0], ys + flow[..., 1]
        outside = (target_x < 0) | (target_y < 0) | (target_x > width - 1) | (target_y > height - 1)
        assert outside.any(), "the pair should have flow leaving the image"
        assert np.all(confidence[outside] == 0.0)


def test_classical_reports_a_featureless_pair_as_unmatched():
    flat_r = np.full((47, 63, 3), 0.5, np.float32)
    flat_s = np.full((47, 63, 3), 0.3, np.float32)
    prediction = make_flow_backend("classical")(flat_r, flat_s)
    assert prediction.status.startswith("unmatched")
    assert np.all(prediction.confidence_r == 0) and np.all(prediction.confidence_s == 0)
    assert prediction.sparse is None
    assert np.all(np.isfinite(prediction.flow_r2s))
