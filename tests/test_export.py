"""Export to ONNX and C: parity with the torch policy, rollouts, errors and the CLI."""

from __future__ import annotations

import copy
import ctypes
import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import nldpc
from nldpc import export
from nldpc.cli import main as cli_main
from nldpc.export import c_export, onnx_export, torchscript_export
from nldpc.export.aoti_export import CompileError, compile_package, load_package
from nldpc.nn.activations import SmoothReLU

GCC = shutil.which("gcc")
needs_gcc = pytest.mark.skipif(GCC is None, reason="gcc not found")
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Wshadow", "-Werror", "-O2"]
N_STATES = 10_000

CONFIG = {
    "name": "di-export test",
    "seed": 0,
    "recipe": "fixed",
    "plant": {"type": "linear", "A": [[1.2, 1.0], [0.0, 1.0]], "B": [[1.0], [0.5]]},
    "constraints": {"x_min": -4.0, "x_max": 4.0, "u_min": -1.0, "u_max": 1.0},
    "objective": {"horizon": 10, "Q_x": 5.0, "Q_u": 0.5, "terminal_cost": "dare"},
    "initial_states": {"distribution": "normal", "scale": 2.0, "n_train": 64, "n_dev": 32, "n_test": 8},
    "policy": {"layers": 3, "width": 16, "activation": "relu", "saturation": "tanh", "zero_at_origin": True,
               "base": "lqr", "input_scale": "state_box"},
    "lyapunov": {"type": "icnn", "layers": 2, "width": 8, "offset": "tangent"},
    "training": {"epochs": 2, "rollout": "closed_loop"},
}


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> nldpc.TrainedRun:
    """A tiny trained run with every folded feature: input scale, pi(0) = 0, LQR base, tanh saturation."""
    trained = nldpc.train_run(nldpc.config_from_dict(CONFIG), tmp_path_factory.mktemp("run"), progress=False)
    return nldpc.load(trained.run_dir)


def box_states(run: nldpc.TrainedRun, n: int = N_STATES, seed: int = 1) -> np.ndarray:
    """``n`` states uniform in the state box, float64 (n, nx)."""
    lo, hi = (run.problem.state_set.lower.double().numpy(), run.problem.state_set.upper.double().numpy())
    return lo + (hi - lo) * np.random.default_rng(seed).random((n, lo.size))


def torch_policy(policy: torch.nn.Module, x: np.ndarray, dtype: torch.dtype) -> np.ndarray:
    net = copy.deepcopy(policy).to(dtype)
    with torch.no_grad():
        return net.first_action(torch.as_tensor(x, dtype=dtype)).double().numpy()


def rel_err(got: np.ndarray, ref: np.ndarray) -> float:
    """Largest error relative to the output scale (at least 1)."""
    return float(np.max(np.abs(got - ref)) / max(1.0, float(np.max(np.abs(ref)))))


