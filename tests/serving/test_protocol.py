"""Wire format (byte-identical with openpi_client.msgpack_numpy) and observation validation."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
pytest.importorskip("openpi_client")  # test-only, installed by scripts/setup.sh (not in scripts/setup_env.sh's environments)
from openpi_client import msgpack_numpy as openpi_msgpack

from tests.helpers.serving_fakes import FakePolicy, make_obs
from vidman.serving.protocol import (
    ObservationError,
    ProtocolError,
    image_shapes,
    packb,
    unpackb,
    validate_observation,
)


def _nested() -> dict:
    return {
        "images": {"corner": np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)},
        "state": np.array([0.5, -1.0, 2.0, 3.25], np.float32),
        "f64": np.linspace(0, 1, 5), "i16": np.array([[1, -2]], np.int16), "bool": np.array([True, False]),
        "scalar": np.float32(1.5), "int": np.int64(-7), "instruction": "open the drawer", "reset": True,
        "empty": np.zeros((0, 4), np.float32), "noncontig": np.arange(12, dtype=np.float32).reshape(3, 4)[:, ::2],
    }


def test_packing_is_byte_identical_to_openpi():
    obj = _nested()
    assert packb(obj) == openpi_msgpack.packb(obj)


@pytest.mark.parametrize("encode,decode", [(packb, openpi_msgpack.unpackb), (openpi_msgpack.packb, unpackb)])
def test_round_trip_across_implementations(encode, decode):
    obj = _nested()
    back = decode(encode(obj))
    for k, v in obj.items():
        if isinstance(v, (np.ndarray, np.generic)):
            assert back[k].dtype == v.dtype and np.array_equal(back[k], v), k
        elif isinstance(v, dict):
            np.testing.assert_array_equal(back[k]["corner"], v["corner"])
        else:
            assert back[k] == v


def _array_map(data: bytes, dtype: str, shape) -> bytes:
    return msgpack.packb({b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape})


@pytest.mark.parametrize(
    "frame,needle",
    [
        (b"\xc1\xc1garbage", "malformed msgpack"),
        (packb({"a": 1}) + b"\x00", "malformed msgpack"),
        (_array_map(b"\x00" * 7, "<f4", [2]), "holds 7 bytes but shape (2,)"),
        (_array_map(b"\x00" * 8, "|O", [1]), "unsupported dtype"),
        (_array_map(b"\x00" * 8, "not-a-dtype", [1]), "invalid dtype"),
        (_array_map(b"\x00" * 8, "<f4", [-2]), "non-negative ints"),
        (msgpack.packb({b"__ndarray__": True, b"dtype": "<f4", b"shape": [1]}), "missing its 'data'"),
    ],
)
def test_malformed_frames_raise_protocol_error(frame, needle):
    with pytest.raises(ProtocolError, match=None) as e:
        unpackb(frame)
    assert needle in str(e.value)


def test_unpacked_arrays_are_views_and_validation_copies_them():
    md = FakePolicy().metadata
    obs = unpackb(packb(make_obs(1.0)))
    assert not obs["images"]["corner"].flags.writeable
    clean = validate_observation(obs, md)
    assert clean["images"]["corner"].flags.writeable and clean["state"].flags.writeable
    assert clean["state"].dtype == np.float32


def test_prompt_alias_and_float64_state_accepted():
    md = FakePolicy().metadata
    obs = make_obs(2.0)
    obs["prompt"] = obs.pop("instruction")
    obs["state"] = obs["state"].astype(np.float64)
    obs["step"] = np.int64(12)
    clean = validate_observation(obs, md)
    assert clean["instruction"] == "pick the cube" and clean["state"].dtype == np.float32
    assert clean["step"] == 12 and type(clean["step"]) is int


def _bad(change):
    obs = make_obs(1.0)
    change(obs)
    return obs


BAD_OBSERVATIONS = {
    "missing images": (lambda o: o.pop("images"), "missing key 'images'"),
    "missing state": (lambda o: o.pop("state"), "missing key 'state'"),
    "missing instruction": (lambda o: o.pop("instruction"), "missing key 'instruction'"),
    "missing camera": (lambda o: o["images"].pop("gripperPOV"), "missing camera(s) ['gripperPOV']"),
    "unknown camera": (lambda o: o["images"].update(wrist=o["images"]["corner"]), "unknown camera(s) ['wrist']"),
    "image shape": (lambda o: o["images"].update(corner=np.zeros((16, 32, 3), np.uint8)),
                    "images['corner']: expected shape (32, 32, 3)"),
    "image channels first": (lambda o: o["images"].update(corner=np.zeros((3, 32, 32), np.uint8)),
                             "images['corner']: expected shape"),
    "image dtype": (lambda o: o["images"].update(gripperPOV=np.zeros((32, 32, 3), np.float32)),
                    "images['gripperPOV']: expected dtype uint8, got float32"),
    "image not array": (lambda o: o["images"].update(corner=[1, 2]), "images['corner']: expected a uint8 ndarray"),
    "state length": (lambda o: o.update(state=np.zeros(7, np.float32)), "state: expected length 4, got 7"),
    "state 2d": (lambda o: o.update(state=np.zeros((1, 4), np.float32)), "state: expected shape (D,)"),
    "state int": (lambda o: o.update(state=np.zeros(4, np.int32)), "state: expected a floating dtype"),
    "state list": (lambda o: o.update(state=[0.0, 1.0, 2.0, 3.0]), "state: expected a float32 ndarray, got list"),
    "state nan": (lambda o: o["state"].__setitem__(2, np.nan), "state: non-finite values (NaN/inf) at indices [2]"),
    "state beyond float32": (lambda o: o.update(state=np.array([1e300, 0, 0, 0])),
                             "state: non-finite values (NaN/inf) at indices [0] as float32 (sent float64 [1e+300])"),
    "instruction bytes": (lambda o: o.update(instruction=b"pick"), "instruction: expected str, got bytes"),
    "instruction int": (lambda o: o.update(instruction=3), "instruction: expected str, got int"),
    "both prompt and instruction": (lambda o: o.update(prompt="x"), "give the instruction once"),
    "unknown key": (lambda o: o.update(instructions="typo"), "unknown observation key(s) ['instructions']"),
    "step negative": (lambda o: o.update(step=-1), "step: expected a non-negative int"),
    "step float": (lambda o: o.update(step=1.5), "step: expected a non-negative int"),
    "reset not bool": (lambda o: o.update(reset="yes"), "reset: expected bool"),
}


@pytest.mark.parametrize("name", list(BAD_OBSERVATIONS))
def test_bad_observations_name_the_key(name):
    change, needle = BAD_OBSERVATIONS[name]
    with pytest.raises(ObservationError) as e:
        validate_observation(_bad(change), FakePolicy().metadata)
    assert needle in str(e.value), str(e.value)


def test_non_map_observation():
    with pytest.raises(ObservationError, match="observation must be a map, got list"):
        validate_observation([1, 2], FakePolicy().metadata)


def test_image_size_forms():
    assert image_shapes({"cameras": ["a"], "image_size": 8}) == {"a": (8, 8, 3)}
    assert image_shapes({"cameras": ["a"], "image_size": [8, 12]}) == {"a": (8, 12, 3)}
    per_camera = {"cameras": ["a", "b"], "image_size": {"a": 8, "b": [4, 6]}}
    assert image_shapes(per_camera) == {"a": (8, 8, 3), "b": (4, 6, 3)}
    with pytest.raises(ValueError, match="image_size for camera 'a'"):
        image_shapes({"cameras": ["a"], "image_size": "big"})
