"""Compact, exact encoding of numeric arrays for tracker checkpoints.

A checkpoint is plain JSON. Arrays go in as base64 text of their little-endian bytes
(float64, float32, int64 or complex128), which is exact and about a third of the size of
JSON numbers, and fast to write (no per-element formatting).
"""

from __future__ import annotations

import base64

import numpy as np

_DTYPES = {"f8": "<f8", "f4": "<f4", "i8": "<i8", "c16": "<c16"}


def pack(a, dtype: str = "f8") -> dict:
    """``{"dtype", "shape", "b64"}`` of ``a`` converted to ``dtype`` (f8, f4, i8 or c16)."""
    arr = np.ascontiguousarray(np.asarray(a), dtype=_DTYPES[dtype])
    return {"dtype": dtype, "shape": list(arr.shape), "b64": base64.b64encode(arr.tobytes()).decode("ascii")}


def unpack(d: dict) -> np.ndarray:
    """The array :func:`pack` encoded (a writable copy)."""
    raw = base64.b64decode(d["b64"].encode("ascii"))
    return np.frombuffer(raw, dtype=_DTYPES[d["dtype"]]).reshape(d["shape"]).copy()
