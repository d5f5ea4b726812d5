"""Termination status of a solve, reported as data.

Inside ``jit`` a status is an ``int32`` array (one per problem under ``vmap``) holding a
:class:`Status` code; on the host ``Status(int(code))`` names it, ``.message`` says what
it means and ``.name.lower()`` (``"converged"``, ``"max_iterations"``, ``"nonfinite"``,
``"no_data"``) is its name in written results.
"""

from __future__ import annotations

import enum


class Status(enum.IntEnum):
    """How a solve ended; each member carries a ``message``."""

    CONVERGED = 0, ("the tolerance test was met (relative cost decrease of an accepted step at most rtol, "
                    "cost at most atol, or a step below xtol)")
    MAX_ITERATIONS = 1, ("the iteration budget ran out before the tolerance test was met (the normal outcome of "
                         "fixed-iteration mode)")
    NONFINITE = 2, "the initial cost was not finite; the initial point is returned"
    NO_DATA = 3, "every site weight is zero; nothing is observable and the initial point is returned"

    def __new__(cls, code: int, message: str):
        member = int.__new__(cls, code)
        member._value_ = code
        member.message = message
        return member
