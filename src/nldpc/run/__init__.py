"""The run folder and its lifecycle: config -> objects -> training into a folder -> loading -> evaluation.

``config`` (TOML to frozen dataclasses), ``build`` and ``build_plant`` (config to plant, problem and
networks), ``experiment`` (train and resume into a folder), ``folder`` (save, load, derived-artefact
stamps), ``plant_code`` (a plant file pinned and copied into the folder, the trust check),
``checkpoint``, ``storage`` (atomic writes, safetensors), ``evaluate`` (metrics and baseline
comparison of a folder).
"""

from __future__ import annotations

from .build import build_lyapunov, build_plant, build_policy, build_problem, make_splits
from .config import ConfigError, ExperimentConfig, config_from_dict, default_config_path, load_config
from .evaluate import compare_run, evaluate_run
from .experiment import resume_run, train_run
from .folder import DerivedFile, TrainedRun, TrainingSummary, UntrustedCodeError, load, made_from, read_derived
from .storage import CorruptFileError

__all__ = ["ExperimentConfig", "ConfigError", "load_config", "config_from_dict", "default_config_path",
           "build_plant", "build_problem", "build_policy", "build_lyapunov", "make_splits",
           "train_run", "resume_run", "evaluate_run", "compare_run", "load", "TrainedRun", "CorruptFileError",
           "UntrustedCodeError", "DerivedFile", "read_derived", "made_from", "TrainingSummary"]
