"""The user's cache folder of the project: compiled programs, converted pretrained weights.

``$XDG_CACHE_HOME/dtvsfm-jax`` where ``XDG_CACHE_HOME`` is set and not empty, else
``~/.cache/dtvsfm-jax``. Everything under it can be deleted at any time: it is rebuilt on
first use.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping


def user_cache_root(environ: Mapping[str, str] = os.environ) -> Path:
    """``$XDG_CACHE_HOME/dtvsfm-jax``, else ``~/.cache/dtvsfm-jax``."""
    base = Path(environ["XDG_CACHE_HOME"]) if environ.get("XDG_CACHE_HOME") else Path.home() / ".cache"
    return base / "dtvsfm-jax"
