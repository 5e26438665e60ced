"""The run folder: everything a trained experiment leaves behind, and loading it back.

Layout of ``RUN_DIR``::

    config.toml            resolved experiment config (reloads to the same config)
    model.safetensors      policy and Lyapunov weights (no pickle)
    model.json             sidecar: dimensions, bounds, versions, seeds, hashes, training status
    splits.safetensors     train/dev/test initial states
    train_log.jsonl        one JSON line per epoch, every loss term on train and dev
    checkpoint.safetensors latest checkpoint (current and best weights, optimizer state)
    lyapunov_log.jsonl     one JSON line per epoch of the V-only phase (where it runs)
    plant/NAME.py          pinned copy of a user plant file (``plant.type = "python"``)
    metrics.json, comparison.json, certificate.json, report.md, report.html, figures/
                           derived artefacts (see :data:`DERIVED`), each stamped ``made_from``

Every file is written atomically (temporary file, ``fsync``, rename). ``model.json`` is the
commit point: it holds the SHA-256 of ``config.toml``, ``model.safetensors`` and
``splits.safetensors``. :func:`save_model` stages changed files as ``NAME.pending``, writes
``model.json``, then renames the staged files into place; :func:`load` finishes such a rename
if a crash interrupted it. A crash therefore leaves either the previous complete model or
the new one, and a folder whose files do not match ``model.json`` is reported as corrupted.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import platform
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..problem import ControlProblem
from .build import build_lyapunov, build_policy, build_problem
from .config import ConfigError, ExperimentConfig, config_to_toml, load_config
from .plant_code import UntrustedCodeError, trusted_config
from .storage import CorruptFileError, atomic_write_bytes, atomic_write_text, load_tensors, tensors_to_bytes

__all__ = ["TrainedRun", "save_model", "load", "versions", "write_json", "read_json", "model_tensors",
           "file_sha256", "FORMAT_VERSION", "PENDING", "made_from", "DerivedFile", "read_derived", "DERIVED",
           "UntrustedCodeError"]

FORMAT_VERSION = 1
PENDING = ".pending"
_REQUIRED = ("config.toml", "model.safetensors")
#: What evaluation, certification, comparison and the report write into a run folder: each names the
#: weights and config it was made from (``made_from``) and is removed when the folder is retrained.
DERIVED = ("metrics.json", "comparison.json", "certificate.json", "report.md", "report.html", "figures")
_OPTIONAL_PACKAGES = ("scipy", "clarabel", "osqp", "safetensors", "tqdm", "onnx", "onnxruntime", "matplotlib",
                      "control", "tensorboard", "casadi", "gymnasium")


def versions() -> dict[str, str]:
    """Versions of everything needed to repeat a run (optional packages where installed)."""
    from .. import __version__

    out = {"nldpc": __version__, "torch": torch.__version__, "numpy": np.__version__,
           "python": sys.version.split()[0], "platform": platform.platform()}
    for name in _OPTIONAL_PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return out


def reproducibility(cfg: ExperimentConfig) -> dict:
    """Seeds and numerical settings that, with :func:`versions`, repeat a run bit for bit on CPU.

    Only on the same kind of processor: torch picks its CPU kernels by instruction set
    (``cpu_capability``, e.g. ``"AVX2"`` or ``"AVX512"``), whose results differ in the last bits,
    and training grows those bits into other weights (benchmarks/RESULTS.md, "Problem suite").
    """
    capability = getattr(getattr(torch.backends, "cpu", None), "get_cpu_capability", None)
    return {
        "seed": cfg.seed,
        "splits_seed": cfg.seed,
        "evaluation_seed": cfg.evaluation.seed,
        "torch_threads": torch.get_num_threads(),
        "default_dtype": str(torch.get_default_dtype()).replace("torch.", ""),
        "deterministic_algorithms": torch.are_deterministic_algorithms_enabled(),
        "device": cfg.training.device,
        "cpu_capability": capability() if capability is not None else "unknown",
    }


def write_json(path: Path, obj) -> None:
    """Write JSON atomically (NaN written as null)."""
    atomic_write_text(path, json.dumps(_jsonable(obj), indent=2, allow_nan=False) + "\n")


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return None if not np.isfinite(obj) else float(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray | torch.Tensor):
        return _jsonable(np.asarray(obj).tolist())
    return obj


def read_json(path: Path) -> dict:
    """Read a JSON object of a run folder, with a clear error when missing or corrupted.

    Raises
    ------
    CorruptFileError
        If the file is missing, unreadable, not JSON, or not a JSON object.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise CorruptFileError(f"{path}: file is missing") from None
    except OSError as exc:
        raise CorruptFileError(f"{path}: cannot be read: {exc}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CorruptFileError(f"{path}: corrupted JSON: {exc}") from None
    if not isinstance(data, dict):
        raise CorruptFileError(f"{path}: corrupted: expected a JSON object, got {type(data).__name__}")
    return data


def file_sha256(path: Path) -> str:
    """SHA-256 hex digest of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def made_from(info: dict) -> dict[str, str | None]:
    """The stamp of a derived artefact: SHA-256 of the weights and config of ``model.json`` ``info``."""
    hashes = info.get("sha256") if isinstance(info, dict) else None
    hashes = hashes if isinstance(hashes, dict) else {}
    return {"model_sha256": hashes.get("model.safetensors"), "config_sha256": hashes.get("config.toml")}


@dataclass(frozen=True)
class DerivedFile:
    """A derived JSON file of a run folder, read and checked against the run's weights.

    Attributes
    ----------
    name : str
        File name in the run folder, e.g. ``"certificate.json"``.
    status : {"current", "missing", "corrupt", "stale"}
        ``"stale"``: made from other weights or config than the run's, or carries no record of
        what it was made from (written before such records existed); ``data`` is then ``None``.
    data : dict or None
        The contents, only when ``status == "current"``.
    reason : str
        Why the file is not current (empty when it is).
    """

    name: str
    status: str
    data: dict | None = None
    reason: str = ""

    @property
    def current(self) -> bool:
        return self.status == "current"

    def describe(self) -> str:
        """One line for a report or a message, e.g. ``"certificate.json: stale (made from ...)"``."""
        return f"{self.name}: {self.status}" + (f" ({self.reason})" if self.reason else "")


def read_derived(run: TrainedRun, name: str) -> DerivedFile:
    """Read ``RUN_DIR/name`` and check that it was made from ``run``'s weights and config.

    Never raises for a missing, corrupt or stale file: the status says which, so that a reader
    can refuse it, mark it, or recompute it, but never present it as the run's.
    """
    if run.run_dir is None:
        return DerivedFile(name, "missing", reason="the run has no folder")
    path = Path(run.run_dir) / name
    if not path.exists():
        return DerivedFile(name, "missing", reason=f"no {name}")
    try:
        data = read_json(path)
    except CorruptFileError as exc:
        return DerivedFile(name, "corrupt", reason=str(exc))
    stamp, want = data.get("made_from"), made_from(run.info)
    if not isinstance(stamp, dict):
        return DerivedFile(name, "stale", reason="it records no weights it was made from (written by an older "
                                                 "nldpc, or not by nldpc); recompute it")
    for key, label in (("model_sha256", "weights"), ("config_sha256", "config")):
        if stamp.get(key) != want[key]:
            return DerivedFile(name, "stale", reason=f"made from other {label} (sha256 {str(stamp.get(key))[:12]}, "
                                                     f"the run's is {str(want[key])[:12]}); recompute it")
    return DerivedFile(name, "current", data)


@dataclass(frozen=True)
class TrainingSummary:
    """The ``training`` record of ``model.json``: how training ended, typed.

    Attributes
    ----------
    status : {"complete", "interrupted", "diverged", "-"}
        ``"-"`` for a folder without a record.
    message : str
        Why training stopped, and what to run next ("" when complete).
    best_epoch, best_dev_loss : int, float or None
        Model selection of the joint phase.
    train_seconds, wall_seconds : float or None
        Training time over all sessions (resumes included), and this session's wall time.
    threads : int or None
        Torch threads of the session that wrote the record.
    lyapunov_best_epoch, lyapunov_dev_penalty, lyapunov_seconds : int, float or None
        The V-only phase (``training.lyapunov_epochs``), where it ran.
    lyapunov_stopped_early_at : int or None
        The V-only phase's last epoch where ``training.lyapunov_patience`` ended it early (complete).
    lyapunov_extra_states : int or None
        States sampled for the V-only phase beyond the training split.
    lyapunov_local_mu, lyapunov_local_error : float, str or None
        Outcome of ``training.lyapunov_local_decrease``.
    local_lambda_max, local_excess, local_spectral_radius : float or None
        The trained pair's Lyapunov condition at the equilibrium (:mod:`nldpc.training.local_lyapunov`):
        ``lambda_max(M' P M - P)``, the worst relative change of ``x' P x`` per step on ``M``, and
        ``M``'s spectral radius (``None`` where ``V`` has no local quadratic form).
    resumed_from_epoch, resumed_from_lyapunov_epoch, stopped_at_epoch, stopped_at_lyapunov_epoch : int or None
    diverged_epoch, diverged_term, diverged_phase : int, str or None
    cegis_status : str or None
        How counterexample-guided training (``[cegis]``) ended: ``"target_proven"``,
        ``"no_counterexample"``, ``"rounds"`` (all rounds done), ``"time_budget"``.
    cegis_rounds : int or None
        Rounds of retraining done (each is a line of ``cegis_log.jsonl``, with round 0 the first
        verification).
    cegis_level, cegis_target_level : float or None
        Level proven for the ``V`` kept, and the target level (``None``: no target).
    cegis_best_round : int or None
        The round whose ``V`` was kept (0: the ``V`` of the training phases).
    cegis_ball_closed : bool or None
        The kept ``V``'s certificate closes the ball (asymptotic stability on ``{V <= level}``).
    cegis_states, cegis_seconds : int, float or None
        States added to ``V``'s training and dev states, and the wall time of all rounds.
    mined_states : int or None
        States the joint phase's mining rounds added to the constraint penalties' rollouts
        (``training.mine_states``), all sessions.
    mining_rounds : list of dict or None
        This session's rounds: ``epoch``, ``pool``, ``breaking`` (candidates whose closed loop broke a
        training box), ``added``, ``worst`` (the largest residual of the states added).
    other : dict
        Keys this version does not know (kept, so newer records load).
    """

    status: str = "-"
    message: str = ""
    best_epoch: int | None = None
    best_dev_loss: float | None = None
    train_seconds: float | None = None
    wall_seconds: float | None = None
    threads: int | None = None
    lyapunov_best_epoch: int | None = None
    lyapunov_dev_penalty: float | None = None
    lyapunov_seconds: float | None = None
    lyapunov_extra_states: int | None = None
    lyapunov_stopped_early_at: int | None = None
    lyapunov_local_mu: float | None = None
    lyapunov_local_error: str | None = None
    local_lambda_max: float | None = None
    local_excess: float | None = None
    local_spectral_radius: float | None = None
    resumed_from_epoch: int | None = None
    resumed_from_lyapunov_epoch: int | None = None
    stopped_at_epoch: int | None = None
    stopped_at_lyapunov_epoch: int | None = None
    diverged_epoch: int | None = None
    diverged_term: str | None = None
    diverged_phase: str | None = None
    cegis_status: str | None = None
    cegis_rounds: int | None = None
    cegis_level: float | None = None
    cegis_target_level: float | None = None
    cegis_best_round: int | None = None
    cegis_ball_closed: bool | None = None
    cegis_states: int | None = None
    cegis_seconds: float | None = None
    mined_states: int | None = None
    mining_rounds: list | None = None
    other: dict = field(default_factory=dict)

    @classmethod
    def from_json(cls, record: dict | None) -> TrainingSummary:
        """From the ``training`` object of ``model.json`` (``None`` or missing: an empty summary)."""
        if record is None:
            return cls()
        if not isinstance(record, dict):
            raise ValueError(f"model.json: 'training' must be an object, found {type(record).__name__}")
        known = {f for f in cls.__dataclass_fields__ if f != "other"}
        kw = {k: v for k, v in record.items() if k in known}
        kw["status"] = str(kw.get("status", "-"))
        kw["message"] = str(kw.get("message") or "")
        return cls(**kw, other={k: v for k, v in record.items() if k not in known})

    def as_dict(self) -> dict:
        """The fields that are set (not ``None`` or empty), then :attr:`other`: the record as written."""
        out = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "other"}
        return {**{k: v for k, v in out.items() if v not in (None, "")}, **self.other}


@dataclass(frozen=True, eq=False)
class TrainedRun:
    """A trained experiment: config, problem, policy and Lyapunov function.

    Attributes
    ----------
    config : ExperimentConfig
    problem : ControlProblem
    policy : MLPPolicy
        ``(batch, nx) -> (batch, N, nu)``; ``policy.first_action`` gives the closed-loop input.
    lyapunov : torch.nn.Module
        ``(batch, nx) -> (batch,)``.
    run_dir : Path or None
    info : dict
        The ``model.json`` sidecar.
    """

    config: ExperimentConfig
    problem: ControlProblem
    policy: torch.nn.Module
    lyapunov: torch.nn.Module
    run_dir: Path | None = None
    info: dict = field(default_factory=dict)

    @property
    def training(self) -> TrainingSummary:
        """The typed ``training`` record of ``model.json``."""
        return TrainingSummary.from_json(self.info.get("training"))

    def splits(self) -> dict[str, torch.Tensor]:
        """The train/dev/test initial states saved with the run."""
        if self.run_dir is None:
            raise ValueError("this run has no folder")
        return load_tensors(self.run_dir / "splits.safetensors")[0]


def model_tensors(policy: torch.nn.Module, lyapunov: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Flat name -> tensor map of both networks (``policy.*``, ``lyapunov.*``)."""
    out = {f"policy.{k}": v for k, v in policy.state_dict().items()}
    out.update({f"lyapunov.{k}": v for k, v in lyapunov.state_dict().items()})
    return out


def split_tensors(tensors: dict[str, torch.Tensor], prefix: str = "") -> tuple[dict, dict]:
    """Inverse of :func:`model_tensors`: ``(policy_state, lyapunov_state)`` under ``prefix``."""
    p, q = f"{prefix}policy.", f"{prefix}lyapunov."
    pol = {k[len(p):]: v for k, v in tensors.items() if k.startswith(p)}
    lyap = {k[len(q):]: v for k, v in tensors.items() if k.startswith(q)}
    return pol, lyap


def load_weights(module: torch.nn.Module, state: dict[str, torch.Tensor], where: Path) -> None:
    """``module.load_state_dict(state)`` with a :class:`CorruptFileError` naming ``where``."""
    bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise CorruptFileError(f"{where}: non-finite (NaN or inf) values in {bad[0]!r}")
    try:
        module.load_state_dict(state)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        raise CorruptFileError(f"{where}: weights do not fit the config: {' '.join(first[:3])}") from None


def save_model(run_dir: Path, cfg: ExperimentConfig, problem: ControlProblem, policy: torch.nn.Module,
               lyapunov: torch.nn.Module, *, extra: dict | None = None) -> dict:
    """Write ``config.toml`` and ``model.safetensors``, committed by ``model.json`` (see module doc).

    Returns
    -------
    dict
        The ``model.json`` sidecar.
    """
    run_dir = Path(run_dir)
    contents = {"config.toml": config_to_toml(cfg).encode("utf-8"),
                "model.safetensors": tensors_to_bytes(model_tensors(policy, lyapunov), {"format": "nldpc"})}
    digests = {name: hashlib.sha256(data).hexdigest() for name, data in contents.items()}
    if (run_dir / "splits.safetensors").is_file():
        digests["splits.safetensors"] = file_sha256(run_dir / "splits.safetensors")
    staged = []
    for name, data in contents.items():
        target = run_dir / name
        if target.is_file() and target.read_bytes() == data:
            continue
        atomic_write_bytes(run_dir / (name + PENDING), data)
        staged.append(name)
    info = {
        "format_version": FORMAT_VERSION,
        "name": cfg.name,
        "seed": cfg.seed,
        "nx": problem.nx,
        "nu": problem.nu,
        "horizon": problem.horizon,
        "x_min": problem.state_set.lower, "x_max": problem.state_set.upper,
        "u_min": problem.input_set.lower, "u_max": problem.input_set.upper,
        "versions": versions(),
        "reproducibility": reproducibility(cfg),
        "sha256": digests,
        **(extra or {}),
    }
    write_json(run_dir / "model.json", info)  # the commit point
    for name in staged:
        os.replace(run_dir / (name + PENDING), run_dir / name)
    return info


def _committed(run_dir: Path, name, digest) -> Path:
    """The file holding the committed contents of ``name``, finishing an interrupted rename."""
    sidecar = run_dir / "model.json"
    if not isinstance(name, str) or not isinstance(digest, str) or Path(name).name != name or name.startswith("."):
        raise CorruptFileError(f"{sidecar}: corrupted: bad entry in sha256: {name!r}")
    path = run_dir / name
    if path.is_file() and file_sha256(path) == digest:
        return path
    pending = run_dir / (name + PENDING)
    if pending.is_file() and file_sha256(pending) == digest:
        try:
            os.replace(pending, path)
        except OSError:  # a read-only folder: read the staged file where it is
            return pending
        return path
    if not path.is_file():
        raise CorruptFileError(f"{path}: file is missing")
    raise CorruptFileError(f"{path}: contents do not match the hash recorded in model.json (corrupted?)")


def read_sidecar(run_dir: Path) -> dict:
    """``model.json`` of a run folder, checked for the fields :func:`load` relies on."""
    run_dir = Path(run_dir)
    sidecar = run_dir / "model.json"
    if not sidecar.is_file() and (run_dir / "checkpoint.safetensors").is_file():
        raise CorruptFileError(
            f"{sidecar}: file is missing: training in {run_dir} has not finished "
            f"(continue it with `nldpc train --resume {run_dir}`)"
        )
    info = read_json(sidecar)
    if info.get("format_version") != FORMAT_VERSION:
        raise CorruptFileError(f"{sidecar}: not an nldpc model sidecar (format_version "
                               f"{info.get('format_version')!r}, expected {FORMAT_VERSION})")
    hashes = info.get("sha256")
    if not isinstance(hashes, dict) or any(name not in hashes for name in _REQUIRED):
        raise CorruptFileError(f"{sidecar}: corrupted: the sha256 table must list {', '.join(_REQUIRED)}")
    return info


def load(run_dir: str | Path, *, trust_code: bool = False) -> TrainedRun:
    """Load a run folder written by ``nldpc train``.

    Loading reads JSON, TOML and safetensors only; it never unpickles. A run whose plant is user
    code (``plant.type = "python"``) is built only with ``trust_code=True`` (see
    :func:`trusted_config`).

    Parameters
    ----------
    run_dir : str or Path
    trust_code : bool, keyword-only
        Allow importing and running the plant code the run's config names (its copy in the run
        folder, checked against the SHA-256 recorded at training time).

    Returns
    -------
    TrainedRun
        Holding the problem, the policy ``(batch, nx) -> (batch, N, nu)`` and the Lyapunov
        function ``(batch, nx) -> (batch,)``, in evaluation mode.

    Raises
    ------
    CorruptFileError
        If a file is missing, truncated, does not match the hashes in ``model.json``, or
        holds weights that do not fit the config or are not finite.
    UntrustedCodeError
        If the run's plant is user code and ``trust_code`` is false (nothing is imported).
    ConfigError
        If the saved config no longer builds here (e.g. a user plant that cannot be imported or
        whose file does not match its recorded hash).
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CorruptFileError(f"{run_dir}: no such run folder")
    info = read_sidecar(run_dir)
    paths = {name: _committed(run_dir, name, digest) for name, digest in info["sha256"].items()}
    try:
        cfg = load_config(paths["config.toml"])
    except ConfigError as exc:
        raise CorruptFileError(f"{run_dir / 'config.toml'}: {exc}") from None
    build_cfg = trusted_config(cfg, run_dir, trust_code=trust_code)
    try:
        problem = build_problem(build_cfg)
        policy = build_policy(cfg, problem)
        lyapunov = build_lyapunov(cfg, problem)
    except ConfigError as exc:
        raise ConfigError(f"{run_dir / 'config.toml'}: {exc}") from None
    weights = paths["model.safetensors"]
    tensors, _ = load_tensors(weights)
    pol, lyap = split_tensors(tensors)
    load_weights(policy, pol, run_dir / "model.safetensors")
    load_weights(lyapunov, lyap, run_dir / "model.safetensors")
    policy.eval()
    lyapunov.eval()
    return TrainedRun(cfg, problem, policy, lyapunov, run_dir, info)
