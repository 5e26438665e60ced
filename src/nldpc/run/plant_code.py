"""User plant code and the run folder: pinning it, copying it in, and the check that loading may run it.

A ``type = "python"`` plant is code. Training pins the plant file by the SHA-256 of its bytes
(:func:`pin_plant_code`) and copies it into ``RUN_DIR/plant/`` (:func:`folder_config`), so that a run
folder is self-contained and runs exactly the code it was trained with; loading a run builds such a
plant only when the caller allows it (:func:`trusted_config`).
"""

from __future__ import annotations

import hashlib
from dataclasses import replace
from pathlib import Path

from ..plants.user import code_digest
from .config import ConfigError, ExperimentConfig
from .storage import atomic_write_bytes

__all__ = ["PLANT_DIR", "UntrustedCodeError", "pin_plant_code", "folder_config", "trusted_config"]


#: Folder of a run that holds the copy of a user plant file (``plant.factory = "plant/NAME.py:fn"``).
PLANT_DIR = "plant"


class UntrustedCodeError(ConfigError):
    """Loading a run would import code named in its folder, and the caller did not allow it."""


def pin_plant_code(cfg: ExperimentConfig) -> ExperimentConfig:
    """``cfg`` with a user plant file pinned by the SHA-256 of its bytes now (``plant.factory_sha256``).

    Building from the pinned config imports exactly these bytes; other plants are returned as
    they are (a ``package.module`` factory is pinned by :func:`folder_config` once imported).

    Raises
    ------
    ConfigError
        If the file cannot be read or does not match a pin the config already gives.
    """
    pc = cfg.plant
    if pc.type != "python" or not pc.factory or ":" not in pc.factory:
        return cfg
    target = pc.factory.rpartition(":")[0]
    if not target.endswith(".py") or not Path(target).is_file():
        return cfg  # building reports the missing file with its own message
    digest = hashlib.sha256(Path(target).read_bytes()).hexdigest()
    if pc.factory_sha256 not in (None, digest):
        raise ConfigError(f"plant.factory_sha256: {target} has sha256 {digest}, but the config pins "
                          f"{pc.factory_sha256}: the plant code changed since it was pinned")
    return replace(cfg, plant=replace(pc, factory_sha256=digest))


def folder_config(cfg: ExperimentConfig, run_dir: Path) -> ExperimentConfig:
    """The config a run folder stores, with its plant code made part of the folder.

    A user plant file (pinned by :func:`pin_plant_code`) is copied to ``RUN_DIR/plant/NAME.py``
    and the config names that copy, relative to the run folder, with its SHA-256: the folder is
    self-contained (it loads from any working directory) and the code that runs when it is
    loaded is the code it was trained with, byte for byte. A ``package.module`` factory (already
    imported by training) is pinned by the SHA-256 of its source file.
    """
    pc = cfg.plant
    if pc.type != "python":
        return cfg
    spec = str(pc.factory)
    target, _, attr = spec.rpartition(":")
    if not target.endswith(".py"):
        _, digest = code_digest(spec)
        return replace(cfg, plant=replace(pc, factory_sha256=pc.factory_sha256 or digest))
    data = Path(target).read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    if pc.factory_sha256 not in (None, digest):
        raise ConfigError(f"plant.factory: {target} changed while training started (sha256 {digest}, was "
                          f"{pc.factory_sha256}); train again")
    name = Path(target).name
    atomic_write_bytes(Path(run_dir) / PLANT_DIR / name, data)
    return replace(cfg, plant=replace(pc, factory=f"{PLANT_DIR}/{name}:{attr}", factory_sha256=digest))


def trusted_config(cfg: ExperimentConfig, run_dir: Path, *, trust_code: bool) -> ExperimentConfig:
    """The config to build a run folder's objects from, after the check that loading may run its code.

    Building a ``type = "python"`` plant imports and calls user code. That happens only with
    ``trust_code=True``; then a relative plant file is taken inside the run folder (where
    :func:`folder_config` put the copy), and the pinned SHA-256 is checked before it is imported.

    Raises
    ------
    UntrustedCodeError
        Naming the factory that would run, its file and hash, and how to allow it.
    """
    pc = cfg.plant
    if pc.type != "python":
        return cfg
    spec = str(pc.factory)
    target, _, attr = spec.rpartition(":")
    where = target
    if target.endswith(".py") and not Path(target).is_absolute():
        where = str(Path(run_dir) / target)
    if not trust_code:
        kind = f"the file {where}" if target.endswith(".py") else f"the Python module {target!r}"
        raise UntrustedCodeError(
            f"{Path(run_dir) / 'config.toml'}: the plant is user code: loading this run would import and run "
            f"{kind} (factory {spec!r}, sha256 {pc.factory_sha256 or 'not recorded'}, kwargs {dict(pc.kwargs)}). "
            "Nothing was run. If you trust this run folder, allow it with nldpc.load(run_dir, trust_code=True) "
            "or the CLI option --trust-plant-code")
    if target.endswith(".py"):
        return replace(cfg, plant=replace(pc, factory=f"{where}:{attr}"))
    return cfg
