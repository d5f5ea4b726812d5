"""The torch-free reader of PyTorch checkpoints, on archives written opcode by opcode here."""

import pickle
import struct
import zipfile

import numpy as np
import pytest

from dtvsfm_jax.checkpoints.torch_file import read_torch_state_dict
from dtvsfm_jax.errors import InputError


def _text(value: str) -> bytes:
    data = value.encode()
    return pickle.BINUNICODE + struct.pack("<I", len(data)) + data


def _int(value: int) -> bytes:
    return pickle.BININT + struct.pack("<i", value)


def _tuple(items) -> bytes:
    return pickle.MARK + b"".join(items) + pickle.TUPLE


def _global(module: str, name: str) -> bytes:
    return pickle.GLOBAL + f"{module}\n{name}\n".encode()


def _tensor(storage_type: str, key: str, numel: int, offset: int, size, stride) -> bytes:
    """The pickle of ``torch._utils._rebuild_tensor_v2(storage, offset, size, stride, False, OrderedDict())``."""
    storage = _tuple([_text("storage"), _global("torch", storage_type), _text(key), _text("cpu"), _int(numel)])
    hooks = _global("collections", "OrderedDict") + pickle.EMPTY_TUPLE + pickle.REDUCE
    arguments = _tuple([storage + pickle.BINPERSID, _int(offset), _tuple(map(_int, size)),
                        _tuple(map(_int, stride)), pickle.NEWFALSE, hooks])
    return _global("torch._utils", "_rebuild_tensor_v2") + arguments + pickle.REDUCE


def _state_dict_pickle(entries) -> bytes:
    body = b"".join(_text(name) + tensor for name, tensor in entries)
    return (pickle.PROTO + b"\x02" + _global("collections", "OrderedDict") + pickle.EMPTY_TUPLE + pickle.REDUCE
            + pickle.MARK + body + pickle.SETITEMS + pickle.STOP)


def _write_archive(path, data_pkl: bytes, storages: dict[str, bytes]) -> None:
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("model/data.pkl", data_pkl)
        for key, raw in storages.items():
            archive.writestr(f"model/data/{key}", raw)
        archive.writestr("model/version", "3\n")


def test_reads_strided_views_offsets_and_integer_scalars(tmp_path):
    floats = np.arange(12, dtype="<f4")
    path = tmp_path / "state.pt"
    _write_archive(path, _state_dict_pickle([
        ("conv.weight", _tensor("FloatStorage", "0", 12, 0, (3, 4), (4, 1))),
        ("conv.weight_t", _tensor("FloatStorage", "0", 12, 0, (4, 3), (1, 4))),  # a transposed view
        ("tail", _tensor("FloatStorage", "0", 12, 6, (2, 3), (3, 1))),  # a view from element 6 on
        ("count", _tensor("LongStorage", "1", 1, 0, (), ())),
    ]), {"0": floats.tobytes(), "1": np.array([7], "<i8").tobytes()})

    state = read_torch_state_dict(path)

    np.testing.assert_array_equal(state["conv.weight"], floats.reshape(3, 4))
    np.testing.assert_array_equal(state["conv.weight_t"], floats.reshape(3, 4).T)
    np.testing.assert_array_equal(state["tail"], floats[6:].reshape(2, 3))
    assert state["count"].dtype == np.int64 and state["count"].shape == () and int(state["count"]) == 7


def test_refuses_globals_other_than_tensors(tmp_path):
    path = tmp_path / "evil.pt"
    evil = pickle.PROTO + b"\x02" + _global("os", "system") + _tuple([_text("true")]) + pickle.REDUCE + pickle.STOP
    _write_archive(path, evil, {})
    with pytest.raises(InputError, match="refusing to load the global os.system"):
        read_torch_state_dict(path)


def test_refuses_a_view_past_its_storage(tmp_path):
    path = tmp_path / "short.pt"
    _write_archive(path, _state_dict_pickle([("w", _tensor("FloatStorage", "0", 4, 2, (2, 2), (2, 1)))]),
                   {"0": np.zeros(4, "<f4").tobytes()})
    with pytest.raises(InputError, match="overruns its storage"):
        read_torch_state_dict(path)


def test_missing_and_non_zip_files_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_torch_state_dict(tmp_path / "absent.pt")
    legacy = tmp_path / "legacy.pt"
    legacy.write_bytes(b"\x80\x02not a zip archive")
    with pytest.raises(InputError, match="unreadable PyTorch checkpoint"):
        read_torch_state_dict(legacy)
