"""The bundle adjustment and its refinement rounds, as one jit-compiled JAX function.

Round 0 is the weighted bundle adjustment of the predicted flow with weights
``w = m * c``. Its depths start by triangulating every site at the RANSAC pose
(``depth_start="triangulated"``, :func:`dtvsfm_jax.geometry.triangulate_depth`) or at
ones (``"ones"``, the paper's start), or round 0 runs from both and keeps the solution
with the lower final cost (``"both"``, the default: from depth ones the first joint steps
fit the pose to wrong depths and can drag even a nearly exact pose away; from a
triangulation at a poor pose the solve stays near that pose; the cost tells which start
went wrong); rounds ``1..N`` first refine both directions through the induced flow of
the previous round's ``(T, Z_r, Z_s)`` (:mod:`.refinement`) and then run the bundle
adjustment again, warm-started from the previous solution. ``Z`` is the previous
round's WBA depth, or, given the depth network's inputs, the network's depth at the
previous round's pose (:mod:`.refinement_depth`); the warm start uses the WBA depth
either way. Where the focal lengths are unknown, each round starts from the previous
round's intrinsics (and its induced flow uses them), and every round's focal prior is
centred on the focal lengths of the start. Rounds ``1..N`` are a
``lax.scan``, so the compiled program does not grow with ``N``. Round 0
(:func:`first_bundle_adjustment`) and rounds ``1..N`` (:func:`refinement_rounds`) are
functions of their own; :func:`bundle_adjust_and_refine` composes them in one jit.

Sites are the ``H * W`` pixels of each image, followed by optional extra sites (sparse
matches) with their own weights; every round re-weights and mixes the extra sites' targets
as it does the pixels' (:func:`.refinement.refine_sites`), so that the rounds do not
shift the balance between the dense and the sparse evidence.

A pixel's depth is known only where its weight is positive in at least one round
(elsewhere the bundle adjustment never moves it from its initial value) and the last
round's solution determines it (its translational parallax is at least
``WBAConfig.min_site_parallax_px``, :func:`dtvsfm_jax.wba.closed_form.depth_determined`:
below that the depth cannot be told from infinity, and the solve lets such depths run
off); elsewhere the output reports it as 0 ("unknown", the convention of the depth files).
A completion network in the refinement rounds is fed the same known depths.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dtvsfm_jax.geometry import bilinear_sample, pixel_grid, triangulate_depth
from dtvsfm_jax.pipeline.config import DEPTH_STARTS, RefinementConfig
from dtvsfm_jax.pipeline.refinement import refine_sites
from dtvsfm_jax.pipeline.refinement_depth import DepthNetworkInputs, network_depths
from dtvsfm_jax.wba import PoseUncertainty, WBAConfig, WBAResult, solve_wba
from dtvsfm_jax.wba.calibration import initial_log_focals
from solvers.compilation import jit as solver_jit
from solvers.lie import se3_inverse


class ExtraSites(NamedTuple):
    """Sites besides the pixel grid (sparse matches): ``pixels (M, 2)``, ``targets (M, 2)``, ``weights (M,)``."""

    pixels: jnp.ndarray
    targets: jnp.ndarray
    weights: jnp.ndarray


class DirectionSites(NamedTuple):
    """The evidence of one direction: the flow ``(H, W, 2)``, its weights ``w = m c`` ``(H, W)``, extra sites."""

    flow: jnp.ndarray
    weight: jnp.ndarray
    extra: ExtraSites


class RefinementHistory(NamedTuple):
    """Per round (``N + 1`` entries): the pose, the final cost, the solver status."""

    T: jnp.ndarray
    cost: jnp.ndarray
    status: jnp.ndarray


class RefinedGeometry(NamedTuple):
    """Output of :func:`bundle_adjust_and_refine`."""

    T: jnp.ndarray
    depth_r: jnp.ndarray  # (H, W), unit of t (||t|| = 1); 0 where unknown (module docstring)
    depth_s: jnp.ndarray
    parallax_ok: jnp.ndarray
    uncertainty: PoseUncertainty  # of the last round's solution
    K_r: jnp.ndarray  # (3, 3), the last round's intrinsics (estimated where the focal lengths are unknown)
    K_s: jnp.ndarray
    focal_observed: jnp.ndarray  # (k,), the last round's WBAResult.focal_observed
    history: RefinementHistory


def _flat_sites(direction: DirectionSites):
    """``(pixels (N, 2), targets (N, 2), weights (N,))``: the pixel grid, then the extra sites."""
    height, width = direction.weight.shape
    pixels = pixel_grid(height, width, direction.flow.dtype).reshape(-1, 2)
    extra = direction.extra
    return (jnp.concatenate([pixels, extra.pixels]),
            jnp.concatenate([pixels + direction.flow.reshape(-1, 2), extra.targets]),
            jnp.concatenate([direction.weight.reshape(-1), extra.weights]))


def _start_depths(depth_start, T_unit, K_r, K_s, sites_r, sites_s):
    """Initial site depths of round 0: triangulated at ``T_unit`` or ones."""
    if depth_start == "ones":
        return jnp.ones_like(sites_r[2]), jnp.ones_like(sites_s[2])
    return (triangulate_depth(T_unit, K_r, K_s, sites_r[0], sites_r[1]),
            triangulate_depth(se3_inverse(T_unit), K_s, K_r, sites_s[0], sites_s[1]))


def _lower_cost(first, second):
    """The one of two round-0 ``(solution, record, observed)`` whose final cost is lower (finite first)."""
    cost = lambda solution: jnp.where(jnp.isfinite(solution.cost), solution.cost, jnp.inf)  # noqa: E731
    use_second = cost(second[0]) < cost(first[0])
    return jax.tree_util.tree_map(lambda a, b: jnp.where(use_second, b, a), first, second)


class FirstAdjustment(NamedTuple):
    """Round 0 (:func:`first_bundle_adjustment`): the solution of the start with the lower final cost.

    ``solution`` the bundle adjustment's result (pose ``T``, site depths of both views,
    cost, status, parallax flag); ``record`` its entry of the history; ``observed_r``,
    ``observed_s`` ``(H * W,)`` True where the round gave the pixel a positive weight.
    """

    solution: WBAResult
    record: RefinementHistory
    observed_r: jnp.ndarray
    observed_s: jnp.ndarray


def _focal_prior(K_r, K_s, wba: WBAConfig):
    """Every round's focal prior centre: the focal length(s) of the start ``K_r``, ``K_s``."""
    return jnp.exp(initial_log_focals(K_r, K_s, wba.calibration))


