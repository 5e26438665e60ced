"""Pickle-free tensor files, atomic writes, and clear errors on corrupted files."""

from __future__ import annotations

import pytest
import torch

from nldpc.storage import CorruptFileError, atomic_write_text, load_tensors, save_tensors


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

    monkeypatch.setattr("nldpc.storage.os.replace", boom)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(p, "new")
    assert p.read_text() == "old"
    assert [q.name for q in tmp_path.iterdir()] == ["f.txt"]
