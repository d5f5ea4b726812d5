"""Tests of the bucket rounding shared by the padded, compile-once code paths."""

import pytest

from dtvsfm_jax.buckets import round_up


@pytest.mark.parametrize("count, multiple, expected", [(0, 512, 512), (1, 512, 512), (512, 512, 512),
                                                       (513, 512, 1024), (5, 1, 5), (7, 4, 8)])
def test_round_up_gives_the_next_multiple_and_at_least_one_bucket(count, multiple, expected):
    assert round_up(count, multiple) == expected


def test_round_up_rejects_a_non_positive_bucket():
    with pytest.raises(ValueError, match="bucket size must be positive"):
        round_up(3, 0)
