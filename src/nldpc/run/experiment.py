"""The main job as library functions: train a config into a run folder, and resume it.

The CLI is a thin layer over :func:`train_run`, :func:`resume_run` and, for evaluation,
:mod:`nldpc.run.evaluate`.

A run folder is written so that nothing is lost and nothing is half-written: the config and
the splits first, then a log line per epoch and a checkpoint every ``training.checkpoint_every``
epochs (and at the end), then the model, committed by ``model.json`` (see
:mod:`nldpc.run.folder`). A run killed at any moment resumes from its last checkpoint
(:func:`resume_run`) and ends with the weights of an uninterrupted run; a run stopped through
``stop`` or Ctrl-C leaves a loadable model (the best dev weights so far, ``"status":
"interrupted"``) and a checkpoint to resume from.
"""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from ..problem import ControlProblem
from ..sets import Box
from ..training.local_decrease import repair_local_decrease
from ..training.local_lyapunov import local_lyapunov_check
from ..training.loop import BestSoFar, TrainingDiverged, adamw, train
from ..training.lyapunov_phase import refine_lyapunov
from ..training.lyapunov_states import converging_states, near_origin_states
from ..training.mining import Miner
from ..training.progress import TrainingCallback, TrainingProgress
from .build import Splits, _stabilizable, build_lyapunov, build_policy, build_problem, make_splits, region_scale
from .checkpoint import (
    CHECKPOINT,
    LOG,
    LYAPUNOV_LOG,
    Checkpoint,
    RunLog,
    load_checkpoint,
    optimizer_state_dict,
    truncate_log,
)
from .config import ConfigError, ExperimentConfig, config_to_toml, load_config
from .folder import (
    DERIVED,
    TrainedRun,
    TrainingSummary,
    file_sha256,
    load,
    load_weights,
    read_json,
    save_model,
)
from .parallel import (
    FollowerLog,
    Session,
    agreed_stop,
    all_ready,
    ask_for_splits,
    broadcast_object,
    is_lead,
    receive_session,
    send_failure,
    send_session,
    to_cpu,
)
from .plant_code import PLANT_DIR, folder_config, pin_plant_code, trusted_config
from .recipe import derive_config
from .regions import check_regions, region_box
from .storage import CorruptFileError, atomic_write_text, load_tensors, save_tensors

__all__ = ["train_run", "resume_run", "training_problem", "lyapunov_training_states"]

CEGIS_LOG = "cegis_log.jsonl"  # one line per round of counterexample-guided training (nldpc.certificates.cegis)

# Files of a run that a fresh run in the same folder replaces; model.json first (the commit point), so
# that no moment leaves a complete model beside artefacts of another one.
_STALE = ("model.json", "model.safetensors", *DERIVED, CHECKPOINT, LOG, LYAPUNOV_LOG, CEGIS_LOG, "splits.safetensors",
          "config.toml", PLANT_DIR, "model.safetensors.pending", "config.toml.pending")


def _clear_run(run_dir: Path) -> None:
    """Remove a previous run's files from ``run_dir`` (``model.json`` first), keeping anything else."""
    for name in _STALE:
        path = run_dir / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)


@dataclass(frozen=True, eq=False)
class _Built:
    problem: ControlProblem
    policy: torch.nn.Module
    lyapunov: torch.nn.Module


def _build(cfg: ExperimentConfig, source: str | None) -> _Built:
    """Problem and freshly initialised networks (seeded), every cross-field check done."""
    try:
        torch.manual_seed(cfg.seed)
        problem = build_problem(cfg)
        built = _Built(problem, build_policy(cfg, problem), build_lyapunov(cfg, problem))
        training_problem(problem, cfg.constraints.training_margin)  # validate the margin now
        check_regions(cfg, problem.nx, files=False)  # evaluation and V-fitting regions against the plant
        device = torch.device(cfg.training.device)
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError(f"training.device: {cfg.training.device!r}, but CUDA is not available here")
        if device.type == "mps" and not torch.backends.mps.is_available():
            raise ConfigError(f"training.device: {cfg.training.device!r}, but MPS is not available here")
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}" if source else str(exc)) from None
    return built


def _status(run_dir: Path) -> str | None:
    """``training.status`` of the run's ``model.json``, ``None`` without one."""
    if not (run_dir / "model.json").is_file():
        return None
    return TrainingSummary.from_json(read_json(run_dir / "model.json").get("training")).status


