"""Reproducibility: the same config and seed give bit-identical weights on CPU, and the run
folder records every version and seed needed to repeat it."""

from __future__ import annotations

import hashlib

import torch

import nldpc
from conftest import tiny_config_dict
from nldpc.run.checkpoint import read_log
from nldpc.run.storage import load_tensors

# Mini-batches, so that the seeded shuffling is exercised too.
CONFIG = tiny_config_dict(training={"epochs": 6, "batch_size": 16, "checkpoint_every": 4},
                          initial_states={"n_train": 48, "n_dev": 16, "n_test": 8})


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_same_config_and_seed_give_bit_identical_weights_and_the_folder_records_them(tmp_path):
    first = nldpc.train_run(nldpc.config_from_dict(CONFIG), tmp_path / "a", progress=False)
    # The second run starts from nothing but the first run's folder: its config repeats it.
    second = nldpc.train_run(nldpc.load(first.run_dir).config, tmp_path / "b", progress=False)
    a, b = first.run_dir, second.run_dir
    for name in ("model.safetensors", "splits.safetensors", "config.toml"):
        assert _sha(a / name) == _sha(b / name), name
    ta, _ = load_tensors(a / "checkpoint.safetensors")
    tb, _ = load_tensors(b / "checkpoint.safetensors")
    assert ta.keys() == tb.keys() and all(torch.equal(ta[k], tb[k]) for k in ta)  # optimizer state too
    la, lb = read_log(a / "train_log.jsonl"), read_log(b / "train_log.jsonl")
    assert [(r["train"], r["dev"]) for r in la] == [(r["train"], r["dev"]) for r in lb]

    info = first.info
    assert {"nldpc", "torch", "numpy", "python", "platform"} <= set(info["versions"])
    assert info["versions"]["torch"] == torch.__version__
    rep = info["reproducibility"]
    assert rep["seed"] == CONFIG["seed"] and rep["evaluation_seed"] == first.config.evaluation.seed
    assert rep["torch_threads"] == torch.get_num_threads() and rep["default_dtype"] == "float32"
    # The instruction set torch's CPU kernels were chosen for: runs repeat bit for bit only on the same.
    assert rep["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert set(info["sha256"]) == {"model.safetensors", "config.toml", "splits.safetensors"}


def test_another_seed_gives_other_weights(tmp_path):
    short = {**CONFIG, "training": {**CONFIG["training"], "epochs": 1}}
    runs = [nldpc.train_run(nldpc.config_from_dict({**short, "seed": s}), tmp_path / str(s), progress=False)
            for s in (1, 2)]
    assert _sha(runs[0].run_dir / "model.safetensors") != _sha(runs[1].run_dir / "model.safetensors")
