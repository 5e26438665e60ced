"""nldpc: certified learning-based predictive control.

Train explicit neural control policies by differentiating through closed-loop rollouts
of a known plant, jointly with an input-convex neural Lyapunov function (Mukherjee et
al., "Neural Lyapunov Differentiable Predictive Control").

The public API is re-exported here; see the README for a worked example.
"""

from __future__ import annotations

__version__ = "0.1.0"

from .evaluation import EvaluationResult, evaluate, rollout_metrics, uniform_box_states
from .lqr import lqr_gain, solve_dare
from .nn.describe import UndescribableModuleError
from .nn.lyapunov import ICNNDescription, ICNNLyapunov, QuadraticDescription, QuadraticLyapunov, describe_lyapunov
from .nn.policy import MLPPolicy, PolicyDescription, describe_policy
from .plants.base import FunctionPlant, LinearPlant, Plant
from .plants.continuous import ContinuousLinearPlant, ContinuousPlant, discretize_linear, integrate
from .plants.operating_point import OperatingPoint, ShiftedPlant, attach_operating_point, operating_point_of
from .plants.pvtol import (
    PVTOLParameters,
    pvtol_dynamics,
    pvtol_linear_plant,
    pvtol_linearization,
    pvtol_nonlinear_plant,
)
from .plants.statespace import plant_from_statespace, statespace_from_plant
from .problem import ControlProblem, NormalStates, SampledStates, UniformStates
from .rollout import Trajectory, closed_loop, closed_loop_jacobian, open_loop
from .run.build import build_lyapunov, build_plant, build_policy, build_problem, make_splits
from .run.config import ConfigError, ExperimentConfig, config_from_dict, default_config_path, load_config
from .run.evaluate import evaluate_run
from .run.experiment import resume_run, train_run
from .run.folder import TrainedRun, TrainingSummary, load
from .run.storage import CorruptFileError
from .sets import Box, InequalitySet
from .training.local_decrease import repair_local_decrease
from .training.local_lyapunov import LocalLyapunov, local_lyapunov_check, local_lyapunov_penalty
from .training.loop import TrainingDiverged, TrainingResult, train
from .training.loss import LossTerms, nldpc_loss
from .training.lyapunov_phase import refine_lyapunov
from .training.lyapunov_states import converging_states

__all__ = [
    "__version__",
    "Box", "InequalitySet",
    "Plant", "LinearPlant", "FunctionPlant", "ContinuousLinearPlant", "ContinuousPlant",
    "discretize_linear", "integrate", "OperatingPoint", "ShiftedPlant", "attach_operating_point",
    "operating_point_of", "plant_from_statespace", "statespace_from_plant",
    "PVTOLParameters", "pvtol_dynamics", "pvtol_linearization", "pvtol_linear_plant", "pvtol_nonlinear_plant",
    "ControlProblem", "NormalStates", "UniformStates", "SampledStates",
    "MLPPolicy", "ICNNLyapunov", "QuadraticLyapunov",
    "describe_policy", "describe_lyapunov", "PolicyDescription", "ICNNDescription", "QuadraticDescription",
    "UndescribableModuleError",
    "Trajectory", "closed_loop", "open_loop",
    "LossTerms", "nldpc_loss",
    "train", "refine_lyapunov", "TrainingResult", "TrainingDiverged",
    "converging_states", "repair_local_decrease", "closed_loop_jacobian",
    "LocalLyapunov", "local_lyapunov_check", "local_lyapunov_penalty",
    "evaluate", "EvaluationResult", "rollout_metrics", "uniform_box_states",
    "ExperimentConfig", "ConfigError", "load_config", "config_from_dict", "default_config_path",
    "build_plant", "build_problem", "build_policy", "build_lyapunov", "make_splits",
    "train_run", "resume_run", "evaluate_run", "load", "TrainedRun", "TrainingSummary", "CorruptFileError",
    "solve_dare", "lqr_gain",
]
