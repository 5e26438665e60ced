"""Online cost of one control step: the explicit policy in several forms against implicit OSQP MPC.

For the double integrator and PVTOL (linearized at hover, ZOH at 0.2 s), one state at a
time and one thread, the wall time of one call of:

* the policy in torch, eager under ``torch.no_grad()`` and under ``torch.inference_mode()``;
* the folded deployed controller (:func:`nldpc.export.torchscript_export.policy_module`: first
  input only, constants folded) in eager torch and as frozen TorchScript (what
  ``nldpc export --format torchscript`` writes), and compiled ahead of time by PyTorch's
  AOTInductor (``nldpc export --format aoti``: ``torch.export`` + generated C++ kernels, one
  state per call);
* the same policy in plain numpy (the folded :class:`nldpc.export.PolicyGraph`);
* the exported forms: onnxruntime (one thread), and the generated C (float64, ``gcc -O2``)
  called through ctypes (which adds ctypes' overhead) and called from a C harness that times
  each call with ``clock_gettime`` (what an embedded deployment pays, plus the clock's own cost);
* implicit MPC (:class:`nldpc.baselines.LinearMPC`, OSQP, warm-started) with N = 10 and
  N = 30, per step along its own closed loops.

The policy forms are timed on the states that the policy's own closed loops visit, from the
same initial states as the MPC. The policy is the one a run of the config trains (same
architecture; random weights unless ``--run NAME=RUN_DIR`` gives a trained run). Every
measurement is repeated ``--rounds`` times, interleaved; the round with the lowest median is
reported. Prints Markdown (and writes it with ``--out``).

Run::

    .venv/bin/python benchmarks/control_step.py --out benchmarks/results/control_step.md
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import ctypes  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.baselines import LinearMPC  # noqa: E402
from nldpc.export import PolicyGraph, aoti_export, policy_graph, torchscript_export  # noqa: E402

CONFIGS = {"double integrator": ("double_integrator", "double_integrator_paper", 2.0),
           "PVTOL": ("pvtol", None, 1.0)}


def numpy_policy(g: PolicyGraph):
    """``u = [pi(x)]_0`` in numpy for one state ``x (nx,)``, from a folded policy graph."""
    nu = g.nu
    Ws, bs = list(g.weights[:-1]), list(g.biases[:-1])
    W_out, b_out = g.weights[-1][:nu], g.biases[-1][:nu]
    gain = None if g.gain is None else g.gain[:nu]
    name = g.activation.name
    acts = {"relu": lambda z: np.maximum(z, 0.0), "tanh": np.tanh}
    if name not in acts:
        raise ValueError(f"numpy_policy: activation {name!r} not written here")
    act = acts[name]
    lo, hi, x_e, u_e = g.u_lower, g.u_upper, g.x_e, g.u_e

    def pi(x: np.ndarray) -> np.ndarray:
        y = x - x_e
        h = y
        for W, b in zip(Ws, bs, strict=True):
            h = act(W @ h + b)
        v = W_out @ h + b_out
        if gain is not None:
            v = v + gain @ y
        if g.saturation == "clamp":
            v = np.minimum(np.maximum(v, lo), hi)
        elif g.saturation == "tanh":
            v = np.where(v >= 0, hi * np.tanh(v / hi), lo * np.tanh(v / lo))
        return v + u_e

    return pi


def onnx_policy(g: PolicyGraph):
    """onnxruntime session of the exported graph (one thread), as a function of one state, or ``None``."""
    try:
        import onnxruntime as ort

        from nldpc.export import onnx_export
    except ImportError:
        return None
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(onnx_export.onnx_model(g).SerializeToString(), opts,
                                providers=["CPUExecutionProvider"])
    return lambda x: sess.run(["u"], {"x": x[None, :].astype(np.float32)})[0]


HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "bench_policy.h"
/* argv: states file (n x NX doubles), n, output file (n doubles: ns per call). */
int main(int argc, char **argv)
{
    long n = atol(argv[2]), i;
    double *X = malloc(sizeof(double) * (size_t)n * BENCH_NX), *t = malloc(sizeof(double) * (size_t)n);
    double u[BENCH_NU] = {0}, sink = 0.0;
    FILE *f = fopen(argv[1], "rb");
    if (!f || fread(X, sizeof(double), (size_t)n * BENCH_NX, f) != (size_t)n * BENCH_NX) return 1;
    fclose(f);
    for (i = 0; i < n; ++i) bench_policy(X + i * BENCH_NX, u);  /* warm-up */
    for (i = 0; i < n; ++i) {
        struct timespec a, b;
        clock_gettime(CLOCK_MONOTONIC, &a);
        bench_policy(X + i * BENCH_NX, u);
        clock_gettime(CLOCK_MONOTONIC, &b);
        t[i] = (double)(b.tv_sec - a.tv_sec) * 1e9 + (double)(b.tv_nsec - a.tv_nsec);
        sink += u[0];
    }
    f = fopen(argv[3], "wb");
    fwrite(t, sizeof(double), (size_t)n, f);
    fclose(f);
    printf("%g\n", sink);
    return 0;
}
"""


