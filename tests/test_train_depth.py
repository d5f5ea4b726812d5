"""Tests of the depth training loop: it fits a tiny batch, and a resumed run equals an uninterrupted one."""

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
from dtvsfm_jax.depth.predict import load_depth_model, predict_depth
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.train.depth import (DepthTrainConfig, depth_l1_loss, init_train_state, make_train_step,
                                    sample_batch, train_depth)
from dtvsfm_jax.train.pair_pool import render_pool

#: With the WBA-depth input, so that the proxy WBA depth of training is exercised too.
TINY_NETWORK = DepthNetConfig(encoder_channels=(8, 12), decoder_channels=(8, 12), attention_level=1,
                              attention_channels=8, num_depths=8, use_wba_depth=True)
#: A constant learning rate (no warm-up, no decay) so the schedule does not depend on ``steps``.
TINY_TRAINING = DepthTrainConfig(network=TINY_NETWORK, scene=SceneConfig(width=32, height=24), num_train_pairs=2,
                                 num_val_pairs=1, batch_size=2, steps=4, learning_rate=5e-3,
                                 final_learning_rate_ratio=1.0, warmup_steps=0, eval_every=2, checkpoint_every=2)
#: ``dtvsfm train depth`` options giving ``TINY_TRAINING`` (but ``--steps``).
TINY_TRAINING_ARGUMENTS = ["--width", "32", "--height", "24", "--train-pairs", "2", "--val-pairs", "1",
                           "--batch-size", "2", "--learning-rate", "5e-3", "--final-learning-rate-ratio", "1",
                           "--warmup-steps", "0", "--eval-every", "2", "--checkpoint-every", "2",
                           "--encoder-channels", "8,12", "--decoder-channels", "8,12", "--attention-level", "1",
                           "--attention-channels", "8", "--num-depths", "8", "--use-wba-depth", "--no-progress"]
#: Steps of the overfitting test (the schedule is constant, so ``TINY_TRAINING.steps`` does not matter).
OVERFIT_STEPS = 300


def test_l1_loss_ignores_pixels_without_ground_truth():
    pred = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    gt = jnp.array([[2.0, 0.0], [jnp.nan, 1.0]])
    np.testing.assert_allclose(depth_l1_loss(pred, gt), (1.0 + 3.0) / 2)
    assert float(depth_l1_loss(pred, jnp.zeros((2, 2)))) == 0.0


def test_a_few_hundred_steps_on_a_tiny_fixed_batch_reduce_the_loss_fivefold():
    pool = render_pool([11, 12], TINY_TRAINING.scene, progress=False)
    batch = sample_batch(pool, TINY_TRAINING, 0)
    train_step = make_train_step(TINY_TRAINING)
    state = init_train_state(TINY_TRAINING)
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
    depth = predict_depth(model, image, image, np.eye(3), np.eye(3), T, np.full((29, 37), 5.0))
    assert np.all(np.isfinite(depth)) and depth.min() >= TINY_NETWORK.min_depth * (1 - 1e-5)

    other = dataclasses.replace(TINY_TRAINING, network=dataclasses.replace(TINY_NETWORK, num_depths=4))
    with pytest.raises(InputError, match="network configuration differs"):
        train_depth(other, tmp_path / "other.msgpack", resume_from=half, progress=False)
    assert main(["train", "depth", "--resume", str(resumed), "--steps", "1", "--no-progress"]) == 2
