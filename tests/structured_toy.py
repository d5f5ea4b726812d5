"""A small structured least-squares problem for the tests of :mod:`solvers`.

Two site groups observe points ``X = d * ray`` through a pinhole of focal
``f (1 + e)``, where ``e`` is one extra global parameter: group 0 through ``pose``,
group 1 through ``pose^{-1}``. A prior ``(|t|^2 - 1)`` fixes the scale gauge shared by
translation and depth, and a prior ``e`` keeps the focal correction weakly pinned.
Targets carry noise, so residuals do not vanish at the solution.

Optionally a third group of known points ``X`` (no local parameter) is seen through
``pose`` (:data:`PROBLEM_WITH_GLOBAL_SITES`), and :data:`GLOBAL_ONLY` keeps that group
alone (a perspective-n-point problem: no local parameter at all).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from solvers import PoseAndExtras, ProblemData, StructuredProblem, Variables
from solvers.lie import se3_exp, se3_inverse

FOCAL = 50.0


def _project(pose, extra, depth, site):
    ray, target = site[:3], site[3:]
    point = pose[:3, :3] @ (depth * ray) + pose[:3, 3]
    z = jnp.where(point[2] > 1e-3, point[2], 1.0)
    return target - FOCAL * (1.0 + extra[0]) * point[:2] / z


def residual_forward(globals_, depth, site, shared):
    return shared * _project(globals_.pose, globals_.extra, depth, site)


def residual_backward(globals_, depth, site, shared):
    return shared * _project(se3_inverse(globals_.pose), globals_.extra, depth, site)


def prior(globals_, strength):
    t = globals_.pose[:3, 3]
    return strength * jnp.stack([0.5 * (jnp.sum(t * t) - 1.0), globals_.extra[0]])


def residual_known_point(globals_, site, shared):
    """A known point ``site[:3]`` with target ``site[3:]``, seen through ``pose``."""
    return shared * _project(globals_.pose, globals_.extra, 1.0, site)


PROBLEM = StructuredProblem(residual_fns=(residual_forward, residual_backward), prior_fn=prior,
                            local_lower_bound=1e-3)
PROBLEM_WITH_GLOBAL_SITES = dataclasses.replace(PROBLEM, global_residual_fns=(residual_known_point,))
GLOBAL_ONLY = StructuredProblem(residual_fns=(), global_residual_fns=(residual_known_point,), prior_fn=prior)


def make(n_sites=40, noise=0.3, seed=0, dtype=jnp.float64, known_points=0):
    """``(x_true, x0, data)``: ground truth, a perturbed start, and the problem data.

    ``known_points > 0`` appends the group of :func:`residual_known_point` (for
    :data:`PROBLEM_WITH_GLOBAL_SITES`; :func:`globals_only` keeps it alone).
    """
    rng = np.random.default_rng(seed)
    pose = se3_exp(jnp.asarray([0.6, -0.2, 0.1, 0.05, -0.08, 0.03], dtype))
    pose = pose.at[:3, 3].divide(jnp.linalg.norm(pose[:3, 3]))
    extra = jnp.zeros((1,), dtype)
    truth_globals = PoseAndExtras(pose, extra)
    sites, depths = [], []
    for fn in (residual_forward, residual_backward):
        rays = np.concatenate([rng.uniform(-0.4, 0.4, (n_sites, 2)), np.ones((n_sites, 1))], axis=1)
        depth = rng.uniform(2.0, 4.0, n_sites)
        site = jnp.asarray(np.concatenate([rays, np.zeros((n_sites, 2))], axis=1), dtype)
        clean = -np.asarray(jax.vmap(fn, in_axes=(None, 0, 0, None))(truth_globals, jnp.asarray(depth, dtype), site,
                                                                       jnp.asarray(1.0, dtype)))
        site = site.at[:, 3:].set(jnp.asarray(clean + noise * rng.normal(size=clean.shape), dtype))
        sites.append(site)
        depths.append(jnp.asarray(depth, dtype))
    weights = [jnp.asarray(rng.uniform(0.5, 1.5, n_sites), dtype) for _ in range(2)]
    if known_points:
        points = np.concatenate([rng.uniform(-1.2, 1.2, (known_points, 2)), rng.uniform(2.0, 4.0, (known_points, 1))],
                                axis=1)
        site = jnp.asarray(np.concatenate([points, np.zeros((known_points, 2))], axis=1), dtype)
        clean = -np.asarray(jax.vmap(residual_known_point, in_axes=(None, 0, None))(truth_globals, site,
                                                                                    jnp.asarray(1.0, dtype)))
        sites.append(site.at[:, 3:].set(jnp.asarray(clean + noise * rng.normal(size=clean.shape), dtype)))
        weights.append(jnp.asarray(rng.uniform(0.5, 1.5, known_points), dtype))
    data = ProblemData(sites=tuple(sites), weights=tuple(weights), shared=(jnp.asarray(1.0, dtype),) * len(sites),
                       prior=jnp.asarray(10.0, dtype))
    x_true = Variables(truth_globals, tuple(depths))
    start_pose = se3_exp(jnp.asarray([0.03, 0.02, -0.02, 0.01, 0.01, -0.01], dtype)) @ pose
    x0 = Variables(PoseAndExtras(start_pose, extra), tuple(jnp.full((n_sites,), 3.0, dtype) for _ in range(2)))
    return x_true, x0, data


def globals_only(x, data):
    """``(x, data)`` of :data:`GLOBAL_ONLY`: no locals, only the known-point group of ``make(known_points=...)``."""
    return Variables(x.globals, ()), data._replace(sites=data.sites[2:], weights=data.weights[2:],
                                                   shared=data.shared[2:])
