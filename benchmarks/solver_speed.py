"""Speed of the two-view weighted bundle adjustment against generic least-squares peers.

Times, after jit compilation, 10 iterations of the bidirectional WBA (``solve_wba_dense``,
default :class:`~dtvsfm_jax.wba.WBAConfig`, float32) on synthetic flow at 160x120,
320x240 and 640x480 (batch 1) and batches of 1, 4 and 16 at 160x120 (``jax.vmap``). Every
program is compiled with the options of :mod:`solvers.compilation` (the library's own
jitted entry points use them; on the CPU they let XLA vectorise the reductions); one
extra row repeats 640x480 with XLA's default options (``compiler_options: {}``).

Peers, in the same process, on the same objective (same residuals, weights and gauge
prior), at 160x120 unless stated:

* optimistix's Gauss-Newton, Dogleg and Levenberg-Marquardt with a matrix-free linear
  solve (``lineax.Normal(lineax.CG)``, same compiler options; float64 and Jacobi-scaled
  variables, see :func:`run_optimistix`), each run with ``max_steps`` climbing a ladder
  (3, 10, 30, 100, 300) until its final cost is within 0.1% of ours
  (``reached_target``) or a time budget runs out: the comparison at equal cost;
* ``scipy.optimize.least_squares`` (trust-region reflective, ``lsmr``, finite
  differences with the sparse Jacobian pattern, float64) for 10 evaluations;
* jaxls (brentyi/jaxls, :mod:`jaxls_peer`), at 160x120 and 320x240, float32 and float64:
  its Levenberg-Marquardt (default trust region and early termination) with the depths
  eliminated by the Schur complement and the reduced 6x6 pose system factored densely
  (``dense_cholesky``), forward-mode autodiff Jacobians, from our start;
  ``max_iterations`` climbs a ladder as the optimistix rows do, to our cost at that size.
  Compiled with our options plus XLA:CPU's YNNPACK fusions off (about ten times faster
  for jaxls, see :func:`jaxls_compiler_options`), and ours is timed again with the same
  options beside it: ``ours_speedup`` is the jaxls median over that row's,
  ``ours_default_speedup`` over our default row's. jaxls' cost is first checked to equal
  ours on a tiny problem. jaxls is no dependency of the project: install it with
  ``pip install ../shared/peers/jaxls`` where that snapshot exists; without it the
  benchmark prints one ``{"solver": "jaxls", "skipped": ...}`` row.

The memory floor: the bandwidth of a streaming kernel on this machine, the bytes any
solver must move per iteration at 640x480 (:data:`FLOOR_BYTES_PER_SITE`), and ours per
iteration from pairs of adjacent 10- and 1-iteration solves (:func:`memory_floor`) with
the convergence test off
(:data:`FLOOR_SOLVER`): the default solve converges after about six iterations and its
later iterations do no work, so only a solve whose every iteration is a full one (a
trial, and where it is rejected the reduced system at the kept point) measures an
iteration.

Last, the backward pass (gradient of a scalar of the solution with respect to flow and
weights, implicit and unrolled adjoints) at 640x480. Backward rows time the whole
value-and-gradient call; ``backward_only_ms`` subtracts the forward median.

    python benchmarks/solver_speed.py --json PATH [--quick] [--only jaxls]

``--quick`` runs fewer repetitions, a shorter optimistix ladder (3, 10, 30, 100), the jaxls
rows at 160x120 only with the ladder (10, 30), and skips 640x480's unrolled backward and
the batch of 16.
``--only jaxls`` runs ours and the jaxls rows alone (at the jaxls rows' sizes). Output: JSON
with the command, the configuration and a list ``cases`` (keys ``solver``, ``height``,
``width``, ``batch``, ``iters``, ``direction``, ``adjoint``, ``median_ms``, ``compile_s``,
``final_cost``, ``peak_rss_mb``, and ``median_cpu_ms``, the process CPU time per call,
for the JAX solvers; the jaxls rows add ``dtype``, ``jaxls_config``, ``max_steps``,
``reached_target``, ``compiler_options``, ``analyze_s`` and the two speedups), also
printed one line per case.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import resource
import sys
import time

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import scipy.optimize
import scipy.sparse

from dtvsfm_jax.geometry import induced_flow, pixel_grid
from dtvsfm_jax.wba import WBA_SOLVER, WBAConfig, solve_wba_dense, wba_prior, wba_problem
from solvers import Implicit, PoseAndExtras, Unrolled
from solvers.compilation import compiler_options
from solvers.lie import se3_exp, se3_inverse

ITERATIONS = 10
#: The adjoints of the backward rows, by the name the JSON reports.
ADJOINTS = {"implicit": Implicit(), "unrolled": Unrolled()}


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def synthetic_pair(height, width, seed=0, dtype=jnp.float32):
    """Smooth depths, a known pose, induced flow both ways plus 0.5 px noise, random weights."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width] / np.array([height, width])[:, None, None]
    depth = 3.0 + 0.4 * np.cos(2 * np.pi * (0.7 * x + 0.3 * y)) + 0.3 * np.sin(2 * np.pi * (0.4 * x - 0.9 * y))
    depth = jnp.asarray(depth, dtype)
    K = jnp.asarray([[0.9 * width, 0, width / 2], [0, 0.9 * width, height / 2], [0, 0, 1]], dtype)
    T = se3_exp(jnp.asarray([0.5, -0.15, 0.08, 0.04, -0.06, 0.02], dtype))
    T = T.at[:3, 3].divide(jnp.linalg.norm(T[:3, 3]))
    flow_r, _ = induced_flow(T, K, K, depth)
    flow_s, _ = induced_flow(se3_inverse(T), K, K, depth)
    noise = lambda: jnp.asarray(0.5 * rng.normal(size=(height, width, 2)), dtype)  # noqa: E731
    weights = lambda: jnp.asarray(rng.uniform(0.2, 1.0, (height, width)), dtype)  # noqa: E731
    T_init = se3_exp(jnp.asarray([0.05, 0.04, -0.03, 0.01, 0.015, -0.01], dtype)) @ T
    return dict(T_init=T_init, flow_r=flow_r + noise(), flow_s=flow_s + noise(), weight_r=weights(),
                weight_s=weights(), K=K)


