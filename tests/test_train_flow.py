"""The flow training loop: data augmentation consistent with the geometry, checkpoints that
resume to the same state, and the ``dtvsfm train flow`` command."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from dtvsfm_jax.checkpoints.store import load_checkpoint, load_metadata
from dtvsfm_jax.cli.main import main
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.flow.learned import LearnedFlow
from dtvsfm_jax.flow.network import FlowNetConfig
from dtvsfm_jax.train.flow import (
    FlowTrainConfig,
    ground_truth_flows,
    init_train_state,
    sparsification,
    train_flow,
)
from dtvsfm_jax.train.pair_pool import PairPool, flip_pair, render_pool

SMALL = FlowNetConfig(stem_channels=4, pyramid_channels=(8,), decoder_channels=(8,), uncertainty_channels=(8,),
                      local_radius=1)


def small_config(**overrides) -> FlowTrainConfig:
    base = FlowTrainConfig(
        network=SMALL, scene=dataclasses.replace(FlowTrainConfig().scene, width=24, height=16),
        steps=4, batch_size=1, num_train_pairs=2, num_val_pairs=1, eval_every=2, checkpoint_every=2,
        warmup_steps=0, final_learning_rate_ratio=1.0)
    return dataclasses.replace(base, **overrides)


@pytest.fixture(scope="module")
def pool():
    return render_pool(range(1), small_config().scene, progress=False)


def test_ground_truth_is_the_renderers_flow_and_flips_follow_the_geometry(pool):
    from dtvsfm_jax.data.synthetic import render_pair

    pair = render_pair(0, small_config().scene)
    batch = PairPool(*(field[:1] for field in pool))
    flow, valid = map(np.asarray, ground_truth_flows(batch))
    np.testing.assert_allclose(flow[0], pair.flow_r2s, atol=1e-3)
    np.testing.assert_allclose(flow[1], pair.flow_s2r, atol=1e-3)
    assert np.array_equal(valid[0], pair.valid_r & valid[0]) and valid[0].mean() > 0.5
    for flip_x, flip_y in ((True, False), (False, True), (True, True)):
        flipped = flip_pair(pool, 0, flip_x, flip_y)
        flow_f, valid_f = map(np.asarray, ground_truth_flows(PairPool(*(f[None] for f in flipped))))
        expected, expected_valid = flow.copy(), valid.copy()
        if flip_x:
            expected, expected_valid = expected[:, :, ::-1] * [-1, 1], expected_valid[:, :, ::-1]
        if flip_y:
            expected, expected_valid = expected[:, ::-1] * [1, -1], expected_valid[:, ::-1]
        np.testing.assert_allclose(flow_f, expected, atol=1e-3)
        assert np.array_equal(valid_f, expected_valid)


def test_sparsification_of_a_perfect_and_an_inverted_ranking():
    errors = np.arange(10, dtype=float)
    perfect = sparsification(errors, -errors, fractions=(0.0, 0.5))
    assert perfect["curve"] == perfect["oracle"] == [4.5, 2.0]
    inverted = sparsification(errors, errors, fractions=(0.0, 0.5))
    assert inverted["curve"] == [4.5, 7.0] and inverted["sparsification_auc"] == 5.75


def test_checkpoint_resumes_to_the_same_step_and_parameters(tmp_path):
    config = small_config()
    half = train_flow(dataclasses.replace(config, steps=2), tmp_path / "half.msgpack", command="half", progress=False)
    assert int(half.state["step"]) == 2
    restored = load_checkpoint(tmp_path / "half.msgpack", init_train_state(dataclasses.replace(config, steps=2)))
    assert int(restored["step"]) == 2
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(half.state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    resumed = train_flow(config, tmp_path / "resumed.msgpack", resume_from=tmp_path / "half.msgpack",
                         command="resumed", progress=False)
    straight = train_flow(config, tmp_path / "straight.msgpack", command="straight", progress=False)
    assert int(resumed.state["step"]) == int(straight.state["step"]) == 4
    for a, b in zip(jax.tree.leaves(resumed.state["params"]), jax.tree.leaves(straight.state["params"])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    # Steps 3 and 4 changed the parameters, so the comparison above is not vacuous.
    assert not all(np.allclose(np.asarray(a), np.asarray(b)) for a, b in
                   zip(jax.tree.leaves(half.state["params"]), jax.tree.leaves(straight.state["params"])))

    metadata = load_metadata(tmp_path / "resumed.msgpack")
    assert metadata["step"] == 4
    assert [run["command"] for run in metadata["history"]] == ["half", "resumed"]
    assert [entry["step"] for entry in metadata["validation"]] == [2, 4]
    assert FlowTrainConfig.from_dict(metadata["config"]) == config
    # A resumed run needs the same network.
    other = dataclasses.replace(config, network=dataclasses.replace(SMALL, decoder_channels=(4,)))
    with pytest.raises(InputError, match="network configuration"):
        train_flow(other, tmp_path / "x.msgpack", resume_from=tmp_path / "half.msgpack", progress=False)

    # The checkpoint serves the learned backend, at an odd size.
    backend = LearnedFlow(tmp_path / "straight.msgpack")
    rng = np.random.default_rng(0)
    prediction = backend(rng.random((19, 27, 3), dtype=np.float32), rng.random((19, 27, 3), dtype=np.float32))
    assert prediction.flow_r2s.shape == (19, 27, 2) and prediction.confidence_s.shape == (19, 27)
    assert 0.0 <= prediction.confidence_r.min() and prediction.confidence_r.max() <= 1.0


def test_cli_trains_and_records_the_command(tmp_path, capsys):
    out = tmp_path / "cli.msgpack"
    args = ["train", "flow", "--out", str(out), "--steps", "4", "--batch-size", "1", "--width", "24",
            "--height", "16", "--train-pairs", "2", "--val-pairs", "1", "--eval-every", "2",
            "--checkpoint-every", "2", "--warmup-steps", "0", "--final-learning-rate-ratio", "1",
            "--stem-channels", "4", "--pyramid-channels", "8", "--decoder-channels", "8",
            "--uncertainty-channels", "8", "--local-radius", "1", "--no-progress"]
    assert main(args) == 0
    metadata = json.loads(out.with_suffix(".json").read_text())
    assert metadata["step"] == 4 and metadata["command"].startswith("dtvsfm ")
    # Every option reached the configuration (it equals the one built in Python).
    assert FlowTrainConfig.from_dict(metadata["config"]) == small_config()
    assert "checkpoint written" in capsys.readouterr().out
    # Missing checkpoints are reported by name.
    assert main(["train", "flow", "--resume", str(tmp_path / "missing.msgpack"), "--no-progress"]) == 2
    with pytest.raises(InputError, match="missing.msgpack"):
        LearnedFlow(tmp_path / "missing.msgpack")


def test_shipped_checkpoint_beats_zero_flow_and_ranks_its_errors():
    """The shipped checkpoint (trained by ``dtvsfm train flow``) on a held-out synthetic pair."""
    from dtvsfm_jax.data.synthetic import SceneConfig, render_pair

    backend = LearnedFlow()
    assert backend.checkpoint.name == "flow_small.msgpack"
    assert load_metadata(backend.checkpoint)["command"].startswith("dtvsfm train flow ")
    pair = render_pair(2_000_000, SceneConfig(width=96, height=72))  # seed outside training and validation
    prediction = backend(pair.image_r, pair.image_s)
    for flow, flow_gt, valid, conf in ((prediction.flow_r2s, pair.flow_r2s, pair.valid_r, prediction.confidence_r),
                                       (prediction.flow_s2r, pair.flow_s2r, pair.valid_s, prediction.confidence_s)):
        error = np.linalg.norm(flow - flow_gt, axis=-1)[valid]
        conf = conf[valid]
        zero_flow_error = np.linalg.norm(flow_gt, axis=-1)[valid].mean()
        assert error.mean() < 0.6 * zero_flow_error
        assert error[conf >= np.median(conf)].mean() < error.mean()
