"""Pickle-free tensor files, atomic writes, and clear errors on corrupted files."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest
import safetensors.torch as st
import torch

from nldpc.run.storage import CHECKSUM_KEY, CorruptFileError, atomic_write_text, load_tensors, save_tensors

# Written by the hand-written writer of nldpc 0.1 (commit c412c17), before the safetensors package.
OLD_FORMAT = Path(__file__).parent / "data" / "nldpc_0_1_format.safetensors"


def test_roundtrip_and_compatibility_with_safetensors(tmp_path):
    tensors = {"a": torch.randn(3, 4), "b": torch.arange(5, dtype=torch.int64), "c": torch.randn(2).double(),
               "scalar": torch.tensor(1.5)}
    p = tmp_path / "w.safetensors"
    save_tensors(p, tensors, {"k": "v"})
    back, meta = load_tensors(p)
    assert meta == {"k": "v"}
    for k, v in tensors.items():
        assert torch.equal(back[k], v)
    theirs = st.load_file(str(p))
    assert all(torch.equal(theirs[k], v) for k, v in tensors.items())
    q = tmp_path / "theirs.safetensors"
    st.save_file(tensors, str(q))
    mine, meta = load_tensors(q)
    assert all(torch.equal(mine[k], v) for k, v in tensors.items())
    assert meta == {}  # no checksum of ours: loaded unchecked


def test_files_are_written_by_the_safetensors_package(tmp_path):
    """The bytes on disk are the package's own serialisation (its layout and alignment), checksum included."""
    tensors = {"w": torch.randn(3, 2), "n": torch.arange(4, dtype=torch.int64), "m": torch.tensor([True, False])}
    p = tmp_path / "w.safetensors"
    save_tensors(p, tensors, {"k": "v"})
    with st.safe_open(str(p), framework="pt") as fh:
        meta = fh.metadata()
    assert set(meta) == {"k", CHECKSUM_KEY} and len(meta[CHECKSUM_KEY]) == 64
    ours, theirs = p.read_bytes(), st.save(tensors, metadata=meta)
    n, m = struct.unpack("<Q", ours[:8])[0], struct.unpack("<Q", theirs[:8])[0]
    assert json.loads(ours[8:8 + n]) == json.loads(theirs[8:8 + m])  # the package's header ...
    assert ours[8 + n:] == theirs[8 + m:]  # ... and its data section, byte for byte


def test_the_same_tensors_give_the_same_bytes(tmp_path):
    """The package orders metadata keys by hash, differently per call; run folders must stay bit-identical."""
    tensors = {"w": torch.randn(3, 2), "n": torch.arange(4, dtype=torch.int64)}
    meta = {"format": "nldpc", "epoch": "3", "phase": "joint", "z": "last"}
    files = []
    for k in range(12):
        save_tensors(tmp_path / f"{k}.safetensors", tensors, meta)
        files.append((tmp_path / f"{k}.safetensors").read_bytes())
    assert len(set(files)) == 1
    assert all(torch.equal(st.load_file(str(tmp_path / "0.safetensors"))[k], v) for k, v in tensors.items())


def test_old_format_run_files_still_load_and_are_still_checked(tmp_path):
    """Files of nldpc 0.1 (tensors in name order, metadata last) verify against their checksum unchanged."""
    tensors, meta = load_tensors(OLD_FORMAT)
    assert meta == {"format": "nldpc", "commit": "c412c17"}
    assert tensors["count"].tolist() == [0, 1, 2] and tensors["mask"].tolist() == [True, False]
    assert tensors["policy.0.bias"].dtype == torch.float64 and tensors["scalar"].item() == 1.5
    assert tensors["policy.0.weight"][0, 0].item() == pytest.approx(1.5409960746765137, abs=0)
    data = bytearray(OLD_FORMAT.read_bytes())
    data[-1] ^= 0x01  # one bit of the last tensor
    p = tmp_path / "old.safetensors"
    p.write_bytes(bytes(data))
    with pytest.raises(CorruptFileError, match="checksum mismatch"):
        load_tensors(p)