#: Short cases repeat until their timed calls add up to at least this long (seconds).
MIN_TIMED_S = 1.0


def timed(fn, args, repeats):
    """``(median_ms, compile_s, output, median_cpu_ms)``: the first call compiles, the rest are timed.

    At least ``repeats`` timed calls, more for short calls (until :data:`MIN_TIMED_S`),
    so that the median of a millisecond case is not a handful of samples.
    ``median_cpu_ms`` is this process's CPU time (all threads) per call, a figure less
    disturbed than wall time when the machine is shared.
    """
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - start
    times, cpu_times = [], []
    while len(times) < repeats or sum(times) < MIN_TIMED_S:
        start, cpu_start = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
        cpu_times.append(time.process_time() - cpu_start)
    return 1000.0 * float(np.median(times)), compile_s, out, 1000.0 * float(np.median(cpu_times))


def case(solver, height, width, batch, direction, median_ms, compile_s, final_cost, adjoint=None, iters=ITERATIONS,
         **extra):
    row = dict(solver=solver, height=height, width=width, batch=batch, iters=iters, direction=direction,
               adjoint=adjoint, median_ms=round(median_ms, 3), compile_s=round(compile_s, 3),
               final_cost=float(final_cost), peak_rss_mb=round(peak_rss_mb(), 1), **extra)
    print(json.dumps(row), flush=True)
    return row


def wba_call(config):
    def call(T_init, flow_r, flow_s, weight_r, weight_s, K):
        return solve_wba_dense(T_init, flow_r, flow_s, weight_r, weight_s, K, K, config=config)
    return call


def pair_args(pair):
    return (pair["T_init"], pair["flow_r"], pair["flow_s"], pair["weight_r"], pair["weight_s"], pair["K"])


