"""The flow network: building blocks against direct formulas, shapes and ranges at odd sizes,
and a real optimisation on a tiny fixed batch."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtvsfm_jax.flow.network import (
    FlowNetConfig,
    FlowNetwork,
    global_match,
    local_correlation,
    predict_flow_and_confidence,
    split_directions,
    warp_features,
)
from dtvsfm_jax.train.flow import FlowTrainConfig, init_train_state, train_step
from dtvsfm_jax.train.pair_pool import PairPool, render_pool

TINY = FlowNetConfig(stem_channels=8, pyramid_channels=(12, 16), decoder_channels=(24, 16),
                     uncertainty_channels=(12,), local_radius=2)


def test_local_correlation_matches_the_definition():
    rng = np.random.default_rng(0)
    f_r = rng.normal(size=(2, 5, 6, 3)).astype(np.float32)
    f_s = rng.normal(size=(2, 5, 6, 3)).astype(np.float32)
    corr = np.asarray(local_correlation(jnp.asarray(f_r), jnp.asarray(f_s), 1))
    n, i, j = 1, 2, 4
    for k, (dy, dx) in enumerate((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)):
        assert corr[n, i, j, k] == pytest.approx(np.mean(f_r[n, i, j] * f_s[n, i + dy, j + dx]), abs=1e-6)
    # Outside the map the source is zero.
    assert corr[0, 0, 0, 0] == 0.0


def test_warp_features_shifts_by_the_flow():
    rng = np.random.default_rng(1)
    features = jnp.asarray(rng.normal(size=(1, 6, 7, 2)).astype(np.float32))
    flow = jnp.broadcast_to(jnp.asarray([1.0, 2.0]), (1, 6, 7, 2))
    warped = np.asarray(warp_features(features, flow))
    np.testing.assert_allclose(warped[0, :4, :6], np.asarray(features)[0, 2:6, 1:7], atol=1e-6)
    assert np.all(warped[0, 4:] == 0.0) and np.all(warped[0, :, 6] == 0.0)


def test_global_match_finds_a_translation():
    rng = np.random.default_rng(2)
    source = rng.normal(size=(1, 6, 8, 16)).astype(np.float32)
    reference = np.roll(source, shift=(-1, -2), axis=(1, 2))  # f_r(p) = f_s(p + (2, 1))
    flow, cues = global_match(jnp.asarray(reference), jnp.asarray(source), jnp.asarray(100.0))
    np.testing.assert_allclose(np.asarray(flow)[0, :5, :6], np.broadcast_to([2.0, 1.0], (5, 6, 2)), atol=1e-3)
    np.testing.assert_allclose(np.asarray(cues)[0, :5, :6, 2], 1.0, atol=1e-5)  # peak correlation


@pytest.mark.parametrize("decode_stem", [False, True])
def test_shapes_and_ranges_at_odd_sizes(decode_stem):
    height, width = 37, 53  # not multiples of the stride (8): padded inside, cropped back
    config = dataclasses.replace(TINY, decode_stem=decode_stem)
    rng = np.random.default_rng(3)
    images_r = jnp.asarray(rng.random((2, height, width, 3)), jnp.float32)
    images_s = jnp.asarray(rng.random((2, height, width, 3)), jnp.float32)
    params = FlowNetwork(config).init(jax.random.PRNGKey(0), images_r[:1], images_s[:1])
    flow, conf = predict_flow_and_confidence(config, params, images_r, images_s)
    assert flow.shape == (4, height, width, 2) and conf.shape == (4, height, width)
    assert flow.dtype == jnp.float32 and conf.dtype == jnp.float32
    assert np.all(np.isfinite(flow)) and float(conf.min()) >= 0.0 and float(conf.max()) <= 1.0
    assert float(jnp.std(conf)) > 0.0  # a per-pixel confidence, not a constant
    # The batch halves are the two directions: swapping the inputs swaps them.
    levels = FlowNetwork(config).apply(params, images_s, images_r, all_levels=True)
    assert len(levels) == len(TINY.pyramid_channels) + decode_stem  # the stem is a level of its own
    assert all(level.flow.shape == (4, height, width, 2) for level in levels)
    swapped_forward, swapped_backward = split_directions(levels[-1])
    np.testing.assert_allclose(np.asarray(swapped_forward.flow), np.asarray(flow[2:]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(swapped_backward.flow), np.asarray(flow[:2]), atol=1e-5)


def test_a_few_hundred_steps_fit_a_tiny_fixed_batch():
    """The NLL above its infimum falls at least tenfold on a fixed batch, and so does the EPE.

    The mixture NLL is bounded below by ``log(2 sigma_1^2)`` (all weight on the fixed
    component, zero residual), so it is compared after subtracting that bound. The
    figures are those of the network's output (the finest level).
    """
    config = FlowTrainConfig(
        network=TINY, scene=dataclasses.replace(FlowTrainConfig().scene, width=32, height=24),
        batch_size=2, num_train_pairs=2, num_val_pairs=1, steps=400, learning_rate=3e-3, warmup_steps=0,
        final_learning_rate_ratio=1.0, weight_decay=0.0, clip_norm=10.0)
    batch = PairPool(*render_pool(range(2), config.scene, progress=False))
    floor = math.log(2.0 * TINY.mixture.variance_fixed)
    state = init_train_state(config)
    history = []
    for _ in range(config.steps):
        state, metrics = train_step(state, batch, config)
        history.append((float(metrics["nll"]) - floor, float(metrics["epe"])))
    history = np.asarray(history)
    assert np.all(np.isfinite(history))
    first, last = history[0], history[-10:].min(axis=0)
    assert last[0] < first[0] / 10.0
    assert last[1] < first[1] / 10.0
