"""``device``: training, evaluation and the statistical certificate on a torch device.

The plumbing (copies of the networks and the plant on the device, states moved there, results back
on the CPU) runs here on the CPU device; only the CUDA part is skipped where there is no GPU.
"""

from __future__ import annotations

import pytest
import torch

import nldpc
from nldpc.certificates.statistical import statistical_certificate
from nldpc.cli import main
from nldpc.evaluation import check_device
from nldpc.run.config import ConfigError, with_overrides

CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="no CUDA device here")
no_cuda = pytest.mark.skipif(CUDA, reason="the refusal is of a machine without CUDA")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from conftest import tiny_config_dict

    torch.set_num_threads(1)
    cfg = nldpc.config_from_dict(tiny_config_dict())
    return nldpc.train_run(cfg, tmp_path_factory.mktemp("run"), progress=False)


def _rates(results):
    return {k: (v.reach_rate, v.input_violations, v.state_violations, v.decrease_rate, v.mean_cost)
            for k, v in results.items()}


def test_bad_device_names_are_refused_naming_the_field():
    with pytest.raises(ValueError, match=r"device: expected a torch device .* got 'gpu0'"):
        check_device("gpu0")
    assert check_device("cpu") == torch.device("cpu")


@no_cuda
def test_cuda_without_a_gpu_is_refused_before_any_work(tiny_run, tmp_path, capsys):
    with pytest.raises(ValueError, match="CUDA is not available here"):
        check_device("cuda", field="device")
    with pytest.raises(ValueError, match="CUDA is not available here"):
        nldpc.evaluate_run(tiny_run, write=False, device="cuda")
    for argv in (["evaluate", str(tiny_run.run_dir), "--device", "cuda"],
                 ["certify", str(tiny_run.run_dir), "--device", "cuda"],
                 ["train", "--out", str(tmp_path / "r"), "--device", "cuda"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2 and "CUDA is not available here" in capsys.readouterr().err
    cfg = with_overrides(tiny_run.config, training={"device": "cuda"})
    with pytest.raises(ConfigError, match="training.device: 'cuda', but CUDA is not available here"):
        nldpc.train_run(cfg, tmp_path / "cuda_run", progress=False)
    assert not (tmp_path / "r").exists() and not (tmp_path / "cuda_run").exists()


def test_evaluation_on_a_device_is_the_cpu_evaluation_and_leaves_the_run_alone(tiny_run):
    ref = nldpc.evaluate_run(tiny_run, write=False)
    got = nldpc.evaluate_run(tiny_run, write=False, device="cpu")
    assert _rates(got) == _rates(ref)
    assert next(tiny_run.policy.parameters()).device.type == "cpu"


def test_statistical_certificate_on_a_device_counts_the_same_failures(tiny_run):
    run = tiny_run
    kw = {"m": 600, "delta": 1e-3, "steps": 20, "seed": 11, "batch_size": 256}
    ref = statistical_certificate(run.problem, run.policy, run.lyapunov, **kw)
    got = statistical_certificate(run.problem, run.policy, run.lyapunov, device="cpu", **kw)
    assert got.failures == ref.failures and got.successes == ref.successes
    assert got.failing_states == ref.failing_states


@needs_cuda
def test_cuda_evaluation_and_certificate_agree_with_the_cpu(tiny_run):
    ref = nldpc.evaluate_run(tiny_run, write=False)
    got = nldpc.evaluate_run(tiny_run, write=False, device="cuda")
    assert list(got) == list(ref)
    for k, r in ref.items():
        g = got[k]
        assert abs(r.reach_rate - g.reach_rate) <= 0.01 and abs(r.mean_cost - g.mean_cost) <= 1e-3 * (
            1 + abs(r.mean_cost)), (r, g)
    run = tiny_run
    kw = {"m": 600, "delta": 1e-3, "steps": 20, "seed": 11}
    a = statistical_certificate(run.problem, run.policy, run.lyapunov, **kw)
    b = statistical_certificate(run.problem, run.policy, run.lyapunov, device="cuda", **kw)
    assert abs(a.successes - b.successes) <= 3  # float32 rounding may flip a borderline state


@needs_cuda
def test_training_on_cuda_runs_and_saves_cpu_weights(tmp_path):
    from conftest import tiny_config_dict

    cfg = nldpc.config_from_dict(tiny_config_dict(training={"device": "cuda", "epochs": 2}))
    run = nldpc.train_run(cfg, tmp_path / "r", progress=False)
    assert run.training.status == "complete"
    assert all(p.device.type == "cpu" and torch.isfinite(p).all() for p in run.policy.parameters())