def objective_data(pair, dtype):
    """The WBA objective's data: ``(T0, K, sites, weights, prior, problem)``.

    ``T0`` the start ``T_init`` scaled to ``|t| = 1``; ``sites`` and ``weights`` one entry
    per direction (forward, backward), flat ``(px, py, qx, qy)`` and ``w``; ``prior``
    the priors' data (:class:`dtvsfm_jax.wba.WBAPrior`: known intrinsics, the gauge prior alone); ``problem`` the :func:`wba_problem` whose residuals and
    prior define the objective.
    """
    height, width = pair["flow_r"].shape[:2]
    K = pair["K"].astype(dtype)
    T0 = pair["T_init"].astype(dtype)
    T0 = T0.at[:3, 3].divide(jnp.linalg.norm(T0[:3, 3]))
    grid = pixel_grid(height, width, dtype).reshape(-1, 2)
    sites = [(grid[:, 0], grid[:, 1], grid[:, 0] + f.reshape(-1, 2)[:, 0].astype(dtype),
              grid[:, 1] + f.reshape(-1, 2)[:, 1].astype(dtype)) for f in (pair["flow_r"], pair["flow_s"])]
    weights = [w.ravel().astype(dtype) for w in (pair["weight_r"], pair["weight_s"])]
    return T0, K, sites, weights, wba_prior(*weights, K, K, WBAConfig()), wba_problem(WBAConfig())


def objective_pieces(pair, dtype):
    """The WBA residual vector ``y -> sqrt(w) r`` (plus the gauge prior) for generic solvers.

    ``y = (xi, depth_r, depth_s)`` with pose ``exp(xi) T0``, the unit-translation start.
    """
    height, width = pair["flow_r"].shape[:2]
    T0, K, sites, weights, prior, problem = objective_data(pair, dtype)

    def residuals(y, args=None):
        xi, depth_r, depth_s = y
        g = PoseAndExtras(se3_exp(xi) @ T0, jnp.zeros((0,), dtype))
        out = []
        for fn, d, s, w in zip(problem.residual_fns, (depth_r, depth_s), sites, weights):
            r = jax.vmap(fn, in_axes=(None, 0, 0, None))(g, d, s, (K, K))
            out.append((jnp.sqrt(w)[:, None] * r).ravel())
        return jnp.concatenate(out + [problem.prior_fn(g, prior)])

    n = height * width
    y0 = (jnp.zeros(6, dtype), jnp.ones(n, dtype), jnp.ones(n, dtype))
    return residuals, y0


#: :data:`WBA_SOLVER` with its convergence test off (no accepted step meets ``rtol`` or
#: ``xtol`` below zero), for the per-iteration time of the memory-floor row.
FLOOR_SOLVER = dataclasses.replace(WBA_SOLVER, rtol=-1.0, xtol=-1.0)


def run_ours(pair, batch, repeats, options=None, iterations=ITERATIONS, solver=WBA_SOLVER):
    """Our solver; ``options`` are the XLA compiler options (default: :mod:`solvers.compilation`'s)."""
    height, width = pair["flow_r"].shape[:2]
    options = compiler_options() if options is None else options
    call = wba_call(WBAConfig(solver=dataclasses.replace(solver, max_iterations=iterations)))
    if batch == 1:
        fn, args = jax.jit(call, compiler_options=options), pair_args(pair)
    else:
        fn = jax.jit(jax.vmap(call), compiler_options=options)
        args = tuple(jnp.broadcast_to(a, (batch,) + a.shape) for a in pair_args(pair))
    median_ms, compile_s, out, cpu_ms = timed(fn, args, repeats)
    extra = {} if solver is WBA_SOLVER else {"convergence_test": "off"}
    return case("ours", height, width, batch, "forward", median_ms, compile_s, jnp.max(out.cost), iters=iterations,
                median_cpu_ms=round(cpu_ms, 3), compiler_options=options, **extra), median_ms


#: Bytes per site, direction and iteration that any solver must move: read the site
#: ``(px, py, qx, qy)``, its weight and depth, write the depth (float32).
FLOOR_BYTES_PER_SITE = 4 * (4 + 1 + 1 + 1)


#: Pairs of adjacent 10- and 1-iteration solves behind the per-iteration time of the floor row.
FLOOR_PAIRS = 40


