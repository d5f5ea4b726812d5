"""A torch-free reader of PyTorch checkpoint files (``torch.save`` zip format).

A checkpoint written by ``torch.save`` (PyTorch >= 1.6) is a zip archive::

    <root>/data.pkl      a pickle of the saved object (here: a state dict)
    <root>/data/<key>    the raw little-endian bytes of each tensor storage
    <root>/byteorder     optional, "little" or "big"
    <root>/version       the format version

In ``data.pkl`` every tensor is a call ``torch._utils._rebuild_tensor_v2(storage,
storage_offset, size, stride, requires_grad, backward_hooks[, metadata])`` whose
``storage`` is a *persistent id* ``("storage", <dtype>Storage, key, location, numel)``
naming ``data/<key>``. A tensor is therefore the strided view
``numpy.lib.stride_tricks.as_strided(storage[offset:], size, stride * itemsize)``.

The unpickler here is restricted: it admits only the globals a plain state dict needs
(``collections.OrderedDict``, the tensor and parameter rebuild functions and the storage
types) and refuses anything else, so a checkpoint cannot run code on load (unlike
``pickle.load``). It returns ``{name: numpy.ndarray}``; nested containers are refused.
"""

from __future__ import annotations

import collections
import os
import pickle
import zipfile
from pathlib import Path

import numpy as np

from dtvsfm_jax.errors import InputError

#: Storage classes of ``torch`` and the numpy dtype of their elements (little-endian).
STORAGE_DTYPES = {
    "FloatStorage": np.dtype("<f4"),
    "DoubleStorage": np.dtype("<f8"),
    "HalfStorage": np.dtype("<f2"),
    "LongStorage": np.dtype("<i8"),
    "IntStorage": np.dtype("<i4"),
    "ShortStorage": np.dtype("<i2"),
    "CharStorage": np.dtype("i1"),
    "ByteStorage": np.dtype("u1"),
    "BoolStorage": np.dtype("?"),
}


class _StorageType:
    """Stands for ``torch.<Name>Storage`` inside the pickle: only its element type matters."""

    def __init__(self, name: str):
        self.dtype = STORAGE_DTYPES[name]


def _rebuild_tensor(storage: np.ndarray, storage_offset: int, size, stride, *_ignored) -> np.ndarray:
    """``torch._utils._rebuild_tensor_v2`` on a numpy storage: a copied strided view."""
    size, stride = tuple(size), tuple(stride)
    needed = storage_offset + sum((n - 1) * s for n, s in zip(size, stride)) + 1 if all(size) else 0
    if needed > storage.size:
        raise pickle.UnpicklingError(f"tensor of size {size} and stride {stride} overruns its storage")
    view = np.lib.stride_tricks.as_strided(storage[storage_offset:], shape=size,
                                           strides=tuple(s * storage.itemsize for s in stride))
    return np.array(view)


def _rebuild_parameter(data: np.ndarray, *_ignored) -> np.ndarray:
    """``torch._utils._rebuild_parameter``: a parameter is its data."""
    return data


class _StateDictUnpickler(pickle.Unpickler):
    """Unpickles a state dict whose storages are read from the open archive."""

    ALLOWED = {
        ("collections", "OrderedDict"): collections.OrderedDict,
        ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
        ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    }

    def __init__(self, archive: zipfile.ZipFile, root: str, byteorder: str):
        self.archive, self.root, self.byteorder = archive, root, byteorder
        super().__init__(archive.open(f"{root}/data.pkl"))

    def find_class(self, module: str, name: str):
        if module == "torch" and name in STORAGE_DTYPES:
            return _StorageType(name)
        try:
            return self.ALLOWED[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(f"refusing to load the global {module}.{name}") from None

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"
                and isinstance(pid[1], _StorageType)):
            raise pickle.UnpicklingError(f"unsupported persistent id {pid!r}")
        _, storage_type, key, _location, numel = pid
        dtype = storage_type.dtype.newbyteorder("<" if self.byteorder == "little" else ">")
        data = np.frombuffer(self.archive.read(f"{self.root}/data/{key}"), dtype=dtype)
        if data.size != numel:
            raise pickle.UnpicklingError(f"storage {key} holds {data.size} elements, expected {numel}")
        return data.astype(dtype.newbyteorder("="), copy=False)


def read_torch_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The tensors of the state dict saved by ``torch.save`` at ``path``, as numpy arrays.

    InputError naming the file when it is missing, not a zip-format checkpoint, or holds
    anything but a flat mapping from names to tensors.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: PyTorch checkpoint not found")
    try:
        with zipfile.ZipFile(path) as archive:
            pickles = [name for name in archive.namelist() if name.endswith("/data.pkl")]
            if len(pickles) != 1:
                raise InputError(f"{path}: not a zip-format PyTorch checkpoint (no single data.pkl)")
            root = pickles[0][: -len("/data.pkl")]
            names = set(archive.namelist())
            byteorder = (archive.read(f"{root}/byteorder").decode().strip()
                         if f"{root}/byteorder" in names else "little")
            state = _StateDictUnpickler(archive, root, byteorder).load()
    except (zipfile.BadZipFile, pickle.UnpicklingError, EOFError, KeyError) as error:
        raise InputError(f"{path}: unreadable PyTorch checkpoint ({error})") from error
    if not isinstance(state, dict) or not all(
            isinstance(k, str) and isinstance(v, np.ndarray) for k, v in state.items()):
        raise InputError(f"{path}: the checkpoint is not a flat state dict of tensors")
    return dict(state)