def train_run(cfg: ExperimentConfig, run_dir: str | Path, *, progress: bool = True, source: str | None = None,
              stop: Callable[[], bool] | None = None, overwrite: bool = False,
              tensorboard: str | Path | None = None, group=None) -> TrainedRun:
    """Train the experiment of ``cfg`` into ``run_dir``.

    Everything is built and validated before anything is written. A folder that is not empty
    is refused unless ``overwrite`` is given: then the previous run's files (``model.json``
    first, then every derived artefact: metrics, comparison, certificate, report, figures, then
    the weights, log, checkpoint and splits) are removed before anything new is written, so no
    certificate or report of the old weights can be read as the new ones'. A folder holding an
    unfinished run (a checkpoint without a complete model) is refused even with ``overwrite``,
    so that a night of training is not lost by mistake.

    Parameters
    ----------
    cfg : ExperimentConfig
    run_dir : str or Path
        Created if missing.
    progress : bool, keyword-only
        Show the progress on stderr: a live bar on a terminal, else ``logging.progress_lines``
        plain lines per phase. ``False`` prints nothing.
    source : str, optional, keyword-only
        Where ``cfg`` came from (e.g. its file), named in configuration errors.
    stop : callable, optional, keyword-only
        Checked after every epoch; when it returns true a checkpoint is written, the best
        weights so far are saved with ``"status": "interrupted"``, and the run is returned.
    overwrite : bool, keyword-only
        Replace the run in a non-empty ``run_dir`` (see above).
    tensorboard : str or Path, optional, keyword-only
        Write TensorBoard event files there (relative to the working directory), instead of
        ``logging.tensorboard`` of ``cfg`` (relative to ``run_dir``); needs the extra ``tensorboard``.
    group : ProcessGroup, optional, keyword-only
        Train data-parallel over this ``torch.distributed`` group (every rank calls this with
        the same arguments): rank 0 alone checks and writes ``run_dir`` and shows progress, the
        others get the session from it (:mod:`nldpc.run.parallel`). ``None``: one process.

    Returns
    -------
    TrainedRun
        ``run.info["training"]["status"]`` is ``"complete"`` or ``"interrupted"`` (on every rank).

    Raises
    ------
    ConfigError
        Naming ``source`` and the field, before anything is written; or ``run_dir`` is not empty
        and ``overwrite`` was not given, or is a file.
    TrainingDiverged
        After the best weights before the divergence were saved with ``"status": "diverged"``
        (the last good checkpoint is kept).
    KeyboardInterrupt
        After the best weights so far were saved with ``"status": "interrupted"``.
    """
    run_dir = Path(run_dir)
    if not is_lead(group):
        return _follow(run_dir, group, stop)
    try:
        build_cfg, cfg, splits, built, tb = _prepare_new(cfg, run_dir, source=source, overwrite=overwrite,
                                                         tensorboard=tensorboard, group=group)
    except BaseException as exc:
        send_failure(exc, group)
        raise
    send_session(Session(build_cfg, cfg, splits), group)
    return _session(cfg, run_dir, built, splits, None, progress=progress, stop=stop, tensorboard=tb, group=group)


def _follow(run_dir: Path, group, stop: Callable[[], bool] | None) -> TrainedRun:
    """A follower's part of a run that rank 0 prepared (:func:`train_run`, :func:`resume_run`)."""
    spec = receive_session(group, on_splits=lambda build_cfg: _help_with_splits(build_cfg, group))
    if spec.finished is not None:
        return spec.finished
    built = _build(spec.build_config, None)
    return _session(spec.config, run_dir, built, spec.splits, spec.checkpoint, progress=False, stop=stop,
                    group=group)


def _help_with_splits(build_cfg: ExperimentConfig, group) -> None:
    """A follower's share of the lead's :func:`make_splits` (its QPs); errors are left to the lead to send."""
    try:
        split_problem = _split_problem(build_cfg, _build(build_cfg, None).problem)
        ok = True
    except Exception:  # noqa: BLE001 - then the lead checks the states alone
        ok = False
    if not all_ready(ok, group):
        return
    # The lead meets the same error (or the reduction's) and sends it next.
    with contextlib.suppress(Exception):
        make_splits(build_cfg, split_problem, group=group)


def _split_problem(cfg: ExperimentConfig, problem: ControlProblem) -> ControlProblem:
    """The problem whose states the splits are drawn from (see :func:`_prepare_new`)."""
    # The derived recipe keeps the states stabilizable inside the box trained on (less the
    # margin); the fixed recipe keeps those of the real box, as it always has.
    return training_problem(problem, cfg.constraints.training_margin) if cfg.recipe == "derived" else problem