def memory_floor(pair, repeats, ms_10, ms_1):
    """The memory-bandwidth floor of one iteration at ``pair``'s size, and ours per iteration.

    Bandwidth: a jitted ``2 x + 1`` over 64 MiB of float32 (read once, written once).
    Ours per iteration, both solves with :data:`FLOOR_SOLVER`:

    * ``ours_ms_per_iteration``: the median over :data:`FLOOR_PAIRS` pairs of adjacent
      calls of ``(t(10 iterations) - t(1 iteration)) / 9``, with its quartiles
      (``ours_ms_per_iteration_quartiles``): the two calls of a pair see the same state of
      a shared machine, whose load moves a whole solve by more than the difference;
    * ``ours_ms_per_iteration_from_medians``: ``(ms_10 - ms_1) / 9`` from the two rows'
      medians (the earlier estimate).
    """
    height, width = pair["flow_r"].shape[:2]
    x = jnp.ones(16 * 2**20, jnp.float32)
    stream_ms, _, _, _ = timed(jax.jit(lambda v: 2.0 * v + 1.0), (x,), repeats)
    bandwidth = 2 * x.nbytes / (stream_ms / 1000.0)
    floor_bytes = 2 * height * width * FLOOR_BYTES_PER_SITE
    solves = [jax.jit(wba_call(WBAConfig(solver=dataclasses.replace(FLOOR_SOLVER, max_iterations=k))),
                      compiler_options=compiler_options()) for k in (ITERATIONS, 1)]
    args = pair_args(pair)
    for solve in solves:
        jax.block_until_ready(solve(*args))
    per_iteration = []
    for _ in range(FLOOR_PAIRS):
        times = []
        for solve in solves:
            start = time.perf_counter()
            jax.block_until_ready(solve(*args))
            times.append(1000.0 * (time.perf_counter() - start))
        per_iteration.append((times[0] - times[1]) / (ITERATIONS - 1))
    quartiles = np.percentile(per_iteration, [25, 50, 75])
    row = dict(solver="memory_floor", height=height, width=width, bandwidth_gb_s=round(bandwidth / 1e9, 2),
               floor_bytes_per_iteration=floor_bytes, floor_ms_per_iteration=round(1000.0 * floor_bytes / bandwidth, 3),
               ours_ms_per_iteration=round(float(quartiles[1]), 3),
               ours_ms_per_iteration_quartiles=[round(float(q), 3) for q in quartiles[[0, 2]]],
               ours_ms_per_iteration_from_medians=round((ms_10 - ms_1) / (ITERATIONS - 1), 3))
    print(json.dumps(row), flush=True)
    return row


