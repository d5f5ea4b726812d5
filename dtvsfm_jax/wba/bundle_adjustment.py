"""Weighted bundle adjustment (WBA) of two views: the paper's Eqs. 4 to 7 on :mod:`solvers`.

Unknowns: the relative pose ``T`` (reference to source, ``X_s = R X_r + t``), one depth
per reference site ``Z_r(p)`` and one per source site ``Z_s(p)``. For a reference site
``p`` with flow target ``q = p + Y_{r->s}(p)`` and weight ``w = m c`` the residual is
``q - p_ind(T, Z_r(p))`` with the induced projection of Eq. 2,
``p_ind ~ K_s (R Z_r K_r^{-1} [p; 1] + t)``; the backward direction is the same with
``T^{-1}``, ``Z_s``, ``K_s -> K_r`` and ``Y_{s->r}``. The objective is::

    1/2 sum_r w |q - p_ind(T, Z_r)|^2 + 1/2 sum_s w |q - p_ind(T^{-1}, Z_s)|^2
      + 1/2 mu ((|t|^2 - 1) / 2)^2                                    (gauge prior)
      + 1/2 mu_f sum_k (log f_k - log f_prior,k)^2                     (focal prior, unknown K only)

Pose updates are ``T <- exp(v, w) T`` (:mod:`solvers.lie` order), depth updates additive
and clamped below at ``min_depth``.

Calibration (``WBAConfig.calibration``, :mod:`dtvsfm_jax.wba.calibration`): with
``"known"`` the globals are the pose; with ``"shared_focal"`` or ``"two_focals"`` they are
the pose and the log focal length(s), ``K_r`` and ``K_s`` are then the start (principal
point, aspect ratio and skew kept), and the weak focal prior keeps them defined on
near-degenerate pairs (``WBAResult.focal_observed`` says where the prior, not the data,
decided a focal length).

Gauge. ``(t, Z) -> (s t, s Z)`` leaves both data terms unchanged. The initial
translation is scaled to ``|t| = 1`` and the prior above, zero on ``|t| = 1``, adds
curvature ``mu`` along exactly that direction (``J_prior = sqrt(mu) (t, 0)`` for the
left update), so the reduced system and the implicit adjoint's Hessian are
non-singular, and the minimiser keeps ``|t| = 1`` (any point of a gauge orbit can be
rescaled onto the sphere without changing the data terms). ``mu = gauge_weight * sum(w)
* f^2`` with ``f`` the mean focal length, a constant (no gradient) of the data's scale.
Outputs use the ``|t| = 1`` convention: the returned ``T`` and depths are divided by the
final ``|t|``. Pure rotation (``t`` close to 0 in truth): the data then want ``Z -> inf``
at ``|t| = 1``; the depths grow (a finite amount per iteration), their influence on the
residuals ``t / Z`` fades, and the rotation is still recovered. The returned depth is
then meaningless; ``parallax_ok`` is False in that case (below
``min_parallax_px``: the weighted mean over reference sites of the translational part of
the induced flow, ``|pi(R Z rho + t) - pi(R Z rho)|`` in pixels, at the solution).

Robustness. A site whose pixel, target or weight is not finite, or whose weight is
negative, gets weight 0 (its target is replaced by its pixel). Points behind the
destination camera (``z <= min_depth``) contribute nothing (zero residual). Depths start
from ``depth_init`` (default ones); non-finite initial depths become 1, and all depths are
clamped at ``min_depth``. If every weight is zero the initial pose (with ``|t| = 1``) and
initial depths are returned with ``status = Status.NO_DATA``.

Two linearisations of the same objective are available (``WBAConfig.jacobian``): the
closed-form structure-of-arrays blocks of :mod:`dtvsfm_jax.wba.closed_form` (default,
fast) and the generic autodiff of :mod:`solvers.structured_problem` on the per-site
residuals below (the reference the tests compare against).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dtvsfm_jax.geometry import backproject, pixel_grid, project, transform_points
from dtvsfm_jax.wba.closed_form import (Direction, ReducedShare, depth_determined, direction_blocks, direction_cost,
                                        direction_reduced, direction_terms, direction_trial, translational_parallax)
from dtvsfm_jax.wba.calibration import PRIOR_DOMINATES, focal_columns, initial_log_focals, intrinsics
from dtvsfm_jax.wba.config import WBAConfig
from dtvsfm_jax.wba.covariance import PoseUncertainty, pose_uncertainty
from dtvsfm_jax.wba.residual_correlation import correlation_area, inflate
from solvers import (ArrowheadSystem, PoseAndExtras, ProblemData, Status, StructuredProblem, Trial, Variables, damp,
                     gauss_newton_system, global_damping, schur_complement, solve, solve_reduced)
from solvers.lie import se3_inverse


class WBAResult(NamedTuple):
    """Solution of :func:`solve_wba` (a pytree; batched under vmap).

    ``T`` (4, 4) with ``|t| = 1`` and depths in the same unit; ``cost`` and
    ``cost_history`` (solver.max_iterations + 1,) of the objective in the solver's scale;
    ``status`` an ``int32`` :class:`solvers.Status` code; ``parallax_ok`` False where the translation
    (hence depth and its scale) is not observable; ``uncertainty`` the covariance of the
    globals at the solution and its standard deviations (:mod:`dtvsfm_jax.wba.covariance`);
    ``K_r``, ``K_s`` the intrinsics at the solution (the given ones where K is known);
    ``focal_observed`` ``(k,)`` False for a focal length the prior rather than the data
    decided (or without a covariance); ``depth_determined_r`` ``(N_r,)`` and
    ``depth_determined_s`` ``(N_s,)`` whether each site's depth is determined by its flow
    (:func:`dtvsfm_jax.wba.closed_form.depth_determined`; a property of the geometry at the solution, whatever the
    site's weight).
    """

    T: jnp.ndarray
    depth_r: jnp.ndarray
    depth_s: jnp.ndarray
    cost: jnp.ndarray
    cost_history: jnp.ndarray
    iterations: jnp.ndarray
    status: jnp.ndarray
    parallax_ok: jnp.ndarray
    uncertainty: PoseUncertainty
    K_r: jnp.ndarray
    K_s: jnp.ndarray
    focal_observed: jnp.ndarray
    depth_determined_r: jnp.ndarray
    depth_determined_s: jnp.ndarray


class WBAPrior(NamedTuple):
    """The priors' data (``ProblemData.prior``): the gauge's ``sqrt(mu)``; the focal prior's ``sqrt(mu_f)`` and
    ``log f_prior`` ``(k,)``."""

    sqrt_mu: jnp.ndarray
    sqrt_mu_focal: jnp.ndarray
    log_focal: jnp.ndarray


def _site_residual(pose, depth, site, K_a, K_b, min_depth):
    """``(q - pi_b(T_ab Z K_a^{-1} [p; 1]), in_front)``, the residual zero for points behind camera b.

    ``site = (px, py, qx, qy)``: pixel and flow target, scalars or ``(N,)`` columns (with
    ``depth`` alike): the residual is ``(2,)`` or ``(N, 2)``.
    """
    pixel, target = jnp.stack(site[:2], axis=-1), jnp.stack(site[2:], axis=-1)
    projected, in_front = project(K_b, transform_points(pose, backproject(K_a, pixel, depth)), min_depth)
    return jnp.where(in_front[..., None], target - projected, jnp.zeros_like(target)), in_front


def _direction_intrinsics(globals_: PoseAndExtras, shared, backward: bool, calibration: str):
    """``(K_a, K_b)`` of a direction at ``globals_``; its shared data are the given ``(K_a, K_b)``."""
    K_a, K_b = shared
    if backward:
        K_r, K_s = intrinsics(globals_.extra, K_b, K_a, calibration)
        return K_s, K_r
    return intrinsics(globals_.extra, K_a, K_b, calibration)


def _residual(globals_, depth, site, shared, backward: bool, config: WBAConfig):
    """The residual of one site of the forward (reference sites) or backward (source sites) direction."""
    pose = se3_inverse(globals_.pose) if backward else globals_.pose
    K_a, K_b = _direction_intrinsics(globals_, shared, backward, config.calibration)
    return _site_residual(pose, depth, site, K_a, K_b, config.min_depth)[0]


def _prior_residual(globals_: PoseAndExtras, prior: WBAPrior):
    """``(sqrt(mu) (|t|^2 - 1) / 2, sqrt(mu_f) (e - log f_prior))`` ``(1 + k,)``."""
    t = globals_.pose[:3, 3]
    gauge = prior.sqrt_mu * 0.5 * (jnp.sum(t * t) - 1.0)
    return jnp.concatenate([gauge[None], prior.sqrt_mu_focal * (globals_.extra - prior.log_focal)])


def _prior_jacobian(globals_: PoseAndExtras, prior: WBAPrior):
    """``J_prior`` ``(1 + k, P)``: ``sqrt(mu) (t, 0, 0)`` for the left update, ``sqrt(mu_f)`` on each focal."""
    t = globals_.pose[:3, 3]
    k = globals_.extra.shape[0]
    gauge = prior.sqrt_mu * jnp.concatenate([t, jnp.zeros(3 + k, t.dtype)])
    focal = prior.sqrt_mu_focal * jnp.concatenate([jnp.zeros((k, 6), t.dtype), jnp.eye(k, dtype=t.dtype)], axis=1)
    return jnp.concatenate([gauge[None], focal])


def _directions(x: Variables, data: ProblemData, config: WBAConfig):
    """The forward (reference sites) and backward (source sites) :class:`Direction` at ``x``."""
    directions = []
    for backward, d, sites, w, shared in zip((False, True), x.locals, data.sites, data.weights, data.shared):
        K_a, K_b = _direction_intrinsics(x.globals, shared, backward, config.calibration)
        directions.append(Direction(x.globals.pose, K_a, K_b, sites, w, d, backward, config.min_depth,
                                    focal_columns(config.calibration, backward)))
    return directions


def _closed_form_cost(x: Variables, data: ProblemData, config: WBAConfig):
    r_prior = _prior_residual(x.globals, data.prior)
    total = 0.5 * jnp.sum(r_prior * r_prior)
    for direction in _directions(x, data, config):
        total = total + direction_cost(direction)
    return total


def _prior_share(globals_: PoseAndExtras, data: ProblemData) -> ReducedShare:
    """The priors' ``(J^T J, -J^T r, diag(J^T J))`` (they have no local block)."""
    J_prior = _prior_jacobian(globals_, data.prior)
    r_prior = _prior_residual(globals_, data.prior)
    return ReducedShare(J_prior.T @ J_prior, -J_prior.T @ r_prior, jnp.sum(J_prior * J_prior, axis=0))


def _solve_shares(shares, damping):
    """``dp`` from the summed shares of the reduced system, Marquardt-damped with ``damping``."""
    S, b, diag_pp = (sum(parts) for parts in zip(*shares))
    return solve_reduced(S + jnp.diag(global_damping(diag_pp, damping)), b)


def _closed_form_global_step(x: Variables, data: ProblemData, damping, config: WBAConfig):
    """``dp`` of the damped Schur-reduced step, one fused pass per direction."""
    shares = [direction_reduced(direction, damping) for direction in _directions(x, data, config)]
    return _solve_shares([_prior_share(x.globals, data)] + shares, damping)


def _closed_form_trial(x: Variables, data: ProblemData, dp, damping, next_damping, config: WBAConfig) -> Trial:
    """:meth:`solvers.StructuredProblem.trial`, one fused pass per direction (:func:`direction_trial`)."""
    moved_globals = x.globals.retract(dp)
    moved = _directions(Variables(moved_globals, x.locals), data, config)
    trials = [direction_trial(direction, dp, (trial.T, trial.K_a, trial.K_b), damping, next_damping)
              for direction, trial in zip(_directions(x, data, config), moved)]
    prior = _prior_residual(moved_globals, data.prior)
    shares = [_prior_share(moved_globals, data)] + [trial.share for trial in trials]
    return Trial(x=Variables(moved_globals, tuple(trial.depth for trial in trials)),
                 cost=0.5 * jnp.sum(prior * prior) + sum(trial.cost for trial in trials),
                 local_step=jnp.max(jnp.stack([trial.local_step for trial in trials])),
                 next_step=_solve_shares(shares, next_damping))


def _closed_form_linearize(x: Variables, data: ProblemData, config: WBAConfig):
    J_prior = _prior_jacobian(x.globals, data.prior)
    r_prior = _prior_residual(x.globals, data.prior)
    H_pp, g_p, total = J_prior.T @ J_prior, J_prior.T @ r_prior, 0.5 * jnp.sum(r_prior * r_prior)
    H_pd, H_dd, g_d = [], [], []
    for direction in _directions(x, data, config):
        blocks = direction_blocks(direction)
        H_pp, g_p, total = H_pp + blocks.H_pp, g_p + blocks.g_p, total + blocks.cost
        H_pd.append(blocks.H_pd)
        H_dd.append(blocks.H_dd)
        g_d.append(blocks.g_d)
    return ArrowheadSystem(H_pp, tuple(H_pd), tuple(H_dd), g_p, tuple(g_d)), total


def _observed_sites(x: Variables, data: ProblemData, config: WBAConfig):
    """``n``: the sites with a positive weight whose point lies in front of the destination camera."""
    count = jnp.zeros((), jnp.int32)
    for direction in _directions(x, data, config):
        count = count + jnp.sum(direction_terms(direction).w > 0)
    return count


def _reduced_information(problem: StructuredProblem, x: Variables, data: ProblemData, config: WBAConfig):
    """The undamped reduced Gauss-Newton matrix ``S`` ``(P, P)`` at ``x``, priors included.

    ``lambda = 0``: the local ridge of :func:`solvers.damp_local` is then ``rho H_dd + tiny``
    per site, which eliminates every depth exactly up to the relative ``rho`` (a floor
    taken from the largest ``H_dd`` instead would treat the sites of little parallax as
    if their depths were known and overstate the information: by 40% on the rotation of
    a 192x144 synthetic pair in float32).
    """
    zero = jnp.zeros((), x.dtype)
    if config.jacobian == "autodiff":
        system, _ = gauss_newton_system(problem, x, data)
        system = damp(system, zero)
        S, _ = schur_complement(system, jnp.zeros_like(system.g_p), tuple(jnp.zeros_like(g) for g in system.g_d))
        return S
    shares = [_prior_share(x.globals, data)] + [direction_reduced(direction, zero)
                                                for direction in _directions(x, data, config)]
    return sum(share.S for share in shares)


def solution_uncertainty(problem: StructuredProblem, x: Variables, data: ProblemData, cost,
                         config: WBAConfig) -> PoseUncertainty:
    """:func:`dtvsfm_jax.wba.covariance.pose_uncertainty` at the solution ``x`` with objective ``cost``."""
    x, data, cost = jax.lax.stop_gradient((x, data, cost))
    r_prior = problem.prior_fn(x.globals, data.prior)
    return pose_uncertainty(_reduced_information(problem, x, data, config), cost - 0.5 * jnp.sum(r_prior * r_prior),
                            _observed_sites(x, data, config), x.globals.pose)


def _focal_observed(uncertainty: PoseUncertainty, prior: WBAPrior):
    """Per focal: the prior's share ``mu_f [S^{-1}]_kk`` of its marginal information is at most :data:`PRIOR_DOMINATES`."""
    variance = jnp.diagonal(uncertainty.covariance)[6:]
    sigma_sq = jnp.where(uncertainty.ok, uncertainty.residual_variance, 1.0)
    share = prior.sqrt_mu_focal**2 * variance / jnp.where(sigma_sq > 0, sigma_sq, 1.0)
    return uncertainty.ok & (share <= PRIOR_DOMINATES)


def gauge_strength(weights_r, weights_s, K_r, K_s, config: WBAConfig):
    """``sqrt(mu) = sqrt(gauge_weight * sum(w)) * f``, ``f`` the mean focal length (no gradient)."""
    focal = 0.25 * (K_r[0, 0] + K_r[1, 1] + K_s[0, 0] + K_s[1, 1])
    return jax.lax.stop_gradient(jnp.sqrt(config.gauge_weight * (jnp.sum(weights_r) + jnp.sum(weights_s))) * focal)


def focal_prior_strength(weights_r, weights_s, config: WBAConfig):
    """``sqrt(mu_f) = sqrt(focal_prior_weight * sum(w))`` (no gradient; :mod:`dtvsfm_jax.wba.calibration`)."""
    return jax.lax.stop_gradient(jnp.sqrt(config.focal_prior_weight * (jnp.sum(weights_r) + jnp.sum(weights_s))))


def wba_prior(weights_r, weights_s, K_r, K_s, config: WBAConfig, focal_prior=None) -> WBAPrior:
    """The priors' data of :func:`solve_wba` (``focal_prior`` ``(k,)`` pixels; default the start's focal lengths)."""
    log_focal_start = jax.lax.stop_gradient(initial_log_focals(K_r, K_s, config.calibration))
    log_focal_prior = (log_focal_start if focal_prior is None else
                       jnp.log(jnp.broadcast_to(jnp.asarray(focal_prior, K_r.dtype), log_focal_start.shape)))
    return WBAPrior(gauge_strength(weights_r, weights_s, K_r, K_s, config),
                    focal_prior_strength(weights_r, weights_s, config), log_focal_prior)


def wba_problem(config: WBAConfig) -> StructuredProblem:
    """The two-direction WBA as a :class:`StructuredProblem` (groups: reference, source)."""
    residual_fns = (lambda g, d, s, c: _residual(g, d, s, c, False, config),
                    lambda g, d, s, c: _residual(g, d, s, c, True, config))
    closed = config.jacobian == "closed_form"
    return StructuredProblem(
        residual_fns=residual_fns,
        prior_fn=_prior_residual,
        local_lower_bound=config.min_depth,
        linearize_fn=(lambda x, data: _closed_form_linearize(x, data, config)) if closed else None,
        cost_fn=(lambda x, data: _closed_form_cost(x, data, config)) if closed else None,
        global_step_fn=(lambda x, data, damping: _closed_form_global_step(x, data, damping, config)) if closed else None,
        trial_fn=(lambda x, data, dp, damping, next_damping: _closed_form_trial(x, data, dp, damping, next_damping,
                                                                                config)) if closed else None,
    )


def _clean_sites(px, py, qx, qy, weights):
    """``((px, py, qx, qy), w)`` as flat arrays; non-finite or negative inputs -> weight 0.

    A site with zero weight gets its target replaced by its pixel (and a non-finite
    pixel by 0), so that nothing downstream sees a NaN.
    """
    pixel_ok = jnp.isfinite(px) & jnp.isfinite(py)
    ok = pixel_ok & jnp.isfinite(qx) & jnp.isfinite(qy) & jnp.isfinite(weights) & (weights > 0)
    px, py = jnp.where(pixel_ok, px, 0.0), jnp.where(pixel_ok, py, 0.0)
    sites = (px, py, jnp.where(ok, qx, px), jnp.where(ok, qy, py))
    return sites, jnp.where(ok, weights, jnp.zeros_like(weights))


def _clean_depth(depth, n, dtype, min_depth):
    if depth is None:
        return jnp.ones((n,), dtype)
    depth = jnp.asarray(depth, dtype).reshape(n)
    return jnp.maximum(jnp.where(jnp.isfinite(depth), depth, jnp.ones_like(depth)), min_depth)


def _float_dtype(T_init):
    """The working dtype: that of ``T_init`` if floating, else float32."""
    dtype = jnp.asarray(T_init).dtype
    return dtype if jnp.issubdtype(dtype, jnp.floating) else jnp.dtype(jnp.float32)


def _safe_norm(v):
    """``|v|`` with a zero (not NaN) gradient at ``v = 0``."""
    sq = jnp.sum(v * v)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def _with_unit_translation(T, depths):
    """Divide ``t`` and the depths by ``|t|`` (left as they are where ``t = 0``)."""
    norm = _safe_norm(T[:3, 3])
    scale = jnp.where(norm > jnp.finfo(T.dtype).tiny, 1.0 / jnp.where(norm > 0, norm, 1.0), 1.0)
    return T.at[:3, 3].multiply(scale), tuple(d * scale for d in depths)


def _parallax_ok(direction: Direction, min_parallax_px):
    """Weighted mean of the translational induced flow ``|pi(R X + t) - pi(R X)|`` >= threshold."""
    full, weights = translational_parallax(direction), direction.weights
    mean = jnp.sum(weights * full) / jnp.maximum(jnp.sum(weights), jnp.finfo(direction.T.dtype).tiny)
    return mean >= min_parallax_px


def solve_wba(T_init, pixels_r, targets_r, weights_r, pixels_s, targets_s, weights_s, K_r, K_s,
              depth_r_init=None, depth_s_init=None, focal_prior=None, config: WBAConfig = WBAConfig(),
              grid_shapes=None) -> WBAResult:
    """Two-view weighted bundle adjustment on flat site arrays.

    Args:
      T_init: ``(4, 4)`` initial reference-to-source pose (its translation is rescaled
        to unit length; the initial depths are not).
      pixels_r, targets_r, weights_r: reference sites ``(N_r, 2)`` pixel positions ``p``,
        ``(N_r, 2)`` flow targets ``p + Y_{r->s}(p)`` in the source image, ``(N_r,)``
        weights. Sparse matches enter as extra sites with their own weights.
      pixels_s, targets_s, weights_s: the same for source sites ``(N_s, ...)``.
      K_r, K_s: ``(3, 3)`` intrinsics; where ``config.calibration`` makes a focal length
        unknown, its start (and the principal point, aspect ratio and skew, which stay).
      depth_r_init, depth_s_init: ``(N_r,)`` / ``(N_s,)`` initial depths (default ones).
      focal_prior: ``(k,)`` focal lengths (pixels) at the centre of the focal prior
        (:mod:`dtvsfm_jax.wba.calibration`; shared: one, two focals: ``(f_r, f_s)``);
        default the start's. Unused where K is known.
      config: :class:`WBAConfig`.
      grid_shapes: ``((H_r, W_r), (H_s, W_s))`` where each direction's first ``H W``
        sites are its pixel grid in row-major order (pixel ``(i, j)`` at ``(x, y) = (j,
        i)``): the covariance is then inflated by their residuals' correlation area
        (:mod:`dtvsfm_jax.wba.residual_correlation`, ``config.correlation_radius_px``);
        None (sites anywhere): the covariance of independent residuals.

    The dtype is that of ``T_init`` (float32 by default; float64 supported). jit-able,
    vmap-able, differentiable with respect to targets, weights, intrinsics, the focal
    prior and ``T_init`` (the latter and the start's focal lengths only with
    ``adjoint=Unrolled()``; the implicit adjoint gives them zero).
    """
    dtype = _float_dtype(T_init)
    columns = lambda pixels, targets: tuple(jnp.asarray(a, dtype) for a in  # noqa: E731
                                            (pixels[:, 0], pixels[:, 1], targets[:, 0], targets[:, 1]))
    return _solve_sites(T_init, columns(pixels_r, targets_r), weights_r, columns(pixels_s, targets_s), weights_s,
                        K_r, K_s, depth_r_init, depth_s_init, focal_prior, config, grid_shapes)


def _grid_residuals(direction: Direction, shape: tuple[int, int]):
    """``(z (H, W, 2), observed (H, W))``: the weighted residuals ``sqrt(w) r`` of the first ``H W`` sites."""
    count = shape[0] * shape[1]
    pose = se3_inverse(direction.T) if direction.backward else direction.T
    residual, in_front = _site_residual(pose, direction.depth[:count], tuple(c[:count] for c in direction.sites),
                                        direction.K_a, direction.K_b, direction.min_depth)
    w = jnp.where(in_front, direction.weights[:count], 0.0)
    return (jnp.sqrt(w)[:, None] * residual).reshape(*shape, 2), (w > 0).reshape(shape)


def _solve_sites(T_init, columns_r, weights_r, columns_s, weights_s, K_r, K_s, depth_r_init, depth_s_init,
                 focal_prior, config: WBAConfig, grid_shapes=None) -> WBAResult:
    """:func:`solve_wba` on sites given as flat ``(px, py, qx, qy)`` columns."""
    dtype = _float_dtype(T_init)
    cast = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    T_init, K_r, K_s = cast(T_init), cast(K_r), cast(K_s)
    sites_r = _clean_sites(*columns_r, cast(weights_r))
    sites_s = _clean_sites(*columns_s, cast(weights_s))
    depth_r0 = _clean_depth(depth_r_init, sites_r[1].shape[0], dtype, config.min_depth)
    depth_s0 = _clean_depth(depth_s_init, sites_s[1].shape[0], dtype, config.min_depth)
    T0, _ = _with_unit_translation(T_init, ())
    prior = wba_prior(sites_r[1], sites_s[1], K_r, K_s, config, focal_prior)
    data = ProblemData(sites=(sites_r[0], sites_s[0]), weights=(sites_r[1], sites_s[1]),
                       shared=((K_r, K_s), (K_s, K_r)), prior=prior)
    x0 = Variables(PoseAndExtras(T0, initial_log_focals(K_r, K_s, config.calibration)), (depth_r0, depth_s0))
    problem = wba_problem(config)
    solution = solve(problem, x0, data, config.solver, config.adjoint)
    no_data = solution.status == Status.NO_DATA
    T, depths = _with_unit_translation(solution.x.globals.pose, solution.x.locals)
    # without data, the start itself (rescaling it again would move it by an ulp)
    T, (depth_r, depth_s) = jax.tree_util.tree_map(lambda a, b: jnp.where(no_data, a, b), (T0, x0.locals), (T, depths))
    K_r_hat, K_s_hat = intrinsics(solution.x.globals.extra, K_r, K_s, config.calibration)
    # the solver's own scale (parallax does not depend on it), where a clamped depth equals min_depth exactly
    fixed = jax.lax.stop_gradient
    solved_T, (solved_r, solved_s) = solution.x.globals.pose, solution.x.locals
    forward, backward = (Direction(T=fixed(solved_T), K_a=fixed(K_a), K_b=fixed(K_b), sites=sites[0],
                                   weights=sites[1], depth=fixed(depth), backward=is_backward,
                                   min_depth=config.min_depth)
                         for K_a, K_b, sites, depth, is_backward in ((K_r_hat, K_s_hat, sites_r, solved_r, False),
                                                                     (K_s_hat, K_r_hat, sites_s, solved_s, True)))
    parallax = _parallax_ok(forward, config.min_parallax_px) & ~no_data
    uncertainty = solution_uncertainty(problem, solution.x, data, solution.cost, config)
    focal_observed = _focal_observed(uncertainty, prior)
    if grid_shapes is not None and config.correlation_radius_px > 0:
        fields = [_grid_residuals(direction, shape) for direction, shape in zip((forward, backward), grid_shapes)]
        uncertainty = inflate(uncertainty, correlation_area(fields, config.correlation_radius_px))
    return WBAResult(T, depth_r, depth_s, solution.cost, solution.cost_history, solution.iterations, solution.status,
                     parallax, uncertainty, K_r_hat, K_s_hat, focal_observed,
                     depth_determined(forward, config.min_site_parallax_px),
                     depth_determined(backward, config.min_site_parallax_px))


def solve_wba_dense(T_init, flow_r2s, flow_s2r, weight_r, weight_s, K_r, K_s, depth_r_init=None,
                    depth_s_init=None, focal_prior=None, config: WBAConfig = WBAConfig()) -> WBAResult:
    """:func:`solve_wba` on dense flow fields; depths come back as ``(H, W)`` / ``(H_s, W_s)``.

    ``flow_r2s`` ``(H, W, 2)`` and ``flow_s2r`` ``(H_s, W_s, 2)`` in pixels, ``(dx, dy)``;
    ``weight_r`` ``(H, W)``, ``weight_s`` ``(H_s, W_s)`` (mask times confidence). Pixel
    ``(i, j)`` is the site at ``(x, y) = (j, i)``. The covariance is inflated by the
    residuals' correlation area (``grid_shapes`` of :func:`solve_wba`).
    """
    dtype = _float_dtype(T_init)
    (h_r, w_r), (h_s, w_s) = flow_r2s.shape[:2], flow_s2r.shape[:2]

    def columns(flow):
        grid = pixel_grid(*flow.shape[:2], dtype)
        flow = jnp.asarray(flow, dtype)
        px, py = grid[..., 0].ravel(), grid[..., 1].ravel()
        return px, py, px + flow[..., 0].ravel(), py + flow[..., 1].ravel()

    result = _solve_sites(T_init, columns(flow_r2s), jnp.reshape(weight_r, (-1,)), columns(flow_s2r),
                          jnp.reshape(weight_s, (-1,)), K_r, K_s,
                          None if depth_r_init is None else jnp.reshape(depth_r_init, (-1,)),
                          None if depth_s_init is None else jnp.reshape(depth_s_init, (-1,)), focal_prior, config,
                          ((h_r, w_r), (h_s, w_s)))
    return result._replace(depth_r=result.depth_r.reshape(h_r, w_r), depth_s=result.depth_s.reshape(h_s, w_s))