def c_build(g: PolicyGraph, workdir: Path, *, cc: str | None):
    """Compile the generated C (float64): a shared library and a timing harness; ``None`` without a compiler.

    Returns
    -------
    (pi, time_native) or None
        ``pi(x)`` calls the library through ctypes; ``time_native(states)`` runs the harness,
        which times each call from C with ``clock_gettime`` and returns the times in seconds.
    """
    if cc is None:
        return None
    from nldpc.export import c_export

    src = c_export.c_sources(g, name="bench", dtype="float64")
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / src.header_name).write_text(src.header)
    (workdir / src.source_name).write_text(src.source)
    (workdir / "harness.c").write_text(HARNESS)
    lib = workdir / "libbench.so"
    subprocess.run([cc, "-std=c99", "-O2", "-shared", "-fPIC", src.source_name, "-o", str(lib), "-lm"],
                   cwd=workdir, check=True)
    subprocess.run([cc, "-std=c99", "-O2", "harness.c", src.source_name, "-o", "harness", "-lm"],
                   cwd=workdir, check=True)
    fn = ctypes.CDLL(str(lib)).bench_policy
    dbl_p = ctypes.POINTER(ctypes.c_double)
    fn.argtypes, fn.restype = [dbl_p, dbl_p], None
    u = np.zeros(g.nu)
    u_ptr = u.ctypes.data_as(dbl_p)

    def pi(x: np.ndarray) -> np.ndarray:
        fn(x.ctypes.data_as(dbl_p), u_ptr)
        return u

    def time_native(states: np.ndarray) -> np.ndarray:
        np.ascontiguousarray(states, dtype=np.float64).tofile(workdir / "states.bin")
        subprocess.run([str(workdir / "harness"), "states.bin", str(len(states)), "times.bin"], cwd=workdir,
                       check=True, capture_output=True)
        return np.fromfile(workdir / "times.bin", dtype=np.float64) * 1e-9

    return pi, time_native


def pvtol_problem() -> nldpc.ControlProblem:
    """Linearized PVTOL (Astrom & Murray, Example 3.12) sampled by ZOH at 0.2 s, |x_i| <= 5, |u_i| <= 5.

    Used only where ``configs/pvtol.toml`` is missing.
    """
    from scipy.linalg import expm

    m, J, r, g, c, dt = 4.0, 0.0475, 0.25, 9.8, 0.05, 0.2
    Ac = np.zeros((6, 6))
    Ac[0:3, 3:6] = np.eye(3)
    Ac[3, 2], Ac[3, 3], Ac[4, 4] = -g, -c / m, -c / m
    Bc = np.zeros((6, 2))
    Bc[3, 0], Bc[4, 1], Bc[5, 0] = 1 / m, 1 / m, r / J
    M = expm(np.block([[Ac, Bc], [np.zeros((2, 8))]]) * dt)
    return nldpc.ControlProblem(
        plant=nldpc.LinearPlant(M[:6, :6], M[:6, 6:]), horizon=10, Q_x=3.0, Q_u=0.1,
        state_set=nldpc.Box.symmetric(5.0, 6), input_set=nldpc.Box.symmetric(5.0, 2),
        initial_states=nldpc.UniformStates(torch.full((6,), -1.0), torch.full((6,), 1.0)),
    )


