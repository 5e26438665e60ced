"""The run report: figures, evaluation, certificate, config and everything needed to reproduce a run.

:func:`write_report` writes ``RUN_DIR/report.md`` (figures linked from ``RUN_DIR/figures/``)
and a standalone ``RUN_DIR/report.html`` with the images embedded. Figures need the
optional ``plot`` extra; the report reads ``metrics.json`` and ``certificate.json`` where
present (evaluating the run when ``metrics.json`` is missing).

Examples
--------
>>> import nldpc
>>> from nldpc.report import write_report
>>> report = write_report(nldpc.load("runs/double_integrator"))  # doctest: +SKIP
>>> report.markdown                                              # doctest: +SKIP
PosixPath('runs/double_integrator/report.md')
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import math
import subprocess
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from ..run.folder import TrainedRun, load, made_from, read_derived, versions
from ..run.storage import atomic_write_text
from ._doc import Document

__all__ = ["Report", "write_report", "git_revision", "package_versions"]

_CAPTIONS = {
    "phase_portrait": (
        "Closed-loop trajectories x_{k+1} = f(x_k, pi(x_k)) from a grid of initial states (circles): blue "
        "where the state reaches the origin within the rollout, red where it does not. Curves: level sets of the "
        "learned V (convex by construction, so closed convex curves); grey arrows: direction of one closed-loop "
        "step."
    ),
    "lyapunov_surface": "The learned Lyapunov function V over the same plane, with its level sets underneath.",
    "stability_regions": (
        "Green where V(F(x)) - V(x) < 0 along the closed loop F, orange where V does not decrease, for the "
        "learned V (left), the quadratic x'x (middle) and the DARE cost-to-go x'Px (right). Solid box: state "
        "constraints; dashed: boundary of the set of states any admissible controller can stabilize; purple: "
        "the verified region Omega_c where a certificate provides one."
    ),
    "verified_region": (
        "The formally verified sublevel sets {V <= c} of the certificate (learned V and the quadratic comparisons "
        "it verified), proven by sound bound propagation for linear and nonlinear plants alike: the set itself "
        "for two states, 2-D slices through the origin otherwise. Dashed: the exempt ball |x|_inf <= r; the legend "
        "says whether it was closed (convergence to the origin itself)."
    ),
    "time_series": (
        "Every state and input of the closed loop against time from one held-out initial state, with the "
        "constraint bounds (dotted) and implicit MPC from the same state (dashed) where it applies."
    ),
    "training_curves": (
        "Every loss term per epoch on the train (solid) and dev (dashed) splits; the dotted line marks the "
        "epoch whose weights were kept (lowest dev loss)."
    ),
}


@dataclass(frozen=True)
class Report:
    """Files written by :func:`write_report`.

    Attributes
    ----------
    markdown : Path
    html : Path or None
    figures : dict of str to RenderedFigure
        Empty when matplotlib is not installed (then ``notes`` says so).
    notes : tuple of str
    """

    markdown: Path
    html: Path | None
    figures: dict = field(default_factory=dict)
    notes: tuple[str, ...] = ()


def git_revision(path: str | Path | None = None) -> str:
    """``git rev-parse HEAD`` of the repository holding ``path`` (default: this package), or ``"unknown"``.

    ``" (uncommitted changes)"`` is appended when tracked files differ from that revision.
    """
    where = Path(path) if path is not None else Path(__file__).resolve().parent

    def git(*args: str) -> str | None:
        try:
            res = subprocess.run(["git", "--no-optional-locks", "-C", str(where), *args], capture_output=True,
                                 text=True, timeout=10, check=False)
        except (OSError, subprocess.SubprocessError):
            return None
        return res.stdout.strip() if res.returncode == 0 else None

    rev = git("rev-parse", "HEAD")
    if not rev:
        return "unknown"
    dirty = git("status", "--porcelain", "--untracked-files=no")
    return rev + (" (uncommitted changes)" if dirty else "")


def package_versions() -> dict[str, str]:
    """Versions now: nldpc, torch, numpy, python, platform and the optional dependencies found."""
    out = dict(versions())
    for dist in ("matplotlib", "scipy", "clarabel", "osqp", "onnx", "onnxruntime", "control"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    return out


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.4g}"
    if isinstance(v, list) and len(v) <= 8 and all(isinstance(x, int | float) for x in v):
        return "[" + ", ".join(_fmt(float(x)) for x in v) + "]"
    return str(v)


def _pct(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f} %"


def _metrics(run: TrainedRun, notes: list[str]) -> dict | None:
    found = read_derived(run, "metrics.json")
    if found.current:
        return found.data
    if found.status == "missing":
        notes.append("metrics.json missing: the run was evaluated for this report (not saved)")
    else:
        notes.append(f"{found.describe()}: the run was evaluated for this report (not saved)")
    from ..run.evaluate import evaluate_run

    res = evaluate_run(run, write=False)
    return {"evaluation": {k: v.to_dict() for k, v in res.items()}}


def _evaluation(doc: Document, metrics: dict | None) -> None:
    doc.heading("Evaluation")
    ev = (metrics or {}).get("evaluation") or {}
    if not ev:
        doc.para("No evaluation available.")
        return
    doc.para("Closed-loop rollouts from held-out initial states of each region (uniform in its box, or a file "
             "of states). Rates, violations and the "
             "cost ratio are over the states the QP baseline finds stabilizable where it applies "
             "(`stabilizable` column), else over all states; `reach (all)` counts every state.")
    header = ["region", "states", "stabilizable", "reach", "reach (all)", "input viol.", "state viol.",
              "V decreasing", "cost / optimal", "median ratio"]
    rows = []
    for region, r in ev.items():
        rows.append([region, r.get("n_states"), _fmt(r.get("n_stabilizable")), _pct(r.get("reach_rate")),
                     _pct(r.get("reach_rate_all")), r.get("input_violations"), r.get("state_violations"),
                     _pct(r.get("decrease_rate")), _fmt(r.get("cost_ratio")), _fmt(r.get("median_cost_ratio"))])
    doc.table(header, rows)
    first = next(iter(ev.values()))
    doc.para(f"A state counts as reached when `||x_T|| < {_fmt(first.get('reach_tol'))}` after "
             f"{first.get('steps')} steps; `V decreasing` is the share of trajectories along which "
             f"`V(x_(k+1)) < V(x_k)` at every step with `||x_k|| >= {_fmt(first.get('ball'))}`.")


def _comparison(doc: Document, run: TrainedRun) -> None:
    """The policy beside the baselines, from a current ``comparison.json`` (``nldpc evaluate --against``)."""
    found = read_derived(run, "comparison.json")
    if found.status == "missing":
        return
    doc.heading("Comparison with baselines")
    if not found.current:
        doc.para(f"comparison: not shown ({found.describe()}; rerun `nldpc evaluate RUN_DIR --against lqr,mpc`).")
        return
    header = ["region", "controller", "stabilizable", "reach", "input viol.", "state viol.", "cost ratio",
              "step median (s)", "step p99 (s)"]
    rows, notes = [], []
    for region, c in (found.data.get("comparison") or {}).items():
        stab = c.get("n_stabilizable")
        for r in c.get("controllers") or []:
            rows.append([region, r.get("label", r.get("controller")), _fmt(stab), _pct(r.get("reach_rate")),
                         r.get("input_violations"), r.get("state_violations"), _fmt(r.get("cost_ratio")),
                         _fmt(r.get("step_median_s")), _fmt(r.get("step_p99_s"))])
            if r.get("notes"):
                notes.append(f"{region}, {r.get('controller')}: {r['notes']}")
        ref = {"optimal": "the optimal constrained cost of each state",
               "nonlinear mpc": "the nonlinear MPC's closed-loop cost (rates on the states it brings to the "
                                "origin without a violation)"}.get(c.get("reference", ""))
        if ref:
            notes.insert(0, f"{region}: cost ratios against {ref}")
    doc.table(header, rows)
    if notes:
        doc.items(notes)


def _flatten(d, prefix: str = "") -> list[tuple[str, str]]:
    rows: list[tuple[str, str]] = []
    for k, v in (d.items() if isinstance(d, dict) else []):
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict):
            rows += _flatten(v, key)
        elif isinstance(v, list) and not (len(v) <= 8 and all(isinstance(x, int | float) for x in v)):
            rows.append((key, f"list of {len(v)}"))
        elif not (isinstance(v, str) and len(v) > 160):
            rows.append((key, _fmt(v)))
    return rows


def _certificate(doc: Document, found, level: float | None, share) -> None:
    from ._cert import certificate_rows, statements

    doc.heading("Certificate")
    if not found.current:
        why = {"missing": "no `certificate.json`", "corrupt": f"`certificate.json` is corrupt: {found.reason}",
               "stale": f"`certificate.json` is stale and not shown: {found.reason}"}[found.status]
        doc.para(f"certificate: not available ({why}; run `nldpc certify RUN_DIR`).")
        return
    cert = found.data
    rows = certificate_rows(cert, share)
    if rows:
        doc.table(["what", "value", "holds on"], rows)
    said = statements(cert)
    if said:
        doc.items(said)
    if level is not None:
        doc.para(f"Verified sublevel set drawn in the figures: `Omega_c = {{x : V(x) <= {level:.6g}}}`.")
    if rows:
        doc.para("Every parameter, counterexample and open box is in `certificate.json`.")
    else:  # not the format of nldpc.certify_run: show what is there
        doc.table(["quantity", "value"], [list(r) for r in _flatten(cert)[:80]])


def _reproduce(doc: Document, run: TrainedRun) -> None:
    cfg, info = run.config, run.info
    doc.heading("Reproduce")
    ec = cfg.evaluation
    doc.items([
        (f"command: `cd {run.run_dir} && nldpc run config.toml --out ../NEW_RUN_DIR` (the resolved config below; "
         "its plant file is the copy under `plant/`, relative to the run folder)"
         if cfg.plant.type == "python" else
         f"command: `nldpc run {run.run_dir / 'config.toml'} --out NEW_RUN_DIR` (the resolved config below)"),
        f"seeds: training `seed = {cfg.seed}` (initialization, splits, mini-batches); evaluation "
        f"`evaluation.seed = {ec.seed}`",
        f"git revision of nldpc: `{git_revision()}`",
        f"training threads: {_fmt(run.training.threads)}",
    ])
    trained = info.get("versions") or {}
    now = package_versions()
    names = list(dict.fromkeys([*trained, *now]))
    doc.table(["package", "at training", "for this report"],
              [[n, trained.get(n, "-"), now.get(n, "-")] for n in names])
    hashes = info.get("sha256") or {}
    if hashes:
        doc.table(["file", "sha256"], [[k, f"`{v}`"] for k, v in hashes.items()])


def write_report(run: TrainedRun | str | Path, *, formats: Sequence[str] = ("png",), html: bool = True,
                 figures: bool = True, dims: tuple[int, int] | None = None, resolution: int = 61,
                 notes: Sequence[str] = (), progress: Callable[[str], None] | None = None) -> Report:
    """Write ``report.md`` (and ``report.html``) into the run folder.

    Parameters
    ----------
    run : TrainedRun or str or Path
    formats : sequence of str, keyword-only
        Figure formats; PNG is always written (the HTML embeds it), add ``"svg"`` for vector copies.
    html : bool, keyword-only
        Also write the standalone ``report.html``.
    figures : bool, keyword-only
        Draw the figures (``False`` gives a quick text-only report).
    dims : (int, int), keyword-only
        0-based state coordinates of the state-space figures' plane.
    resolution : int, keyword-only
        Grid points per axis of the stability-region map.
    notes : sequence of str, keyword-only
        Extra remarks for the summary (e.g. a failed certification).
    progress : callable, keyword-only
        Called with a short message at each step.

    Returns
    -------
    Report
    """
    from ..figures._common import certificate_level
    from ._cert import summary_line

    if not isinstance(run, TrainedRun):
        run = load(run)
    if run.run_dir is None:
        raise ValueError("write_report needs a run with a folder (nldpc.load(run_dir))")
    say = progress or (lambda msg: None)
    rd = Path(run.run_dir)
    notes = list(notes)
    found = read_derived(run, "certificate.json")
    cert = found.data
    level = certificate_level(cert)
    share = None
    if found.current and level is not None:
        from ._cert import stabilizable_share

        say("share of the stabilizable set in Omega_c")
        share = stabilizable_share(run, level, cert=cert)
    figs: dict = {}
    if not figures:
        notes.append("figures: not drawn (asked for a text-only report)")
    else:
        try:
            from ..figures import render_figures
        except ImportError as exc:
            notes.append(f"figures: not drawn ({exc})")
        else:
            fmts = ("png", *[f for f in formats if f != "png"])
            try:
                figs = render_figures(run, rd / "figures", formats=fmts, dims=dims, resolution=resolution,
                                      progress=say)
            except ImportError as exc:
                notes.append(f"figures: not drawn ({exc})")
    say("evaluation table")
    metrics = _metrics(run, notes)
    cfg, t = run.config, run.training
    doc = Document(f"nldpc run report: {cfg.name}")
    doc.para(f"Run folder `{rd}`; report written {_dt.datetime.now().astimezone().isoformat(timespec='seconds')}.")
    stamp = made_from(run.info)
    doc.para(f"Made from `model.safetensors` sha256 `{stamp['model_sha256']}` and `config.toml` sha256 "
             f"`{stamp['config_sha256']}`; every number and figure below is of these weights.")
    doc.heading("Summary")
    p = run.problem
    doc.items([
        f"plant `{type(p.plant).__name__}` with nx = {p.nx}, nu = {p.nu}; horizon N = {p.horizon}; "
        f"Lyapunov candidate `{type(run.lyapunov).__name__}`",
        f"training: {t.status}, best dev epoch {_fmt(t.best_epoch)} of {cfg.training.epochs}, "
        f"{_fmt(t.train_seconds)} s",
        "certificate: " + (summary_line(cert, share, level) if found.current
                           else f"not available ({found.describe()})"),
        *notes,
    ])
    doc.heading("Figures")
    for k, (name, rf) in enumerate(figs.items(), 1):
        doc.heading(f"{k}. {rf.title}", 3)
        png = next((f for f in rf.files if f.suffix == ".png"), None)
        caption = _CAPTIONS.get(name, "")
        if rf.notes:
            caption += " Notes: " + "; ".join(rf.notes) + "."
        if rf.error:
            caption = f"**not drawn**: {rf.error}"
        doc.figure(name, png, caption, [f for f in rf.files if f.suffix != ".png"])
    _evaluation(doc, metrics)
    _comparison(doc, run)
    _certificate(doc, found, level, share)
    doc.heading("Training")
    doc.table(["quantity", "value"], [[k, _fmt(v)] for k, v in t.as_dict().items()])
    _reproduce(doc, run)
    doc.heading("Config")
    cfg_text = (rd / "config.toml").read_text() if (rd / "config.toml").is_file() else ""
    doc.code(cfg_text, "toml")
    md = rd / "report.md"
    atomic_write_text(md, doc.to_markdown(rd))
    html_path = None
    if html:
        html_path = rd / "report.html"
        atomic_write_text(html_path, doc.to_html())
    return Report(md, html_path, figs, tuple(notes))