@partial(solver_jit, static_argnames=("wba", "grid_shapes"))
def _solve_round(T, sites_r, sites_s, site_depth_r, site_depth_s, K_r, K_s, focal_prior, wba: WBAConfig,
                 grid_shapes: tuple[tuple[int, int], tuple[int, int]]):
    """One bundle adjustment from ``T``, ``K_r``, ``K_s`` and the site depths: ``(solution, record, observed pixels)``.

    The first ``H W`` sites of each direction are its pixel grid, of ``grid_shapes``
    ``((H_r, W_r), (H_s, W_s))`` (the pose covariance is inflated by their residuals'
    correlation area).

    Jitted on its own so that the rounds, whose arguments have the same shapes, share one
    trace (and one lowering) of the solver: tracing the solver takes seconds, and a run
    whose compiled programs come from the persistent cache still traces them.
    """
    solution = solve_wba(T, *sites_r, *sites_s, K_r, K_s, site_depth_r, site_depth_s, focal_prior=focal_prior,
                         config=wba, grid_shapes=grid_shapes)
    record = RefinementHistory(solution.T, solution.cost_history[-1], solution.status)
    (h_r, w_r), (h_s, w_s) = grid_shapes
    observed = (sites_r[2][:h_r * w_r] > 0, sites_s[2][:h_s * w_s] > 0)
    return solution, record, observed


