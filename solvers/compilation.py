"""XLA compiler options for programs that contain the solver, and a ``jit`` that applies them.

A solver iteration is a handful of reductions over every site (the Schur-reduced
``6 x 6`` system, the cost, the step size). On the CPU, XLA emits a reduction as a
scalar loop that adds the sites in their strict IEEE order, so the reduction cannot use
the vector units; it runs about 3 times slower than the arithmetic it sums. Allowing
the compiler to reassociate floating-point additions and multiplications
(``xla_cpu_enable_fast_math``) lets it vectorise those loops. Every other IEEE
guarantee stays on: NaN and infinity semantics (the solver's ``isfinite`` tests and its
zero-weighting of non-finite data depend on them), exact division, and exact
transcendental functions. The only numerical change is the order of the summation,
which moves a float32 sum by a few units in the last place.

The options are per executable: JAX accepts them only on the outermost compiled
function. :func:`jit` therefore compiles two versions of ``fun``: with the options when
it is called on concrete arrays (the outermost call), and plain when it is called
inside another transformation (``jit``, ``grad``, ``vmap``: any argument is a tracer),
where the enclosing program's options apply. Compile your own outermost function with
:func:`jit` (or pass ``compiler_options=compiler_options()`` to ``jax.jit``) to get them
there. On other backends :func:`compiler_options` is empty.
"""

from __future__ import annotations

import functools

import jax

#: CPU options: reassociation allowed, NaN / inf / division / function semantics honoured.
CPU_COMPILER_OPTIONS = {
    "xla_cpu_enable_fast_math": True,
    "xla_cpu_fast_math_honor_nans": True,
    "xla_cpu_fast_math_honor_infs": True,
    "xla_cpu_fast_math_honor_division": True,
    "xla_cpu_fast_math_honor_functions": True,
}


def compiler_options(backend: str | None = None) -> dict:
    """The options for ``backend`` (default: JAX's default backend); empty except on the CPU."""
    backend = jax.default_backend() if backend is None else backend
    return dict(CPU_COMPILER_OPTIONS) if backend == "cpu" else {}


def jit(fun, **jit_kwargs):
    """``jax.jit(fun, **jit_kwargs)``, with :func:`compiler_options` when called outermost (module docstring).

    The options are those of the default backend at the first outermost call, not at
    decoration: decorating at import time must not initialise a backend (which would, for
    one, make a later ``jax.distributed.initialize()`` fail).
    """
    nested = jax.jit(fun, **jit_kwargs)
    outermost = None

    @functools.wraps(fun)
    def call(*args, **kwargs):
        nonlocal outermost
        if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves((args, kwargs))):
            return nested(*args, **kwargs)
        if outermost is None:
            outermost = jax.jit(fun, compiler_options=compiler_options(), **jit_kwargs)
        return outermost(*args, **kwargs)

    return call
