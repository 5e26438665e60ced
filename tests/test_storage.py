"""Pickle-free tensor files, atomic writes, and clear errors on corrupted files."""

from __future__ import annotations

import pytest
import torch

from nldpc.run.storage import CorruptFileError, atomic_write_text, load_tensors, save_tensors


def test_roundtrip_and_compatibility_with_safetensors(tmp_path):
    st = pytest.importorskip("safetensors.torch")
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
    mine, _ = load_tensors(q)
    assert all(torch.equal(mine[k], v) for k, v in tensors.items())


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