def first_bundle_adjustment(T_init: jax.Array, forward: DirectionSites, backward: DirectionSites, K_r: jax.Array,
                            K_s: jax.Array, wba: WBAConfig, depth_start: str = "both") -> FirstAdjustment:
    """Round 0: the WBA of the predicted flow and weights from ``depth_start`` (module docstring).

    Args:
      T_init: ``(4, 4)`` initial pose (RANSAC).
      forward, backward: the reference-to-source and source-to-reference evidence; the
        extra sites' count ``M`` may be 0.
      K_r, K_s: ``(3, 3)`` intrinsics; where ``wba.calibration`` makes the focal lengths
        unknown, the start and the centre of the focal prior.
      wba: the bundle adjustment.
      depth_start: "both", "triangulated" or "ones"; with "both" the solution of the
        lower final cost (finite first) is kept.
    """
    if depth_start not in DEPTH_STARTS:
        raise ValueError(f"depth_start must be one of {DEPTH_STARTS}, got {depth_start!r}")
    T_init = T_init.astype(forward.flow.dtype)
    sites_r, sites_s = _flat_sites(forward), _flat_sites(backward)
    T_unit = T_init.at[:3, 3].divide(jnp.maximum(jnp.linalg.norm(T_init[:3, 3]), jnp.finfo(T_init.dtype).tiny))
    starts = ("triangulated", "ones") if depth_start == "both" else (depth_start,)
    focal_prior = _focal_prior(K_r, K_s, wba)
    rounds = [_solve_round(T_init, sites_r, sites_s, *_start_depths(start, T_unit, K_r, K_s, sites_r, sites_s),
                           K_r, K_s, focal_prior, wba, (forward.weight.shape, backward.weight.shape))
              for start in starts]
    solution, record, (observed_r, observed_s) = rounds[0] if len(rounds) == 1 else _lower_cost(*rounds)
    return FirstAdjustment(solution, record, observed_r, observed_s)


