"""openpi's msgpack_numpy frames, written here the way openpi's client writes and reads them (the protocol tests
check that our server and openpi's client understand each other)."""

from __future__ import annotations

import msgpack
import numpy as np


def openpi_pack(obj):
    """Frames as openpi's msgpack_numpy writes them: bin keys, dtype.str, shape as a list."""

    def default(x):
        if isinstance(x, np.ndarray):
            return {b"__ndarray__": True, b"data": x.tobytes(), b"dtype": x.dtype.str, b"shape": x.shape}
        if isinstance(x, np.generic):
            return {b"__npgeneric__": True, b"data": x.item(), b"dtype": x.dtype.str}
        return x

    return msgpack.packb(obj, default=default)


def openpi_unpack(frame):
    """How openpi's client reads our frames."""

    def hook(obj):
        if b"__ndarray__" in obj:
            return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
        if b"__npgeneric__" in obj:
            return np.dtype(obj[b"dtype"]).type(obj[b"data"])
        return obj

    return msgpack.unpackb(frame, object_hook=hook)
