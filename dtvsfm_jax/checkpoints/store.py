"""Checkpoints of training states: a msgpack file of arrays plus a JSON sidecar.

``NAME.msgpack`` holds a pytree (a dict of parameters, optimiser state, step, ...)
written by :func:`flax.serialization.to_bytes`; ``NAME.json`` beside it holds the
metadata needed to rebuild the target pytree and to reproduce the run (configuration,
step, the command that produced it, validation results). Both are written to a
temporary file first and renamed, so an interrupted save never leaves a torn file.

Loading restores into a *target* pytree with the same structure (built by the caller
from the configuration in the sidecar), or into a dict holding a subset of the saved
top-level keys (e.g. only ``"params"`` for inference).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import flax.serialization
import jax
import numpy as np

from dtvsfm_jax.errors import InputError


def sidecar_path(path: str | os.PathLike) -> Path:
    """The JSON sidecar of a checkpoint: same name, ``.json`` suffix."""
    return Path(path).with_suffix(".json")


def _write_atomically(path: Path, data: bytes) -> None:
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_bytes(data)
    os.replace(temporary, path)


def save_checkpoint(path: str | os.PathLike, state: Any, metadata: dict) -> None:
    """Write ``state`` (a pytree) to ``path`` and ``metadata`` (JSON-serialisable) to its sidecar."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_atomically(path, flax.serialization.to_bytes(state))
    _write_atomically(sidecar_path(path), json.dumps(metadata, indent=2, allow_nan=False).encode())


def load_metadata(path: str | os.PathLike) -> dict:
    """The sidecar of the checkpoint at ``path``; InputError naming the file if it is missing or unreadable."""
    sidecar = sidecar_path(path)
    if not sidecar.is_file():
        raise InputError(f"{sidecar}: checkpoint sidecar not found")
    try:
        return json.loads(sidecar.read_text())
    except (OSError, ValueError) as error:
        raise InputError(f"{sidecar}: unreadable checkpoint sidecar ({error})") from error


def load_checkpoint(path: str | os.PathLike, target: Any) -> Any:
    """Restore the checkpoint at ``path`` into ``target``.

    ``target`` is a pytree of the saved structure, or a dict of some of its top-level
    keys; leaves may be arrays or ``jax.ShapeDtypeStruct``. InputError naming the file
    when it is missing or does not match the target.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: checkpoint not found")
    try:
        raw = flax.serialization.msgpack_restore(path.read_bytes())
        restored = flax.serialization.from_state_dict(target, raw)
    except (ValueError, KeyError, TypeError) as error:
        raise InputError(f"{path}: checkpoint does not match the expected structure ({error})") from error
    expected = [np.shape(leaf) for leaf in jax.tree.leaves(target)]
    found = [np.shape(leaf) for leaf in jax.tree.leaves(restored)]
    if expected != found:
        mismatches = [(e, f) for e, f in zip(expected, found) if e != f]
        raise InputError(f"{path}: checkpoint array shapes do not match the expected ones "
                         f"(first mismatch: expected {mismatches[0][0] if mismatches else expected}, "
                         f"found {mismatches[0][1] if mismatches else found})")
    return restored
