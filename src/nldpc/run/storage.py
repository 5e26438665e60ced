"""Atomic file writes and a pickle-free tensor format (safetensors).

The safetensors layout is small enough to write here without a dependency: an 8-byte
little-endian header length, a JSON header mapping names to dtype, shape and byte
offsets, then the raw little-endian bytes. Files written here load with the
``safetensors`` package and vice versa (tested).

Files written here also carry a SHA-256 of their tensors in the header metadata
(``nldpc.sha256``), so a flipped byte anywhere in the data is reported as corruption
rather than loaded as wrong numbers. Files without it (written by other tools) load
unchecked. Loading never unpickles and never trusts sizes from the header: every
offset, shape and dtype is checked against the file before any tensor is built.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import secrets
import struct
from pathlib import Path

import numpy as np
import torch

__all__ = ["atomic_write_bytes", "atomic_write_text", "save_tensors", "load_tensors", "tensors_to_bytes",
           "append_line", "CorruptFileError", "CHECKSUM_KEY"]

CHECKSUM_KEY = "nldpc.sha256"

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


def _fsync_dir(path: Path) -> None:
    """Make a rename in ``path`` durable (best effort: not every platform opens directories)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file and ``os.replace``.

    A crash leaves either the old file or the new one, never a partial file. The file gets
    the mode ``open(path, "w")`` would give a new file (``0o666`` less the umask, e.g.
    ``0o644``), also when it replaces an existing file of another mode; the process umask is
    not touched. On failure the temporary file is removed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0) | getattr(os, "O_CLOEXEC", 0)
    while True:  # tempfile.mkstemp would create the file 0o600 whatever the umask
        tmp = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp"
        try:
            fd = os.open(tmp, flags, 0o666)
            break
        except FileExistsError:
            continue
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Text version of :func:`atomic_write_bytes` (UTF-8)."""
    atomic_write_bytes(path, text.encode("utf-8"))


def append_line(fd: int, text: str) -> None:
    """Append one line to a file opened with ``os.O_APPEND`` in a single ``write`` call.

    A process killed at any moment leaves the line either whole or (at worst, on a
    full disk) cut at its end, never interleaved with another; readers drop a last
    line without its newline.
    """
    data = (text.rstrip("\n") + "\n").encode("utf-8")
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _digest(entries: dict, metadata: dict, body: bytes | memoryview) -> str:
    h = hashlib.sha256(json.dumps([entries, metadata], sort_keys=True, separators=(",", ":")).encode())
    h.update(body)
    return h.hexdigest()


def tensors_to_bytes(tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> bytes:
    """The safetensors bytes of ``tensors`` (with the ``nldpc.sha256`` checksum), not written."""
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
    meta = {str(k): str(v) for k, v in (metadata or {}).items()}
    meta.pop(CHECKSUM_KEY, None)
    body = b"".join(chunks)
    meta[CHECKSUM_KEY] = _digest(header, meta, body)
    header["__metadata__"] = meta
    hbytes = json.dumps(header, separators=(",", ":")).encode()
    hbytes += b" " * (-len(hbytes) % 8)  # align the data section to 8 bytes
    return struct.pack("<Q", len(hbytes)) + hbytes + body


def save_tensors(path: str | Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> None:
    """Write tensors as a safetensors file, atomically."""
    atomic_write_bytes(path, tensors_to_bytes(tensors, metadata))


def _entry(path: Path, name: str, info, body_len: int) -> tuple[np.dtype, tuple[int, ...], int, int]:
    """Check one header entry against the file; return its numpy dtype, shape and byte range."""
    try:
        _, ndt = _BY_CODE[info["dtype"]]
        start, end = (int(v) for v in info["data_offsets"])
        shape = tuple(int(s) for s in info["shape"])
    except (KeyError, TypeError, ValueError):
        raise CorruptFileError(f"{path}: corrupted entry for {name!r} in the header") from None
    if any(s < 0 for s in shape) or not (0 <= start <= end <= body_len):
        raise CorruptFileError(f"{path}: truncated or corrupted data for {name!r}")
    if end - start != math.prod(shape) * np.dtype(ndt).itemsize:
        raise CorruptFileError(f"{path}: truncated or corrupted data for {name!r} (size does not match its shape)")
    return np.dtype(ndt), shape, start, end


def load_tensors(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Read a safetensors file without pickle.

    Returns
    -------
    tensors : dict of str to Tensor
    metadata : dict of str to str
        Without the checksum entry.

    Raises
    ------
    CorruptFileError
        If the file is missing, truncated, malformed, or its checksum does not match.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CorruptFileError(f"{path}: file is missing") from None
    except OSError as exc:
        raise CorruptFileError(f"{path}: cannot be read: {exc}") from None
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
        raise CorruptFileError(f"{path}: corrupted header (not a JSON object)")
    metadata = header.pop("__metadata__", None) or {}
    if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
        raise CorruptFileError(f"{path}: corrupted header metadata")
    body = memoryview(data)[8 + n:]
    entries = {name: _entry(path, name, info, len(body)) for name, info in header.items()}
    metadata = dict(metadata)
    digest = metadata.pop(CHECKSUM_KEY, None)
    if digest is not None and digest != _digest(header, metadata, body):
        raise CorruptFileError(f"{path}: checksum mismatch: the file was modified or damaged")
    out = {}
    for name, (ndt, shape, start, end) in entries.items():
        arr = np.frombuffer(body[start:end], dtype=ndt.newbyteorder("<")).reshape(shape)
        out[name] = torch.from_numpy(arr.astype(ndt, copy=True))
    return out, metadata