class CPolicy:
    """The generated C compiled with gcc (strict warnings as errors) into a shared library."""

    def __init__(self, src: c_export.CSources, folder: Path, *, dtype: str, lyapunov: bool = False) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / src.header_name).write_text(src.header)
        (folder / src.source_name).write_text(src.source)
        name, T = src.header_name[: -len("_policy.h")], c_export.C_TYPES[dtype][0]
        M = name.upper()
        wrapper = [f'#include "{src.header_name}"',
                   f"void batch_policy(int n, const {T} *x, {T} *u)",
                   f"{{ int k; for (k = 0; k < n; ++k) {name}_policy(x + k * {M}_NX, u + k * {M}_NU); }}"]
        if lyapunov:
            wrapper += [f"void batch_lyapunov(int n, const {T} *x, {T} *v)",
                        f"{{ int k; for (k = 0; k < n; ++k) v[k] = {name}_lyapunov(x + k * {M}_NX); }}"]
        (folder / "wrapper.c").write_text("\n".join(wrapper) + "\n")
        lib = folder / "libpolicy.so"
        extra = ["-Wdouble-promotion", "-Wconversion"] if dtype == "float32" else []
        proc = subprocess.run([GCC, *STRICT, *extra, "-shared", "-fPIC", src.source_name, "wrapper.c",
                               "-o", lib.name, "-lm"], cwd=folder, capture_output=True, text=True)
        assert proc.returncode == 0 and not proc.stderr, proc.stderr
        self.lib, self.np_type = ctypes.CDLL(str(lib)), np.float32 if dtype == "float32" else np.float64
        self.c_type = ctypes.c_float if dtype == "float32" else ctypes.c_double
        self.nu = int(src.header.split(f"#define {M}_NU ")[1].split()[0])

    def _ptr(self, a: np.ndarray):
        return a.ctypes.data_as(ctypes.POINTER(self.c_type))

    def policy(self, x: np.ndarray) -> np.ndarray:
        xin = np.ascontiguousarray(x, dtype=self.np_type)
        u = np.zeros((x.shape[0], self.nu), dtype=self.np_type)
        self.lib.batch_policy(ctypes.c_int(x.shape[0]), self._ptr(xin), self._ptr(u))
        return u.astype(np.float64)

    def lyapunov(self, x: np.ndarray) -> np.ndarray:
        xin = np.ascontiguousarray(x, dtype=self.np_type)
        v = np.zeros(x.shape[0], dtype=self.np_type)
        self.lib.batch_lyapunov(ctypes.c_int(x.shape[0]), self._ptr(xin), self._ptr(v))
        return v.astype(np.float64)


def compile_run(run, folder: Path, dtype: str) -> CPolicy:
    res = export.export_c(run, folder, dtype=dtype, lyapunov=True)
    h, c = res.files[0], res.files[1]
    return CPolicy(c_export.CSources(h.name, h.read_text(), c.name, c.read_text()), folder, dtype=dtype,
                   lyapunov=True)


