"""Shared fixtures: float64 switched on for one test and restored afterwards; the command line's
persistent compilation cache off for every test (the tests that call ``dtvsfm`` in-process must
neither write into the user's cache folder nor change JAX's global configuration)."""

import jax
import pytest

from dtvsfm_jax.cli.compile_cache import DISABLE_ENV


@pytest.fixture(autouse=True, scope="session")
def no_compile_cache():
    """``DTVSFM_NO_COMPILE_CACHE=1`` for the whole session (tests of the cache set their own environment)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(DISABLE_ENV, "1")
        yield


@pytest.fixture
def x64():
    """Enable float64 for the duration of a test (finite differences need it)."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", previous)
