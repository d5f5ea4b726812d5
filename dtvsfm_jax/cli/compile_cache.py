"""JAX's persistent compilation cache, as the command line turns it on.

The first pair a ``dtvsfm`` process runs pays for compiling the pipeline's programs (the
RANSAC polish, the mask, the bundle adjustments and the refinement rounds): at 640x480 on
the CPU that takes longer than running them. With the persistent cache JAX writes every
compiled executable to a folder and a later process loads it instead of compiling again.
An entry's key is the program after lowering, its compiler options, the JAX and jaxlib
versions and the device, so a change of image size or of a static option gives new
entries and never a stale one. Tracing and lowering still run in every process, except
for the programs kept traced in the subfolder ``exported/`` (:mod:`dtvsfm_jax.program_cache`,
turned on and off with this cache).

Where: ``$DTVSFM_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/dtvsfm-jax/jax``, else
``~/.cache/dtvsfm-jax/jax``. Off: the global option ``dtvsfm --no-compile-cache ...`` or
``DTVSFM_NO_COMPILE_CACHE=1``. The folder is JAX's cache: it grows by about a megabyte
per image size and configuration (1.1 MB for a 640x480 ``run`` with the defaults) and can
be deleted at any time.

Only the command line calls :func:`configure_compile_cache`; importing the library changes
no global JAX state.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Mapping

import jax

from dtvsfm_jax.checkpoints.user_cache import user_cache_root
from dtvsfm_jax.program_cache import enable_program_cache

#: Environment variable naming the cache folder (overrides the XDG default).
CACHE_DIR_ENV = "DTVSFM_CACHE_DIR"
#: Environment variable that turns the cache off when set to 1 / true / yes / on.
DISABLE_ENV = "DTVSFM_NO_COMPILE_CACHE"
#: Programs that compile faster than this are not written. JAX's default, 1 s, would leave
#: out the few dozen small programs of the eager operations around the stages, each compiled
#: in well under a second but together about 5 s of a cold 640x480 ``run``; a cache entry
#: costs only a file read.
MIN_COMPILE_TIME_S = 0.0

#: Subfolder of the cache folder with the exported (traced and lowered) programs.
EXPORTED_SUBFOLDER = "exported"

_TRUE_WORDS = ("1", "true", "yes", "on")


def compile_cache_dir(environ: Mapping[str, str] = os.environ) -> Path:
    """The cache folder: ``$DTVSFM_CACHE_DIR``, else ``$XDG_CACHE_HOME/dtvsfm-jax/jax``, else ``~/.cache/...``."""
    if environ.get(CACHE_DIR_ENV):
        return Path(environ[CACHE_DIR_ENV]).expanduser()
    return user_cache_root(environ) / "jax"


def compile_cache_disabled(no_compile_cache: bool, environ: Mapping[str, str] = os.environ) -> bool:
    """Whether the cache is off: the ``--no-compile-cache`` option or ``DTVSFM_NO_COMPILE_CACHE``."""
    return no_compile_cache or environ.get(DISABLE_ENV, "").strip().lower() in _TRUE_WORDS


def configure_compile_cache(no_compile_cache: bool = False, environ: Mapping[str, str] = os.environ) -> Path | None:
    """Turn JAX's persistent compilation cache on (module docstring); the folder used, or None when off.

    Call it before the first compilation of the process. A folder that cannot be created
    leaves the cache off, with a note on standard error.
    """
    if compile_cache_disabled(no_compile_cache, environ):
        return None
    directory = compile_cache_dir(environ)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        print(f"dtvsfm: note: compilation cache off, cannot create {directory}: {error.strerror or error}",
              file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    enable_program_cache(directory / EXPORTED_SUBFOLDER)
    return directory
