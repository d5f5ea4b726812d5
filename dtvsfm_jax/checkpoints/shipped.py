"""Where the checkpoints shipped with the package lie, found through ``importlib.resources``."""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def shipped_checkpoint(name: str) -> Path:
    """Path of the shipped checkpoint ``name`` (``"flow_small"``, ``"depth_small"``): ``NAME.msgpack``.

    Its sidecar is :func:`dtvsfm_jax.checkpoints.store.sidecar_path` of it. The file may
    be missing (a source tree where it was not trained yet); the loaders say so by name.
    """
    return Path(str(resources.files("dtvsfm_jax.checkpoints") / f"{name}.msgpack"))
