"""Atomic file writes and a pickle-free tensor format (safetensors).

The safetensors layout is small enough to write here without a dependency: an 8-byte
little-endian header length, a JSON header mapping names to dtype, shape and byte
offsets, then the raw little-endian bytes. Files written here load with the
``safetensors`` package and vice versa (tested).
"""

from __future__ import annotations

import json
import os
import struct
import tempfile
from pathlib import Path

import numpy as np
import torch

__all__ = ["atomic_write_bytes", "atomic_write_text", "save_tensors", "load_tensors", "CorruptFileError"]

_DTYPES = {
    torch.float64: ("F64", np.float64),
    torch.float32: ("F32", np.float32),
    torch.float16: ("F16", np.float16),
    torch.int64: ("I64", np.int64),
    torch.int32: ("I32", np.int32),
    torch.bool: ("BOOL", np.bool_),
}
_BY_CODE = {code: (tdt, ndt) for tdt, (code, ndt) in _DTYPES.items()}


class CorruptFileError(ValueError):
    """A run-folder file is missing, truncated or not in the expected format."""


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file and ``os.replace``.

    A crash leaves either the old file or the new one, never a partial file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Text version of :func:`atomic_write_bytes` (UTF-8)."""
    atomic_write_bytes(path, text.encode("utf-8"))


def save_tensors(path: str | Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> None:
    """Write tensors as a safetensors file, atomically."""
    header: dict = {}
    chunks, offset = [], 0
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        if t.dtype not in _DTYPES:
            raise TypeError(f"save_tensors: unsupported dtype {t.dtype} for {name!r}")
        code, ndt = _DTYPES[t.dtype]
        raw = t.numpy().astype(np.dtype(ndt).newbyteorder("<"), copy=False).tobytes()
        header[name] = {"dtype": code, "shape": list(t.shape), "data_offsets": [offset, offset + len(raw)]}
        chunks.append(raw)
        offset += len(raw)
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    hbytes = json.dumps(header, separators=(",", ":")).encode()
    hbytes += b" " * (-len(hbytes) % 8)  # align the data section to 8 bytes
    atomic_write_bytes(path, struct.pack("<Q", len(hbytes)) + hbytes + b"".join(chunks))


def load_tensors(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Read a safetensors file without pickle.

    Returns
    -------
    tensors : dict of str to Tensor
    metadata : dict of str to str

    Raises
    ------
    CorruptFileError
        If the file is missing, truncated or malformed.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CorruptFileError(f"{path}: file is missing") from None
    if len(data) < 8:
        raise CorruptFileError(f"{path}: truncated ({len(data)} bytes), not a safetensors file")
    (n,) = struct.unpack("<Q", data[:8])
    if n > len(data) - 8:
        raise CorruptFileError(f"{path}: truncated: header says {n} bytes, file has {len(data) - 8}")
    try:
        header = json.loads(data[8:8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CorruptFileError(f"{path}: corrupted header: {exc}") from None
    if not isinstance(header, dict):
        raise CorruptFileError(f"{path}: corrupted header")
    metadata = header.pop("__metadata__", {}) or {}
    body = memoryview(data)[8 + n:]
    out = {}
    for name, info in header.items():
        try:
            tdt, ndt = _BY_CODE[info["dtype"]]
            start, end = info["data_offsets"]
            shape = tuple(int(s) for s in info["shape"])
        except (KeyError, TypeError, ValueError):
            raise CorruptFileError(f"{path}: corrupted entry for {name!r}") from None
        count = int(np.prod(shape)) if shape else 1
        if not (0 <= start <= end <= len(body)) or end - start != count * np.dtype(ndt).itemsize:
            raise CorruptFileError(f"{path}: truncated or corrupted data for {name!r}")
        arr = np.frombuffer(body[start:end], dtype=np.dtype(ndt).newbyteorder("<")).reshape(shape)
        out[name] = torch.from_numpy(arr.astype(ndt, copy=True))
    return out, metadata