def test_onnx_matches_torch(run, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    res = export.export_onnx(run, tmp_path, sequence=True, lyapunov=True)
    x = box_states(run)
    sess = ort.InferenceSession(str(res.files[0]), providers=["CPUExecutionProvider"])
    u, seq, V = sess.run(["u", "u_sequence", "V"], {"x": x.astype(np.float32)})
    assert u.shape == (N_STATES, 1) and seq.shape == (N_STATES, 10, 1) and V.shape == (N_STATES,)
    assert rel_err(u, torch_policy(run.policy, x, torch.float32)) <= 1e-6
    with torch.no_grad():
        xt = torch.as_tensor(x, dtype=torch.float32)
        assert rel_err(seq, run.policy(xt).numpy()) <= 1e-6
        assert rel_err(V, run.lyapunov(xt).numpy()) <= 1e-5
    meta = json.loads(res.files[1].read_text())
    assert meta["check"]["max_abs_error"] < 1e-5
    assert meta["outputs"] == ["u", "u_sequence", "V"]


@needs_gcc
@pytest.mark.parametrize(("dtype", "tol"), [("float64", 1e-6), ("float32", 1e-5)])
def test_c_matches_torch(run, tmp_path, dtype, tol):
    c = compile_run(run, tmp_path, dtype)
    x = box_states(run)
    tdtype = torch.float64 if dtype == "float64" else torch.float32
    assert rel_err(c.policy(x), torch_policy(run.policy, x, tdtype)) <= tol
    with torch.no_grad():
        V = copy.deepcopy(run.lyapunov).to(tdtype)(torch.as_tensor(x, dtype=tdtype)).double().numpy()
    assert rel_err(c.lyapunov(x), V) <= 10 * tol
    # float64 C also reproduces the float32 network the run was trained as.
    assert rel_err(c.policy(x), torch_policy(run.policy, x, torch.float32)) <= 1e-5


@needs_gcc
@pytest.mark.parametrize(("dtype", "tol"), [("float64", 1e-9), ("float32", 1e-4)])
def test_c_closed_loop_reproduces_torch(run, tmp_path, dtype, tol):
    c = compile_run(run, tmp_path, dtype)
    tdtype = torch.float64 if dtype == "float64" else torch.float32
    x0 = 0.4 * box_states(run, 12, seed=7)  # mostly inside the region the clipped LQR base stabilizes
    plant, policy = copy.deepcopy(run.problem.plant).to(tdtype), copy.deepcopy(run.policy).to(tdtype)
    with torch.no_grad():
        ref = nldpc.closed_loop(plant, policy, torch.as_tensor(x0, dtype=tdtype), 50)
    A, B = (m.double().numpy() for m in (plant.A, plant.B))
    xs, us, xk = [x0], [], x0
    for _ in range(50):
        uk = c.policy(xk)
        xk = xk @ A.T + uk @ B.T
        xs.append(xk)
        us.append(uk)
    ref_x = ref.x.double().numpy()
    assert np.max(np.abs(np.stack(us, 1) - ref.u.double().numpy())) <= tol
    assert np.max(np.abs(np.stack(xs, 1) - ref_x) / np.maximum(1.0, np.abs(ref_x))) <= tol


# (policy activation, saturation, ICNN activation, ICNN offset): every emitter branch at least once.
CASES = [
    ("relu", "none", "relu", "value"),
    ("tanh", "clamp", "smooth_relu", "tangent"),
    ("elu", "tanh", "softplus", "value"),
    ("gelu", "none", "leaky_relu", "tangent"),
    ("gelu_tanh", "clamp", "relu", "tangent"),
    ("relu", "clamp", "relu+R", "tangent"),  # the learned quadratic term ||R x||^2
    ("softplus", "tanh", "smooth_relu", "value"),
    ("leaky_relu", "clamp", "softplus", "tangent"),
    ("smooth_relu", "tanh", "quadratic", "value"),
    ("relu+T", "clamp", "relu", "tangent"),  # +T: policy.base_tangent (the gain less the net's tangent at 0)
    ("leaky_relu+T", "none", "leaky_relu", "value"),
]


def random_models(act: str, sat: str, v_act: str, offset: str, nx: int = 3, nu: int = 2):
    torch.manual_seed(3)
    tangent, act = act.endswith("+T"), act.removesuffix("+T")
    policy = nldpc.MLPPolicy(nx, nu, 4, layers=2, width=12, activation_name="gelu" if act == "gelu_tanh" else act,
                             saturation=sat, u_lower=[-1.0, -0.5], u_upper=[2.0, 0.5], zero_at_origin=True,
                             base_gains=np.random.default_rng(0).normal(size=(4, nu, nx)),
                             input_scale=[2.0, 1.0, 0.5], base_tangent=tangent)
    if act == "gelu_tanh":
        policy.net[1] = policy.net[3] = torch.nn.GELU(approximate="tanh")
    if act == "smooth_relu":
        policy.net[1] = policy.net[3] = SmoothReLU(0.3)
    with torch.no_grad():  # larger weights than the default init, so every branch of s(z) is visited
        for p in policy.parameters():
            p.mul_(3.0)
    if v_act == "quadratic":
        lyap = nldpc.QuadraticLyapunov(nx)
    else:
        rank = 2 if v_act.endswith("+R") else 0
        lyap = nldpc.ICNNLyapunov(nx, layers=2, width=6, activation_name=v_act.removesuffix("+R"), offset=offset,
                                  eps=0.01, quadratic_rank=rank)
        if rank:
            with torch.no_grad():
                lyap.R.copy_(torch.randn(rank, nx))
    return policy.eval(), lyap.eval()


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_every_activation_and_saturation(case, tmp_path):
    policy, lyap = random_models(*case)
    x_e, u_e = np.array([0.5, -1.0, 2.0]), np.array([0.25, -0.1])
    graph = export.policy_graph(policy, x_e=x_e, u_e=u_e)
    vgraph = export.lyapunov_graph(lyap, x_e=x_e)
    x = np.random.default_rng(5).uniform(-4, 4, size=(2000, 3))
    ref_u = torch_policy(policy, x, torch.float64) + u_e
    with torch.no_grad():
        ref_v = copy.deepcopy(lyap).double()(torch.as_tensor(x)).numpy()
    x_phys = x + x_e
    if graph.activation.name == "smooth_relu":
        with pytest.raises(export.UnsupportedActivationError, match="smooth_relu"):
            torchscript_export.policy_module(graph)
    else:
        module = torchscript_export.scripted(torchscript_export.policy_module(graph, dtype=torch.float64))
        with torch.no_grad():
            assert rel_err(module(torch.as_tensor(x_phys)).numpy(), ref_u) <= 1e-9
    if GCC is not None:
        c = CPolicy(c_export.c_sources(graph, name="case", dtype="float64", lyapunov=vgraph), tmp_path,
                    dtype="float64", lyapunov=True)
        assert rel_err(c.policy(x_phys), ref_u) <= 1e-9
        assert rel_err(c.lyapunov(x_phys), ref_v) <= 1e-9
    ort = pytest.importorskip("onnxruntime")
    model = onnx_export.onnx_model(graph, lyapunov=vgraph)
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    u, V = sess.run(["u", "V"], {"x": x_phys.astype(np.float32)})
    assert rel_err(u, ref_u) <= 1e-5
    assert rel_err(V, ref_v) <= 1e-5


@needs_gcc
def test_linear_policy_without_bias(tmp_path):
    """No hidden layer, no bias, no saturation: the smallest graph still compiles and matches."""
    policy = nldpc.MLPPolicy(2, 1, 3, layers=0, width=4, bias=False).eval()
    lyap = nldpc.ICNNLyapunov(2, layers=1, width=3).eval()
    c = CPolicy(c_export.c_sources(export.policy_graph(policy), name="lin", dtype="float32",
                                   lyapunov=export.lyapunov_graph(lyap)), tmp_path, dtype="float32", lyapunov=True)
    x = np.random.default_rng(0).normal(size=(100, 2))
    assert rel_err(c.policy(x), torch_policy(policy, x, torch.float32)) <= 1e-5
    with torch.no_grad():
        assert rel_err(c.lyapunov(x), lyap(torch.as_tensor(x, dtype=torch.float32)).numpy()) <= 1e-5


def test_operating_point_is_read_from_the_run(run, tmp_path):
    assert np.all(export.operating_point(run).x_e == 0)
    assert export.operating_point(run).state_units == ("unknown", "unknown")
    shifted = dataclasses.replace(run, info={**run.info, "x_e": [1.0, -2.0], "u_e": [0.5],
                                              "units": {"state": ["m", "m/s"], "input": "N"}})
    op = export.operating_point(shifted)
    assert op.x_e.tolist() == [1.0, -2.0] and op.u_e.tolist() == [0.5]
    assert op.state_units == ("m", "m/s") and op.input_units == ("N",)
    meta = export.export_c(shifted, tmp_path, dtype="float64").metadata
    assert meta["state"]["equilibrium"] == [1.0, -2.0] and meta["input"]["units"] == ["N"]
    assert meta["state"]["lower"] == [-3.0, -6.0] and meta["input"]["upper"] == [1.5]
    if GCC is not None:
        c = compile_run(shifted, tmp_path / "c", "float64")
        x = box_states(run, 500)
        assert rel_err(c.policy(x + [1.0, -2.0]), torch_policy(run.policy, x, torch.float64) + 0.5) <= 1e-9


def test_unsupported_activation_is_named(run, tmp_path):
    broken = copy.deepcopy(run.policy)
    broken.net[1] = torch.nn.SiLU()
    broken.activation_name = "silu"
    with pytest.raises(export.UnsupportedActivationError, match=r"activation 'silu' \(torch.*SiLU\)"):
        export.export_c(dataclasses.replace(run, policy=broken), tmp_path)
    with pytest.raises(export.UnsupportedActivationError, match="silu"):
        export.export_onnx(dataclasses.replace(run, policy=broken), tmp_path)
    assert not list(tmp_path.iterdir())


def test_missing_onnx_says_how_to_install(run, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "onnx", None)
    with pytest.raises(ImportError, match=r"pip install 'nldpc\[export\]'"):
        export.export_onnx(run, tmp_path)
    assert cli_main(["export", str(run.run_dir), "--format", "all", "--out", str(tmp_path)]) == 2
    assert "optional dependency 'onnx'" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_cli_exports_everything(run, tmp_path):
    pytest.importorskip("onnx")
    out = tmp_path / "out"
    assert cli_main(["export", str(run.run_dir), "--format", "all", "--out", str(out), "--lyapunov"]) == 0
    stem = "di_export_test"
    names = {p.name for p in out.iterdir()}
    assert names == {f"{stem}.onnx", f"{stem}.onnx.json", f"{stem}_policy.h", f"{stem}_policy.c",
                     f"{stem}_policy.json", f"{stem}_policy.pt", f"{stem}_policy.pt.json",
                     f"{stem}_policy.pt2", f"{stem}_policy.pt2.json", f"{stem}_policy.casadi",
                     f"{stem}_lyapunov.casadi", f"{stem}_policy.casadi.json"}
    scripted = torch.jit.load(str(out / f"{stem}_policy.pt"))
    x = torch.as_tensor(box_states(run, 500), dtype=torch.float32)
    with torch.no_grad():
        got = scripted(x).double().numpy()
    want = torch_policy(run.policy, x.double().numpy(), torch.float32)
    assert rel_err(got, want) <= 1e-5
    assert json.loads((out / f"{stem}_policy.pt.json").read_text())["check"]["max_abs_error"] < 1e-5
    # The AOTInductor package, one state per call, through nldpc's loader and torch's own.
    compiled = load_package(out / f"{stem}_policy.pt2")
    with torch.inference_mode():
        got = torch.cat([compiled(row[None]) for row in x]).double().numpy()
        by_torch = torch._inductor.aoti_load_package(str(out / f"{stem}_policy.pt2"))(x[:1])
    assert rel_err(got, want) <= 1e-5
    assert torch.allclose(by_torch, compiled(x[:1]))
    aoti_meta = json.loads((out / f"{stem}_policy.pt2.json").read_text())
    assert aoti_meta["check"]["max_abs_error"] < 1e-5 and aoti_meta["inputs"] == {"x": [1, 2]}
    meta = json.loads((out / f"{stem}_policy.json").read_text())
    assert (meta["nx"], meta["nu"], meta["horizon"], meta["dtype"]) == (2, 1, 10, "float32")
    assert meta["state"]["lower"] == [-4.0, -4.0] and meta["input"]["upper"] == [1.0]
    assert meta["state"]["equilibrium"] == [0.0, 0.0] and meta["state"]["units"] == ["unknown"] * 2
    assert meta["versions"]["nldpc"] == nldpc.__version__
    src = (out / f"{stem}_policy.c").read_text()
    assert "#include <math.h>" in src and "malloc" not in src and src.count("#include") == 2
    if GCC is not None:
        proc = subprocess.run([GCC, "-std=c99", "-Wall", "-Wextra", "-O2", "-c", f"{stem}_policy.c", "-o",
                               str(tmp_path / "p.o")], cwd=out, capture_output=True, text=True)
        assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    onnx = pytest.importorskip("onnx")
    model = onnx.load(str(out / f"{stem}.onnx"))
    assert json.loads({p.key: p.value for p in model.metadata_props}["nldpc"])["nx"] == 2
    assert cli_main(["export", str(run.run_dir), "--format", "c", "--dtype", "float64",
                           "--name", "di", "--out", str(tmp_path / "c64")]) == 0
    assert "double di_" not in (tmp_path / "c64" / "di_policy.h").read_text()
    assert "void di_policy(const double x[DI_NX], double u[DI_NU]);" in (tmp_path / "c64" / "di_policy.h").read_text()


def test_aoti_compile_failure_is_a_clear_error(tmp_path):
    class Unexportable(torch.nn.Module):
        def forward(self, x):
            return torch.as_tensor(x.numpy())  # leaves the graph: torch.export refuses it

    with pytest.raises(CompileError, match="AOTInductor export failed"):
        compile_package(Unexportable(), 2, tmp_path / "bad.pt2")
    assert not (tmp_path / "bad.pt2").exists()
