"""Array sizes rounded up to a bucket, so that varying counts reuse one compiled program.

A jitted function compiles once per input shape. Where the number of items varies from
call to call (sparse matches of a pair, correspondences of a host estimate, pairs of a
batch spread over devices), the arrays are padded to the next multiple of a bucket size
with entries that change nothing (weight 0, or a repeated item whose result is dropped).
"""

from __future__ import annotations


def round_up(count: int, multiple: int) -> int:
    """The smallest multiple of ``multiple`` that is at least ``count``, and at least ``multiple``.

    ``round_up(0, 512) == 512`` (an empty input still gets one bucket, so that its shape is
    that of the smallest non-empty one), ``round_up(513, 512) == 1024``.
    """
    if multiple < 1:
        raise ValueError(f"the bucket size must be positive, got {multiple}")
    return max(multiple, -(-count // multiple) * multiple)
