"""Shared fixtures: float64 switched on for one test and restored afterwards; the command line's
persistent compilation cache off for every test (the tests that call ``dtvsfm`` in-process must
neither write into the user's cache folder nor change JAX's global configuration); JAX's
in-memory caches emptied when the process holds too many memory mappings (at the end of a
module, or after a test where the count nears the limit).

Why the last: XLA:CPU maps the code of every compiled kernel into a memory region of its
own, and a jitted solver with its gradient holds a few thousand. The whole suite in one
process compiles far more than the kernel's ``vm.max_map_count`` (65530 by default) allows;
past it ``mmap`` fails inside LLVM and the process dies of a segmentation fault in the
middle of a compilation. Dropping the compiled executables (``jax.clear_caches``) unmaps them.
"""

import gc
from pathlib import Path

import jax
import pytest

from dtvsfm_jax.cli.compile_cache import DISABLE_ENV


@pytest.fixture(autouse=True, scope="session")
def no_compile_cache():
    """``DTVSFM_NO_COMPILE_CACHE=1`` for the whole session (tests of the cache set their own environment)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(DISABLE_ENV, "1")
        yield


#: Empty JAX's caches at the end of a test module once the process holds more memory mappings
#: than this, a quarter of the default ``vm.max_map_count``; one solver test with its gradients
#: adds 2000 to 3000. The tests of one module share their configurations and sizes, so their
#: compiled programs are kept until the module ends.
MODULE_MAPPING_BUDGET = 16384
#: Empty them after any test once the process holds more than this, half the default
#: ``vm.max_map_count``: a module of many solver tests never gets near the limit.
TEST_MAPPING_BUDGET = 32768
_MAPS = Path("/proc/self/maps")


def _mapping_count() -> int | None:
    """Memory mappings of this process (Linux), None where ``/proc`` has no maps file."""
    try:
        with _MAPS.open() as maps:
            return sum(1 for _ in maps)
    except OSError:
        return None


def _clear_compiled_code_over(budget: int) -> None:
    """``jax.clear_caches()`` when the process holds more than ``budget`` mappings (always, without ``/proc``)."""
    count = _mapping_count()
    if count is None or count > budget:
        jax.clear_caches()
        gc.collect()


@pytest.fixture(autouse=True, scope="module")
def compiled_code_bounded_per_module():
    """After the module: :func:`_clear_compiled_code_over` :data:`MODULE_MAPPING_BUDGET`."""
    yield
    _clear_compiled_code_over(MODULE_MAPPING_BUDGET)


@pytest.fixture(autouse=True)
def compiled_code_bounded_per_test():
    """After the test: :func:`_clear_compiled_code_over` :data:`TEST_MAPPING_BUDGET`."""
    yield
    _clear_compiled_code_over(TEST_MAPPING_BUDGET)


@pytest.fixture
def x64():
    """Enable float64 for the duration of a test (finite differences need it)."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", previous)