def _prepare_new(cfg: ExperimentConfig, run_dir: Path, *, source: str | None, overwrite: bool,
                 tensorboard: str | Path | None, group=None):
    """:func:`train_run` up to the session: every check, then the folder's config and splits.

    With a process ``group`` and ``initial_states.stabilizable_only``, the followers solve
    their share of the splits' QPs (:func:`make_splits`), which is most of the time here.
    """
    _check_target(run_dir, overwrite)
    if group is not None and cfg.training.lyapunov_epochs and cfg.training.lyapunov_adversarial:
        raise ConfigError("training.lyapunov_adversarial: not supported with distributed training (torchrun); "
                          f"got {cfg.training.lyapunov_adversarial}, expected 0 there")
    if group is not None and cfg.training.mine_states:
        raise ConfigError("training.mine_states: not supported with distributed training (torchrun); "
                          f"got {cfg.training.mine_states}, expected 0 there")
    tb = _tensorboard_dir(cfg, run_dir, tensorboard)
    try:
        cfg = pin_plant_code(cfg)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}" if source else str(exc)) from None
    try:
        given = cfg.given or frozenset()
        cfg = derive_config(cfg)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}" if source else str(exc)) from None
    cfg = _recipe_mining_alone(cfg, given, group)
    built = _build(cfg, source)
    try:
        check_regions(cfg, built.problem.nx)  # and the evaluation's files of states, before training
        split_problem = _split_problem(cfg, built.problem)
        shard = None
        if group is not None and cfg.initial_states.stabilizable_only:
            ask_for_splits(cfg, group)
            shard = group if all_ready(True, group) else None
        splits = make_splits(cfg, split_problem, group=shard)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}" if source else str(exc)) from None
    run_dir.mkdir(parents=True, exist_ok=True)
    _clear_run(run_dir)
    build_cfg, cfg = cfg, folder_config(cfg, run_dir)
    atomic_write_text(run_dir / "config.toml", config_to_toml(cfg))
    save_tensors(run_dir / "splits.safetensors", {"train": splits.train, "dev": splits.dev, "test": splits.test})
    return build_cfg, cfg, splits, built, tb


def _tensorboard_dir(cfg: ExperimentConfig, run_dir: Path, override: str | Path | None) -> Path | None:
    """Where this session writes event files, if anywhere; checks that the extra is installed."""
    if override is not None and str(override) == "":
        raise ConfigError("tensorboard: expected a directory path, got ''")
    where = Path(override) if override is not None else (
        run_dir / cfg.logging.tensorboard if cfg.logging.tensorboard else None)
    if where is not None:
        from ..training.tensorboard import require_tensorboard

        try:
            require_tensorboard()
        except ImportError as exc:
            field = "--tensorboard" if override is not None else "logging.tensorboard"
            raise ConfigError(f"{field} = {str(override or cfg.logging.tensorboard)!r}: {exc}") from None
    return where


def _callbacks(cfg: ExperimentConfig, progress: bool, tensorboard: Path | None) -> list[TrainingCallback]:
    """The progress display and the TensorBoard logger of a session, as asked."""
    out: list[TrainingCallback] = []
    if progress:
        out.append(TrainingProgress(lines=cfg.logging.progress_lines))
    if tensorboard is not None:
        from ..training.tensorboard import TensorBoardLogger

        out.append(TensorBoardLogger(tensorboard))
    return out


def _check_target(run_dir: Path, overwrite: bool) -> None:
    """Refuse a run folder that is a file, holds an unfinished run, or is not empty without ``overwrite``."""
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"--out {run_dir}: is a file, not a folder; choose a folder for the run")
    if not run_dir.is_dir():
        return
    if (run_dir / CHECKPOINT).is_file() and _status(run_dir) in (None, "interrupted"):
        raise ConfigError(f"{run_dir} holds an unfinished run: continue it with `nldpc train --resume {run_dir}` "
                          "(nldpc.resume_run), or remove the folder or choose another one to start afresh")
    entries = sorted(p.name for p in run_dir.iterdir())
    if entries and not overwrite:
        shown = ", ".join(entries[:6]) + (", ..." if len(entries) > 6 else "")
        raise ConfigError(f"{run_dir} is not empty (it holds {shown}): give --overwrite (overwrite=True) to replace "
                          "the run in it, removing its model, metrics, certificate, report and figures first, or "
                          "--resume to continue an interrupted run, or choose a new folder")