def test_checksum_does_not_depend_on_the_layout(tmp_path):
    """Re-saved by the package itself (another order of the data), a file keeps verifying; edits do not."""
    tensors, meta = load_tensors(OLD_FORMAT)
    with st.safe_open(str(OLD_FORMAT), framework="pt") as fh:
        full = fh.metadata()
    p = tmp_path / "resaved.safetensors"
    st.save_file(tensors, str(p), metadata=full)
    assert p.read_bytes() != OLD_FORMAT.read_bytes()
    assert load_tensors(p)[1] == meta
    st.save_file(tensors, str(p), metadata={**full, "commit": "0000000"})
    with pytest.raises(CorruptFileError, match="checksum mismatch"):
        load_tensors(p)
    tensors["count"] = torch.tensor([0, 1, 3])
    st.save_file(tensors, str(p), metadata=full)
    with pytest.raises(CorruptFileError, match="checksum mismatch"):
        load_tensors(p)


def test_header_that_lies_about_sizes_is_refused(tmp_path):
    """Offsets past the end of the file are refused before any tensor is built."""
    p = tmp_path / "w.safetensors"
    save_tensors(p, {"a": torch.zeros(4)})
    data = p.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    header["a"]["data_offsets"] = [0, 1 << 40]
    h = json.dumps(header).encode()
    p.write_bytes(struct.pack("<Q", len(h)) + h + data[8 + n:])
    with pytest.raises(CorruptFileError, match="w.safetensors"):
        load_tensors(p)


@pytest.mark.parametrize("damage", ["empty", "truncated", "header", "missing"])
def test_corrupted_tensor_file_gives_clear_error(tmp_path, damage):
    p = tmp_path / "w.safetensors"
    save_tensors(p, {"a": torch.randn(10)})
    data = p.read_bytes()
    if damage == "empty":
        p.write_bytes(b"")
    elif damage == "truncated":
        p.write_bytes(data[:-7])
    elif damage == "header":
        p.write_bytes(data[:8] + b"#" * 8 + data[16:])
    else:
        p.unlink()
    with pytest.raises(CorruptFileError, match="w.safetensors"):
        load_tensors(p)


def test_atomic_write_leaves_old_file_on_failure(tmp_path, monkeypatch):
    p = tmp_path / "f.txt"
    atomic_write_text(p, "old")

    def boom(*args):
        raise OSError("disk full")

    monkeypatch.setattr("nldpc.run.storage.os.replace", boom)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(p, "new")
    assert p.read_text() == "old"
    assert [q.name for q in tmp_path.iterdir()] == ["f.txt"]


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_write_honours_the_umask(tmp_path, umask, mode):
    import os
    import stat

    old = os.umask(umask)
    try:
        p = tmp_path / "f.txt"
        atomic_write_text(p, "new")
        assert stat.S_IMODE(p.stat().st_mode) == mode  # as open(path, "w") would create it
        atomic_write_text(p, "again")  # replacing an existing file: the mode still comes from the umask
        assert stat.S_IMODE(p.stat().st_mode) == mode and p.read_text() == "again"
        save_tensors(tmp_path / "w.safetensors", {"a": torch.zeros(2)})
        assert stat.S_IMODE((tmp_path / "w.safetensors").stat().st_mode) == mode
        assert os.umask(umask) == umask  # the process umask was not changed
    finally:
        os.umask(old)
    assert sorted(q.name for q in tmp_path.iterdir()) == ["f.txt", "w.safetensors"]  # no temporary file left


def test_atomic_write_removes_its_temporary_file_when_the_write_fails(tmp_path, monkeypatch):
    import os

    p = tmp_path / "f.txt"
    atomic_write_text(p, "old")
    real_fsync = os.fsync

    def boom(fd):
        raise OSError("I/O error")

    monkeypatch.setattr("nldpc.run.storage.os.fsync", boom)
    with pytest.raises(OSError, match="I/O error"):
        atomic_write_text(p, "new")
    monkeypatch.setattr("nldpc.run.storage.os.fsync", real_fsync)
    assert p.read_text() == "old"
    assert [q.name for q in tmp_path.iterdir()] == ["f.txt"]
