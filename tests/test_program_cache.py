"""Exported programs kept across processes (dtvsfm_jax.program_cache)."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtvsfm_jax import program_cache
from dtvsfm_jax.program_cache import CachedProgram

#: Incremented each time :func:`scaled_sine` is traced.
TRACES = []


def scaled_sine(x, y, *, scale):
    TRACES.append(scale)
    return {"value": jnp.sin(x) * scale + y, "sum": jnp.sum(x)}


def fresh_program():
    """A new :class:`CachedProgram` of :func:`scaled_sine`: nothing in memory, as in a new process."""
    return CachedProgram(scaled_sine, "scaled_sine", static_argnames=("scale",))


@pytest.fixture
def cache_folder(tmp_path):
    program_cache.enable_program_cache(tmp_path / "exported")
    yield tmp_path / "exported"
    program_cache.disable_program_cache()


def test_a_second_program_object_calls_what_the_first_exported_without_tracing(cache_folder):
    x, y = jnp.linspace(0.0, 2.0, 7), jnp.float32(0.5)
    expected = jax.jit(scaled_sine, static_argnames="scale")(x, y, scale=3.0)
    TRACES.clear()
    first = fresh_program()(x, y, scale=3.0)
    assert len(TRACES) == 1 and len(list(cache_folder.iterdir())) == 1
    second = fresh_program()(x, y, scale=3.0)
    assert len(TRACES) == 1  # read back, not traced
    for out in (first, second):
        np.testing.assert_array_equal(out["value"], expected["value"])
        np.testing.assert_array_equal(out["sum"], expected["sum"])


def test_static_values_shapes_and_dtypes_key_separate_entries(cache_folder):
    program = fresh_program()
    x = jnp.ones(4)
    program(x, 1.0, scale=2.0)
    program(x, 1.0, scale=2.0)
    assert len(list(cache_folder.iterdir())) == 1
    np.testing.assert_allclose(program(x, 1.0, scale=5.0)["value"], np.sin(1.0) * 5.0 + 1.0, rtol=1e-6)
    program(jnp.ones(5), 1.0, scale=2.0)
    program(jnp.ones(4, jnp.int32), 1.0, scale=2.0)
    assert len(list(cache_folder.iterdir())) == 4


def test_transformations_and_a_disabled_cache_take_the_plain_path(cache_folder):
    x = jnp.linspace(-1.0, 1.0, 5)
    gradient = jax.grad(lambda v: fresh_program()(v, 0.0, scale=2.0)["value"].sum())(x)
    np.testing.assert_allclose(gradient, 2.0 * np.cos(np.asarray(x)), rtol=1e-6)
    assert not cache_folder.exists()
    program_cache.disable_program_cache()
    fresh_program()(x, 0.0, scale=2.0)
    assert not cache_folder.exists()


def test_a_static_argument_without_a_value_repr_is_not_keyed(cache_folder):
    class Opaque:  # repr: "<...Opaque object at 0x...>"; hashable by identity
        pass

    def shifted(x, *, tag):
        return x + 1.0

    program = CachedProgram(shifted, "shifted", static_argnames=("tag",))
    np.testing.assert_array_equal(program(jnp.zeros(3), tag=Opaque()), np.ones(3))
    assert not cache_folder.exists()


def test_a_program_jax_cannot_export_runs_the_plain_way(cache_folder):
    def with_host_callback(x):  # a host callback has no stable serialised form: export refuses it
        doubled = jax.pure_callback(lambda v: np.asarray(v) * 2.0, jax.ShapeDtypeStruct(x.shape, x.dtype), x)
        return doubled + 1.0

    program = CachedProgram(with_host_callback, "with_host_callback")
    for _ in range(2):
        np.testing.assert_array_equal(program(jnp.arange(3.0)), [1.0, 3.0, 5.0])
    assert not cache_folder.exists()


def test_an_unreadable_entry_is_exported_again(cache_folder):
    x = jnp.ones(3)
    fresh_program()(x, 0.0, scale=1.0)
    (entry,) = cache_folder.iterdir()
    entry.write_bytes(b"not an exported program")
    TRACES.clear()
    out = fresh_program()(x, 0.0, scale=1.0)
    assert len(TRACES) == 1
    np.testing.assert_allclose(out["value"], np.sin(1.0) * np.ones(3), rtol=1e-6)
    TRACES.clear()
    fresh_program()(x, 0.0, scale=1.0)
    assert not TRACES  # the rewritten entry reads back


#: Fixed correspondences of a small scene and a start 0.29 deg off its pose (numpy only).
POLISH_SCENE = """
import numpy as np
rng = np.random.default_rng(3)
K = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
X = np.concatenate([rng.uniform(-1, 1, (200, 2)), rng.uniform(4, 8, (200, 1))], axis=1)
c, s = np.cos(0.1), np.sin(0.1)
R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
t = np.array([1.0, 0.1, 0.05]) / np.linalg.norm([1.0, 0.1, 0.05])
project = lambda P: (P @ K.T)[:, :2] / P[:, 2:]
points_r, points_s = project(X), project(X @ R.T + t) + rng.normal(0, 0.3, (200, 2))
c, s = np.cos(0.005), np.sin(0.005)
T0 = np.eye(4)
T0[:3, :3], T0[:3, 3] = R @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), t
"""
#: A fresh process: the program cache on in the folder ``argv[1]``, the polish of
#: :data:`POLISH_SCENE`; prints how many programs it exported, the pose's first three rows
#: and the cost.
POLISH_PROGRAM = POLISH_SCENE + """
import sys
from dtvsfm_jax import program_cache
from dtvsfm_jax.pose.polish import polish_relative_pose
exports = []
export = program_cache.CachedProgram._export
program_cache.CachedProgram._export = lambda self, *a: exports.append(self.name) or export(self, *a)
program_cache.enable_program_cache(sys.argv[1])
T, inliers, cost = polish_relative_pose(T0, points_r, points_s, K, K, 3.0, 10)
print(len(exports), " ".join(repr(float(v)) for v in [*T[:3].ravel(), cost]))
"""


def test_a_second_process_polishes_with_the_first_process_s_export(tmp_path):
    from dtvsfm_jax.pose.polish import polish_relative_pose

    def polish_in_a_fresh_process():
        completed = subprocess.run([sys.executable, "-c", POLISH_PROGRAM, str(tmp_path / "exported")],
                                   env=dict(os.environ), capture_output=True, text=True, check=True)
        count, *values = completed.stdout.split()
        return int(count), [float(v) for v in values]

    exports, first = polish_in_a_fresh_process()
    assert exports == 1 and len(list((tmp_path / "exported").iterdir())) == 1
    exports, second = polish_in_a_fresh_process()
    assert exports == 0 and second == first  # read back, not traced: the same pose to the last bit
    scene = {}
    exec(POLISH_SCENE, scene)
    T, _, cost = polish_relative_pose(scene["T0"], scene["points_r"], scene["points_s"], scene["K"], scene["K"],
                                      3.0, 10)  # the plain jitted path of this process
    assert [float(v) for v in [*T[:3].ravel(), cost]] == first
    rotation_error = lambda R: np.arccos(np.clip((np.trace(R.T @ scene["R"]) - 1) / 2, -1, 1))  # noqa: E731
    assert rotation_error(T[:3, :3]) < 0.5 * rotation_error(scene["T0"][:3, :3])  # the polish did polish