def resume_run(run_dir: str | Path, *, progress: bool = True, stop: Callable[[], bool] | None = None,
               trust_code: bool = False, tensorboard: str | Path | None = None, group=None) -> TrainedRun:
    """Continue an interrupted run from its last checkpoint, to the weights of an uninterrupted run.

    The config, splits and checkpoint are read from ``run_dir`` and checked against each
    other; the optimizer state, the best dev weights and the shuffling sequence are restored
    and the log is cut back to the checkpoint's epoch. A run without a checkpoint yet starts
    over on its saved splits; a complete run is returned as it is. A checkpoint of the
    ``V``-only phase continues that phase on the frozen policy it holds (the joint phase is
    not repeated).

    Parameters
    ----------
    run_dir : str or Path
    progress, stop, tensorboard
        As in :func:`train_run` (without ``tensorboard``, the saved config's ``logging.tensorboard``).
    trust_code : bool, keyword-only
        Allow running the run's plant code (see :func:`nldpc.load`).
    group : ProcessGroup, optional, keyword-only
        As in :func:`train_run`: rank 0 reads and checks the folder and sends the checkpoint.

    Returns
    -------
    TrainedRun

    Raises
    ------
    UntrustedCodeError
        If the run's plant is user code and ``trust_code`` is false.
    CorruptFileError
        If a file of the folder is missing, damaged, or does not belong with the others.
    ConfigError
        If the saved config no longer builds, or the run diverged (resuming would repeat it).
    """
    run_dir = Path(run_dir)
    if not is_lead(group):
        return _follow(run_dir, group, stop)
    try:
        prepared = _prepare_resume(run_dir, trust_code=trust_code, tensorboard=tensorboard)
    except BaseException as exc:
        send_failure(exc, group)
        raise
    if isinstance(prepared, TrainedRun):
        send_session(Session(None, None, None, finished=prepared), group)
        return prepared
    build_cfg, cfg, built, splits, ckpt, tb = prepared
    send_session(Session(build_cfg, cfg, splits, ckpt), group)
    return _session(cfg, run_dir, built, splits, ckpt, progress=progress, stop=stop, tensorboard=tb, group=group)


def _prepare_resume(run_dir: Path, *, trust_code: bool, tensorboard: str | Path | None):
    """:func:`resume_run` up to the session: the complete run, or what the session starts from."""
    if not run_dir.is_dir():
        raise CorruptFileError(f"{run_dir}: no such run folder")
    cfg_path = run_dir / "config.toml"
    cfg = load_config(cfg_path)
    status = _status(run_dir)
    ckpt = load_checkpoint(run_dir / CHECKPOINT) if (run_dir / CHECKPOINT).is_file() else None
    if status == "complete" and _finished(ckpt, cfg):
        return load(run_dir, trust_code=trust_code)
    if status == "diverged":
        msg = TrainingSummary.from_json(read_json(run_dir / "model.json").get("training")).message
        raise ConfigError(f"{run_dir}: {msg or 'training diverged'}; resuming would repeat it: "
                          "change the config and train afresh")
    tb = _tensorboard_dir(cfg, run_dir, tensorboard)
    build_cfg = trusted_config(cfg, run_dir, trust_code=trust_code)
    built = _build(build_cfg, str(cfg_path))
    splits = _saved_splits(run_dir, cfg, built.problem.nx)
    if ckpt is not None:
        for name, digest, saved in (("config.toml", file_sha256(cfg_path), ckpt.config_sha256),
                                    ("splits.safetensors", file_sha256(run_dir / "splits.safetensors"),
                                     ckpt.splits_sha256)):
            if digest != saved:
                raise CorruptFileError(f"{run_dir / name}: does not match {run_dir / CHECKPOINT} (changed or "
                                       "damaged since the checkpoint was written)")
    _cut_logs(run_dir, cfg, ckpt)
    return build_cfg, cfg, built, splits, ckpt, tb


def _saved_splits(run_dir: Path, cfg: ExperimentConfig, nx: int) -> Splits:
    path = run_dir / "splits.safetensors"
    tensors, _ = load_tensors(path)
    s = cfg.initial_states
    for name, n in (("train", s.n_train), ("dev", s.n_dev), ("test", s.n_test)):
        t = tensors.get(name)
        if t is None or tuple(t.shape) != (n, nx) or not torch.isfinite(t).all():
            got = "missing" if t is None else f"shape {tuple(t.shape)}"
            raise CorruptFileError(f"{path}: the {name} split must be finite of shape ({n}, {nx}), got {got}")
    return Splits(tensors["train"], tensors["dev"], tensors["test"])


def _finished(ckpt: Checkpoint | None, cfg: ExperimentConfig) -> bool:
    """Whether ``ckpt`` is the last checkpoint of a run (or there is none): nothing left to resume."""
    if ckpt is None:
        return True
    t = cfg.training
    return ckpt.epoch >= (t.lyapunov_epochs if ckpt.phase == "lyapunov" else t.epochs)


