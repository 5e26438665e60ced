"""CasADi export: every activation as torch computes it, parity in float64, the files, refusals, the CLI."""

from __future__ import annotations

import copy
import dataclasses
import json
import sys

import casadi
import numpy as np
import pytest
import torch

import nldpc
from nldpc import export
from nldpc.cli import main as cli_main
from nldpc.export import casadi_export
from nldpc.export.graph import Activation
from nldpc.nn.activations import SmoothReLU
from nldpc.nn.describe import describe_activation

CONFIG = {
    "name": "di-casadi test",
    "seed": 0,
    "plant": {"type": "linear", "A": [[1.2, 1.0], [0.0, 1.0]], "B": [[1.0], [0.5]]},
    "constraints": {"x_min": -4.0, "x_max": 4.0, "u_min": -1.0, "u_max": 1.0},
    "objective": {"horizon": 5, "Q_x": 5.0, "Q_u": 0.5, "terminal_cost": "dare"},
    "initial_states": {"distribution": "normal", "scale": 2.0, "n_train": 32, "n_dev": 16, "n_test": 8},
    "policy": {"layers": 2, "width": 8, "activation": "tanh", "saturation": "tanh", "zero_at_origin": True,
               "base": "lqr", "input_scale": "state_box"},
    "lyapunov": {"type": "icnn", "layers": 2, "width": 8, "offset": "tangent"},
    "training": {"epochs": 2, "rollout": "closed_loop"},
}

# Non-default parameters, so a formula that ignored one would show.
MODULES = {
    "relu": torch.nn.ReLU(), "tanh": torch.nn.Tanh(), "elu": torch.nn.ELU(alpha=0.7),
    "gelu": torch.nn.GELU(), "gelu_tanh": torch.nn.GELU(approximate="tanh"),
    "softplus": torch.nn.Softplus(beta=2.0, threshold=1.0), "leaky_relu": torch.nn.LeakyReLU(0.2),
    "smooth_relu": SmoothReLU(0.3),
}


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> nldpc.TrainedRun:
    trained = nldpc.train_run(nldpc.config_from_dict(CONFIG), tmp_path_factory.mktemp("run"), progress=False)
    return nldpc.load(trained.run_dir)


def box_states(run, n: int = 2000) -> np.ndarray:
    lo, hi = run.problem.state_set.lower.double().numpy(), run.problem.state_set.upper.double().numpy()
    return lo + (hi - lo) * np.random.default_rng(1).random((n, lo.size))


@pytest.mark.parametrize("name", list(MODULES))
def test_every_activation_is_torchs_formula(name):
    """On a grid through every branch point (0, d, threshold / beta, large |z|), to 1e-12."""
    module = MODULES[name]
    act = describe_activation(module, "test")
    assert act.name == name
    z = np.concatenate([np.linspace(-40, 40, 4001), [0.0, 0.3, 0.5, -1e-9, 1e-9, 300.0, -300.0]])
    zs = casadi.SX.sym("z", z.size)
    f = casadi.Function("s", [zs], [casadi_export._activation(casadi, act, zs)])
    got = np.asarray(f(z)).ravel()
    with torch.no_grad():
        want = module(torch.as_tensor(z)).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_softplus_threshold_is_torchs_branch():
    """Above threshold / beta torch returns z itself, not log1p(exp(beta z)) / beta (a gap of 0.13 at z = 0.6)."""
    act = Activation("softplus", (("beta", 2.0), ("threshold", 1.0)))
    zs = casadi.SX.sym("z")
    f = casadi.Function("s", [zs], [casadi_export._activation(casadi, act, zs)])
    assert float(f(0.6)) == 0.6
    assert float(f(0.4)) == pytest.approx(np.log1p(np.exp(0.8)) / 2, abs=1e-15)


@pytest.mark.parametrize("act", [Activation("silu"), Activation("softplus", (("beta", 1.0),)),
                                 Activation("elu", (("alpha", 1.0), ("inplace", 0.0)))])
def test_an_activation_without_exact_formula_is_refused(act):
    with pytest.raises(export.UnsupportedActivationError, match=act.name):
        casadi_export._activation(casadi, act, casadi.SX.sym("z"))


def random_models(act: str, sat: str, v_act: str):
    torch.manual_seed(3)
    policy = nldpc.MLPPolicy(3, 2, 4, layers=2, width=12, activation_name="gelu" if act == "gelu_tanh" else act,
                             saturation=sat, u_lower=[-1.0, -0.5], u_upper=[2.0, 0.5], zero_at_origin=True,
                             base_gains=np.random.default_rng(0).normal(size=(4, 2, 3)), input_scale=[2.0, 1.0, 0.5])
    if act in ("gelu_tanh", "smooth_relu", "softplus"):  # non-default modules, so the parameters matter
        policy.net[1] = policy.net[3] = {"gelu_tanh": MODULES["gelu_tanh"], "smooth_relu": MODULES["smooth_relu"],
                                         "softplus": MODULES["softplus"]}[act]
    with torch.no_grad():  # larger weights than the default init, so every branch is visited
        for p in policy.parameters():
            p.mul_(3.0)
    rank = 2 if v_act.endswith("+R") else 0
    lyap = (nldpc.QuadraticLyapunov(3) if v_act == "quadratic"
            else nldpc.ICNNLyapunov(3, layers=2, width=6, activation_name=v_act.removesuffix("+R"), offset="tangent",
                                    eps=0.01, quadratic_rank=rank))
    if rank:  # the learned quadratic term ||R x||^2
        with torch.no_grad():
            lyap.R.copy_(torch.randn(rank, 3))
    return policy.eval(), lyap.eval()


