"""The shipped completion network as the pipeline's depth source (``depth_source="completed"``)."""

import numpy as np
import pytest

from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.depth.predict import COMPLETION_CHECKPOINT, DEFAULT_CHECKPOINT, load_depth_model, predict_depth
from dtvsfm_jax.flow.base import FlowPrediction
from dtvsfm_jax.metrics.depth import demon_depth_errors
from dtvsfm_jax.pipeline import PipelineConfig, TwoViewSfM
from dtvsfm_jax.pipeline.config import RefinementConfig


def _noisy_true_flow(pair, seed=0):
    """The true flow plus 0.3 px noise, with confidences drawn from [0.3, 1] where the pixel is visible."""
    rng = np.random.default_rng(seed)

    def backend(image_r, image_s):
        noisy = [f + rng.normal(0.0, 0.3, f.shape) for f in (pair.flow_r2s, pair.flow_s2r)]
        confidence = [v * rng.uniform(0.3, 1.0, v.shape) for v in (pair.valid_r, pair.valid_s)]
        return FlowPrediction(*(x.astype(np.float32) for x in (*noisy, *confidence)))

    return backend


@pytest.fixture(scope="module")
def shipped():
    for path in (COMPLETION_CHECKPOINT, DEFAULT_CHECKPOINT):
        if not path.is_file():
            pytest.skip(f"shipped depth checkpoint {path} is absent; train it with `dtvsfm train depth`")
    return load_depth_model(COMPLETION_CHECKPOINT)


def test_the_shipped_completion_network_is_one(shipped):
    assert shipped.config.use_wba_depth


def test_completed_depth_is_dense_keeps_the_wba_accuracy_and_beats_the_plain_network(shipped):
    """One held-out pair at 192x144, flow = truth + noise (a WBA depth far more accurate than in training): the
    completed depth covers every pixel, is within 10% of the WBA's L1-rel where the WBA observed with a weight of
    at least 0.9, and better than the plain network's over all pixels."""
    pair = render_pair(2_100_000, SceneConfig(width=192, height=144))
    t = pair.T_0to1[:3, 3]
    results = {source: TwoViewSfM(PipelineConfig(depth_source=source, refinement=RefinementConfig(iterations=1)),
                                  flow_backend=_noisy_true_flow(pair)).run(pair.image_r, pair.image_s, pair.K, pair.K)
               for source in ("wba", "completed")}
    assert not any(r.failed for r in results.values())
    np.testing.assert_array_equal(results["wba"].T_0to1, results["completed"].T_0to1)
    assert results["completed"].flags["depth_source"] == "completed"
    completed, wba = results["completed"].depth_r, results["wba"].depth_r
    assert np.all(completed > 0) and np.all(np.isfinite(completed))
    observed = wba > 0
    assert 0.3 < observed.mean() < 1.0
    trusted = observed & (results["wba"].mask_r * results["wba"].confidence_r >= 0.9)
    assert trusted.mean() > 0.05
    on_trusted = demon_depth_errors(np.where(trusted, completed, 0.0), pair.depth_r, t).l1_rel
    assert on_trusted <= 1.1 * demon_depth_errors(np.where(trusted, wba, 0.0), pair.depth_r, t).l1_rel
    everywhere = demon_depth_errors(completed, pair.depth_r, t).l1_rel
    plain = predict_depth(load_depth_model(DEFAULT_CHECKPOINT), pair.image_r, pair.image_s, pair.K, pair.K,
                          results["wba"].T_0to1)
    assert everywhere < demon_depth_errors(plain, pair.depth_r, t).l1_rel
    assert np.all(results["completed"].depth_s > 0)