def _cut_logs(run_dir: Path, cfg: ExperimentConfig, ckpt: Checkpoint | None) -> None:
    """Check the checkpoint's epoch against the config; cut the logs back to it (resuming)."""
    t = cfg.training
    if ckpt is not None and ckpt.phase == "lyapunov":
        if ckpt.epoch > t.lyapunov_epochs:
            raise CorruptFileError(f"{run_dir / CHECKPOINT}: epoch {ckpt.epoch} of the V-only phase is beyond "
                                   "training.lyapunov_epochs")
        truncate_log(run_dir / LOG, t.epochs)  # the joint phase is complete
        truncate_log(run_dir / LYAPUNOV_LOG, ckpt.epoch)
        return
    if ckpt is not None and ckpt.epoch > t.epochs:
        raise CorruptFileError(f"{run_dir / CHECKPOINT}: epoch {ckpt.epoch} is beyond training.epochs")
    truncate_log(run_dir / LOG, ckpt.epoch if ckpt else 0)


def _session(cfg: ExperimentConfig, run_dir: Path, built: _Built, splits: Splits, ckpt: Checkpoint | None, *,
             progress: bool, stop: Callable[[], bool] | None, tensorboard: Path | None = None,
             group=None) -> TrainedRun:
    """One training session of a run folder, from scratch or from ``ckpt``, ending in :func:`save_model`.

    With a process ``group`` every rank runs this; rank 0 (the lead) alone writes (see
    :mod:`nldpc.run.parallel`), and every collective call comes at the same point on all ranks.

    ``ckpt`` may be of the joint phase (:func:`train`, then the ``V``-only phase from its
    start) or of the ``V``-only phase (:func:`refine_lyapunov`: the policy is the frozen
    result of the joint phase, and the ``V`` phase continues from the checkpoint's epoch).
    """
    t = cfg.training
    problem, policy, lyapunov = built.problem, built.policy, built.lyapunov
    fit_problem = training_problem(problem, cfg.constraints.training_margin)
    where = run_dir / CHECKPOINT
    lead = is_lead(group)
    if group is not None:  # a stop on one rank (Ctrl-C, SIGTERM) stops all of them after the same epoch
        stop = agreed_stop(stop, group)
    hashes = {"config_sha256": file_sha256(run_dir / "config.toml"),
              "splits_sha256": file_sha256(run_dir / "splits.safetensors")} if lead else {}
    in_v = ckpt is not None and ckpt.phase == "lyapunov"  # resuming inside the V-only phase
    opt_state, best, v_opt_state, v_best, joint = None, None, None, None, None
    if in_v:
        for module, current, best_w in ((policy, ckpt.policy, ckpt.best.weights["policy"]),
                                        (lyapunov, ckpt.lyapunov, ckpt.best.weights["lyapunov"])):
            load_weights(module, best_w, where)
            load_weights(module, current, where)
        template = adamw(lyapunov.parameters(), lr=t.lyapunov_lr, weight_decay=0.0)
        v_opt_state = optimizer_state_dict(template, ckpt.optimizer, where)
        v_best = BestSoFar(ckpt.best.epoch, ckpt.best.dev_loss, {"lyapunov": ckpt.best.weights["lyapunov"]})
        joint = dict(ckpt.joint)
    elif lead:
        (run_dir / LYAPUNOV_LOG).unlink(missing_ok=True)  # a V-only phase of this run starts afresh
    if ckpt is not None and not in_v:
        for module, current, best_w in ((policy, ckpt.policy, ckpt.best.weights["policy"]),
                                        (lyapunov, ckpt.lyapunov, ckpt.best.weights["lyapunov"])):
            load_weights(module, best_w, where)
            load_weights(module, current, where)
        template = adamw([*policy.parameters(), *lyapunov.parameters()], lr=t.lr, weight_decay=t.weight_decay)
        opt_state, best = optimizer_state_dict(template, ckpt.optimizer, where), ckpt.best
    if in_v:
        log = None
    elif lead:
        log = RunLog(run_dir, every=t.checkpoint_every, total=t.epochs, **hashes,
                     seconds_before=ckpt.train_seconds if ckpt else 0.0, stop_requested=stop, append=ckpt is not None)
    else:
        log = FollowerLog(stop)
    vlog: RunLog | None = None
    start = ckpt.epoch if ckpt else 0
    v_start = start if in_v else 0
    if in_v:
        summary: dict = {"resumed_from_epoch": t.epochs, "resumed_from_lyapunov_epoch": v_start, **joint}
    else:
        summary = {"resumed_from_epoch": start} if ckpt else {}
    phase = "lyapunov" if in_v else "joint"
    status, message = "complete", ""
    callbacks = _callbacks(cfg, progress, tensorboard) if lead else []  # closed in the finally below
    mult = _multipliers(cfg, fit_problem, run_dir, start, group) if not in_v else None
    miner = _miner(cfg, fit_problem, problem) if not in_v and t.mine_states else None
    t0 = time.perf_counter()
    try:
        if not in_v:
            result = train(
                fit_problem, policy, lyapunov, splits.train, splits.dev,
                epochs=t.epochs, lr=t.lr, weight_decay=t.weight_decay, batch_size=t.batch_size or None,
                rollout=t.rollout, rollout_steps=t.rollout_steps or None, lr_schedule=t.lr_schedule,
                grad_clip=t.grad_clip or None, seed=cfg.seed, device=t.device, progress=False, on_epoch=log,
                start_epoch=start, optimizer_state=opt_state, best=best, stop=lambda: log.stopped,
                callbacks=callbacks, multipliers=mult, group=group, augment=miner,
                added=ckpt.added if ckpt is not None else (),
            )
            joint = {"best_epoch": result.best_epoch, "best_dev_loss": result.best_dev_loss,
                     "train_seconds": (ckpt.train_seconds if ckpt else 0.0) + result.seconds}
            summary.update(joint)
            if miner is not None:  # rounds of this session (a resumed one logs only its own)
                before = sum(int(a.shape[0]) for _, a in (ckpt.added if ckpt is not None else ()))
                summary.update({"mined_states": before + sum(r["added"] for r in miner.log),
                                "mining_rounds": miner.log})
            if result.stopped_at is not None:
                status = "interrupted"
                message = (f"stopped after epoch {result.stopped_at} of {t.epochs}; continue with "
                           f"`nldpc train --resume {run_dir}`")
                summary["stopped_at_epoch"] = result.stopped_at
        if status == "complete" and t.lyapunov_epochs:
            phase = "lyapunov"
            if in_v:  # where train() leaves them in an uninterrupted run: the states below depend on it
                for m in (policy, lyapunov, problem.plant):
                    m.to(t.device)
            # Seeded, and a function of the frozen policy only: a resumed phase gets the same states.
            tr, dv, extra = _refinement_states(cfg, problem, policy, splits) if lead else (None, None, None)
            if group is not None:  # computed once, by the lead
                tr, dv, extra = broadcast_object((tr, dv, extra), group)
            v_before = ckpt.train_seconds - joint["train_seconds"] if in_v else 0.0  # V seconds of earlier sessions
            vlog = RunLog(run_dir, every=t.checkpoint_every, total=t.lyapunov_epochs, **hashes,
                          seconds_before=joint["train_seconds"] + v_before, stop_requested=stop, append=in_v,
                          phase="lyapunov", joint=joint) if lead else FollowerLog(stop)
            if t.lyapunov_adversarial and (v_start or v_best is not None):
                raise ConfigError(f"{run_dir}: its V phase stopped at epoch {v_start} and "
                                  f"training.lyapunov_adversarial = {t.lyapunov_adversarial}: the states that search "
                                  "added are not saved, so the phase cannot resume; train afresh (or without it)")
            ref = refine_lyapunov(fit_problem, policy, lyapunov, tr, dv, epochs=t.lyapunov_epochs,
                                  lr=t.lyapunov_lr, steps=t.lyapunov_steps, device=t.device, progress=False,
                                  on_epoch=vlog, start_epoch=v_start, optimizer_state=v_opt_state, best=v_best,
                                  stop=lambda: vlog.stopped, callbacks=callbacks, group=group,
                                  batch_size=t.lyapunov_batch_size or None, seed=cfg.seed,
                                  reach_tol=cfg.evaluation.reach_tol,
                                  lr_schedule=t.lyapunov_lr_schedule, adversarial=t.lyapunov_adversarial,
                                  thin_after=t.lyapunov_thin_after, thin_every=t.lyapunov_thin_every,
                                  patience=t.lyapunov_patience)
            summary.update({"lyapunov_best_epoch": ref.best_epoch, "lyapunov_dev_penalty": ref.best_dev_loss,
                            "lyapunov_seconds": v_before + ref.seconds, **extra})
            last = ref.history[-1].epoch if ref.history else v_start
            if ref.stopped_at is None and last < t.lyapunov_epochs:  # training.lyapunov_patience ended it
                summary["lyapunov_stopped_early_at"] = last
            summary["train_seconds"] = joint["train_seconds"] + v_before + ref.seconds
            if ref.stopped_at is not None:
                status = "interrupted"
                message = (f"stopped after epoch {ref.stopped_at} of {t.lyapunov_epochs} of the V-only phase "
                           f"(training.lyapunov_epochs); continue with `nldpc train --resume {run_dir}`")
                summary["stopped_at_lyapunov_epoch"] = ref.stopped_at
            elif t.lyapunov_local_decrease:
                try:
                    summary["lyapunov_local_mu"] = repair_local_decrease(
                        problem, policy.cpu(), lyapunov.cpu(), rate=problem.decrease_rate)
                except ValueError as exc:  # not Schur: V stays as trained, the run is kept
                    summary["lyapunov_local_error"] = str(exc)
    except TrainingDiverged as exc:
        status, message = "diverged", str(exc)
        summary.update({"diverged_epoch": exc.epoch, "diverged_term": exc.term})
        if phase == "lyapunov":  # the policy is the joint phase's; V the best of its phase so far
            summary["diverged_phase"] = "lyapunov"
            _restore_best_lyapunov(lyapunov, (vlog.best if vlog else None) or v_best, summary)
        else:
            _restore_best(policy, lyapunov, log.best or best, summary)
    except KeyboardInterrupt:
        for cb in callbacks:  # the bar ends before the messages below
            cb.close()
        for lg in (log, vlog):
            if lg is not None:
                lg.close()
        if phase == "lyapunov":
            done = vlog.epoch if vlog is not None and vlog.epoch else v_start
            restored = (_restore_best_lyapunov(lyapunov, (vlog.best if vlog else None) or v_best, summary)
                        or _restore_best(policy, lyapunov, (log.best if log else None) or best, summary))
            when = f"epoch {done + 1} of the V-only phase (training.lyapunov_epochs)"
        else:
            restored = _restore_best(policy, lyapunov, log.best or best, summary)
            when = f"epoch {log.epoch + 1}"
        if restored and lead:
            summary.update({"status": "interrupted", "message": f"interrupted during {when}; "
                            f"continue with `nldpc train --resume {run_dir}`"})
            _save(cfg, run_dir, problem, policy, lyapunov, summary, t0)
        raise
    finally:
        for cb in callbacks:
            cb.close()
        for lg in (log, vlog):
            if lg is not None:
                lg.close()
    summary.update({"status": status, "message": message})
    # The pair's condition at the equilibrium, as trained (M' P M - P < 0 for a local certificate); left out
    # where V has no local form (an ICNN with offset 'value') or the weights are not finite (diverged).
    with contextlib.suppress(ValueError, RuntimeError):
        summary.update(local_lyapunov_check(problem, policy, lyapunov).items())
    if lead:
        run = _save(cfg, run_dir, problem, policy, lyapunov, summary, t0)
    else:
        to_cpu(policy, lyapunov, problem.plant)
        run = TrainedRun(cfg, problem, policy, lyapunov, run_dir, {})
    if group is not None:  # every rank returns the lead's model.json
        run = dataclasses.replace(run, info=broadcast_object(run.info if lead else None, group))
    if status == "diverged":
        raise TrainingDiverged(summary["diverged_epoch"], summary["diverged_term"])
    return run


