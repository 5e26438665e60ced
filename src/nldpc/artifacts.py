"""The run folder: everything a trained experiment leaves behind, and loading it back.

Layout of ``RUN_DIR``::

    config.toml            resolved experiment config (reloads to the same config)
    model.safetensors      policy and Lyapunov weights (no pickle)
    model.json             sidecar: dimensions, bounds, versions, seed, hashes
    splits.safetensors     train/dev/test initial states
    train_log.jsonl        one JSON line per epoch, every loss term on train and dev
    checkpoint.safetensors latest checkpoint during training (weights + optimizer)
    metrics.json           closed-loop evaluation (after ``nldpc evaluate``)

Every file is written atomically; ``model.json`` is written last and holds the SHA-256 of
the weights, so a folder whose weights do not match is reported as corrupted.
"""

from __future__ import annotations

import hashlib
import json
import platform
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .builders import build_lyapunov, build_policy, build_problem
from .config import ConfigError, ExperimentConfig, config_to_toml, load_config
from .problem import ControlProblem
from .storage import CorruptFileError, atomic_write_text, load_tensors, save_tensors

__all__ = ["TrainedRun", "save_model", "load", "versions", "write_json", "read_json", "FORMAT_VERSION"]

FORMAT_VERSION = 1


def versions() -> dict[str, str]:
    """Versions of everything needed to repeat a run."""
    from . import __version__

    return {"nldpc": __version__, "torch": torch.__version__, "numpy": np.__version__,
            "python": sys.version.split()[0], "platform": platform.platform()}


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
    """Read a JSON file of a run folder, with a clear error when missing or corrupted."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise CorruptFileError(f"{path}: file is missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CorruptFileError(f"{path}: corrupted JSON: {exc}") from None


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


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


def _split_tensors(tensors: dict[str, torch.Tensor]) -> tuple[dict, dict]:
    pol = {k[len("policy."):]: v for k, v in tensors.items() if k.startswith("policy.")}
    lyap = {k[len("lyapunov."):]: v for k, v in tensors.items() if k.startswith("lyapunov.")}
    return pol, lyap


def save_model(run_dir: Path, cfg: ExperimentConfig, problem: ControlProblem, policy: torch.nn.Module,
               lyapunov: torch.nn.Module, *, extra: dict | None = None) -> dict:
    """Write ``config.toml``, ``model.safetensors`` and, last, the ``model.json`` sidecar."""
    run_dir = Path(run_dir)
    atomic_write_text(run_dir / "config.toml", config_to_toml(cfg))
    save_tensors(run_dir / "model.safetensors", model_tensors(policy, lyapunov), {"format": "nldpc"})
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
        "sha256": {"model.safetensors": _sha256(run_dir / "model.safetensors"),
                   "config.toml": _sha256(run_dir / "config.toml")},
        **(extra or {}),
    }
    write_json(run_dir / "model.json", info)
    return info


def load(run_dir: str | Path) -> TrainedRun:
    """Load a run folder written by ``nldpc train``.

    Parameters
    ----------
    run_dir : str or Path

    Returns
    -------
    TrainedRun
        Holding the problem, the policy ``(batch, nx) -> (batch, N, nu)`` and the Lyapunov
        function ``(batch, nx) -> (batch,)``, in evaluation mode.

    Raises
    ------
    CorruptFileError
        If a file is missing, truncated, or does not match the hashes in ``model.json``.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CorruptFileError(f"{run_dir}: no such run folder")
    info = read_json(run_dir / "model.json")
    if not isinstance(info, dict) or info.get("format_version") != FORMAT_VERSION:
        raise CorruptFileError(f"{run_dir / 'model.json'}: not an nldpc model sidecar (format_version)")
    for name, digest in (info.get("sha256") or {}).items():
        p = run_dir / name
        if not p.is_file():
            raise CorruptFileError(f"{p}: file is missing")
        if _sha256(p) != digest:
            raise CorruptFileError(f"{p}: contents do not match the hash recorded in model.json (corrupted?)")
    try:
        cfg = load_config(run_dir / "config.toml")
    except ConfigError as exc:
        raise CorruptFileError(f"{run_dir / 'config.toml'}: {exc}") from None
    problem = build_problem(cfg)
    policy = build_policy(cfg, problem)
    lyapunov = build_lyapunov(cfg, problem)
    tensors, _ = load_tensors(run_dir / "model.safetensors")
    pol, lyap = _split_tensors(tensors)
    try:
        policy.load_state_dict(pol)
        lyapunov.load_state_dict(lyap)
    except RuntimeError as exc:
        raise CorruptFileError(f"{run_dir / 'model.safetensors'}: weights do not fit the config: {exc}") from None
    policy.eval()
    lyapunov.eval()
    return TrainedRun(cfg, problem, policy, lyapunov, run_dir, info)
