"""Levenberg-Marquardt (and plain Gauss-Newton) on a :class:`StructuredProblem`.

One iteration at ``x`` with damping ``lambda``, the damped Gauss-Newton step
``(H + lambda D) dx = -g`` (:mod:`solvers.arrowhead`, Schur-reduced):

1. trial: the globals' part ``dp`` of the step is already known (from the previous
   iteration, or from ``init``); :meth:`StructuredProblem.trial` back-substitutes the
   locals' part ``dd``, moves to ``x' = x (+) (dp, dd)``, evaluates ``f(x')`` and
   linearises there, returning the next ``dp'`` at ``x'`` for the damping that follows an
   accepted step;
2. step acceptance: with adaptive damping the step is accepted when ``f(x')`` is finite
   and ``f(x') <= f(x)``, and then ``lambda <- max(lambda * decrease, min_damping)`` and
   ``dp <- dp'``; otherwise ``x`` is kept, ``lambda <- min(lambda * increase,
   max_damping)`` and ``dp`` is recomputed at ``x`` for the new ``lambda``
   (:meth:`StructuredProblem.global_step`, a ``lax.cond`` branch taken only on
   rejection). Without adaptive damping (Gauss-Newton) every finite step is taken and
   ``lambda`` stays at ``initial_damping``.

So an accepted iteration linearises once, at the trial point, and a problem with a fused
trial (the two-view bundle adjustment's closed form) passes over its sites once or twice
per iteration. A step from a state that has converged, or has nothing to solve, changes
only the iteration count and the cost history and does no work (a ``lax.cond``): in
``LoopMode.FIXED`` the iterations after convergence are free. (Under ``vmap`` a
``lax.cond`` runs both branches.)

Convergence test after an accepted step: ``f(x) - f(x') <= rtol * f(x)``, or
``f(x') <= atol``, or a small step, ``max |dp| <= xtol`` and ``|d'_i - d_i| <= xtol (1 +
|d_i|)`` for every site (``xtol = None``: the square root of the dtype's machine epsilon).

The solver has optimistix's shape: an immutable :class:`LMState` pytree and the methods
``init`` / ``step`` / ``terminate`` / ``postprocess``; ``run`` drives them with
``lax.scan`` for ``LoopMode.FIXED`` (exactly ``max_iterations`` steps) or ``lax.while_loop``
for ``LoopMode.TOLERANCE`` (stop at convergence or after ``max_iterations``). Reverse-mode
differentiation through the loop (the unrolled adjoint) needs a scan, so for
``LoopMode.TOLERANCE`` with ``differentiable=True`` the loop is a scan of
``max_iterations`` steps that freezes the state once converged.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp

from solvers.status import Status
from solvers.structured_problem import ProblemData, StructuredProblem, Trial, Variables


class LMState(NamedTuple):
    """Immutable iteration state."""

    x: Variables
    cost: jax.Array  # f(x), a scalar
    damping: jax.Array  # lambda, a scalar
    step: jax.Array  # (P,), the globals' part of the damped step at (x, damping)
    iteration: jax.Array  # int32, steps taken
    cost_history: jax.Array  # (max_iterations + 1,), entry k = cost after step k
    status: jax.Array  # int32, a Status code


class Solution(NamedTuple):
    """What a solve returns (all arrays; ``status`` an ``int32`` :class:`Status` code)."""

    x: Variables
    cost: jax.Array  # f(x), a scalar
    cost_history: jax.Array  # (max_iterations + 1,), entry k = cost after step k (the last repeated)
    iterations: jax.Array  # int32, steps taken
    status: jax.Array  # int32, a Status code


def _select(pred, a, b):
    """``a`` where ``pred``, else ``b``, leaf by leaf."""
    return jax.tree_util.tree_map(lambda u, v: jnp.where(pred, u, v), a, b)


class LoopMode(str, enum.Enum):
    """How many iterations run: exactly ``max_iterations`` (``lax.scan``), or until converged."""

    FIXED = "fixed"
    TOLERANCE = "tolerance"


@dataclasses.dataclass(frozen=True)
class LevenbergMarquardt:
    """Solver settings (static).

    Attributes:
      max_iterations: iterations of ``LoopMode.FIXED``, upper bound of ``LoopMode.TOLERANCE``.
      mode: :class:`LoopMode`, ``FIXED`` (``lax.scan``) or ``TOLERANCE`` (``lax.while_loop``).
      adaptive_damping: True for Levenberg-Marquardt, False for Gauss-Newton steps with the
        fixed damping ``initial_damping``.
      initial_damping, damping_increase, damping_decrease, min_damping, max_damping:
        the ``lambda`` schedule of the module docstring.
      rtol, atol, xtol: the convergence test of the module docstring.
    """

    max_iterations: int = 10
    mode: LoopMode = LoopMode.FIXED
    adaptive_damping: bool = True
    initial_damping: float = 1e-4
    damping_increase: float = 10.0
    damping_decrease: float = 0.1
    min_damping: float = 1e-9
    max_damping: float = 1e9
    rtol: float = 1e-10
    atol: float = 0.0
    xtol: float | None = None

    def __post_init__(self):
        if not isinstance(self.mode, LoopMode):
            raise TypeError(f"mode must be a LoopMode (FIXED or TOLERANCE), got {self.mode!r}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be at least 1, got {self.max_iterations}")

    def init(self, problem: StructuredProblem, x0: Variables, data: ProblemData) -> LMState:
        """The state at ``x0``; the status starts as NO_DATA / NONFINITE where nothing can be solved."""
        dtype = x0.dtype
        cost0 = problem.cost(x0, data)
        damping = jnp.asarray(self.initial_damping, dtype)
        total_weight = sum(jnp.sum(w) for w in data.weights)
        initial_status = jnp.where(
            total_weight > 0, jnp.where(jnp.isfinite(cost0), Status.MAX_ITERATIONS, Status.NONFINITE), Status.NO_DATA
        ).astype(jnp.int32)
        return LMState(
            x=x0,
            cost=cost0,
            damping=damping,
            step=problem.global_step(x0, data, damping),
            iteration=jnp.zeros((), jnp.int32),
            cost_history=jnp.full((self.max_iterations + 1,), cost0, dtype),
            status=initial_status,
        )

    def step(self, problem: StructuredProblem, state: LMState, data: ProblemData) -> LMState:
        """One iteration: trial of the known step, accept or reject, the next step (module docstring).

        From a converged state, or one with nothing to solve, only the iteration count and
        the cost history move (no trial is evaluated).
        """
        solvable = state.status == Status.MAX_ITERATIONS  # neither converged already, nor NO_DATA / NONFINITE
        return jax.lax.cond(solvable, lambda: self._iterate(problem, state, data), lambda: self._frozen(state))

    @staticmethod
    def _frozen(state: LMState) -> LMState:
        iteration = state.iteration + 1
        return state._replace(iteration=iteration, cost_history=state.cost_history.at[iteration].set(state.cost))

    def _iterate(self, problem: StructuredProblem, state: LMState, data: ProblemData) -> LMState:
        """:meth:`step` from a state still to be solved."""
        accepted_damping = jnp.maximum(state.damping * self.damping_decrease, self.min_damping)
        if not self.adaptive_damping:
            accepted_damping = state.damping
        trial: Trial = problem.trial(state.x, data, state.step, state.damping,
                                     accepted_damping.astype(state.damping.dtype))
        finite = jnp.isfinite(trial.cost)
        if self.adaptive_damping:
            accept = finite & (trial.cost <= state.cost)
            rejected_damping = jnp.minimum(state.damping * self.damping_increase,
                                           self.max_damping).astype(state.damping.dtype)
            damping = jnp.where(accept, accepted_damping, rejected_damping).astype(state.damping.dtype)
            x, step = jax.lax.cond(accept, lambda: (trial.x, trial.next_step),
                                   lambda: (state.x, problem.global_step(state.x, data, rejected_damping)))
        else:
            accept = finite
            damping = state.damping
            x = _select(accept, trial.x, state.x)
            # a rejected (non-finite) trial leaves x and the damping, hence the step, as they were
            step = jnp.where(accept, trial.next_step, state.step)
        decrease = state.cost - trial.cost
        xtol = self.xtol if self.xtol is not None else float(jnp.finfo(state.cost.dtype).eps) ** 0.5
        small_step = (jnp.max(jnp.abs(state.step)) <= xtol) & (trial.local_step <= xtol)
        met = accept & ((decrease <= self.rtol * state.cost) | (trial.cost <= self.atol) | small_step)
        new_cost = jnp.where(accept, trial.cost, state.cost)
        iteration = state.iteration + 1
        return LMState(
            x=x,
            cost=new_cost,
            damping=damping,
            step=step,
            iteration=iteration,
            cost_history=state.cost_history.at[iteration].set(new_cost),
            status=jnp.where(met, Status.CONVERGED, state.status).astype(jnp.int32),
        )

    def terminate(self, state: LMState) -> jax.Array:
        """True (a bool scalar) once converged, after ``max_iterations`` steps, or when nothing can be solved."""
        return (state.status != Status.MAX_ITERATIONS) | (state.iteration >= self.max_iterations)

    def postprocess(self, state: LMState) -> Solution:
        """Pad the cost history past the last step with the final cost."""
        steps = jnp.arange(self.max_iterations + 1)
        history = jnp.where(steps <= state.iteration, state.cost_history, state.cost)
        return Solution(state.x, state.cost, history, state.iteration, state.status)

    def run(self, problem: StructuredProblem, x0: Variables, data: ProblemData,
            differentiable: bool = False) -> Solution:
        """Iterate from ``x0``; ``differentiable`` asks for a reverse-differentiable loop."""
        state = self.init(problem, x0, data)
        if self.mode is LoopMode.FIXED:
            state, _ = jax.lax.scan(lambda s, _: (self.step(problem, s, data), None), state, None,
                                    length=self.max_iterations)
        elif differentiable:
            def frozen_step(s, _):
                return _select(self.terminate(s), s, self.step(problem, s, data)), None

            state, _ = jax.lax.scan(frozen_step, state, None, length=self.max_iterations)
        else:
            state = jax.lax.while_loop(lambda s: ~self.terminate(s), lambda s: self.step(problem, s, data), state)
        return self.postprocess(state)