CASES = [("relu", "none", "relu"), ("tanh", "clamp", "smooth_relu"), ("elu", "tanh", "softplus"),
         ("gelu", "none", "leaky_relu"), ("gelu_tanh", "clamp", "relu"), ("softplus", "tanh", "quadratic"),
         ("leaky_relu", "clamp", "softplus"), ("smooth_relu", "tanh", "relu"), ("relu", "clamp", "relu+R")]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_policy_and_lyapunov_match_torch_in_float64(case):
    policy, lyap = random_models(*case)
    x_e, u_e = np.array([0.5, -1.0, 2.0]), np.array([0.25, -0.1])
    fn = casadi_export.policy_function(export.policy_graph(policy, x_e=x_e, u_e=u_e), name="pi")
    vfn = casadi_export.lyapunov_function(export.lyapunov_graph(lyap, x_e=x_e), name="V")
    x = np.random.default_rng(5).uniform(-4, 4, size=(2000, 3))
    with torch.no_grad():
        want_u = copy.deepcopy(policy).double().first_action(torch.as_tensor(x)).numpy() + u_e
        want_v = copy.deepcopy(lyap).double()(torch.as_tensor(x)).numpy()
    assert np.abs(casadi_export.evaluate(fn, x + x_e) - want_u).max() <= 1e-9
    assert np.abs(casadi_export.evaluate(vfn, x + x_e)[:, 0] - want_v).max() <= 1e-9
    assert (fn.size1_in(0), fn.size1_out(0), vfn.size1_out(0)) == (3, 2, 1)


def test_export_writes_loadable_functions_that_match_torch(run, tmp_path):
    res = export.export_casadi(run, tmp_path, lyapunov=True)
    stem = "di_casadi_test"
    assert [f.name for f in res.files] == [f"{stem}_policy.casadi", f"{stem}_lyapunov.casadi",
                                           f"{stem}_policy.casadi.json"]
    pi = casadi.Function.load(str(tmp_path / f"{stem}_policy.casadi"))
    V = casadi.Function.load(str(tmp_path / f"{stem}_lyapunov.casadi"))
    assert (pi.name(), V.name()) == (f"{stem}_policy", f"{stem}_lyapunov")
    x = box_states(run)
    with torch.no_grad():
        want_u = copy.deepcopy(run.policy).double().first_action(torch.as_tensor(x)).numpy()
        want_v = copy.deepcopy(run.lyapunov).double()(torch.as_tensor(x)).numpy()
    assert np.abs(casadi_export.evaluate(pi, x) - want_u).max() <= 1e-6
    assert np.abs(casadi_export.evaluate(V, x)[:, 0] - want_v).max() <= 1e-6
    meta = json.loads((tmp_path / f"{stem}_policy.casadi.json").read_text())
    assert meta["dtype"] == "float64" and meta["check"]["max_abs_error"] <= 1e-6
    assert meta["check"]["lyapunov_max_abs_error"] <= 1e-6 and meta["casadi_version"] == casadi.__version__
    # Symbolic use, as in an MPC: the Jacobian of the policy equals torch's autograd one.
    xs = casadi.MX.sym("x", 2)
    jac = casadi.Function("J", [xs], [casadi.jacobian(pi(xs), xs)])
    x0 = torch.tensor([[0.7, -0.3]], dtype=torch.float64, requires_grad=True)
    (g,) = torch.autograd.grad(copy.deepcopy(run.policy).double().first_action(x0).sum(), x0)
    np.testing.assert_allclose(np.asarray(jac([0.7, -0.3])).ravel(), g.numpy().ravel(), atol=1e-9)


def test_unsupported_activation_writes_nothing(run, tmp_path):
    broken = copy.deepcopy(run.policy)
    broken.net[1] = torch.nn.SiLU()
    with pytest.raises(export.UnsupportedActivationError, match="SiLU"):
        export.export_casadi(dataclasses.replace(run, policy=broken), tmp_path)
    assert not list(tmp_path.iterdir())


def test_cli_format_casadi(run, tmp_path, capsys):
    assert cli_main(["export", str(run.run_dir), "--format", "casadi", "--out", str(tmp_path), "--name", "di"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["di_policy.casadi", "di_policy.casadi.json"]
    assert "casadi vs the torch policy" in capsys.readouterr().err
    assert float(casadi.Function.load(str(tmp_path / "di_policy.casadi"))([0.0, 0.0])) == pytest.approx(0, abs=1e-12)


def test_missing_casadi_says_how_to_install(run, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "casadi", None)
    with pytest.raises(ImportError, match=r"pip install 'nldpc\[casadi\]'"):
        export.export_casadi(run, tmp_path)
    assert cli_main(["export", str(run.run_dir), "--format", "all", "--out", str(tmp_path)]) == 2
    assert "optional dependency 'casadi'" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
