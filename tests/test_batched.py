"""Batched and sharded pose estimation (dtvsfm_jax.pipeline.batched) against the per-pair path."""

import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.flow.base import FlowPrediction
from dtvsfm_jax.metrics.pose import pose_error
from dtvsfm_jax.pipeline import PipelineConfig, TwoViewSfM
from dtvsfm_jax.pipeline.batched import estimate_poses, pair_keys
from dtvsfm_jax.pipeline.config import JAX_RANSAC, RefinementConfig, SampleConfig, replace_fields
from dtvsfm_jax.pipeline.initial_pose import DenseFlow, padded_sparse_matches
from dtvsfm_jax.pipeline.post_flow import estimate_pose_from_flow

#: Small problem: few hypotheses, iterations and one refinement round keep compilation short.
CONFIG = replace_fields(PipelineConfig(ransac=JAX_RANSAC, refinement=RefinementConfig(iterations=1),
                                       sampling=SampleConfig(samples_per_cell=32)),
                        {"ransac.num_hypotheses": 256, "wba.solver.max_iterations": 5})


def _noisy_flows(seeds, size=(64, 48)):
    rng = np.random.default_rng(0)
    pairs = [render_pair(seed, SceneConfig(width=size[0], height=size[1])) for seed in seeds]
    noise = lambda a: (a + rng.normal(0, 0.2, a.shape)).astype(np.float32)  # noqa: E731
    return pairs, {
        "flows_r2s": np.stack([noise(p.flow_r2s) for p in pairs]),
        "flows_s2r": np.stack([noise(p.flow_s2r) for p in pairs]),
        "confidences_r": np.stack([p.valid_r for p in pairs]).astype(np.float32),
        "confidences_s": np.stack([p.valid_s for p in pairs]).astype(np.float32),
        "K_r": np.stack([p.K for p in pairs]).astype(np.float32),
        "K_s": np.stack([p.K for p in pairs]).astype(np.float32),
    }


def _single_pair(batch, b, key):
    """The per-pair JAX pipeline on pair ``b`` of ``batch`` (no sparse matches, like the batch)."""
    flow = DenseFlow(*(batch[name][b] for name in ("flows_r2s", "flows_s2r", "confidences_r", "confidences_s")))
    return estimate_pose_from_flow(flow, batch["K_r"][b], batch["K_s"][b], padded_sparse_matches(None), key,
                                   config=CONFIG)


def test_batched_equals_per_pair_and_is_accurate():
    pairs, batch = _noisy_flows([1, 2])
    key = jax.random.key(CONFIG.seed)
    result = estimate_poses(**batch, key=key, config=CONFIG)
    keys = pair_keys(key, 2)
    for b, pair in enumerate(pairs):
        single = _single_pair(batch, b, keys[b])
        np.testing.assert_allclose(result.T[b], single.T, atol=1e-4)
        np.testing.assert_allclose(result.depth_r[b], single.depth_r, rtol=1e-3, atol=1e-3)
        assert bool(result.success[b])
        errors = pose_error(np.asarray(result.T[b]), pair.T_0to1, sign_ambiguous=False)
        assert errors.rotation < 0.3 and errors.translation < 2.0


def test_two_view_sfm_with_jax_ransac_is_the_batch_of_one():
    pairs, batch = _noisy_flows([1])

    def backend(image_r, image_s):
        return FlowPrediction(batch["flows_r2s"][0], batch["flows_s2r"][0], batch["confidences_r"][0],
                              batch["confidences_s"][0])

    result = TwoViewSfM(CONFIG, flow_backend=backend).run(pairs[0].image_r, pairs[0].image_s, pairs[0].K, pairs[0].K)
    single = _single_pair(batch, 0, pair_keys(jax.random.key(CONFIG.seed), 1)[0])
    np.testing.assert_allclose(result.T_0to1, single.T, atol=1e-6)
    assert result.flags["ransac_method"] == "jax"


def test_failed_pair_is_flagged_not_nan():
    _, batch = _noisy_flows([1, 2])
    batch["confidences_r"][1] = 0.0
    batch["confidences_s"][1] = 0.0
    result = estimate_poses(**batch, config=CONFIG)
    assert bool(result.success[0]) and not bool(result.success[1])
    np.testing.assert_array_equal(result.T[1], np.eye(4))
    assert np.all(np.isfinite(np.asarray(result.depth_r)))


SHARDED_SCRIPT = textwrap.dedent("""
    import jax, numpy as np
    assert len(jax.devices()) == 2, jax.devices()
    from tests.test_batched import CONFIG, _noisy_flows
    from dtvsfm_jax.pipeline.batched import batch_mesh, estimate_poses
    _, batch = _noisy_flows([1, 2, 3])  # 3 pairs on 2 devices: exercises the padding
    sharded = estimate_poses(**batch, config=CONFIG, mesh=batch_mesh())
    # The second call runs the compiled programs at once; concurrent executions on the
    # simulated devices used to dead-lock here.
    again = estimate_poses(**batch, config=CONFIG, mesh=batch_mesh())
    np.testing.assert_array_equal(again.T, sharded.T)
    single = estimate_poses(**batch, config=CONFIG, mesh=batch_mesh(jax.devices()[:1]))
    np.testing.assert_allclose(sharded.T, single.T, atol=5e-4)  # float32; batch 2 vs 3 fuses differently
    # float32 round-off can flip a Levenberg-Marquardt accept/reject on a weakly observed
    # pixel; all but a handful of the 9216 depths must agree.
    close = np.isclose(np.asarray(sharded.depth_r), np.asarray(single.depth_r), rtol=1e-3, atol=1e-3)
    assert close.mean() > 0.999, close.mean()
    assert sharded.T.shape == (3, 4, 4)
    print("sharded == single-device")
""")


def test_sharded_equals_single_device_on_two_simulated_devices_and_runs_twice():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
               PYTHONPATH=root)
    completed = subprocess.run([sys.executable, "-c", SHARDED_SCRIPT], cwd=root, env=env, capture_output=True,
                               text=True)
    assert completed.returncode == 0, completed.stderr[-3000:]
    assert "sharded == single-device" in completed.stdout


def test_mismatched_shapes_raise_input_error():
    _, batch = _noisy_flows([1])
    batch["flows_s2r"] = batch["flows_s2r"][:, :-1]
    with pytest.raises(InputError, match="flows_s2r"):
        estimate_poses(**batch, config=CONFIG)


def test_the_batched_path_refuses_what_it_cannot_run():
    """The host RANSAC and the network's refinement depth (which needs images) are refused with a clear message."""
    _, batch = _noisy_flows([1])
    with pytest.raises(InputError, match="must be a RansacConfig"):
        estimate_poses(**batch, config=PipelineConfig())
    with pytest.raises(InputError, match="refinement depth must be 'wba'"):
        estimate_poses(**batch, config=replace_fields(CONFIG, {"refinement.depth": "network"}))