def load_case(label: str, run: str | None) -> tuple[nldpc.ControlProblem, torch.nn.Module, str, float]:
    """Problem and policy of a case: a trained run, or the config's architecture with random weights."""
    name, fallback, box = CONFIGS[label]
    if run:
        r = nldpc.load(run)
        return r.problem, r.policy.eval(), f"trained run `{run}`", box
    torch.manual_seed(0)
    for candidate in (name, fallback):
        path = _bench.ROOT / "configs" / f"{candidate}.toml"
        if candidate and path.is_file():
            cfg = nldpc.load_config(path)
            problem = nldpc.build_problem(cfg)
            return problem, nldpc.build_policy(cfg, problem).eval(), f"`configs/{candidate}.toml`, random weights", box
    problem = pvtol_problem()
    policy = nldpc.MLPPolicy(6, 2, 10, layers=4, width=20, saturation="clamp", u_lower=[-5.0, -5.0],
                             u_upper=[5.0, 5.0], zero_at_origin=True)
    return problem, policy.eval(), "PVTOL built in the benchmark (A&M Ex. 3.12, ZOH 0.2 s), 4x20 relu, random", box


def policy_states(problem, policy, x0: np.ndarray, steps: int) -> np.ndarray:
    """The states visited by the policy's closed loops from ``x0``, shape ``(m * steps, nx)``, float64."""
    with torch.no_grad():
        traj = nldpc.closed_loop(problem.plant, policy, torch.as_tensor(x0, dtype=torch.float32), steps)
    return np.ascontiguousarray(traj.x[:, :-1].reshape(-1, problem.nx).double().numpy())


def mpc_times(problem, horizon: int, x0: np.ndarray, steps: int) -> tuple[np.ndarray, int]:
    """Per-step solve times of OSQP MPC along its closed loops, and the number of Clarabel fallbacks."""
    d = problem.linear_box_data()
    mpc = LinearMPC(d["A"], d["B"], horizon=horizon, **{k: d[k] for k in ("Q_x", "Q_u", "x_lb", "x_ub",
                                                                          "u_lb", "u_ub")})
    times = np.concatenate([mpc.rollout(x, steps)[2] for x in x0])
    return times, mpc.clarabel_fallbacks


