"""The msgpack-numpy codec: openpi's layout both ways, and refusal of everything that is not plain data."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from lap.serve import protocol
from lap.serve.protocol import ProtocolError, pack, unpack
from tests.helpers.openpi_codec import openpi_pack, openpi_unpack


def test_round_trip_of_a_request_with_images_state_and_text():
    rng = np.random.default_rng(0)
    msg = {
        "observation": {
            "base_0_rgb": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "state": rng.normal(size=10).astype(np.float32),
        },
        "prompt": "pick up the cup",
        "noise_seed": np.int64(7),
        "list": [1, 2.5, None, True],
    }
    out = unpack(pack(msg))
    np.testing.assert_array_equal(out["observation"]["base_0_rgb"], msg["observation"]["base_0_rgb"])
    assert out["observation"]["state"].dtype == np.float32
    assert out["noise_seed"] == 7 and isinstance(out["noise_seed"], np.int64)
    assert out["prompt"] == "pick up the cup" and out["list"] == [1, 2.5, None, True]


def test_openpi_frames_decode_and_our_frames_decode_with_openpi_reader():
    actions = np.arange(16 * 7, dtype=np.float64).reshape(16, 7)
    ours = unpack(openpi_pack({"actions": actions, "t": np.float32(1.5)}))
    np.testing.assert_array_equal(ours["actions"], actions)
    assert ours["t"] == np.float32(1.5)
    theirs = openpi_unpack(pack({"actions": actions.astype(np.float32), "step": np.int32(3)}))
    np.testing.assert_array_equal(theirs["actions"], actions.astype(np.float32))
    assert theirs["step"] == 3


def test_str_keyed_arrays_are_accepted():
    x = np.array([[1, 2], [3, 4]], dtype=">i2")  # big-endian survives too
    frame = msgpack.packb({"a": {"__ndarray__": True, "data": x.tobytes(), "dtype": x.dtype.str, "shape": [2, 2]}})
    np.testing.assert_array_equal(unpack(frame)["a"], x)


def test_decoded_arrays_are_writable_copies():
    out = unpack(pack({"x": np.zeros(3, np.float32)}))["x"]
    out[0] = 1.0
    assert out[0] == 1.0


def _array_frame(dtype: str, shape, data: bytes) -> bytes:
    return msgpack.packb({b"x": {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}})


@pytest.mark.parametrize(
    ("frame", "match"),
    [
        (_array_frame("|O", [1], b"\0" * 8), "not accepted"),  # object arrays would read raw pointers
        (_array_frame("|V8", [1], b"\0" * 8), "not accepted"),
        (_array_frame("[('a', '<i4')]", [1], b"\0" * 4), "unknown numpy dtype|not accepted"),
        (_array_frame("(2,)<f4", [1], b"\0" * 8), "not accepted"),
        (_array_frame("<M8[s]", [1], b"\0" * 8), "not accepted"),
        (_array_frame("nonsense", [1], b"\0"), "unknown numpy dtype"),
        (_array_frame("<f4", [3], b"\0" * 8), "needs 12 bytes"),
        (_array_frame("<f4", [-1], b""), "non-negative"),
        (_array_frame("<f4", [1] * 9, b"\0" * 4), "at most 8"),
        (msgpack.packb({b"x": {b"__ndarray__": True, b"dtype": "<f4", b"shape": [1]}}), "'data'"),
        (msgpack.packb(msgpack.ExtType(3, b"payload")), "extension type 3"),
        (msgpack.packb({1: 2}), "not a msgpack message"),
        (b"\xc1\xc1\xc1", "not a msgpack message"),
        (b"\x92\x01", "not a msgpack message"),
        (b"\x91" * 100_000 + b"\x00", "not a msgpack message"),
        (b"", "not a msgpack message"),
        # numpy computes a string dtype's item size in 32 bits: '<U2000000000' comes out at -589934592 bytes
        (_array_frame("<U2000000000", [1], b""), r"string dtype '<U2000000000': expected .* n <= 65536"),
        (_array_frame("<U1073741825", [1], b"\0" * 4), "string dtype"),  # wraps to a plausible 4 bytes
        (_array_frame("|S0", [1], b""), "string dtype '|S0'"),
        (_array_frame("U", [0], b""), "string dtype 'U'"),
    ],
)
def test_malformed_frames_raise_protocol_errors(frame, match):
    with pytest.raises(ProtocolError, match=match):
        unpack(frame)


def test_no_error_message_shows_an_overflowed_size():
    for chars in (2**29, 2**30 + 1, 2**31 - 1, 10**12):
        with pytest.raises(ProtocolError) as err:
            unpack(_array_frame(f"<U{chars}", [2, 3], b"\0" * 24))
        assert str(chars) in str(err.value) and "-" not in str(err.value).split(":")[-1]
    with pytest.raises(ProtocolError, match=r"needs 2400000000000000000000 bytes of data, got 0"):
        unpack(_array_frame("<f8", [10**10, 3 * 10**10], b""))
    assert unpack(_array_frame("<U3", [2], "abcdef".encode("utf-32-le")))[b"x"].tolist() == ["abc", "def"]


def test_tokens_and_addresses():
    assert protocol.check_token(None) is None and protocol.check_token("") is None
    assert protocol.check_token("0123456789abcdef", min_chars=16) == "0123456789abcdef"
    for token, match in (
        ("abc\n", r"'\\n' at position 3"),
        ("   ", r"' ' at position 0"),
        ("t\u00e9", "'\u00e9' at position 1"),
    ):
        with pytest.raises(ValueError, match=r"\$LAP_SERVE_TOKEN: the token holds " + match):
            protocol.check_token(token, name="$LAP_SERVE_TOKEN")
    with pytest.raises(ValueError, match="the token has 3 characters, at least 16") as err:
        protocol.check_token("abc", min_chars=16)
    assert "abc" not in str(err.value).replace("characters", "")  # the secret is never echoed
    assert protocol.ws_url("::1", 8000) == "ws://[::1]:8000" and protocol.ws_url("10.0.0.2", 1) == "ws://10.0.0.2:1"
    from lap.serve.client import normalize_url

    assert normalize_url("::1") == "ws://[::1]:8000" and normalize_url("[::1]:9000") == "ws://[::1]:9000"
    assert normalize_url("ws://[fe80::1]:8001/x") == "ws://[fe80::1]:8001/x"


def test_pickle_frames_are_not_unpickled(tmp_path):
    import pickle

    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (marker.write_text, ("pwned",))

    with pytest.raises(ProtocolError):
        unpack(pickle.dumps({"observation": Evil()}))
    assert not marker.exists()


def test_unsupported_values_cannot_be_sent():
    with pytest.raises(TypeError, match="dtype object"):
        pack({"x": np.array([object()])})
    with pytest.raises(TypeError, match="complex"):
        pack({"x": np.zeros(2, np.complex64)})
    with pytest.raises(TypeError, match="set"):
        pack({"x": {1, 2}})


def test_error_text_round_trip_and_openpi_tracebacks():
    text = protocol.error_text("bad_request", "observation/state: expected shape [10], got [9]")
    assert text == "bad_request: observation/state: expected shape [10], got [9]"
    assert protocol.parse_error_text(text) == ("bad_request", "observation/state: expected shape [10], got [9]")
    tb = "Traceback (most recent call last):\n  File ..."
    assert protocol.parse_error_text(tb) == ("internal", tb)


def test_error_kinds_of_the_exception_types():
    assert protocol.RequestError("x").kind == "bad_request"
    assert protocol.ProtocolError("x").kind == "bad_request"
    assert protocol.UnsafeActionError("x").kind == "unsafe_action"
    assert protocol.ServeError("x", kind="overloaded").kind == "overloaded"