def refinement_rounds(first: FirstAdjustment, forward: DirectionSites, backward: DirectionSites, K_r: jax.Array,
                      K_s: jax.Array, refinement: RefinementConfig, wba: WBAConfig,
                      depth_network: DepthNetworkInputs | None = None) -> RefinedGeometry:
    """Rounds ``1..N`` after :func:`first_bundle_adjustment`, and the output geometry (module docstring).

    Args:
      first: round 0's solution, warm start of round 1.
      forward, backward, K_r, K_s: the evidence and intrinsics round 0 was given (``K_r``,
        ``K_s`` centre every round's focal prior; each round starts from the previous
        round's intrinsics).
      refinement: rounds, referee depth, RBF width and flow mix.
      wba: the bundle adjustment of every round.
      depth_network: the depth network and the two images; needed (and used) when
        ``refinement.depth`` is "network" or "completed".
    """
    if (refinement.depth != "wba") != (depth_network is not None):
        raise ValueError("depth_network is needed exactly when refinement.depth is 'network' or 'completed'")
    if depth_network is not None and depth_network.config.use_wba_depth != (refinement.depth == "completed"):
        raise ValueError("refinement.depth 'completed' needs a completion network (use_wba_depth), "
                         "'network' a plain one")
    height, width = forward.weight.shape
    n_dense = height * width
    sites_r, sites_s = _flat_sites(forward), _flat_sites(backward)
    focal_prior = _focal_prior(K_r, K_s, wba)

    def referee_depths(T, K_r, K_s, site_depth_r, site_depth_s, determined_r, determined_s):
        """Per site, the depth of the induced flow: the WBA's, or the network's at ``T`` (and ``K_r``, ``K_s``)."""
        if depth_network is None:
            return site_depth_r, site_depth_s

        def observed_wba(site_depth, determined, weight):  # a completion network's input; 0 = unknown
            known = (weight > 0) & determined[:n_dense].reshape(height, width)
            return jnp.where(known, site_depth[:n_dense].reshape(height, width), 0.0), jnp.where(known, weight, 0.0)

        depth_r, depth_s = network_depths(depth_network, T, K_r, K_s,
                                          observed_wba(site_depth_r, determined_r, forward.weight),
                                          observed_wba(site_depth_s, determined_s, backward.weight))

        def at_sites(depth, sites):
            extra_depth, inside = bilinear_sample(depth, sites[0][n_dense:])
            return jnp.concatenate([depth.reshape(-1), jnp.where(inside, extra_depth, 0.0)])

        return at_sites(depth_r, sites_r), at_sites(depth_s, sites_s)

    def one_round(carry, _):
        T, K_r, K_s, site_depth_r, site_depth_s, _, _ = carry
        referee_r, referee_s = referee_depths(*carry)
        refine = partial(refine_sites, to_size=(height, width), sigma=refinement.rbf_sigma, alpha=refinement.flow_mix)
        refined_r = (sites_r[0], *refine(T, K_r, K_s, *sites_r, referee_r))
        refined_s = (sites_s[0], *refine(se3_inverse(T), K_s, K_r, *sites_s, referee_s))
        solution, record, observed = _solve_round(T, refined_r, refined_s, site_depth_r, site_depth_s, K_r, K_s,
                                                  focal_prior, wba, (forward.weight.shape, backward.weight.shape))
        return carry_of(solution), (record, last_of(solution), observed)

    def carry_of(solution):
        """What the next round starts from."""
        return (solution.T, solution.K_r, solution.K_s, solution.depth_r, solution.depth_s,
                solution.depth_determined_r, solution.depth_determined_s)

    def last_of(solution):
        """What the result keeps of the last round only."""
        return solution.parallax_ok, solution.uncertainty, solution.K_r, solution.K_s, solution.focal_observed

    start = first.solution
    (T, _, _, site_depth_r, site_depth_s, determined_r, determined_s), (history, last, (observed_r, observed_s)) = (
        jax.lax.scan(one_round, carry_of(start), None, length=refinement.iterations))
    prepend_first = lambda a, b: jnp.concatenate([a[None], b])  # noqa: E731
    history = jax.tree_util.tree_map(prepend_first, first.record, history)
    parallax, uncertainty, K_r, K_s, focal_observed = jax.tree_util.tree_map(lambda a, b: prepend_first(a, b)[-1],
                                                                             last_of(start), last)
    observed_r = jnp.concatenate([first.observed_r[None], observed_r])
    observed_s = jnp.concatenate([first.observed_s[None], observed_s])
    known_r = jnp.any(observed_r, axis=0) & determined_r[:n_dense]
    known_s = jnp.any(observed_s, axis=0) & determined_s[:n_dense]
    depth_r = jnp.where(known_r, site_depth_r[:n_dense], 0.0).reshape(height, width)
    depth_s = jnp.where(known_s, site_depth_s[:n_dense], 0.0).reshape(height, width)
    return RefinedGeometry(T, depth_r, depth_s, parallax, uncertainty, K_r, K_s, focal_observed, history)


@partial(solver_jit, static_argnames=("refinement", "wba", "depth_start"))
def bundle_adjust_and_refine(T_init: jax.Array, forward: DirectionSites, backward: DirectionSites, K_r: jax.Array,
                             K_s: jax.Array, refinement: RefinementConfig, wba: WBAConfig, depth_start: str = "both",
                             depth_network: DepthNetworkInputs | None = None) -> RefinedGeometry:
    """WBA, then ``refinement.iterations`` rounds of induced-flow refinement and WBA.

    :func:`first_bundle_adjustment`, then :func:`refinement_rounds`; each can be called,
    and compiled, on its own (``benchmarks/pipeline_speed.py`` times them so).

    Args:
      T_init: ``(4, 4)`` initial pose (RANSAC).
      forward, backward: the reference-to-source and source-to-reference evidence; the
        extra sites' count ``M`` may be 0.
      K_r, K_s: ``(3, 3)`` intrinsics; where ``wba.calibration`` makes the focal lengths
        unknown, the start, and the centre of every round's focal prior.
      refinement: rounds, referee depth, RBF width and flow mix.
      wba: the bundle adjustment of every round.
      depth_start: "both", "triangulated" or "ones" (module docstring).
      depth_network: the depth network and the two images; needed (and used) when
        ``refinement.depth`` is "network" or "completed".
    """
    first = first_bundle_adjustment(T_init, forward, backward, K_r, K_s, wba, depth_start)
    return refinement_rounds(first, forward, backward, K_r, K_s, refinement, wba, depth_network)