@contextlib.contextmanager
def float64():
    """JAX with 64-bit types enabled inside the block (the float64 peers)."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", previous)


def jacobi_scaling(residuals, y0):
    """``1 / sqrt(diag(J^T J))`` at ``y0`` per variable block ``(pose, depth_r, depth_s)``.

    The pose columns come from six JVPs; every residual row sees one depth only, so one
    JVP with a tangent of ones per depth group gives each depth column's two entries.
    """
    n = y0[1].shape[0]
    zeros = tuple(jnp.zeros_like(a) for a in y0)

    def jvp(tangent):
        return jax.jvp(residuals, (y0,), (tangent,))[1]

    diag_p = jnp.stack([jnp.sum(jvp((jnp.eye(6, dtype=y0[0].dtype)[k], zeros[1], zeros[2])) ** 2) for k in range(6)])
    rows_r = jvp((zeros[0], jnp.ones_like(y0[1]), zeros[2]))[:4 * n].reshape(2, n, 2)[0]
    rows_s = jvp((zeros[0], zeros[1], jnp.ones_like(y0[2])))[:4 * n].reshape(2, n, 2)[1]
    diags = (diag_p, jnp.sum(rows_r**2, axis=-1), jnp.sum(rows_s**2, axis=-1))
    return tuple(jax.lax.rsqrt(jnp.maximum(d, 1e-12 * jnp.max(d))) for d in diags)


#: optimistix solvers of the peer rows, each with a matrix-free CG on the normal equations.
OPTIMISTIX_SOLVERS = {
    "GaussNewton": lambda cg: optx.GaussNewton(rtol=1e-8, atol=1e-8, linear_solver=cg),
    "Dogleg": lambda cg: optx.Dogleg(rtol=1e-8, atol=1e-8, linear_solver=cg),
    "LevenbergMarquardt": lambda cg: optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8, linear_solver=cg),
}


def run_optimistix(pair, repeats, solver_name, max_steps):
    """An optimistix solver on the same objective, at most ``max_steps`` steps.

    float64, and the variables scaled by :func:`jacobi_scaling` (``y = y0 + D z``): in
    float32, or unscaled, lineax's CG breaks down on this problem (non-finite output or
    its step limit after the first step, so the solve stops where it started). CG on the
    normal equations with ``rtol = atol = 1e-3``, at most 200 CG steps. Same compiler
    options as ours; the scaling is computed outside the timed call.
    """
    height, width = pair["flow_r"].shape[:2]
    with float64():
        residuals, y0 = objective_pieces(jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), pair),
                                         jnp.float64)
        scale = jacobi_scaling(residuals, y0)

        def scaled_residuals(z, args=None):
            return residuals(tuple(a + d * b for a, d, b in zip(y0, scale, z)))

        cg = lx.Normal(lx.CG(rtol=1e-3, atol=1e-3, max_steps=200))
        solver = OPTIMISTIX_SOLVERS[solver_name](cg)

        def solve(z):
            sol = optx.least_squares(scaled_residuals, solver, z, max_steps=max_steps, throw=False)
            r = scaled_residuals(sol.value)
            return 0.5 * jnp.sum(r * r), sol.stats["num_steps"]

        z0 = tuple(jnp.zeros_like(a) for a in y0)
        median_ms, compile_s, (cost, steps), cpu_ms = timed(jax.jit(solve, compiler_options=compiler_options()),
                                                            (z0,), repeats)
    return case("optimistix", height, width, 1, "forward", median_ms, compile_s, cost, iters=int(steps),
                median_cpu_ms=round(cpu_ms, 3), optimistix_solver=solver_name, dtype="float64",
                linear_solver="lineax.Normal(lineax.CG(rtol=1e-3, atol=1e-3, max_steps=200))", max_steps=max_steps)


def climb_to_cost(run_row, step_ladder, target_cost, budget_s):
    """Rows of ``run_row(max_steps)`` with ``max_steps`` climbing ``step_ladder`` until the cost is within 0.1% of ours.

    The last row reached ``target_cost`` unless the ladder or the time budget
    (``budget_s``) ran out first (each row says ``reached_target``).
    """
    rows, start = [], time.perf_counter()
    for max_steps in step_ladder:
        row = run_row(max_steps)
        row["reached_target"] = bool(row["final_cost"] <= target_cost * (1.0 + 1e-3))
        rows.append(row)
        if row["reached_target"] or time.perf_counter() - start > budget_s:
            break
    return rows


def optimistix_to_equal_cost(pair, repeats, target_cost, step_ladder, budget_s):
    """Each optimistix solver climbing ``step_ladder`` (:func:`climb_to_cost`, ``budget_s`` per solver)."""
    rows = []
    for solver_name in OPTIMISTIX_SOLVERS:
        rows += climb_to_cost(lambda max_steps: run_optimistix(pair, repeats, solver_name, max_steps), step_ladder,
                              target_cost, budget_s)
    return rows


def run_scipy(pair, repeats):
    height, width = pair["flow_r"].shape[:2]
    with float64():
        residuals, y0 = objective_pieces(jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), pair),
                                         jnp.float64)
        n = height * width
        fun = jax.jit(lambda v: residuals((v[:6], v[6:6 + n], v[6 + n:])))
        v0 = np.concatenate([np.asarray(a) for a in y0])
        # residual rows: forward site i -> rows 2i, 2i+1 (pose, depth_r[i]); backward likewise; prior row
        rows = np.arange(4 * n)
        depth_cols = 6 + np.repeat(np.arange(2 * n), 2)
        pattern = scipy.sparse.lil_matrix((4 * n + 1, 6 + 2 * n), dtype=np.int8)
        pattern[:, :6] = 1
        pattern[rows, depth_cols] = 1
        pattern = pattern.tocsr()
        f = lambda v: np.asarray(fun(jnp.asarray(v)))  # noqa: E731
        f(v0)  # compile the residual function
        times, result = [], None
        for _ in range(max(1, repeats // 2)):
            start = time.perf_counter()
            result = scipy.optimize.least_squares(f, v0, jac_sparsity=pattern, method="trf", tr_solver="lsmr",
                                                  max_nfev=ITERATIONS, x_scale="jac")
            times.append(time.perf_counter() - start)
    return case("scipy", height, width, 1, "forward", 1000.0 * float(np.median(times)), 0.0, result.cost,
                method="trf+lsmr, jac_sparsity", nfev=int(result.nfev))


#: How to install jaxls (from the repository root, where the snapshot of brentyi/jaxls lies beside it).
JAXLS_INSTALL = "pip install ../shared/peers/jaxls"
#: The sizes (height, width) of the jaxls rows (``--quick``: the first alone).
JAXLS_SIZES = ((120, 160), (240, 320))
#: jaxls' linear solver of the peer rows (with the depths eliminated by the Schur complement).
JAXLS_LINEAR_SOLVER = "dense_cholesky"
#: The XLA option that turns XLA:CPU's YNNPACK fusions off (an empty list of fusion types).
YNN_FUSIONS_OFF = {"xla_cpu_experimental_ynn_fusion_type": ""}


def jaxls_unavailable():
    """Why the jaxls rows cannot run: ``None`` where jaxls is importable, else the note to print."""
    try:
        import jaxls  # noqa: F401
    except ImportError as error:
        return f"jaxls is not importable ({error}); install it with {JAXLS_INSTALL}"
    return None


def jaxls_compiler_options():
    """Ours plus :data:`YNN_FUSIONS_OFF` on the CPU (where this XLA knows that option), for jaxls and ours alike.

    With XLA:CPU's YNNPACK fusions, jaxls' per-cost Jacobians (jaxlie's batched
    quaternion products, differentiated for every site) take most of its time and the
    solve is about ten times slower; the jaxls rows therefore run without them, and ours
    is timed again with the same options beside them.
    """
    options = compiler_options()
    if not options:
        return options
    trial = {**options, **YNN_FUSIONS_OFF}
    try:
        jax.jit(lambda x: x + 1.0, compiler_options=trial).lower(1.0).compile()
    except RuntimeError:  # an XLA without that option
        return options
    return trial


def jaxls_objective_mismatch():
    """``None`` if jaxls' cost equals ours on a tiny problem (float64), else what differs.

    Compared at the start (``T0``, depths one) and at a point with random depths in
    ``[1, 3]`` (which a mix-up of the sites' depth ids would change).
    """
    import jaxls_peer

    with float64():
        pair = synthetic_pair(6, 8, seed=1, dtype=jnp.float64)
        residuals, y0 = objective_pieces(pair, jnp.float64)
        T0, K, sites, weights, prior, problem = objective_data(pair, jnp.float64)
        analyzed = jaxls_peer.jaxls_problem(K, sites, weights, prior, problem)
        depths = jnp.asarray(np.random.default_rng(0).uniform(1.0, 3.0, (2, y0[1].shape[0])))
        for label, y in (("start", y0), ("random depths", (y0[0], depths[0], depths[1]))):
            ours = 0.5 * float(jnp.sum(residuals(y) ** 2))
            theirs = float(jaxls_peer.cost(analyzed, jaxls_peer.values_at(T0, y[1], y[2])))
            if not abs(theirs - ours) <= 1e-9 * ours:
                return f"jaxls cost {theirs!r} != ours {ours!r} at the {label} of an 8x6 problem"
    return None


def run_jaxls(pair, repeats, dtype, max_iterations, options, ours_ms, ours_default_ms):
    """jaxls' Levenberg-Marquardt on the same objective (:mod:`jaxls_peer`), at most ``max_iterations`` steps.

    From our start (``T0``, depths one), the depths eliminated by the Schur complement
    and the reduced 6x6 system factored densely (:data:`JAXLS_LINEAR_SOLVER`), in
    ``dtype``, compiled with ``options``. ``analyze`` (jaxls' host-side sparsity
    analysis, ``analyze_s``) runs outside the timed call. ``final_cost`` is jaxls'
    ``1/2 sum r^2`` at its solution. ``ours_speedup`` is its median over ``ours_ms``
    (ours with the same options), ``ours_default_speedup`` over ``ours_default_ms``.
    """
    import jaxls_peer

    height, width = pair["flow_r"].shape[:2]
    with float64() if dtype == jnp.float64 else contextlib.nullcontext():
        T0, K, sites, weights, prior, problem = objective_data(
            jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), pair), dtype)
        start = time.perf_counter()
        analyzed = jaxls_peer.jaxls_problem(K, sites, weights, prior, problem)
        analyze_s = time.perf_counter() - start
        n = height * width
        initial = jaxls_peer.values_at(T0, jnp.ones(n, dtype), jnp.ones(n, dtype))
        solve = jax.jit(jaxls_peer.solve_fn(JAXLS_LINEAR_SOLVER, max_iterations), compiler_options=options)
        median_ms, compile_s, (values, iterations), cpu_ms = timed(solve, (analyzed, initial), repeats)
        final_cost = jaxls_peer.cost(analyzed, values)
    config = (f"Levenberg-Marquardt (TrustRegionConfig defaults), Schur elimination of the depths, "
              f"{JAXLS_LINEAR_SOLVER} on the reduced 6x6 pose system, jac_mode={jaxls_peer.JAC_MODE}, "
              f"TerminationConfig(max_iterations={max_iterations}) with its default early termination")
    return case("jaxls", height, width, 1, "forward", median_ms, compile_s, final_cost, iters=int(iterations),
                median_cpu_ms=round(cpu_ms, 3), dtype=jnp.dtype(dtype).name, jaxls_config=config,
                max_steps=max_iterations, compiler_options=options, analyze_s=round(analyze_s, 3),
                ours_speedup=round(median_ms / ours_ms, 2), ours_default_speedup=round(median_ms / ours_default_ms, 2))


def ours_default_row(cases, height, width):
    """Our row at that size with the defaults (batch 1, :data:`ITERATIONS`, the library's compiler options)."""
    return next(row for row in cases if row["solver"] == "ours" and row["direction"] == "forward"
                and row["batch"] == 1 and row["iters"] == ITERATIONS and row["compiler_options"] == compiler_options()
                and (row["height"], row["width"]) == (height, width))


def jaxls_to_equal_cost(pairs, cases, repeats, quick):
    """The jaxls rows at the sizes of ``pairs``, and ours with their compiler options.

    Per size: ours compiled with :func:`jaxls_compiler_options` (``repeats``), then
    jaxls in float32 and float64, each climbing a ladder (:func:`climb_to_cost`; the
    optimistix ladder, 600 s per ladder; ``quick``: (10, 30), 120 s) to our default
    row's cost there (``cases`` holds those rows, :func:`ours_default_row`).
    Where jaxls is not importable, or its objective is not ours
    (:func:`jaxls_objective_mismatch`), one note row instead.
    """
    reason = jaxls_unavailable()
    if reason is None:
        import jaxls_peer

        jaxls_peer.quiet()
        reason = jaxls_objective_mismatch()
    if reason is not None:
        note = dict(solver="jaxls", skipped=reason)
        print(json.dumps(note), flush=True)
        return [note]
    options = jaxls_compiler_options()
    ladder, budget_s = ((10, 30), 120.0) if quick else ((3, 10, 30, 100, 300), 600.0)
    rows = []
    for size in pairs:
        ours = ours_default_row(cases, *size)
        row, ours_ms = run_ours(pairs[size], 1, repeats, options=options)
        rows.append(row)
        for dtype in (jnp.float32, jnp.float64):
            rows += climb_to_cost(lambda k: run_jaxls(pairs[size], 1 if quick else 2, dtype, k, options, ours_ms,
                                                      ours["median_ms"]), ladder, ours["final_cost"], budget_s)
    return rows


def run_backward(pair, adjoint, forward_ms, repeats):
    height, width = pair["flow_r"].shape[:2]
    config = WBAConfig(solver=dataclasses.replace(WBA_SOLVER, max_iterations=ITERATIONS), adjoint=ADJOINTS[adjoint])
    call = wba_call(config)

    def loss(flow_r, weight_r, T_init, flow_s, weight_s, K):
        out = call(T_init, flow_r, flow_s, weight_r, weight_s, K)
        return jnp.sum(out.T[:3, :]) + jnp.mean(out.depth_r), out.cost

    fn = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True), compiler_options=compiler_options())
    p = pair
    median_ms, compile_s, ((_, cost), _), cpu_ms = timed(fn, (p["flow_r"], p["weight_r"], p["T_init"], p["flow_s"],
                                                              p["weight_s"], p["K"]), repeats)
    return case("ours", height, width, 1, "backward", median_ms, compile_s, cost, adjoint=adjoint,
                backward_only_ms=round(median_ms - forward_ms, 3), median_cpu_ms=round(cpu_ms, 3))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, help="where to write the results")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions and cases (about a minute)")
    parser.add_argument("--only", choices=("jaxls",),
                        help="only ours and the jaxls rows, at 160x120 and 320x240 (with --quick: 160x120)")
    args = parser.parse_args(argv)
    repeats = 3 if args.quick else 10
    jaxls_sizes = JAXLS_SIZES[:1] if args.quick else JAXLS_SIZES
    if args.only == "jaxls":
        pairs = {size: synthetic_pair(*size) for size in jaxls_sizes}
        cases = [run_ours(pair, 1, repeats)[0] for pair in pairs.values()]
        return write_report(args, cases + jaxls_to_equal_cost(pairs, cases, repeats, args.quick))
    cases = []
    pairs = {size: synthetic_pair(*size) for size in ((120, 160), (240, 320), (480, 640))}
    forward_ms = {}
    for size, pair in pairs.items():
        row, forward_ms[size] = run_ours(pair, 1, repeats)
        cases.append(row)
    cases.append(run_ours(pairs[(480, 640)], 1, repeats, options={})[0])
    full_iterations, ms_10 = run_ours(pairs[(480, 640)], 1, repeats, solver=FLOOR_SOLVER)
    one_iteration, ms_1 = run_ours(pairs[(480, 640)], 1, repeats, iterations=1, solver=FLOOR_SOLVER)
    cases += [full_iterations, one_iteration, memory_floor(pairs[(480, 640)], repeats, ms_10, ms_1)]
    for batch in ((4,) if args.quick else (4, 16)):
        cases.append(run_ours(pairs[(120, 160)], batch, repeats)[0])
    ours_small_cost = cases[0]["final_cost"]  # ours at 160x120, batch 1
    ladder = (3, 10, 30, 100) if args.quick else (3, 10, 30, 100, 300)
    cases += optimistix_to_equal_cost(pairs[(120, 160)], 1 if args.quick else 2, ours_small_cost, ladder,
                                      budget_s=120.0 if args.quick else 1200.0)
    cases.append(run_scipy(pairs[(120, 160)], repeats))
    cases += jaxls_to_equal_cost({size: pairs[size] for size in jaxls_sizes}, cases, repeats, args.quick)
    for adjoint in (("implicit",) if args.quick else ("implicit", "unrolled")):
        cases.append(run_backward(pairs[(480, 640)], adjoint, forward_ms[(480, 640)], repeats))
    return write_report(args, cases)


def write_report(args, cases):
    report = dict(command=" ".join([sys.executable.rsplit("/", 1)[-1], *sys.argv]), quick=args.quick, only=args.only,
                  config=dict(iterations=ITERATIONS, dtype="float32", wba=repr(WBAConfig())),
                  device=str(jax.devices()[0]), cases=cases)
    with open(args.json, "w") as handle:
        json.dump(report, handle, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
