"""The manifold interface of the globals (:class:`solvers.Manifold`) on :class:`solvers.PoseAndExtras`."""

import jax.numpy as jnp
import numpy as np
import pytest

from manifold_checks import check_manifold
from solvers import PoseAndExtras
from solvers.lie import se3_act, se3_exp

POINTS = np.random.default_rng(4).uniform(-1.0, 1.0, (5, 3)) + np.array([0.0, 0.0, 3.0])


def residual(globals_):
    """Points seen through the pose, the extras entering nonlinearly."""
    seen = jnp.tanh(se3_act(globals_.pose, jnp.asarray(POINTS)))
    return jnp.concatenate([(seen * (1.0 + jnp.sum(globals_.extra))).ravel(), jnp.sin(globals_.extra)])


def on_se3(globals_):
    """Zero for a rigid motion: ``R^T R - I``, ``det R - 1`` and the last row ``[0, 0, 0, 1]``."""
    R = globals_.pose[:3, :3]
    return jnp.concatenate([(R.T @ R - jnp.eye(3)).ravel(), (jnp.linalg.det(R) - 1.0)[None],
                            globals_.pose[3] - jnp.asarray([0.0, 0.0, 0.0, 1.0])])


def pose(name):
    """A rigid motion (built under x64, so it is one to float64 precision)."""
    if name == "identity":
        return jnp.eye(4)
    if name == "generic":
        return se3_exp(jnp.asarray([0.6, -0.2, 0.1, 0.05, -0.08, 0.03]))
    return se3_exp(jnp.asarray([0.2, 0.0, 1.0, 0.0, 3.1415, 0.0]))  # rotation near pi


@pytest.mark.parametrize("name", ["identity", "generic", "near_pi"])
@pytest.mark.parametrize("k", [0, 1, 3])
def test_pose_and_extras_is_a_manifold(x64, name, k):
    point = PoseAndExtras(pose(name), jnp.asarray(np.linspace(0.1, 0.3, k)))
    assert point.tangent_dim == 6 + k
    check_manifold(point, residual, on_se3)
