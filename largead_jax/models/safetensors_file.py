"""Read a .safetensors file (open_clip's and Hugging Face's weight format) into numpy arrays.

The format (huggingface/safetensors, its README): an 8-byte little-endian header length N, N
bytes of JSON mapping each tensor name to its dtype, shape and [begin, end) byte offsets into
the data that follows, and an optional "__metadata__" entry. Nothing in it executes; the
offsets, sizes and shapes are still checked before anything is read, and the file is named in
every error.
"""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from ..common.errors import ExpectedError

MAX_HEADER_BYTES = 100 << 20
_DTYPES = {"F64": np.float64, "F32": np.float32, "F16": np.float16, "I64": np.int64, "I32": np.int32,
           "I16": np.int16, "I8": np.int8, "U8": np.uint8, "BOOL": np.bool_}


class SafetensorsError(ExpectedError, ValueError):
    pass


def _dtype(name, path, key):
    if name == "BF16":
        import ml_dtypes

        return np.dtype(ml_dtypes.bfloat16)
    if name not in _DTYPES:
        raise SafetensorsError(f"{path}: tensor {key!r} has unsupported dtype {name!r}")
    return np.dtype(_DTYPES[name])


def read_safetensors(path) -> dict[str, np.ndarray]:
    p = Path(path)
    size = p.stat().st_size
    with open(p, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise SafetensorsError(f"{p}: {size} bytes, too short for a safetensors header")
        n = struct.unpack("<Q", head)[0]
        if n > min(MAX_HEADER_BYTES, size - 8):
            raise SafetensorsError(f"{p}: header claims {n} bytes, the file has {size - 8} after the length")
        try:
            header = json.loads(f.read(n))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise SafetensorsError(f"{p}: header is not JSON ({e})") from None
        if not isinstance(header, dict):
            raise SafetensorsError(f"{p}: header is not a JSON object")
        data_len = size - 8 - n
        out = {}
        for key, info in header.items():
            if key == "__metadata__":
                continue
            try:
                dt, shape, (begin, end) = _dtype(info["dtype"], p, key), [int(s) for s in info["shape"]], info["data_offsets"]
            except (KeyError, TypeError, ValueError):
                raise SafetensorsError(f"{p}: tensor {key!r} has a malformed entry {info!r}") from None
            want = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
            if min(shape, default=0) < 0 or not 0 <= begin <= end <= data_len or end - begin != want:
                raise SafetensorsError(f"{p}: tensor {key!r} ({info['dtype']} {shape}) has byte range [{begin}, {end}) "
                                       f"of {end - begin} bytes; it needs {want} inside the {data_len} data bytes")
            f.seek(8 + n + begin)
            out[key] = np.frombuffer(f.read(end - begin), dt).reshape(shape).copy()
    return out
