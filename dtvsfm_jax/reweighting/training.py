"""Training the confidence re-weighting through the WBA: the batched loss and the optax step.

For pair ``b`` of a batch, with network parameters ``theta``::

    a_r = net_theta(F_r),  a_s = net_theta(F_s)                     (:mod:`.network`)
    (T_b, Z_r, Z_s) = WBA(T_init_b, Y_{r->s}, Y_{s->r}, c_r a_r, c_s a_s, K_b)
    L(theta) = mean_b pose_loss(T_b, T*_b)                          (:mod:`.pose_loss`)

The WBA is :func:`dtvsfm_jax.wba.solve_wba_dense`; ``dL/dtheta`` flows through its
adjoint (``WBAConfig.adjoint``: :class:`solvers.Implicit`, the implicit function theorem
at the solution, or :class:`solvers.Unrolled`, backpropagation through every iteration)
into the weights and from there into the network. The features ``F`` are fixed inputs (no gradient).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import optax

from dtvsfm_jax.reweighting.features import reweighting_features
from dtvsfm_jax.reweighting.network import ConfidenceReweighting
from dtvsfm_jax.reweighting.pose_loss import pose_loss
from dtvsfm_jax.reweighting.structured_outliers import MovingObjectPair
from dtvsfm_jax.wba import WBAConfig, WBAResult, solve_wba_dense
from solvers.compilation import jit as solver_jit


class PairBatch(NamedTuple):
    """A batch of pairs, every array with a leading batch axis ``B`` (float32)."""

    features_r: jnp.ndarray  # (B, H, W, NUM_FEATURES)
    features_s: jnp.ndarray
    flow_r2s: jnp.ndarray  # (B, H, W, 2)
    flow_s2r: jnp.ndarray
    confidence_r: jnp.ndarray  # (B, H, W)
    confidence_s: jnp.ndarray
    K: jnp.ndarray  # (B, 3, 3), shared by both views
    T_init: jnp.ndarray  # (B, 4, 4) initial poses of the WBA
    T_gt: jnp.ndarray  # (B, 4, 4) ground truth


def make_batch(pairs: Sequence[MovingObjectPair], T_init, dtype=jnp.float32) -> PairBatch:
    """Stack ``pairs`` and their features; ``T_init`` ``(B, 4, 4)``."""
    stack = lambda name: jnp.asarray([getattr(p, name) for p in pairs], dtype)  # noqa: E731
    flow_r2s, flow_s2r = stack("flow_r2s"), stack("flow_s2r")
    confidence_r, confidence_s = stack("confidence_r"), stack("confidence_s")
    features = jax.vmap(reweighting_features)
    return PairBatch(features(stack("image_r"), flow_r2s, flow_s2r, confidence_r),
                     features(stack("image_s"), flow_s2r, flow_r2s, confidence_s),
                     flow_r2s, flow_s2r, confidence_r, confidence_s, stack("K"), jnp.asarray(T_init, dtype),
                     stack("T_0to1"))


def reweighted_wba(model: ConfidenceReweighting, params, batch: PairBatch, wba_config: WBAConfig) -> WBAResult:
    """The WBA of every pair with the re-weighted confidences ``c * net(F)`` (vmapped)."""
    weight_r = batch.confidence_r * model.apply(params, batch.features_r)
    weight_s = batch.confidence_s * model.apply(params, batch.features_s)

    def one(T_init, flow_r2s, flow_s2r, w_r, w_s, K):
        return solve_wba_dense(T_init, flow_r2s, flow_s2r, w_r, w_s, K, K, config=wba_config)

    return jax.vmap(one)(batch.T_init, batch.flow_r2s, batch.flow_s2r, weight_r, weight_s, batch.K)


def batch_loss(model: ConfidenceReweighting, params, batch: PairBatch, wba_config: WBAConfig):
    """``(mean pose loss, WBAResult)`` of the batch."""
    result = reweighted_wba(model, params, batch, wba_config)
    return jnp.mean(pose_loss(result.T, batch.T_gt)), result


def make_train_step(model: ConfidenceReweighting, optimizer: optax.GradientTransformation, wba_config: WBAConfig):
    """A jitted ``step(params, opt_state, batch) -> (params, opt_state, loss, grads)``.

    ``loss`` and ``grads`` are those at the parameters before the step.
    """
    value_and_grad = jax.value_and_grad(partial(batch_loss, model, wba_config=wba_config), has_aux=True)

    @solver_jit
    def step(params, opt_state, batch: PairBatch):
        (loss, _), grads = value_and_grad(params, batch)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, grads

    return step
