"""Tests of the depth training loop: it fits a tiny batch, a resumed run equals an uninterrupted one, and the
completion network's data (the pipeline's WBA output) is flipped and swapped consistently."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtvsfm_jax.checkpoints.store import load_checkpoint
from dtvsfm_jax.cli.main import main
from dtvsfm_jax.data.synthetic import SceneConfig
from dtvsfm_jax.depth.network import DepthNetConfig
from dtvsfm_jax.depth.predict import DepthModel, load_depth_model, predict_depth
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.train.depth import (DepthTrainConfig, depth_example, depth_loss, embed_parameters, init_params,
                                    init_train_state, make_train_step, sample_batch, train_depth)
from dtvsfm_jax.train.pair_pool import render_pool
from dtvsfm_jax.train.wba_pairs import WBAPool, pipeline_wba_pool

#: The plain network (ground-truth pose, no WBA input).
TINY_NETWORK = DepthNetConfig(encoder_channels=(8, 12), decoder_channels=(8, 12), attention_level=1,
                              attention_channels=8, num_depths=8)
#: The same network completing the WBA depth (that of tests/test_depth_network.py, so compilations are shared).
TINY_COMPLETION = dataclasses.replace(TINY_NETWORK, use_wba_depth=True)
#: A constant learning rate (no warm-up, no decay) so the schedule does not depend on ``steps``.
TINY_TRAINING = DepthTrainConfig(network=TINY_NETWORK, scene=SceneConfig(width=32, height=24), num_train_pairs=2,
                                 num_val_pairs=1, batch_size=2, steps=4, learning_rate=5e-3,
                                 final_learning_rate_ratio=1.0, warmup_steps=0, eval_every=2, checkpoint_every=2)
#: ``dtvsfm train depth`` options giving ``TINY_TRAINING`` (but ``--steps``).
TINY_TRAINING_ARGUMENTS = ["--width", "32", "--height", "24", "--train-pairs", "2", "--val-pairs", "1",
                           "--batch-size", "2", "--learning-rate", "5e-3", "--final-learning-rate-ratio", "1",
                           "--warmup-steps", "0", "--eval-every", "2", "--checkpoint-every", "2",
                           "--encoder-channels", "8,12", "--decoder-channels", "8,12", "--attention-level", "1",
                           "--attention-channels", "8", "--num-depths", "8", "--no-progress"]
#: Steps of the overfitting test (the schedule is constant, so ``TINY_TRAINING.steps`` does not matter).
OVERFIT_STEPS = 300


def test_losses_ignore_pixels_without_ground_truth():
    pred = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    gt = jnp.array([[2.0, 0.0], [jnp.nan, 1.0]])
    np.testing.assert_allclose(depth_loss(pred, gt), (1.0 + 3.0) / 2)
    np.testing.assert_allclose(depth_loss(pred, gt, "l1_rel"), (1.0 / 2.0 + 3.0 / 1.0) / 2)
    assert float(depth_loss(pred, jnp.zeros((2, 2)))) == 0.0
    with pytest.raises(InputError, match="loss must be one of"):
        DepthTrainConfig(loss="l2")


def _wba_pool_from_ground_truth(pool, rng):
    """A WBAPool whose 'estimate' is the ground truth: the pose with unit t, the depth / ||t|| with holes."""
    norms = np.linalg.norm(pool.T_0to1[:, :3, 3], axis=1)
    T_est = pool.T_0to1.copy()
    T_est[:, :3, 3] /= norms[:, None]
    depth = pool.depths / norms[:, None, None, None]
    weight = np.where(rng.uniform(size=depth.shape) < 0.6, rng.uniform(0.2, 1.0, depth.shape), 0.0)
    return WBAPool(pool, T_est, np.where(weight > 0, depth, 0.0).astype(np.float32), weight.astype(np.float32),
                   np.zeros(len(norms), bool))


@pytest.mark.parametrize("flip_x, flip_y, swap", [(False, False, False), (True, False, True), (False, True, False),
                                                  (True, True, True)])
def test_completion_examples_flip_and_swap_the_wba_output_with_the_pair(flip_x, flip_y, swap):
    """Where the 'estimate' is the ground truth, every flip and swap keeps input pose = true pose and WBA = target."""
    pool = render_pool([11, 12], TINY_TRAINING.scene, progress=False)
    wba = _wba_pool_from_ground_truth(pool, np.random.default_rng(0))
    example = depth_example(wba, 1, flip_x, flip_y, swap)
    plain = depth_example(pool, 1, flip_x, flip_y, swap)
    np.testing.assert_allclose(example.T, plain.T, atol=1e-6)
    np.testing.assert_array_equal(example.image_r, plain.image_r)
    observed = example.wba_weight > 0
    assert 0.4 < observed.mean() < 0.8
    np.testing.assert_allclose(example.wba_depth[observed], example.depth_r[observed], rtol=1e-5)
    assert np.all(example.wba_depth[~observed] == 0.0)


def test_the_wba_pool_runs_the_pipeline_once_per_pair_and_then_reads_its_cache(tmp_path, monkeypatch):
    """A stand-in pipeline: its output is stored (weight = mask * confidence where the depth is known), failures
    give the ground-truth pose and no WBA evidence, and a second call runs nothing."""
    import dtvsfm_jax.pipeline.two_view as two_view

    pool = render_pool([11, 12], TINY_TRAINING.scene, progress=False)
    calls = []

    class StandIn:
        def __init__(self, config):
            pass

        def run(self, image_r, image_s, K_r, K_s):
            calls.append(image_r)
            failed = len(calls) == 2
            shape = image_r.shape[:2]
            T = np.eye(4)
            T[:3, 3] = [0.0, 0.0, 2.0]
            depth = np.where(np.arange(shape[1])[None, :] < 10, 0.0, 4.0) * np.ones(shape)
            return type("Result", (), dict(failed=failed, T_0to1=T, depth_r=depth, depth_s=2.0 * depth,
                                           mask_r=np.ones(shape), confidence_r=np.full(shape, 0.5),
                                           mask_s=np.ones(shape), confidence_s=np.full(shape, 0.25)))

    monkeypatch.setattr(two_view, "TwoViewSfM", StandIn)
    first = pipeline_wba_pool(pool, [11, 12], TINY_TRAINING.scene, tmp_path, progress=False)
    assert len(calls) == 2
    np.testing.assert_allclose(first.T_est[0][:3, 3], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(first.weight[0, 0], np.where(first.depth[0, 0] > 0, 0.5, 0.0))
    np.testing.assert_allclose(first.weight[0, 1], np.where(first.depth[0, 1] > 0, 0.25, 0.0))
    assert first.depth[0, 1].max() == 8.0 and list(first.failed) == [False, True]
    assert not first.depth[1].any() and not first.weight[1].any()
    np.testing.assert_allclose(np.linalg.norm(first.T_est[1][:3, 3]), 1.0, rtol=1e-6)
    np.testing.assert_allclose(first.T_est[1][:3, :3], pool.T_0to1[1][:3, :3])
    again = pipeline_wba_pool(pool, [11, 12], TINY_TRAINING.scene, tmp_path, progress=False)
    assert len(calls) == 2
    for a, b in zip(first[1:], again[1:]):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="1 seeds for 2 pairs"):
        pipeline_wba_pool(pool, [11], TINY_TRAINING.scene, tmp_path, progress=False)


def test_embedding_copies_trained_arrays_into_the_leading_block():
    fresh = {"conv": {"kernel": jnp.full((3, 3, 4, 2), 7.0), "bias": jnp.zeros(2)}, "new": {"bias": jnp.ones(1)}}
    trained = {"conv": {"kernel": jnp.full((3, 3, 3, 2), -1.0), "bias": jnp.array([5.0, 6.0])}}
    merged = embed_parameters(fresh, trained)
    np.testing.assert_array_equal(merged["conv"]["kernel"][:, :, :3], -1.0)
    np.testing.assert_array_equal(merged["conv"]["kernel"][:, :, 3], 7.0)
    np.testing.assert_array_equal(merged["conv"]["bias"], [5.0, 6.0])
    np.testing.assert_array_equal(merged["new"]["bias"], [1.0])
    with pytest.raises(ValueError, match="does not fit"):
        embed_parameters(trained, fresh)


def test_a_warm_started_completion_network_keeps_the_trained_network_s_depth_where_nothing_is_observed(tmp_path):
    """Warm start from a plain checkpoint: with no WBA evidence, the completion network returns its depth."""
    plain = train_depth(dataclasses.replace(TINY_TRAINING, steps=2), tmp_path / "plain.msgpack", progress=False)
    completion = dataclasses.replace(TINY_TRAINING, network=TINY_COMPLETION, init_from=str(tmp_path / "plain.msgpack"))
    params = init_train_state(completion)["params"]
    pair = render_pool([13], TINY_TRAINING.scene, progress=False)
    T = pair.T_0to1[0].copy()
    T[:3, 3] /= np.linalg.norm(T[:3, 3])
    zeros = np.zeros(pair.depths.shape[2:], np.float32)
    arguments = (pair.images[0, 0], pair.images[0, 1], pair.K[0], pair.K[0], T)
    expected = predict_depth(load_depth_model(tmp_path / "plain.msgpack"), *arguments)
    got = predict_depth(DepthModel(TINY_COMPLETION, params), *arguments, zeros, zeros)
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    fresh = init_params(TINY_COMPLETION, 24, 32, seed=0)
    assert not np.allclose(predict_depth(DepthModel(TINY_COMPLETION, fresh), *arguments, zeros, zeros), expected)
    assert plain.metadata["step"] == 2


@pytest.mark.parametrize("network", [TINY_NETWORK, TINY_COMPLETION], ids=["plain", "completion"])
def test_a_few_hundred_steps_on_a_tiny_fixed_batch_reduce_the_loss_fivefold(network):
    config = dataclasses.replace(TINY_TRAINING, network=network)
    pool = render_pool([11, 12], TINY_TRAINING.scene, progress=False)
    if network.use_wba_depth:
        pool = _wba_pool_from_ground_truth(pool, np.random.default_rng(1))
    batch = sample_batch(pool, config, 0)
    train_step = make_train_step(config)
    state = init_train_state(config)
    losses = []
    for _ in range(OVERFIT_STEPS):
        state, loss = train_step(state, batch)
        losses.append(float(loss))
    assert np.all(np.isfinite(losses))
    assert np.mean(losses[-10:]) < losses[0] / 5, (losses[0], losses[-10:])


def test_resumed_training_equals_uninterrupted_training(tmp_path, capsys):
    """The first half through the command line, resumed by it; the whole run through the library."""
    whole = train_depth(TINY_TRAINING, tmp_path / "whole.msgpack", command="whole", progress=False)
    half, resumed = tmp_path / "half.msgpack", tmp_path / "resumed.msgpack"
    assert main(["train", "depth", "--out", str(half), *TINY_TRAINING_ARGUMENTS, "--steps", "2"]) == 0
    assert main(["train", "depth", "--resume", str(half), "--out", str(resumed), "--steps", "4",
                 "--no-progress"]) == 0
    assert "checkpoint written" in capsys.readouterr().out
    metadata = json.loads(resumed.with_suffix(".json").read_text())
    assert DepthTrainConfig.from_dict(metadata["config"]) == TINY_TRAINING
    assert metadata["model"] == "depth" and metadata["step"] == 4
    assert [(r["start_step"], r["end_step"]) for r in metadata["history"]] == [(0, 2), (2, 4)]
    assert all(r["command"].startswith("dtvsfm ") for r in metadata["history"])
    assert metadata["train_wall_time_s"] == pytest.approx(sum(r["wall_time_s"] for r in metadata["history"]), abs=0.2)
    assert [v["step"] for v in metadata["validation"]] == [2, 4]

    restored = load_checkpoint(resumed, {"params": whole.state["params"], "step": whole.state["step"]})
    assert int(restored["step"]) == int(whole.state["step"]) == 4
    for a, b in zip(jax.tree.leaves(whole.state["params"]), jax.tree.leaves(restored["params"])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    model = load_depth_model(resumed)
    image = np.full((29, 37, 3), 0.5, np.float32)
    T = np.eye(4)
    T[0, 3] = 1.0
    depth = predict_depth(model, image, image, np.eye(3), np.eye(3), T)
    assert np.all(np.isfinite(depth)) and depth.min() >= TINY_NETWORK.min_depth * (1 - 1e-5)

    other = dataclasses.replace(TINY_TRAINING, network=dataclasses.replace(TINY_NETWORK, num_depths=4))
    with pytest.raises(InputError, match="network configuration differs"):
        train_depth(other, tmp_path / "other.msgpack", resume_from=half, progress=False)
    assert main(["train", "depth", "--resume", str(resumed), "--steps", "1", "--no-progress"]) == 2
