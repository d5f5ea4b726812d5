"""Checkpoints: the shipped files are found by name, and a saved state loads back exactly."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from dtvsfm_jax.checkpoints.shipped import shipped_checkpoint
from dtvsfm_jax.checkpoints.store import load_checkpoint, load_metadata, save_checkpoint, sidecar_path
from dtvsfm_jax.errors import InputError


@pytest.mark.parametrize("name, model", [("flow_small", "flow"), ("depth_small", "depth")])
def test_shipped_checkpoints_are_found_with_their_sidecars(name, model):
    path = shipped_checkpoint(name)
    assert path.name == f"{name}.msgpack" and path.parent.name == "checkpoints"
    assert path.is_file() and sidecar_path(path).is_file()
    assert load_metadata(path)["model"] == model


def test_save_then_load_restores_values_and_metadata(tmp_path):
    state = {"params": {"w": jnp.arange(6.0).reshape(2, 3), "b": jnp.ones(3)}, "step": jnp.asarray(7, jnp.int32)}
    path = tmp_path / "sub" / "run.msgpack"
    save_checkpoint(path, state, {"model": "toy", "step": 7})
    assert sorted(p.name for p in path.parent.iterdir()) == ["run.json", "run.msgpack"]  # no temporary left
    assert json.loads(sidecar_path(path).read_text()) == {"model": "toy", "step": 7}
    assert load_metadata(path) == {"model": "toy", "step": 7}
    restored = load_checkpoint(path, state)
    np.testing.assert_array_equal(restored["params"]["w"], np.arange(6.0).reshape(2, 3))
    np.testing.assert_array_equal(restored["params"]["b"], np.ones(3))
    assert int(restored["step"]) == 7
    # A subset of the top-level keys loads alone (inference needs only the parameters).
    only_params = load_checkpoint(path, {"params": state["params"]})
    np.testing.assert_array_equal(only_params["params"]["w"], np.arange(6.0).reshape(2, 3))


def test_missing_or_mismatched_checkpoints_name_the_file(tmp_path):
    path = tmp_path / "run.msgpack"
    with pytest.raises(InputError, match="run.msgpack: checkpoint not found"):
        load_checkpoint(path, {})
    with pytest.raises(InputError, match="run.json: checkpoint sidecar not found"):
        load_metadata(path)
    save_checkpoint(path, {"w": jnp.zeros((2, 3))}, {})
    with pytest.raises(InputError, match="array shapes do not match"):
        load_checkpoint(path, {"w": jnp.zeros((3, 2))})
    with pytest.raises(InputError, match="does not match the expected structure"):
        load_checkpoint(path, {"v": jnp.zeros((2, 3))})
    sidecar_path(path).write_text("{not json")
    with pytest.raises(InputError, match="unreadable checkpoint sidecar"):
        load_metadata(path)
