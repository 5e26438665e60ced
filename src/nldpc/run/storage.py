"""Atomic file writes and pickle-free tensor files (safetensors, through the ``safetensors`` package).

Tensor files are written and read by the ``safetensors`` package (a Rust core that checks every
offset, shape and dtype of the header against the file and never unpickles), so they load
with ``safetensors.torch.load_file`` and files written by it load here (tested).

Files written here also carry a SHA-256 of their tensors in the header metadata
(``nldpc.sha256``), so a flipped byte anywhere in the data is reported as corruption rather
than loaded as wrong numbers. Files without it (written by other tools) load unchecked.

The checksum is a function of the tensors and the metadata alone, not of the file layout:
names in sorted order, each with its dtype, shape and the byte range it would have if the
tensors were laid out one after another in that order, then their little-endian bytes in
that order. That is exactly the header and data section the writer of nldpc 0.1 produced
(before this module used the package), so run folders written by it verify unchanged and
need no migration (tested with a file written the old way), while the package is free to
order and align the data as it likes.

The package writes the metadata keys in the order of a Rust hash map, which changes from call
to call; the header is rewritten with them sorted (the data section and its offsets are the
package's, untouched), so the same tensors give the same bytes and a run folder repeated
with the same config and seed is bit-identical, as ``model.json``'s hashes promise.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save as _st_save

__all__ = ["atomic_write_bytes", "atomic_write_text", "save_tensors", "load_tensors", "tensors_to_bytes",
           "append_line", "CorruptFileError", "CHECKSUM_KEY"]

CHECKSUM_KEY = "nldpc.sha256"

# The dtypes run folders use; the checksum hashes their little-endian bytes.
_DTYPES = {
    torch.float64: ("F64", np.float64),
    torch.float32: ("F32", np.float32),
    torch.float16: ("F16", np.float16),
    torch.int64: ("I64", np.int64),
    torch.int32: ("I32", np.int32),
    torch.bool: ("BOOL", np.bool_),
}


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


def _raw(name: str, t: torch.Tensor) -> tuple[str, bytes]:
    """The dtype code and little-endian bytes of one tensor, as the checksum hashes them."""
    if t.dtype not in _DTYPES:
        raise TypeError(f"save_tensors: unsupported dtype {t.dtype} for {name!r}; "
                        f"expected one of {', '.join(str(d) for d in _DTYPES)}")
    code, ndt = _DTYPES[t.dtype]
    return code, t.numpy().astype(np.dtype(ndt).newbyteorder("<"), copy=False).tobytes()


def _digest(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> str:
    """SHA-256 of ``tensors`` and ``metadata`` in the layout-independent form of the module docstring."""
    entries, chunks, offset = {}, [], 0
    for name in sorted(tensors):
        code, raw = _raw(name, tensors[name])
        entries[name] = {"dtype": code, "shape": list(tensors[name].shape), "data_offsets": [offset, offset + len(raw)]}
        chunks.append(raw)
        offset += len(raw)
    h = hashlib.sha256(json.dumps([entries, metadata], sort_keys=True, separators=(",", ":")).encode())
    for raw in chunks:
        h.update(raw)
    return h.hexdigest()


def tensors_to_bytes(tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> bytes:
    """The safetensors bytes of ``tensors`` (with the ``nldpc.sha256`` checksum), not written."""
    # Own contiguous CPU copies: safetensors refuses tensors that share memory (views of one buffer).
    own = {str(k): v.detach().cpu().clone(memory_format=torch.contiguous_format) for k, v in tensors.items()}
    meta = {str(k): str(v) for k, v in (metadata or {}).items()}
    meta.pop(CHECKSUM_KEY, None)
    meta[CHECKSUM_KEY] = _digest(own, meta)
    return _sorted_metadata(_st_save(own, metadata=meta))


def _sorted_metadata(data: bytes) -> bytes:
    """``data`` (the package's output) with the header's metadata keys in sorted order."""
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + n])
    out = {"__metadata__": dict(sorted(header.pop("__metadata__", {}).items()))}
    out.update(header)  # the tensor entries in the package's (deterministic) order
    head = json.dumps(out, separators=(",", ":")).encode()
    head += b" " * (-len(head) % 8)  # the package's alignment of the data section
    return len(head).to_bytes(8, "little") + head + data[8 + n:]


def save_tensors(path: str | Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> None:
    """Write tensors as a safetensors file, atomically."""
    atomic_write_bytes(path, tensors_to_bytes(tensors, metadata))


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
    if not path.exists():
        raise CorruptFileError(f"{path}: file is missing")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as fh:
            metadata = dict(fh.metadata() or {})
            tensors = {name: fh.get_tensor(name) for name in fh.keys()}  # noqa: SIM118 (not a dict)
    except SafetensorError as exc:
        raise CorruptFileError(f"{path}: truncated or corrupted safetensors file: {exc}") from None
    except OSError as exc:
        raise CorruptFileError(f"{path}: cannot be read: {exc}") from None
    digest = metadata.pop(CHECKSUM_KEY, None)
    if digest is not None:
        try:
            ok = digest == _digest(tensors, metadata)
        except TypeError:  # a dtype nldpc never writes under a checksum of its own
            ok = False
        if not ok:
            raise CorruptFileError(f"{path}: checksum mismatch: the file was modified or damaged")
    return tensors, metadata
