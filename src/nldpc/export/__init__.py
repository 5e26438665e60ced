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
* :func:`export_run`: any of them, as ``nldpc export`` does.

Each export writes a metadata JSON file beside it (dimensions, bounds, operating point,
units, versions).
"""

from __future__ import annotations

import copy
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from . import c_export, onnx_export, torchscript_export

__all__ = [
    "Activation", "PolicyGraph", "LyapunovGraph", "ExportCoordinates", "ExportResult",
    "UnsupportedActivationError", "SUPPORTED_ACTIVATIONS", "FORMATS", "EXPORT_FORMAT_VERSION",
    "policy_graph", "lyapunov_graph", "operating_point", "export_onnx", "export_c", "export_torchscript",
    "export_run",
]

EXPORT_FORMAT_VERSION = 1
FORMATS = ("onnx", "c", "torchscript")
SUPPORTED_ACTIVATIONS = ("relu", "tanh", "elu", "gelu", "gelu_tanh", "softplus", "leaky_relu", "smooth_relu")


class UnsupportedActivationError(ValueError):
    """A network uses an activation that the C and ONNX emitters cannot write."""


@dataclass(frozen=True)
class Activation:
    """An elementwise activation by name with its numeric parameters.

    Attributes
    ----------
    name : str
        One of :data:`SUPPORTED_ACTIVATIONS`.
    params : tuple of (str, float)
        E.g. ``(("alpha", 1.0),)`` for ELU.
    """

    name: str
    params: tuple[tuple[str, float], ...] = ()

    def __getitem__(self, key: str) -> float:
        return dict(self.params)[key]


def _activation(module: torch.nn.Module, *, label: str | None, where: str) -> Activation:
    from ..activations import SmoothReLU

    # Exact types: a subclass may compute something else under the same name.
    kind = type(module)
    if kind is torch.nn.ReLU:
        return Activation("relu")
    if kind is torch.nn.Tanh:
        return Activation("tanh")
    if kind is torch.nn.ELU:
        return Activation("elu", (("alpha", float(module.alpha)),))
    if kind is torch.nn.GELU:
        return Activation("gelu" if module.approximate == "none" else "gelu_tanh")
    if kind is torch.nn.Softplus:
        return Activation("softplus", (("beta", float(module.beta)), ("threshold", float(module.threshold))))
    if kind is torch.nn.LeakyReLU:
        return Activation("leaky_relu", (("slope", float(module.negative_slope)),))
    if kind is SmoothReLU:
        return Activation("smooth_relu", (("d", float(module.d)),))
    name = label or kind.__name__
    raise UnsupportedActivationError(
        f"cannot export the {where}: its activation {name!r} ({kind.__module__}.{kind.__qualname__}) is not "
        f"supported by the C and ONNX emitters; supported: {', '.join(SUPPORTED_ACTIVATIONS)}"
    )


def _np(t: torch.Tensor | None, shape: tuple[int, ...]) -> np.ndarray:
    return np.zeros(shape) if t is None else t.detach().to(torch.float64).cpu().numpy().copy()


def _vector(value, n: int, what: str) -> np.ndarray:
    arr = np.zeros(n) if value is None else np.asarray(value, dtype=float).reshape(-1)
    if arr.size == 1 and n != 1:
        arr = np.full(n, arr.item())
    if arr.shape != (n,) or not np.isfinite(arr).all():
        raise ValueError(f"{what}: expected {n} finite numbers, got {np.asarray(value).tolist()}")
    return arr


@dataclass(frozen=True, eq=False)
class PolicyGraph:
    """A policy as float64 arrays, constants folded (see the module docstring).

    Attributes
    ----------
    nx, nu, horizon : int
    weights : tuple of ndarray, each (n_out, n_in)
        Dense layers; the last has ``N * nu`` rows, input ``k`` at rows ``k*nu .. (k+1)*nu``.
    biases : tuple of ndarray, each (n_out,)
    activation : Activation
        Applied after every layer but the last.
    gain : ndarray, shape (N * nu, nx), or None
        Linear law added to the last layer (``base_gains``).
    saturation : {"none", "clamp", "tanh"}
    u_lower, u_upper : ndarray, shape (nu,), or None
    x_e : ndarray, shape (nx,)
        Subtracted from the input.
    u_e : ndarray, shape (nu,)
        Added to the output (after the saturation).
    """

    nx: int
    nu: int
    horizon: int
    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activation: Activation
    gain: np.ndarray | None
    saturation: str
    u_lower: np.ndarray | None
    u_upper: np.ndarray | None
    x_e: np.ndarray
    u_e: np.ndarray

    @property
    def sizes(self) -> list[int]:
        """Layer widths from input to output, e.g. ``[2, 20, 20, 10]``."""
        return [self.nx] + [w.shape[0] for w in self.weights]


@dataclass(frozen=True, eq=False)
class LyapunovGraph:
    """A Lyapunov function as float64 arrays.

    ``kind = "icnn"``: ``z_1 = s(W_0 x + b_0)``, ``z_{i+1} = s(U_i z_i + W_i x + b_i)``, the last
    layer without ``s``, already centred (``g(0)`` and, for ``offset = "tangent"``, the tangent
    plane folded in); ``V = s_out(g) + eps ||x||^2``. ``kind = "quadratic"``: ``V = x' P x``.
    ``x`` is ``x_phys - x_e`` in both.

    Attributes
    ----------
    kind : {"icnn", "quadratic"}
    nx : int
    weights, biases : tuple of ndarray
        ``W_i`` (n_out, nx) and ``b_i`` (n_out,) of each ICNN layer.
    U : tuple of (ndarray or None)
        ``U_i`` (n_out, n_prev), ``None`` for the first layer.
    activation, out_activation : Activation or None
        ``s`` and ``s_out``.
    eps : float
    P : ndarray, shape (nx, nx), or None
    x_e : ndarray, shape (nx,)
    """

    kind: str
    nx: int
    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    U: tuple[np.ndarray | None, ...]
    activation: Activation | None
    out_activation: Activation | None
    eps: float
    P: np.ndarray | None
    x_e: np.ndarray


def policy_graph(policy: torch.nn.Module, *, x_e=None, u_e=None) -> PolicyGraph:
    """Fold an :class:`~nldpc.MLPPolicy` into a :class:`PolicyGraph`.

    Parameters
    ----------
    policy : MLPPolicy
    x_e : array_like, shape (nx,), optional, keyword-only
        Equilibrium state subtracted from the input (default zeros).
    u_e : array_like, shape (nu,), optional, keyword-only
        Equilibrium input added to the output (default zeros).

    Raises
    ------
    UnsupportedActivationError
        Naming the activation, if the emitters cannot write it.
    """
    mods = list(policy.net)
    linears, acts = mods[0::2], mods[1::2]
    if not all(type(m) is torch.nn.Linear for m in linears) or len(linears) != len(acts) + 1:
        raise ValueError("policy.net: expected alternating Linear and activation layers ending in Linear")
    label = getattr(policy, "activation_name", None)
    found = [_activation(a, label=label, where="policy") for a in acts]
    if any(a != found[0] for a in found):
        raise ValueError(f"policy.net: every hidden layer must use the same activation, got {found}")
    act = found[0] if found else Activation("relu")
    nx, nu, N = policy.nx, policy.nu, policy.horizon
    W = [_np(m.weight, ()) for m in linears]
    b = [_np(m.bias, (m.out_features,)) for m in linears]
    W[0] = W[0] / _np(policy.input_scale, ())[None, :]
    if policy.zero_at_origin:
        with torch.no_grad():
            net0 = copy.deepcopy(policy.net).to(torch.float64)(torch.zeros(1, nx, dtype=torch.float64))
        b[-1] = b[-1] - net0[0].numpy()
    gain = None if policy.base_gains is None else _np(policy.base_gains, ()).reshape(N * nu, nx)
    sat = policy.saturation
    lo, hi = (None, None) if sat == "none" else (_np(policy.u_lower, ()), _np(policy.u_upper, ()))
    return PolicyGraph(
        nx=nx, nu=nu, horizon=N, weights=tuple(W), biases=tuple(b), activation=act, gain=gain, saturation=sat,
        u_lower=lo, u_upper=hi, x_e=_vector(x_e, nx, "x_e"), u_e=_vector(u_e, nu, "u_e"),
    )


def lyapunov_graph(lyapunov: torch.nn.Module, *, x_e=None) -> LyapunovGraph:
    """Fold an :class:`~nldpc.ICNNLyapunov` or :class:`~nldpc.QuadraticLyapunov` into a graph.

    The offset ``g(0)`` (and the gradient ``grad g(0)`` for ``offset = "tangent"``) is computed
    once, in float64, and folded into the output layer.
    """
    from ..lyapunov import ICNNLyapunov, QuadraticLyapunov

    nx = lyapunov.nx
    shift = _vector(x_e, nx, "x_e")
    if isinstance(lyapunov, QuadraticLyapunov):
        with torch.no_grad():  # P = L L' + eps I formed in float64
            P = _np(copy.deepcopy(lyapunov).to(torch.float64).P, ())
        return LyapunovGraph("quadratic", nx, (), (), (), None, None, 0.0, P, shift)
    if not isinstance(lyapunov, ICNNLyapunov):
        raise TypeError(f"cannot export a Lyapunov function of type {type(lyapunov).__name__}")
    m = copy.deepcopy(lyapunov).to(torch.float64)
    act = _activation(m.act, label=m.activation_name, where="Lyapunov function")
    # s_out: ReLU or ReHU in current models; older ones applied ``act`` outside as well.
    act_out = _activation(getattr(m, "act_out", m.act), label=None, where="Lyapunov function (outer)")
    W = [_np(lin.weight, ()) for lin in m.W]
    b = [_np(lin.bias, ()) for lin in m.W]
    with torch.no_grad():
        U = [None] + [_np(m.U(i), ()) for i in range(len(m.W) - 1)]
    zero = torch.zeros(1, nx, dtype=torch.float64, requires_grad=True)
    with torch.enable_grad():
        g0 = m.g(zero)
        (grad0,) = torch.autograd.grad(g0.sum(), zero)
    b[-1] = b[-1] - g0.detach().numpy()
    if m.offset == "tangent":
        W[-1] = W[-1] - grad0.numpy()
    return LyapunovGraph("icnn", nx, tuple(W), tuple(b), tuple(U), act, act_out, float(m.eps), None, shift)


@dataclass(frozen=True)
class ExportCoordinates:
    """Operating point ``(x_e, u_e)`` about which the learning problem is centred, names and units.

    Attributes
    ----------
    x_e : ndarray, shape (nx,)
    u_e : ndarray, shape (nu,)
    state_names, input_names : tuple of str
        ``x1..`` / ``u1..`` where the run does not say.
    state_units, input_units : tuple of str
        ``"unknown"`` where the run does not say.
    """

    x_e: np.ndarray
    u_e: np.ndarray
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    input_names: tuple[str, ...]
    input_units: tuple[str, ...]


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


def operating_point(run) -> ExportCoordinates:
    """Operating point, names and units of a run, read defensively.

    Looks for ``x_e``/``u_e``, ``state_names``/``input_names`` and ``state_units``/``input_units``
    on the plant (where :mod:`nldpc.equilibrium` attaches them), then in ``model.json`` and its
    ``operating_point``/``equilibrium``/``units`` tables; zeros, ``x1..``/``u1..`` and
    ``"unknown"`` where absent.
    """
    nx, nu = run.problem.nx, run.problem.nu
    info = run.info if isinstance(run.info, dict) else {}
    plant = run.problem.plant
    tables = [plant, info] + [info[k] for k in ("operating_point", "equilibrium", "units")
                              if isinstance(info.get(k), dict)]
    return ExportCoordinates(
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
    format : {"onnx", "c", "torchscript"}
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
    from ..artifacts import TrainedRun, load

    return run if isinstance(run, TrainedRun) else load(run)


def _box(box, shift: np.ndarray) -> tuple[list[float], list[float]]:
    return (list(_np(box.lower, ()) + shift), list(_np(box.upper, ()) + shift))


def _metadata(run, graph: PolicyGraph, lyap: LyapunovGraph | None, op: ExportCoordinates, *, fmt: str,
              name: str, dtype: str, files: list[str], physical: bool, **extra) -> dict:
    from .. import __version__

    x_lo, x_hi = _box(run.problem.state_set, graph.x_e)
    u_lo, u_hi = _box(run.problem.input_set, graph.u_e)
    sha = (run.info.get("sha256") or {}).get("model.safetensors") if isinstance(run.info, dict) else None
    return {
        "format": "nldpc-export", "format_version": EXPORT_FORMAT_VERSION, "export": fmt, "name": name,
        "files": files, "dtype": dtype,
        "run": {"name": run.config.name, "seed": run.config.seed,
                "run_dir": None if run.run_dir is None else str(run.run_dir), "model_sha256": sha},
        "nx": graph.nx, "nu": graph.nu, "horizon": graph.horizon,
        "coordinates": ("physical: u = u_e + pi(x - x_e); bounds shifted likewise" if physical
                        else "deviation from the operating point: u - u_e = pi(x - x_e)"),
        "state": {"names": list(op.state_names), "units": list(op.state_units), "lower": x_lo, "upper": x_hi,
                  "equilibrium": list(op.x_e)},
        "input": {"names": list(op.input_names), "units": list(op.input_units), "lower": u_lo, "upper": u_hi,
                  "equilibrium": list(op.u_e)},
        "policy": {"layers": graph.sizes, "activation": graph.activation.name, "saturation": graph.saturation,
                   "zero_at_origin": bool(run.policy.zero_at_origin), "base_gain": graph.gain is not None},
        "lyapunov": None if lyap is None else {"type": lyap.kind, "eps": lyap.eps,
                                               "offset": getattr(run.lyapunov, "offset", None)},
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
    from ..artifacts import write_json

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
    from ..storage import atomic_write_text

    atomic_write_text(files[0], src.header)
    atomic_write_text(files[1], src.source)
    from ..artifacts import write_json

    write_json(files[2], meta)
    return ExportResult("c", tuple(files), meta)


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
    run, graph, _, op, stem, out = _prepare(run, out_dir, name, lyapunov=False, physical=physical_coordinates)
    files = [out / f"{stem}_policy.pt", out / f"{stem}_policy.pt.json"]
    module = torchscript_export.scripted(torchscript_export.policy_module(graph))
    meta = _metadata(run, graph, None, op, fmt="torchscript", name=stem, dtype="float32",
                     files=[f.name for f in files], physical=physical_coordinates,
                     inputs={"x": ["batch", graph.nx]}, outputs=["u"], torch_version=torch.__version__)
    if check:
        box = run.problem.state_set
        g = torch.Generator().manual_seed(0)
        x = box.lower + (box.upper - box.lower) * torch.rand(1000, graph.nx, generator=g)
        with torch.no_grad():
            want = run.policy.first_action(x).double() + torch.as_tensor(graph.u_e)
            got = module(x + torch.as_tensor(graph.x_e, dtype=torch.float32)).double()
        meta["check"] = {"states": 1000, "max_abs_error": float((got - want).abs().max())}
    tmp = files[0].with_name(files[0].name + ".tmp")
    torch.jit.save(module, str(tmp))
    tmp.replace(files[0])  # atomic: a reader sees the old file or the whole new one
    from ..artifacts import write_json

    write_json(files[1], meta)
    return ExportResult("torchscript", tuple(files), meta)


def export_run(run, out_dir: str | Path, *, formats: Sequence[str] = FORMATS, name: str | None = None,
               dtype: str = "float32", sequence: bool = False, lyapunov: bool = False) -> dict[str, ExportResult]:
    """Export a run in each of ``formats`` (``"onnx"``, ``"c"``, ``"torchscript"``) into ``out_dir``.

    ONNX is checked for first, so a missing optional dependency fails before anything is written.

    Returns
    -------
    dict of str to ExportResult
    """
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise ValueError(f"export formats: expected some of {FORMATS}, got {list(formats)}")
    if "onnx" in formats:
        onnx_export.require_onnx()
    run = _load(run)
    out: dict[str, ExportResult] = {}
    if "onnx" in formats:
        out["onnx"] = export_onnx(run, out_dir, name=name, sequence=sequence, lyapunov=lyapunov)
    if "c" in formats:
        out["c"] = export_c(run, out_dir, name=name, dtype=dtype, lyapunov=lyapunov)
    if "torchscript" in formats:
        out["torchscript"] = export_torchscript(run, out_dir, name=name)
    return out
