"""The wire format: round trips, compatibility with openpi_client.msgpack_numpy, and refusal of malformed input."""

import contextlib

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mapvla.serving.wire import MAX_ARRAY_DIMS, WireError, packb, unpackb

DTYPES = ["uint8", "int8", "int16", "int32", "int64", "uint16", "float16", "float32", "float64", "bool", "<f4", ">f8"]

arrays = st.sampled_from(DTYPES).flatmap(
    lambda dt: hnp.arrays(np.dtype(dt), hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5))
)


def same(a, b) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@settings(max_examples=60, deadline=None)
@given(arrays)
def test_array_round_trip_is_bit_exact(arr):
    out = unpackb(packb({"x": arr, "nested": [arr, {"y": arr}]}))
    assert same(out["x"], arr) and same(out["nested"][0], arr) and same(out["nested"][1]["y"], arr)


@settings(max_examples=60, deadline=None)
@given(arrays)
def test_compatible_with_openpi_client_both_ways(arr):
    mn = pytest.importorskip("openpi_client.msgpack_numpy")
    assert same(mn.unpackb(packb({"a": arr}))["a"], arr)
    assert same(unpackb(mn.packb({"a": arr}))["a"], arr)
    assert same(unpackb(mn.Packer().pack({"a": arr}))["a"], arr)


def test_scalars_strings_and_plain_values():
    msg = {"f": np.float32(1.5), "i": np.int64(-3), "s": "text", "b": b"\x00\x01", "n": None, "l": [1, 2.5, True]}
    out = unpackb(packb(msg))
    assert out["f"] == np.float32(1.5) and out["f"].dtype == np.float32
    assert out["i"] == -3 and out["i"].dtype == np.int64
    assert out["s"] == "text" and out["b"] == b"\x00\x01" and out["n"] is None and out["l"] == [1, 2.5, True]
    mn = pytest.importorskip("openpi_client.msgpack_numpy")
    theirs = mn.unpackb(packb(msg))
    assert theirs["f"] == np.float32(1.5) and theirs["f"].dtype == np.float32


def test_non_contiguous_arrays_are_sent_in_c_order():
    a = np.arange(24, dtype=np.float32).reshape(4, 6)[:, ::2].T
    assert np.array_equal(unpackb(packb(a)), a)


def test_decoded_arrays_are_read_only_views():
    out = unpackb(packb(np.zeros(3, np.float32)))
    with pytest.raises(ValueError):
        out[0] = 1.0


def _payload(data=b"\x00" * 8, dtype="<f4", shape=(2,)):
    return msgpack.packb({b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": list(shape)})


@pytest.mark.parametrize(
    "raw, what",
    [
        (b"\xc1", "malformed"),  # a byte msgpack never uses
        (packb({"a": np.zeros(4)})[:-5], "malformed"),  # truncated
        (packb({"a": 1}) + b"\x00", "malformed"),  # trailing bytes
        (_payload(data=b"\x00" * 7), "needs 8 bytes"),
        (_payload(dtype="|O"), "refused"),
        (_payload(dtype="<c8", data=b"\x00" * 16), "refused"),
        (_payload(dtype="not-a-dtype"), "unknown dtype"),
        (_payload(shape=(-1, -2)), "int >= 0"),
        (_payload(shape=(1,) * (MAX_ARRAY_DIMS + 1), data=b"\x00" * 4), "at most"),
        (msgpack.packb({b"__ndarray__": True, b"dtype": "<f4", b"shape": [1]}), "raw bytes"),
        (msgpack.packb({b"__npgeneric__": True, b"data": "x", b"dtype": "<f4"}), "not a valid"),
    ],
)
def test_malformed_messages_raise_wire_error(raw, what):
    with pytest.raises(WireError, match=what):
        unpackb(raw)


def test_text_is_not_a_message():
    with pytest.raises(WireError, match="binary"):
        unpackb("not bytes")


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=64))
def test_garbage_raises_only_wire_error(raw):
    # decoding may succeed (many byte strings are valid msgpack); any failure must be a WireError
    with contextlib.suppress(WireError):
        unpackb(raw)


def test_refuses_to_encode_object_arrays_and_unknown_types():
    with pytest.raises(WireError, match="object"):
        packb({"a": np.array([object()], dtype=object)})
    with pytest.raises(WireError):
        packb({"a": {1, 2}})