def run_case(label: str, run: str | None, *, n_states: int, steps: int, rounds: int, horizons: list[int],
             workdir: Path, cc: str | None, aoti: bool = True) -> tuple[list[tuple], str, dict]:
    problem, policy, source, box = load_case(label, run)
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-box, box, size=(n_states, problem.nx))
    xs = policy_states(problem, policy, x0, steps)
    xs32 = torch.as_tensor(xs, dtype=torch.float32)[:, None, :]
    g = policy_graph(policy)

    def eager(x):
        with torch.no_grad():
            return policy.first_action(x)

    def inference(x):
        with torch.inference_mode():
            return policy.first_action(x)

    folded = torchscript_export.policy_module(g)
    frozen = torchscript_export.scripted(folded)

    def folded_eager(x):
        with torch.inference_mode():
            return folded(x)

    def torchscript(x):
        with torch.inference_mode():
            return frozen(x)

    forms = {"torch eager (no_grad)": (eager, xs32), "torch inference_mode": (inference, xs32),
             "torch, folded (export.policy_module)": (folded_eager, xs32),
             "TorchScript, frozen (nldpc export --format torchscript)": (torchscript, xs32),
             "numpy": (numpy_policy(g), xs)}
    if aoti:
        pkg = aoti_export.compile_package(folded, problem.nx, workdir / f"{label.replace(' ', '_')}.pt2")
        compiled = aoti_export.load_package(pkg)

        def aot_inductor(x):
            with torch.inference_mode():
                return compiled(x)

        forms["torch AOTInductor package (nldpc export --format aoti)"] = (aot_inductor, xs32)
    ort_fn = onnx_policy(g)
    if ort_fn is not None:
        forms["onnxruntime"] = (ort_fn, xs)
    c = c_build(g, workdir / label.replace(" ", "_"), cc=cc)
    if c is not None:
        forms["C via ctypes"] = (c[0], xs)
    ref = eager(xs32[:8].reshape(8, -1)).double().numpy()
    for name, (fn, inp) in forms.items():
        if name.startswith("torch eager") or name.startswith("torch inference"):
            continue
        got = np.stack([np.array(fn(x), dtype=float).reshape(-1) for x in inp[:8]])
        assert np.allclose(got, ref, atol=1e-4), f"{name} disagrees with torch: {got} vs {ref}"
    best: dict[str, tuple[float, float, int]] = {}
    fallbacks: dict[str, int] = {}
    for _ in range(rounds):
        for name, (fn, inp) in forms.items():
            med, p99 = _bench.stats(_bench.time_calls(fn, inp))
            if name not in best or med < best[name][0]:
                best[name] = (med, p99, len(inp))
        if c is not None:
            med, p99 = _bench.stats(c[1](xs))
            if "C, called from C" not in best or med < best["C, called from C"][0]:
                best["C, called from C"] = (med, p99, len(xs))
        for N in horizons:
            t, fb = mpc_times(problem, N, x0, steps)
            med, p99 = _bench.stats(t)
            key = f"OSQP MPC N = {N}"
            if key not in best or med < best[key][0]:
                best[key], fallbacks[key] = (med, p99, len(t)), fb
    ref_key = f"OSQP MPC N = {horizons[0]}"
    rows = []
    for name, (med, p99, n) in best.items():
        speed = best[ref_key][0] / med
        note = f"{fallbacks[name]} Clarabel fallbacks" if name in fallbacks else ""
        rows.append((label, name, _bench.us(med), _bench.us(p99), f"{speed:.3g}x", n, note))
    info = {"problem": problem, "policy": policy, "box": box}
    return rows, source, info


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", action="append", default=[], metavar="NAME=RUN_DIR",
                   help="time a trained run (NAME: di or pvtol) instead of random weights")
    p.add_argument("--states", type=int, default=40, help="initial states (closed loops) per case")
    p.add_argument("--steps", type=int, default=50, help="steps per closed loop")
    p.add_argument("--rounds", type=int, default=3, help="interleaved repetitions (best median reported)")
    p.add_argument("--horizons", default="10,30", help="MPC horizons; the first is the reference of the speed-ups")
    p.add_argument("--cases", default="double integrator,PVTOL")
    p.add_argument("--cc", default="gcc")
    p.add_argument("--no-aoti", action="store_true", help="leave out the AOTInductor package (compiles ~30 s)")
    p.add_argument("--tiny", action="store_true", help="a few states and steps, one round, no AOTInductor (smoke test)")
    p.add_argument("--out", default=None, help="also write the Markdown here")
    args = p.parse_args(argv)
    if args.tiny:
        args.states, args.steps, args.rounds, args.no_aoti = 2, 5, 1, True
    torch.set_num_threads(1)
    runs = {{"di": "double integrator", "pvtol": "PVTOL"}.get(k, k): v
            for k, _, v in (item.partition("=") for item in args.run)}
    horizons = [int(h) for h in args.horizons.split(",")]
    cc = shutil.which(args.cc)
    rows, sources = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for label in [c.strip() for c in args.cases.split(",")]:
            r, source, _ = run_case(label, runs.get(label), n_states=args.states, steps=args.steps,
                                    rounds=args.rounds, horizons=horizons, workdir=Path(tmp), cc=cc,
                                    aoti=not args.no_aoti)
            rows += r
            sources.append(f"{label}: {source}")
    text = _bench.header("Online cost per control step", argv, extra_versions=("osqp", "onnxruntime"),
                         notes=f"Policies: {'; '.join(sources)}. One state per call, one thread "
                               f"(torch, onnxruntime, BLAS); {args.states} closed loops of {args.steps} steps per "
                               f"case, states uniform in the case's evaluation box; best of {args.rounds} rounds. "
                               f"Speed-up: median of OSQP MPC with N = {horizons[0]} over the row's median.")
    text += "\n" + _bench.table(("plant", "controller", "median (us)", "p99 (us)",
                                 f"speed-up vs MPC N={horizons[0]}", "calls", "notes"), rows)
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
