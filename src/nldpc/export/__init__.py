"""Deployment: a trained policy (and its Lyapunov function) as ONNX and as dependency-free C.

Both exporters work from the same plain float64 description of the networks, with every
constant folded in: the input scaling into the first layer, ``pi(0)`` (for
``zero_at_origin``) into the last bias, ``g(0)`` and the tangent plane of the ICNN into
its output layer. The exported controller is the closed loop as deployed::

    u = u_e + sat(W_L s(... s(W_1 (x - x_e) + b_1) ...) + b_L + G (x - x_e))[0]

with ``(x_e, u_e)`` the operating point of the plant (zero for a plant whose equilibrium
is the origin, see :func:`operating_point`).

* :func:`export_onnx`: ``x -> u`` (and optionally the whole sequence and ``V``), float32;
  needs the optional dependency ``onnx`` (``pip install 'nldpc[export]'``).
* :func:`export_c`: one ``.h`` and one ``.c`` file, C99, ``<math.h>`` only, float32 or float64.
* :func:`export_torchscript`: ``NAME_policy.pt``, the folded controller as frozen TorchScript
  (``torch.jit.load`` in Python or C++; no nldpc needed), float32.
* :func:`export_aoti`: ``NAME_policy.pt2``, the folded controller compiled by PyTorch's
  AOTInductor (TorchScript's upstream successor; one state per call), float32.
* :func:`export_casadi`: ``NAME_policy.casadi`` (and ``NAME_lyapunov.casadi``), ``casadi.Function``
  objects in float64 serialized by CasADi, to call from CasADi-based MPC tools; needs the optional
  dependency ``casadi`` (``pip install 'nldpc[casadi]'``).
* :func:`export_run`: any of them, as ``nldpc export`` does.

Each export writes a metadata JSON file beside it (dimensions, bounds, operating point,
units, versions).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..plants.operating_point import OperatingPoint
from . import aoti_export, c_export, casadi_export, onnx_export, torchscript_export
from .graph import (
    SUPPORTED_ACTIVATIONS,
    Activation,
    LyapunovGraph,
    PolicyGraph,
    UnsupportedActivationError,
    _np,
    _vector,
    lyapunov_graph,
    policy_graph,
)

__all__ = [
    "Activation", "PolicyGraph", "LyapunovGraph", "ExportResult",
    "UnsupportedActivationError", "SUPPORTED_ACTIVATIONS", "FORMATS", "EXPORT_FORMAT_VERSION",
    "policy_graph", "lyapunov_graph", "operating_point", "export_onnx", "export_c", "export_torchscript",
    "export_aoti", "export_casadi", "export_run",
]

EXPORT_FORMAT_VERSION = 1
FORMATS = ("onnx", "c", "torchscript", "aoti", "casadi")


def _lookup(sources: Sequence, keys: Sequence[str]):
    for src in sources:
        for key in keys:
            value = src.get(key) if isinstance(src, dict) else getattr(src, key, None)
            if value is not None:
                return value
    return None


def _strings(value, n: int, default: Sequence[str]) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [value] * n
    if isinstance(value, list | tuple) and len(value) == n and all(isinstance(v, str) for v in value):
        return tuple(v or d for v, d in zip(value, default, strict=True))
    return tuple(default)


def _plain(value):
    return value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else value


def operating_point(run) -> OperatingPoint:
    """Operating point, names and units of a run, read defensively.

    Looks for ``x_e``/``u_e``, ``state_names``/``input_names`` and ``state_units``/``input_units``
    on the plant (where :mod:`nldpc.plants.operating_point` attaches them), then in ``model.json`` and its
    ``operating_point``/``equilibrium``/``units`` tables; zeros, ``x1..``/``u1..`` and
    ``"unknown"`` where absent.
    """
    nx, nu = run.problem.nx, run.problem.nu
    info = run.info if isinstance(run.info, dict) else {}
    plant = run.problem.plant
    tables = [plant, info] + [info[k] for k in ("operating_point", "equilibrium", "units")
                              if isinstance(info.get(k), dict)]
    return OperatingPoint(
        x_e=_vector(_plain(_lookup(tables, ("x_e", "x_eq"))), nx, "operating point x_e"),
        u_e=_vector(_plain(_lookup(tables, ("u_e", "u_eq"))), nu, "operating point u_e"),
        state_names=_strings(_lookup(tables, ("state_names",)), nx, [f"x{i + 1}" for i in range(nx)]),
        state_units=_strings(_lookup(tables, ("state_units", "state")), nx, ["unknown"] * nx),
        input_names=_strings(_lookup(tables, ("input_names",)), nu, [f"u{i + 1}" for i in range(nu)]),
        input_units=_strings(_lookup(tables, ("input_units", "input")), nu, ["unknown"] * nu),
    )


@dataclass(frozen=True)
class ExportResult:
    """Files written by one export.

    Attributes
    ----------
    format : {"onnx", "c", "torchscript", "aoti", "casadi"}
    files : tuple of Path
        The export proper, then its metadata JSON.
    metadata : dict
        Contents of the metadata JSON.
    """

    format: str
    files: tuple[Path, ...]
    metadata: dict


def _c_name(name: str) -> str:
    s = re.sub(r"[^0-9a-zA-Z_]", "_", name).strip("_").lower() or "nldpc"
    return f"n{s}" if s[0].isdigit() else s


def _load(run):
    from ..run.folder import TrainedRun, load

    return run if isinstance(run, TrainedRun) else load(run)


def _box(box, shift: np.ndarray) -> tuple[list[float], list[float]]:
    return (list(_np(box.lower, ()) + shift), list(_np(box.upper, ()) + shift))


def _metadata(run, graph: PolicyGraph, lyap: LyapunovGraph | None, op: OperatingPoint, *, fmt: str,
              name: str, dtype: str, files: list[str], physical: bool, **extra) -> dict:
    from .. import __version__

    x_lo, x_hi = _box(run.problem.state_set, graph.x_e)
    u_lo, u_hi = _box(run.problem.input_set, graph.u_e)
    from ..run.folder import made_from

    stamp = made_from(run.info)
    return {
        "format": "nldpc-export", "format_version": EXPORT_FORMAT_VERSION, "export": fmt, "name": name,
        "files": files, "dtype": dtype,
        "run": {"name": run.config.name, "seed": run.config.seed,
                "run_dir": None if run.run_dir is None else str(run.run_dir), **stamp},
        "made_from": stamp,
        "nx": graph.nx, "nu": graph.nu, "horizon": graph.horizon,
        "coordinates": ("physical: u = u_e + pi(x - x_e); bounds shifted likewise" if physical
                        else "deviation from the operating point: u - u_e = pi(x - x_e)"),
        "state": {"names": list(op.state_names), "units": list(op.state_units), "lower": x_lo, "upper": x_hi,
                  "equilibrium": list(op.x_e)},
        "input": {"names": list(op.input_names), "units": list(op.input_units), "lower": u_lo, "upper": u_hi,
                  "equilibrium": list(op.u_e)},
        "policy": {"layers": graph.sizes, "activation": graph.activation.name, "saturation": graph.saturation,
                   "zero_at_origin": bool(run.policy.zero_at_origin), "base_gain": graph.gain is not None,
                   "base_tangent": bool(getattr(run.policy, "base_tangent", False))},
        "lyapunov": None if lyap is None else {"type": lyap.kind, "eps": lyap.eps,
                                               "offset": getattr(run.lyapunov, "offset", None),
                                               "quadratic_rank": 0 if lyap.R is None else int(lyap.R.shape[0])},
        "versions": {"nldpc": __version__, "torch": torch.__version__, "numpy": np.__version__},
        **extra,
    }


def _graphs(run, *, lyapunov: bool, physical: bool):
    op = operating_point(run)
    x_e, u_e = (op.x_e, op.u_e) if physical else (None, None)
    graph = policy_graph(run.policy, x_e=x_e, u_e=u_e)
    lyap = lyapunov_graph(run.lyapunov, x_e=x_e) if lyapunov else None
    return graph, lyap, op


def _prepare(run, out_dir, name: str | None, *, lyapunov: bool, physical: bool):
    """Shared start of every export: the loaded run, its folded graphs, the file stem and the folder."""
    run = _load(run)
    graph, lyap, op = _graphs(run, lyapunov=lyapunov, physical=physical)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return run, graph, lyap, op, _c_name(name or run.config.name), out


def export_onnx(run, out_dir: str | Path, *, name: str | None = None, sequence: bool = False,
                lyapunov: bool = False, physical_coordinates: bool = True, check: bool = True) -> ExportResult:
    """Write ``NAME.onnx`` (float32 ``x -> u``) and ``NAME.onnx.json``.

    Parameters
    ----------
    run : TrainedRun or str or Path
    out_dir : str or Path
        Created if missing.
    name : str, optional, keyword-only
        File stem; default: the run's name.
    sequence : bool, keyword-only
        Add output ``u_sequence`` of shape (batch, N, nu).
    lyapunov : bool, keyword-only
        Add output ``V`` of shape (batch,).
    physical_coordinates : bool, keyword-only
        Fold the operating point in (``u = u_e + pi(x - x_e)``); else deviation coordinates.
    check : bool, keyword-only
        Compare onnxruntime with the torch policy on states in the state box (if onnxruntime is
        installed); the largest difference goes into the metadata.

    Returns
    -------
    ExportResult
        Input ``x`` (batch, nx) float32; output ``u`` (batch, nu).

    Raises
    ------
    ImportError
        If ``onnx`` is not installed.
    UnsupportedActivationError
    """
    onnx_export.require_onnx()
    run, graph, lyap, op, stem, out = _prepare(run, out_dir, name, lyapunov=lyapunov, physical=physical_coordinates)
    files = [out / f"{stem}.onnx", out / f"{stem}.onnx.json"]
    outputs = ["u"] + (["u_sequence"] if sequence else []) + (["V"] if lyapunov else [])
    meta = _metadata(run, graph, lyap, op, fmt="onnx", name=stem, dtype="float32", files=[f.name for f in files],
                     physical=physical_coordinates, inputs={"x": ["batch", graph.nx]}, outputs=outputs,
                     opset=onnx_export.OPSET)
    model = onnx_export.onnx_model(graph, lyapunov=lyap, sequence=sequence, doc=f"nldpc policy of run {stem}")
    if check:
        meta["check"] = onnx_export.check_against_torch(model, run, graph)
    onnx_export.save(model, files[0], metadata=meta)
    from ..run.folder import write_json

    write_json(files[1], meta)
    return ExportResult("onnx", tuple(files), meta)


def export_c(run, out_dir: str | Path, *, name: str | None = None, dtype: str = "float32", lyapunov: bool = False,
             physical_coordinates: bool = True) -> ExportResult:
    """Write ``NAME_policy.h``, ``NAME_policy.c`` and ``NAME_policy.json``.

    The C file defines ``void NAME_policy(const T x[NAME_NX], T u[NAME_NU])`` (and, with
    ``lyapunov``, ``T NAME_lyapunov(const T x[NAME_NX])``), C99, ``<math.h>`` only, no
    dynamic allocation, weights as ``static const`` arrays; ``T`` is ``float`` or ``double``.

    Parameters
    ----------
    run : TrainedRun or str or Path
    out_dir : str or Path
    name : str, optional, keyword-only
        Prefix of files and symbols (made a C identifier); default: the run's name.
    dtype : {"float32", "float64"}, keyword-only
    lyapunov : bool, keyword-only
    physical_coordinates : bool, keyword-only
        See :func:`export_onnx`.

    Returns
    -------
    ExportResult
    """
    if dtype not in c_export.C_TYPES:
        raise ValueError(f"C export dtype: expected one of {tuple(c_export.C_TYPES)}, got {dtype!r}")
    run, graph, lyap, op, stem, out = _prepare(run, out_dir, name, lyapunov=lyapunov, physical=physical_coordinates)
    files = [out / f"{stem}_policy.h", out / f"{stem}_policy.c", out / f"{stem}_policy.json"]
    T, M = c_export.C_TYPES[dtype][0], stem.upper()
    functions = [f"void {stem}_policy(const {T} x[{M}_NX], {T} u[{M}_NU])"]
    if lyap is not None:
        functions.append(f"{T} {stem}_lyapunov(const {T} x[{M}_NX])")
    meta = _metadata(run, graph, lyap, op, fmt="c", name=stem, dtype=dtype, files=[f.name for f in files],
                     physical=physical_coordinates, functions=functions)
    src = c_export.c_sources(graph, name=stem, dtype=dtype, lyapunov=lyap, comment=c_export.comment_lines(meta))
    from ..run.storage import atomic_write_text

    atomic_write_text(files[0], src.header)
    atomic_write_text(files[1], src.source)
    from ..run.folder import write_json

    write_json(files[2], meta)
    return ExportResult("c", tuple(files), meta)


def _export_folded(run, out_dir, name, physical: bool, check: bool, *, fmt: str, suffix: str, batch,
                   build, call) -> ExportResult:
    """Shared body of the torch forms: ``build(module, graph, tmp_path)`` writes the file atomically."""
    run, graph, _, op, stem, out = _prepare(run, out_dir, name, lyapunov=False, physical=physical)
    files = [out / f"{stem}_policy{suffix}", out / f"{stem}_policy{suffix}.json"]
    meta = _metadata(run, graph, None, op, fmt=fmt, name=stem, dtype="float32",
                     files=[f.name for f in files], physical=physical,
                     inputs={"x": [batch, graph.nx]}, outputs=["u"],
                     torch_version=torch.__version__)
    tmp = files[0].with_name(f".{stem}_policy.tmp{suffix}")  # torch wants the suffix (.pt2) kept
    try:
        loaded = build(torchscript_export.policy_module(graph), graph, tmp)
        if check:
            box = run.problem.state_set
            g = torch.Generator().manual_seed(0)
            x = box.lower + (box.upper - box.lower) * torch.rand(1000, graph.nx, generator=g)
            with torch.no_grad():
                want = run.policy.first_action(x).double() + torch.as_tensor(graph.u_e)
                got = call(loaded, x + torch.as_tensor(graph.x_e, dtype=torch.float32)).double()
            meta["check"] = {"states": 1000, "max_abs_error": float((got - want).abs().max())}
        tmp.replace(files[0])  # atomic: a reader sees the old file or the whole new one
    finally:
        tmp.unlink(missing_ok=True)
    from ..run.folder import write_json

    write_json(files[1], meta)
    return ExportResult(fmt, tuple(files), meta)


def export_torchscript(run, out_dir: str | Path, *, name: str | None = None, physical_coordinates: bool = True,
                       check: bool = True) -> ExportResult:
    """Write ``NAME_policy.pt`` (frozen TorchScript, float32 ``x (batch, nx) -> u (batch, nu)``) and its JSON.

    Parameters
    ----------
    run : TrainedRun or str or Path
    out_dir : str or Path
    name : str, optional, keyword-only
        File stem prefix; default: the run's name.
    physical_coordinates : bool, keyword-only
        See :func:`export_onnx`.
    check : bool, keyword-only
        Compare the scripted module with the torch policy on 1000 states of the state box; the
        largest difference goes into the metadata.

    Returns
    -------
    ExportResult
    """
    def build(module, graph, tmp):
        scripted = torchscript_export.scripted(module)
        torch.jit.save(scripted, str(tmp))
        return scripted

    return _export_folded(run, out_dir, name, physical_coordinates, check, fmt="torchscript", suffix=".pt",
                          batch="batch", build=build, call=lambda m, x: m(x))


def export_aoti(run, out_dir: str | Path, *, name: str | None = None, physical_coordinates: bool = True,
                check: bool = True) -> ExportResult:
    """Write ``NAME_policy.pt2`` (AOTInductor package, float32 ``x (1, nx) -> u (1, nu)``) and its JSON.

    The folded controller compiled ahead of time by PyTorch (see :mod:`nldpc.export.aoti_export`;
    needs a C++ compiler, about half a minute). Load it with
    :func:`nldpc.export.aoti_export.load_package` or ``torch._inductor.aoti_load_package``.
    Parameters and checks as for :func:`export_torchscript` (the check calls the package once per state).

    Returns
    -------
    ExportResult
    """
    def build(module, graph, tmp):
        aoti_export.compile_package(module, graph.nx, tmp)
        return aoti_export.load_package(tmp)

    def call(policy, x):
        return torch.cat([policy(row[None]) for row in x])

    return _export_folded(run, out_dir, name, physical_coordinates, check, fmt="aoti", suffix=".pt2",
                          batch=1, build=build, call=call)


def _casadi_check(run, graph: PolicyGraph, lyap: LyapunovGraph | None, fn, vfn, *, n: int = 1000) -> dict:
    """Largest difference between the CasADi functions and the torch networks in float64, on states of the box."""
    import copy

    box = run.problem.state_set
    g = torch.Generator().manual_seed(0)
    lo, hi = box.lower.double(), box.upper.double()
    x = lo + (hi - lo) * torch.rand(n, graph.nx, generator=g, dtype=torch.float64)
    x_phys = x.numpy() + graph.x_e
    with torch.no_grad():
        want = copy.deepcopy(run.policy).double().first_action(x).numpy() + graph.u_e
    out = {"states": n, "dtype": "float64",
           "max_abs_error": float(np.abs(casadi_export.evaluate(fn, x_phys) - want).max())}
    if vfn is not None:
        with torch.no_grad():
            v_want = copy.deepcopy(run.lyapunov).double()(x).numpy()
        out["lyapunov_max_abs_error"] = float(np.abs(casadi_export.evaluate(vfn, x_phys)[:, 0] - v_want).max())
    return out


def export_casadi(run, out_dir: str | Path, *, name: str | None = None, lyapunov: bool = False,
                  physical_coordinates: bool = True, check: bool = True) -> ExportResult:
    """Write ``NAME_policy.casadi`` (and ``NAME_lyapunov.casadi``) and ``NAME_policy.casadi.json``.

    Each file is one serialized ``casadi.Function`` (SX, float64): ``NAME_policy: x (nx, 1) -> u (nu, 1)``
    and ``NAME_lyapunov: x (nx, 1) -> V (1, 1)``; load with ``casadi.Function.load(path)``, call with
    numbers or with CasADi symbols (see :mod:`nldpc.export.casadi_export`).

    Parameters
    ----------
    run : TrainedRun or str or Path
    out_dir : str or Path
    name : str, optional, keyword-only
        File and function name prefix; default: the run's name.
    lyapunov : bool, keyword-only
        Also write ``V``.
    physical_coordinates : bool, keyword-only
        See :func:`export_onnx`.
    check : bool, keyword-only
        Compare the CasADi functions with the torch networks in float64 on 1000 states of the
        state box; the largest differences go into the metadata.

    Returns
    -------
    ExportResult

    Raises
    ------
    ImportError
        If ``casadi`` is not installed.
    UnsupportedActivationError
    """
    ca = casadi_export.require_casadi()
    run, graph, lyap, op, stem, out = _prepare(run, out_dir, name, lyapunov=lyapunov, physical=physical_coordinates)
    fn = casadi_export.policy_function(graph, name=f"{stem}_policy")
    vfn = None if lyap is None else casadi_export.lyapunov_function(lyap, name=f"{stem}_lyapunov")
    files = [out / f"{stem}_policy.casadi"] + ([] if vfn is None else [out / f"{stem}_lyapunov.casadi"])
    files.append(out / f"{stem}_policy.casadi.json")
    functions = [f"{stem}_policy: x ({graph.nx}, 1) -> u ({graph.nu}, 1)"]
    if vfn is not None:
        functions.append(f"{stem}_lyapunov: x ({graph.nx}, 1) -> V (1, 1)")
    meta = _metadata(run, graph, lyap, op, fmt="casadi", name=stem, dtype="float64", files=[f.name for f in files],
                     physical=physical_coordinates, functions=functions, casadi_version=ca.__version__)
    if check:
        meta["check"] = _casadi_check(run, graph, lyap, fn, vfn)
    for f, path in zip([fn] + ([] if vfn is None else [vfn]), files[:-1], strict=True):
        tmp = path.with_name(f".{path.name}.tmp")
        try:
            f.save(str(tmp))
            tmp.replace(path)  # atomic: a reader sees the old file or the whole new one
        finally:
            tmp.unlink(missing_ok=True)
    from ..run.folder import write_json

    write_json(files[-1], meta)
    return ExportResult("casadi", tuple(files), meta)


def export_run(run, out_dir: str | Path, *, formats: Sequence[str] = FORMATS, name: str | None = None,
               dtype: str = "float32", sequence: bool = False, lyapunov: bool = False) -> dict[str, ExportResult]:
    """Export a run in each of ``formats`` (``"onnx"``, ``"c"``, ``"torchscript"``, ``"aoti"``, ``"casadi"``).

    ONNX and CasADi are checked for first, so a missing optional dependency fails before anything is written.

    Returns
    -------
    dict of str to ExportResult
    """
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise ValueError(f"export formats: expected some of {FORMATS}, got {list(formats)}")
    if "onnx" in formats:
        onnx_export.require_onnx()
    if "casadi" in formats:
        casadi_export.require_casadi()
    run = _load(run)
    out: dict[str, ExportResult] = {}
    if "onnx" in formats:
        out["onnx"] = export_onnx(run, out_dir, name=name, sequence=sequence, lyapunov=lyapunov)
    if "c" in formats:
        out["c"] = export_c(run, out_dir, name=name, dtype=dtype, lyapunov=lyapunov)
    if "torchscript" in formats:
        out["torchscript"] = export_torchscript(run, out_dir, name=name)
    if "aoti" in formats:
        out["aoti"] = export_aoti(run, out_dir, name=name)
    if "casadi" in formats:
        out["casadi"] = export_casadi(run, out_dir, name=name, lyapunov=lyapunov)
    return out