def _recipe_mining_alone(cfg: ExperimentConfig, given: frozenset, group) -> ExperimentConfig:
    """``cfg`` without the recipe's mining under a process ``group`` (mining runs in one process
    only; a pool the config gives is refused there before, by :func:`_prepare_new`)."""
    if group is None or not cfg.training.mine_states or "training.mine_states" in given:
        return cfg
    return dataclasses.replace(cfg, training=dataclasses.replace(cfg.training, mine_states=0))


def _miner(cfg: ExperimentConfig, fit_problem: ControlProblem, problem: ControlProblem) -> Miner:
    """The mining rounds of ``training.mine_states`` (:mod:`nldpc.training.mining`) on ``fit_problem``."""
    t, s = cfg.training, cfg.initial_states
    keep = None
    if s.stabilizable_only:  # the splits' filter, on the same boxes
        data = _split_problem(cfg, problem).linear_box_data()
        keep = lambda x: _stabilizable(data, x, None).to(torch.bool)  # noqa: E731
    return Miner(fit_problem, pool=t.mine_states, per_round=max(1, s.n_train // 40), epochs=t.epochs,
                 steps=t.rollout_steps or fit_problem.horizon, seed=cfg.seed, keep=keep)


def _multipliers(cfg: ExperimentConfig, problem: ControlProblem, run_dir: Path, start: int, group=None):
    """The adaptive penalty weights of ``training.multipliers``, restored from the log when resuming.

    With a process ``group`` the lead reads the log and sends the record to the other ranks.
    """
    t = cfg.training
    if t.multipliers == "none":
        return None
    from ..training.multipliers import DualAscent
    from .checkpoint import read_log

    mult = DualAscent(problem, rate=t.multiplier_rate, max_factor=t.multiplier_max,
                      terms=("state", "input") if t.multipliers == "constraints" else None)
    if start:
        record = read_log(run_dir / LOG, upto=start)[-1]["dev"] if is_lead(group) else None
        if group is not None:
            record = broadcast_object(record, group)
        mult.restore(record)
    return mult


def _restore_best_lyapunov(lyapunov, best: BestSoFar | None, summary: dict) -> bool:
    """Load the best ``V`` of the completed epochs of the ``V``-only phase, if there are any."""
    if best is None or not best.weights.get("lyapunov"):
        return False
    lyapunov.load_state_dict(best.weights["lyapunov"])
    summary.update({"lyapunov_best_epoch": best.epoch, "lyapunov_dev_penalty": best.dev_loss})
    return True


def _refinement_states(cfg: ExperimentConfig, problem: ControlProblem, policy, splits: Splits):
    """Train and dev states of the ``V``-only phase: the splits, plus converging states of a wider
    box and near the origin (each split half train, half dev)."""
    t = cfg.training
    extra, info = [], {}
    if isinstance(t.lyapunov_region, dict) or t.lyapunov_region:
        region = (region_box(t.lyapunov_region, problem.nx, where="training.lyapunov_region")
                  if isinstance(t.lyapunov_region, dict) else t.lyapunov_region)
        wide = converging_states(problem, policy, region=region, count=t.lyapunov_samples,
                                 steps=t.lyapunov_steps, seed=cfg.seed + 7919, tol=cfg.evaluation.reach_tol)
        extra.append(wide)
        info["lyapunov_extra_states"] = int(wide.shape[0])
    if t.lyapunov_near_origin:
        near = near_origin_states(problem, policy, scale=region_scale(problem, "training.lyapunov_near_origin"),
                                  count=t.lyapunov_near_origin, steps=t.lyapunov_steps, seed=cfg.seed + 104729,
                                  tol=cfg.evaluation.reach_tol)
        extra.append(near)
        info["lyapunov_near_origin_states"] = int(near.shape[0])
    train_x, dev_x = splits.train, splits.dev
    for X in extra:
        half = X.shape[0] // 2
        train_x = torch.cat([train_x, X[:half].to(train_x)])
        dev_x = torch.cat([dev_x, X[half:].to(dev_x)])
    return train_x, dev_x, info


def lyapunov_training_states(run: TrainedRun) -> tuple[torch.Tensor, torch.Tensor]:
    """The train and dev states of a run's ``V``-only phase: its saved splits plus, with
    ``training.lyapunov_region``, the same converging states that phase drew (seeded).

    Returns
    -------
    (Tensor, Tensor)
        Shapes ``(m_train, nx)`` and ``(m_dev, nx)``.
    """
    if run.run_dir is None:
        raise ValueError("lyapunov_training_states needs a run loaded from its folder (run_dir is None)")
    splits = _saved_splits(Path(run.run_dir), run.config, run.problem.nx)
    tr, dv, _ = _refinement_states(run.config, run.problem, run.policy, splits)
    return tr, dv


def _restore_best(policy, lyapunov, best: BestSoFar | None, summary: dict) -> bool:
    """Load the best dev weights of the completed epochs, if there are any."""
    if best is None or not best.weights:
        return False
    policy.load_state_dict(best.weights["policy"])
    lyapunov.load_state_dict(best.weights["lyapunov"])
    summary.update({"best_epoch": best.epoch, "best_dev_loss": best.dev_loss})
    return True


def training_problem(problem: ControlProblem, margin: float) -> ControlProblem:
    """The problem trained on: the state box shrunk by ``margin`` on every finite side.

    Training on a slightly tighter box leaves room for the small overshoots of unseen states;
    evaluation and certificates always use the real box.
    """
    if not margin:
        return problem
    box = problem.state_set
    if not isinstance(box, Box):
        raise ConfigError("constraints.training_margin needs a box state constraint")
    lo = torch.where(torch.isfinite(box.lower), box.lower + margin, box.lower)
    hi = torch.where(torch.isfinite(box.upper), box.upper - margin, box.upper)
    if not ((lo < 0) & (hi > 0)).all():
        raise ConfigError(f"constraints.training_margin = {margin} leaves no box around the origin")
    return dataclasses.replace(problem, state_set=Box(lo, hi))


def _save(cfg, run_dir: Path, problem, policy, lyapunov, summary: dict, t0: float) -> TrainedRun:
    policy.cpu().eval()
    lyapunov.cpu().eval()
    problem.plant.cpu()
    summary.update({"wall_seconds": time.perf_counter() - t0, "threads": torch.get_num_threads()})
    info = save_model(run_dir, cfg, problem, policy, lyapunov, extra={"training": summary})
    return TrainedRun(cfg, problem, policy, lyapunov, run_dir, info)
