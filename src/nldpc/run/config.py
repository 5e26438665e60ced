"""TOML experiment configs mapped onto frozen dataclasses, validated before any work.

Every section is a dataclass below; unknown keys are rejected with a "did you mean" hint,
and every value is checked for type, shape and range, with errors that name the file,
the field, what was expected and what was given.
"""

from __future__ import annotations

import difflib
import math
import types
import typing
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Literal, Union, get_args, get_origin

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib  # type: ignore[no-redef]

__all__ = [
    "ConfigError", "ExperimentConfig", "PlantConfig", "ConstraintsConfig", "ObjectiveConfig",
    "InitialStatesConfig", "PolicyConfig", "LyapunovConfig", "TrainingConfig", "EvaluationConfig", "LoggingConfig",
    "CegisConfig",
    "load_config", "config_from_dict", "config_to_toml", "default_config_path", "with_overrides",
]

Vector = Union[float, tuple[float, ...]]  # noqa: UP007 - runtime-inspected annotation
Matrix = tuple[tuple[float, ...], ...]
# A region of states: a number b (the cube |x_i| <= b) or a table of per-state bounds
# {lower = [...], upper = [...]} (for evaluation also {file = "states.npy"}); see nldpc.run.regions.
Region = Union[float, dict]  # noqa: UP007 - runtime-inspected annotation


class ConfigError(ValueError):
    """A config value is missing, unknown, of the wrong type or out of range."""


@dataclass(frozen=True)
class PlantConfig:
    """The plant: which model, its discretization and its operating point.

    ``type``:

    * ``"linear"``: discrete ``x+ = A x + B u`` (``dt`` optional, recorded as the sampling time);
    * ``"continuous_linear"``: ``dx/dt = A x + B u`` sampled every ``dt`` s, ``discretization``
      ``"zoh"`` (exact zero-order hold, default) or ``"euler"``;
    * ``"pvtol"``: the PVTOL aircraft linearized at hover (``dt`` default 0.2 s, ``"zoh"`` default,
      ``"euler"`` as in the paper's code); ``kwargs`` may override ``m, J, r, g, c``;
    * ``"pvtol_nonlinear"``: the full PVTOL model, ``"rk4"`` (default) or ``"euler"`` with
      ``substeps`` steps per interval (default 4);
    * ``"python"``: ``factory = "path/to/file.py:make_plant"`` or ``"package.module:make_plant"``
      called with ``kwargs`` (protocol in :mod:`nldpc.plants.user`); ``factory_sha256`` pins the
      SHA-256 of its file (a run folder's config always pins the copy of the plant file it holds).

    ``x_e``, ``u_e`` place the learning problem's origin in physical units: linear matrices act on
    deviations from it; a ``"python"`` plant is a physical model that the library shifts there;
    the PVTOL plants default to hover, ``u_e = (0, m g)``. ``constraints_in = "physical"`` reads
    the bounds of ``[constraints]`` in physical units (shifted by ``x_e``, ``u_e``), the default
    ``"deviation"`` as deviations. Names and units label states and inputs in reports.
    """

    type: Literal["linear", "continuous_linear", "pvtol", "pvtol_nonlinear", "python"] = "linear"
    A: Matrix | None = None
    B: Matrix | None = None
    factory: str | None = None
    factory_sha256: str | None = None
    kwargs: dict = field(default_factory=dict)
    dt: float | None = None
    discretization: Literal["zoh", "euler", "rk4"] | None = None
    substeps: int | None = None
    x_e: Vector | None = None
    u_e: Vector | None = None
    constraints_in: Literal["deviation", "physical"] = "deviation"
    state_names: tuple[str, ...] | None = None
    state_units: tuple[str, ...] | None = None
    input_names: tuple[str, ...] | None = None
    input_units: tuple[str, ...] | None = None


@dataclass(frozen=True)
class ConstraintsConfig:
    """Boxes on states, inputs and the terminal state; scalars broadcast to every coordinate.

    ``training_margin`` shrinks the state box by that much on every side during training
    only (evaluation and certificates use the real box)."""

    x_min: Vector = -math.inf
    x_max: Vector = math.inf
    u_min: Vector = -math.inf
    u_max: Vector = math.inf
    terminal_min: Vector | None = None
    terminal_max: Vector | None = None
    training_margin: float = 0.0


@dataclass(frozen=True)
class ObjectiveConfig:
    """Horizon, stage weights, penalty weights (paper eq. DPC) and the terminal cost.

    ``Q_local`` weighs the Lyapunov condition at the equilibrium, ``ReLU(e + local_margin)``
    with ``e`` the worst relative change of ``V``'s local quadratic form per step on the closed
    loop's linearization (:mod:`nldpc.training.local_lyapunov`), in both training phases. Default ``0``
    (off): the shipped configs' closed-loop floors have not been measured with it. It shapes
    the local form of a quadratic ``V`` and of an ICNN with ``offset = "tangent"`` and softplus
    hidden units; that of a ReLU, leaky-ReLU or smoothed-ReLU ICNN is ``eps |x|^2`` whatever
    its weights (the term then bends the policy alone); an ICNN with ``offset = "value"`` has
    no local form and refuses ``Q_local > 0``.

    ``Q_tangent`` weighs ``||J - K||_F^2 / ||K||_F^2``, the policy's Jacobian at the origin against
    the LQR gain of its base (needs ``policy.base = "lqr"``; :func:`~nldpc.training.local_lyapunov.tangent_penalty`).
    """

    horizon: int = 1
    Q_x: Vector | Matrix = 1.0
    Q_u: Vector | Matrix = 1.0
    Q_V: float = 1.0
    Q_h: float = 1.0
    Q_g: float = 1.0
    Q_terminal: float = 0.0
    terminal_cost: Literal["none", "dare"] = "none"
    decrease_rate: float = 0.0
    decrease_penalty: Literal["absolute", "relative"] = "absolute"
    decrease_ball: float = 0.0
    Q_local: float = 0.0
    local_margin: float = 0.05
    Q_tangent: float = 0.0


@dataclass(frozen=True)
class InitialStatesConfig:
    """Distribution and number of initial states of the train/dev/test splits."""

    distribution: Literal["normal", "uniform"] = "normal"
    scale: Vector = 1.0
    low: Vector = -1.0
    high: Vector = 1.0
    n_train: int = 1000
    n_dev: int = 1000
    n_test: int = 1000
    stabilizable_only: bool = False


@dataclass(frozen=True)
class PolicyConfig:
    """MLP policy (paper eq. dnn) and the structural options of :class:`nldpc.MLPPolicy`.

    ``input_scale`` divides the network's input by the state box's half-widths
    (``"state_box"``) or by the region of initial states (``"region"``: ``max(|low|, |high|)``
    per state for a uniform region, ``3 scale`` for a normal one).
    ``base_tangent`` subtracts the network's tangent at the origin as ``zero_at_origin`` subtracts its
    value, so the policy's Jacobian there is the base law's (:class:`nldpc.MLPPolicy`); it needs
    ``zero_at_origin`` and a ReLU or leaky-ReLU network. ``dead_zone > 0`` keeps the first layer's
    biases at most ``-dead_zone`` (ReLU only): every first-layer unit is off near the origin, so
    the network is constant there and, with ``zero_at_origin``, the policy is its base law."""

    layers: int = 4
    width: int = 20
    activation: Literal["relu", "tanh", "elu", "gelu", "softplus", "leaky_relu", "smooth_relu"] = "relu"
    bias: bool = True
    saturation: Literal["none", "clamp", "tanh"] = "none"
    zero_at_origin: bool = False
    base: Literal["none", "lqr"] = "none"
    input_scale: Literal["none", "state_box", "region"] = "none"
    base_tangent: bool = False
    dead_zone: float = 0.0


@dataclass(frozen=True)
class LyapunovConfig:
    """ICNN (paper eq. ICNN) or quadratic Lyapunov candidate.

    ``init_scale = "region"`` draws the ICNN's initial weights for states of the size of the
    region of initial states (:class:`nldpc.ICNNLyapunov`'s ``init_scale``); initialisation only.
    ``quadratic_rank = r > 0`` adds a learned ``||R x||^2``, ``R`` of ``r <= nx`` rows, to the ICNN:
    ``V = x' (eps I + R'R) x + ICNN part``, whose local form ``objective.Q_local`` can shape.
    ``quadratic_init = "lqr"`` starts ``R'R`` at the LQR's cost-to-go ``P / c0`` (``c0`` its mean
    over the region of initial states), ``"scale"`` at ``diag(1 / s^2)`` (``s`` the region's scale),
    ``"zero"`` at 0: the term then stays 0 through the joint phase and the ``V`` phase starts it at a
    Lyapunov matrix of the trained policy's linearized loop
    (:func:`nldpc.training.local_lyapunov.quadratic_start`).
    """

    type: Literal["icnn", "quadratic"] = "icnn"
    layers: int = 8
    width: int = 40
    activation: Literal["relu", "smooth_relu", "softplus", "leaky_relu"] = "relu"
    eps: float = 1e-3
    smooth_d: float = 0.1
    offset: Literal["value", "tangent"] = "value"
    init_scale: Literal["none", "region"] = "none"
    quadratic_rank: int = 0
    quadratic_init: Literal["scale", "lqr", "zero"] = "scale"


@dataclass(frozen=True)
class TrainingConfig:
    """Options of :func:`nldpc.train`; ``lyapunov_*`` those of the optional second phase,
    :func:`nldpc.refine_lyapunov` (``V`` alone, on the frozen policy's closed loop).

    ``lyapunov_region > 0`` adds to that phase ``lyapunov_samples`` states drawn uniform in
    ``|x_i| <= lyapunov_region`` (or, given as a table ``{lower = [...], upper = [...]}``, in
    those per-state bounds), intersected with the state box, of which those the trained policy brings to the origin
    inside the state constraints are kept (half train, half dev): ``V`` then learns to
    decrease on the policy's region of attraction beyond the training distribution.
    ``lyapunov_near_origin > 0`` adds that many states drawn in every direction at log-uniform
    distances (10^-2.5 to 1 times the region of initial states' half-widths) from the origin, the
    converging ones kept likewise (:func:`nldpc.training.lyapunov_states.near_origin_states`):
    trajectories approach the origin along the slow directions only.
    ``lyapunov_batch_size > 0`` takes that phase's AdamW steps on mini-batches of that many
    trajectories (shuffled with the run's seed) instead of one full-batch step per epoch.
    ``lyapunov_lr_schedule = "cosine"`` decays that phase's learning rate to 0 over its epochs.
    ``lyapunov_adversarial > 0`` runs that many restarts of a gradient-ascent search for states
    where ``V`` fails to decrease at four points of that phase and adds their converging
    trajectories (:mod:`nldpc.training.adversarial`).
    ``lyapunov_thin_every = s > 1`` keeps that phase's pairs ``(x_k, x_{k+1})`` from step
    ``lyapunov_thin_after`` on every ``s``-th, each standing for ``s`` pairs
    (:func:`nldpc.training.loss.trajectory_decrease_penalty`): a long, slowly converging tail costs
    a fraction of its ``V`` evaluations.
    ``lyapunov_patience = p > 0`` ends that phase after ``p`` epochs without a better dev penalty
    (or at a dev penalty of 0), keeping the best epoch's ``V``.
    ``lyapunov_local_decrease`` (quadratic ``V``) then makes ``V`` decrease on the closed
    loop's linearization at the origin as well (:func:`nldpc.training.local_decrease.repair_local_decrease`).
    ``mine_states > 0`` draws that many initial states from the region at four points of the joint
    phase, simulates the current policy's closed loop from them, and adds the (at most
    ``max(1, n_train / 40)`` a round) worst that break the training boxes and that the QP
    stabilizes to the rollouts of the constraint penalties (:mod:`nldpc.training.mining`).
    ``multipliers = "dual_ascent"`` adapts ``Q_h``, ``Q_g`` and ``Q_V`` during the joint phase
    from the dev split's violations (:mod:`nldpc.training.multipliers`): each weight grows by
    ``exp(multiplier_rate)`` after an epoch whose dev term is violated and shrinks back towards
    its configured value otherwise, never beyond ``multiplier_max`` times that value;
    ``multipliers = "constraints"`` adapts ``Q_h`` and ``Q_g`` only (``Q_V`` keeps its value).
    """

    epochs: int = 300
    lr: float = 1e-3
    weight_decay: float = 0.0
    batch_size: int = 0
    rollout: Literal["open_loop", "closed_loop"] = "open_loop"
    rollout_steps: int = 0
    lr_schedule: Literal["constant", "cosine"] = "constant"
    grad_clip: float = 0.0
    device: str = "cpu"
    checkpoint_every: int = 50
    lyapunov_epochs: int = 0
    lyapunov_lr: float = 1e-3
    lyapunov_steps: int = 50
    lyapunov_region: Region = 0.0
    lyapunov_samples: int = 0
    lyapunov_near_origin: int = 0
    lyapunov_local_decrease: bool = False
    lyapunov_batch_size: int = 0
    lyapunov_lr_schedule: Literal["constant", "cosine"] = "constant"
    lyapunov_adversarial: int = 0
    lyapunov_thin_after: int = 0
    lyapunov_thin_every: int = 1
    lyapunov_patience: int = 0
    mine_states: int = 0
    multipliers: Literal["none", "dual_ascent", "constraints"] = "none"
    multiplier_rate: float = 0.05
    multiplier_max: float = 1000.0

    def __post_init__(self) -> None:
        # Without the V-only phase (lyapunov_epochs = 0) the region is unused, so not checked.
        if self.lyapunov_epochs and _region_on(self.lyapunov_region) and self.lyapunov_samples < 2:
            raise ConfigError("training.lyapunov_samples: expected an integer >= 2 when "
                              f"training.lyapunov_region > 0, got {self.lyapunov_samples!r}")


def _region_on(region) -> bool:
    """Whether a ``training.lyapunov_region`` asks for extra states (a table, or a number > 0)."""
    return isinstance(region, dict) or region > 0


@dataclass(frozen=True)
class EvaluationConfig:
    """Held-out evaluation on each region of ``regions`` (or, the older spelling, of ``boxes``).

    A region is a number ``b`` (the cube ``|x_i| <= b``), a table of per-state bounds
    ``{lower = [...], upper = [...]}`` (a number broadcasts to every state), from which
    ``count`` states are drawn uniform (seed ``seed + i`` for the ``i``-th region), or a
    file of states ``{file = "states.npy"}`` (``.npy`` or ``.csv``, shape ``(k, nx)``, in
    deviation coordinates; a relative path is taken from the working directory), used as
    they are. ``boxes`` lists cubes only and is used when ``regions`` is not given; give one
    of the two. See :mod:`nldpc.run.regions`.
    """

    count: int = 1000
    boxes: tuple[float, ...] = (1.0,)
    regions: tuple[Region, ...] | None = None
    steps: int = 50
    seed: int = 12345
    reach_tol: float = 0.01
    ball: float = 0.01


@dataclass(frozen=True)
class LoggingConfig:
    """What training reports besides the run folder's own logs.

    ``tensorboard``: a directory for TensorBoard event files of every loss term, the dev loss
    terms and the learning rate of both phases (extra ``tensorboard``); ``""`` (default) writes
    none. A relative path is taken relative to the run folder. ``progress_lines``: lines of
    progress per phase when the output is not a terminal (on a terminal it is one live bar).
    """

    tensorboard: str = ""
    progress_lines: int = 20


@dataclass(frozen=True)
class CegisConfig:
    """Counterexample-guided training of ``V`` after the training phases (:mod:`nldpc.certificates.cegis`).

    With ``enabled``, up to ``rounds`` rounds of: verify (:func:`nldpc.certificates.verify_region`,
    ``verify_time`` seconds) -> stop if the target is proven with the ball closed -> falsify
    (projected gradient ascent, ``restarts`` starts, seeded by the verifier's open cells) -> add the
    ``per_round`` lowest counterexamples and ``samples`` states uniform in a box of half-width
    ``neighbourhood`` (a fraction of the state box's half-widths) around each to ``V``'s training
    states (half to its dev states) -> retrain ``V`` alone for ``epochs`` epochs (the ``V``-only
    phase's learning rate and rollout length) -> verify again, until the target is proven or
    ``time_budget`` seconds are spent (``verify_time`` and ``time_budget`` may be ``inf``: then only
    the deterministic work limits bound a round -- ``verify_cells`` cells per verification and the
    falsifier's fixed step count -- and the rounds' outcome does not depend on the machine's speed).
    The target: the level ``target_level``; or the sublevel set
    containing the box ``|x_i| <= target_box``; or (both 0) as large a level as the rounds reach.
    The ``V`` kept is the best verified one of all rounds; the policy is never changed. ``ball``:
    half-width of the verifier's exempt box ``|x|_inf <= r`` (0: its sampled ``"auto"`` choice, each round).
    ``refute_time`` (seconds, default 0 = off; ``inf``: the cell budget only): with a target that the
    round did not prove, the branch and bound is also run at the target level itself for that long,
    and the counterexamples it confirms below the target join the falsifier's (in 6-D it finds
    violations that gradient ascent misses; they are rigorous point enclosures, not samples);
    ``refute_cells`` bounds the cells of that search (0: ``verify_cells``). Every round's log line
    has the cells both searches evaluated (``verify_cells``, ``refute_cells``), so a clock-bound
    run can be turned into a clock-free one of the same work.
    The rounds need the verifier, which sits above the training layer: ``nldpc train`` and ``nldpc run``
    run them after :func:`nldpc.train_run`; in Python call :func:`nldpc.certificates.cegis_run` on the run.
    """

    enabled: bool = False
    rounds: int = 5
    target_level: float = 0.0
    target_box: float = 0.0
    neighbourhood: float = 0.02
    per_round: int = 64
    samples: int = 16
    epochs: int = 200
    restarts: int = 512
    verify_time: float = 30.0
    time_budget: float = 600.0
    verify_cells: int = 20_000_000
    ball: float = 0.0
    refute_time: float = 0.0
    refute_cells: int = 0

    def __post_init__(self) -> None:
        if self.target_level > 0 and self.target_box > 0:
            raise ConfigError("cegis.target_level and cegis.target_box: give at most one target (the other 0), "
                              f"got target_level = {self.target_level!r} and target_box = {self.target_box!r}")


@dataclass(frozen=True)
class CertifyConfig:
    """Defaults of ``nldpc certify`` (and of ``nldpc run``'s certify step) for this run.

    ``basin``: also prove the verified basin, the cells of the state box that the closed loop
    brings into the verified set (:mod:`nldpc.certificates.basin`; ``--basin`` / ``--no-basin``
    override it). ``falsify``: run the falsifier before the learned ``V``'s branch and bound
    (``--falsify`` / ``--no-falsify``). ``time_limit``: seconds for the learned ``V``'s
    verification, ``inf`` for none (``--time-limit``).
    """

    basin: bool = False
    falsify: bool = True
    time_limit: float = 90.0


@dataclass(frozen=True)
class ExperimentConfig:
    """A whole experiment: one TOML file.

    ``recipe = "derived"`` (the default) fills every training knob the config does not give
    with a value derived from the problem (:mod:`nldpc.run.recipe`) when training starts;
    ``"fixed"`` keeps the library's constant defaults (the paper's, where it gives them).
    ``given`` records which keys the source set (``None`` for a config built in Python, whose
    every value counts as given); it is not part of the TOML text.
    """

    name: str = "experiment"
    seed: int = 0
    recipe: Literal["derived", "fixed"] = "derived"
    plant: PlantConfig = field(default_factory=PlantConfig)
    constraints: ConstraintsConfig = field(default_factory=ConstraintsConfig)
    objective: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    initial_states: InitialStatesConfig = field(default_factory=InitialStatesConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    lyapunov: LyapunovConfig = field(default_factory=LyapunovConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    cegis: CegisConfig = field(default_factory=CegisConfig)
    certify: CertifyConfig = field(default_factory=CertifyConfig)
    given: frozenset[str] | None = field(default=None, compare=False, repr=False, metadata={"internal": True})

    def __post_init__(self) -> None:
        v = self.lyapunov
        # The default recipe derives the tangent offset when the config leaves it out.
        derived_offset = self.recipe == "derived" and self.given is not None and "lyapunov.offset" not in self.given
        if self.objective.Q_local > 0 and v.type == "icnn" and v.offset != "tangent" and not derived_offset:
            raise ConfigError("objective.Q_local: the local Lyapunov term needs lyapunov.offset = 'tangent' for an "
                              f"ICNN (with {v.offset!r}, V has no local quadratic form at the origin); "
                              f"got Q_local = {self.objective.Q_local!r}")
        derived_base = self.recipe == "derived" and self.given is not None and "policy.base" not in self.given
        if self.objective.Q_tangent > 0 and self.policy.base != "lqr" and not derived_base:
            raise ConfigError("objective.Q_tangent: the tangent term compares the policy's Jacobian at the origin "
                              f"with its LQR base; it needs policy.base = 'lqr', got {self.policy.base!r} "
                              f"(Q_tangent = {self.objective.Q_tangent!r})")
        pol = self.policy
        derived_zero = self.recipe == "derived" and self.given is not None and "policy.zero_at_origin" not in self.given
        if pol.base_tangent and not (pol.zero_at_origin or derived_zero):
            raise ConfigError("policy.base_tangent: needs policy.zero_at_origin = true (the network's value at the "
                              "origin goes with its tangent), got zero_at_origin = false")
        if pol.base_tangent and pol.activation not in ("relu", "leaky_relu"):
            raise ConfigError("policy.base_tangent: needs a piecewise-linear network, policy.activation = 'relu' or "
                              f"'leaky_relu', got {pol.activation!r}")
        if pol.dead_zone > 0 and (pol.activation != "relu" or not pol.bias or pol.layers < 1):
            raise ConfigError("policy.dead_zone: needs a ReLU network with biases and a hidden layer, got "
                              f"activation {pol.activation!r}, bias = {pol.bias}, layers = {pol.layers}")
        if v.quadratic_rank > 0 and v.type != "icnn":
            raise ConfigError(f"lyapunov.quadratic_rank: the learned quadratic term is part of an ICNN V "
                              f"(lyapunov.type = 'icnn'), got type {v.type!r} with quadratic_rank = {v.quadratic_rank}")
        if self.training.lyapunov_local_decrease and self.lyapunov.type != "quadratic":
            raise ConfigError("training.lyapunov_local_decrease: needs lyapunov.type = 'quadratic', "
                              f"got {self.lyapunov.type!r}")


# Range checks beyond the type, per "section.field": (predicate, expectation, finite). With
# ``finite`` every number must also be finite (no inf); a list is checked entry by entry.
_Rule = tuple[typing.Callable, str, bool]
_POSITIVE_INT: _Rule = (lambda v: v >= 1, "an integer >= 1", True)
_NONNEG_INT: _Rule = (lambda v: v >= 0, "an integer >= 0", True)
_NONNEG: _Rule = (lambda v: v >= 0, "a number >= 0", True)
_POSITIVE: _Rule = (lambda v: v > 0, "a number > 0", True)
_ANY_FINITE: _Rule = (lambda v: True, "a finite number", True)
_SEED: _Rule = (lambda v: 0 <= v < 2**63, "an integer in [0, 2**63)", True)


def _is_device(v: str) -> bool:
    import torch

    try:
        torch.device(v)
    except (RuntimeError, ValueError):
        return False
    return True


_RULES: dict[str, _Rule] = {
    "seed": _SEED,
    "objective.horizon": _POSITIVE_INT,
    **{f"objective.{k}": _NONNEG for k in ("Q_V", "Q_h", "Q_g", "Q_terminal")},
    "objective.decrease_rate": (lambda v: 0 <= v < 1, "a number in [0, 1)", True),
    "objective.decrease_ball": _NONNEG,
    "objective.Q_local": _NONNEG,
    "objective.Q_tangent": _NONNEG,
    "objective.local_margin": (lambda v: 0 <= v < 1, "a number in [0, 1)", True),
    "constraints.training_margin": _NONNEG,
    "initial_states.scale": _NONNEG,
    "initial_states.low": _ANY_FINITE,
    "initial_states.high": _ANY_FINITE,
    "initial_states.n_train": _POSITIVE_INT,
    "initial_states.n_dev": _POSITIVE_INT,
    "initial_states.n_test": _NONNEG_INT,
    "policy.layers": _NONNEG_INT,
    "policy.width": _POSITIVE_INT,
    "policy.dead_zone": _NONNEG,
    "lyapunov.layers": _POSITIVE_INT,
    "lyapunov.width": _POSITIVE_INT,
    "lyapunov.eps": _POSITIVE,
    "lyapunov.smooth_d": _POSITIVE,
    "lyapunov.quadratic_rank": _NONNEG_INT,
    "training.epochs": _POSITIVE_INT,
    "training.lr": _POSITIVE,
    "training.weight_decay": _NONNEG,
    "training.batch_size": (lambda v: v >= 0, "an integer >= 0 (0 = full batch)", True),
    "training.rollout_steps": (lambda v: v >= 0, "an integer >= 0 (0 = the horizon)", True),
    "training.grad_clip": (lambda v: v >= 0, "a number >= 0 (0 = off)", True),
    "training.device": (_is_device, "a torch device such as 'cpu', 'cuda' or 'cuda:0'", False),
    "training.checkpoint_every": _POSITIVE_INT,
    "training.lyapunov_epochs": (lambda v: v >= 0, "an integer >= 0 (0 = no refinement phase)", True),
    "training.lyapunov_lr": _POSITIVE,
    "training.lyapunov_steps": _POSITIVE_INT,
    "training.lyapunov_region": (lambda v: isinstance(v, dict) or v >= 0,
                                 "a number >= 0 (0 = only the train/dev splits) or a table {lower, upper}", True),
    "training.lyapunov_samples": _NONNEG_INT,
    "training.lyapunov_near_origin": _NONNEG_INT,
    "training.lyapunov_batch_size": (lambda v: v >= 0, "an integer >= 0 (0 = full batch)", True),
    "training.lyapunov_adversarial": _NONNEG_INT,
    "training.lyapunov_thin_after": _NONNEG_INT,
    "training.lyapunov_thin_every": _POSITIVE_INT,
    "training.lyapunov_patience": (lambda v: v >= 0, "an integer >= 0 (0 = every epoch runs)", True),
    "training.mine_states": _NONNEG_INT,
    "training.multiplier_rate": _POSITIVE,
    "training.multiplier_max": (lambda v: v >= 1, "a number >= 1", True),
    "evaluation.count": _POSITIVE_INT,
    "evaluation.boxes": _POSITIVE,
    "evaluation.regions": (lambda v: isinstance(v, dict) or v > 0, "a number > 0 or a table", True),
    "evaluation.steps": _POSITIVE_INT,
    "evaluation.seed": _SEED,
    "evaluation.reach_tol": _POSITIVE,
    "evaluation.ball": _NONNEG,
    "logging.tensorboard": (lambda v: "\x00" not in v and v == v.strip(),
                            "a directory path without NUL characters or surrounding spaces (\"\" = off)", False),
    "logging.progress_lines": _POSITIVE_INT,
    "cegis.rounds": _POSITIVE_INT,
    "cegis.target_level": (lambda v: v >= 0, "a number >= 0 (0 = no target level)", True),
    "cegis.target_box": (lambda v: v >= 0, "a number >= 0 (0 = no target box)", True),
    "cegis.neighbourhood": (lambda v: 0 < v <= 1, "a number in (0, 1] (a fraction of the state box)", True),
    "cegis.per_round": _POSITIVE_INT,
    "cegis.samples": _NONNEG_INT,
    "cegis.epochs": _POSITIVE_INT,
    "cegis.restarts": _POSITIVE_INT,
    "cegis.verify_time": (lambda v: v > 0, "a number > 0 or inf (seconds; inf: no clock)", False),
    "cegis.time_budget": (lambda v: v > 0, "a number > 0 or inf (seconds; inf: no clock)", False),
    "cegis.verify_cells": _POSITIVE_INT,
    "cegis.ball": (lambda v: v >= 0, "a number >= 0 (0 = the verifier's 'auto' choice)", True),
    "certify.time_limit": (lambda v: v > 0, "a number > 0 or inf (seconds; inf: no clock)", False),
    "cegis.refute_cells": _NONNEG_INT,
    "cegis.refute_time": (lambda v: v >= 0, "a number >= 0 or inf (seconds; 0: off, inf: the cell budget only)",
                          False),
}


# Fields that hold regions (one, or a list), and whether a file of states is allowed there.
_REGION_FIELDS = {"evaluation.regions": True, "training.lyapunov_region": False}
_BOUND_KEYS = ("lower", "upper")


def _check_regions(value, where: str, *, allow_file: bool):
    """Check the table entries of a region field; return it with each table normalised."""
    if isinstance(value, tuple):
        return tuple(_check_region(v, f"{where}[{i}]", allow_file=allow_file) for i, v in enumerate(value))
    return _check_region(value, where, allow_file=allow_file)


def _check_region(value, where: str, *, allow_file: bool):
    """One region: a number is left to the field's rule; a table must be bounds (or a file)."""
    if not isinstance(value, dict):
        return value
    known = (*_BOUND_KEYS, "file") if allow_file else _BOUND_KEYS
    for key in value:
        if key not in known:
            near = difflib.get_close_matches(key, known, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise ConfigError(f"{where}: unknown key {key!r} (a region table has {', '.join(known)}){hint}")
    if "file" in value:
        if set(value) != {"file"}:
            raise ConfigError(f"{where}: a file of states takes no bounds; give either file or lower and upper")
        path = value["file"]
        if not isinstance(path, str) or not path.strip() or "\x00" in path:
            raise ConfigError(f"{where}.file: expected a path to a .npy or .csv file, got {path!r}")
        if Path(path).suffix.lower() not in (".npy", ".csv"):
            raise ConfigError(f"{where}.file: expected a .npy or .csv file, got {path!r}")
        return {"file": path}
    missing = [k for k in _BOUND_KEYS if k not in value]
    if missing:
        also = " (or file)" if allow_file else ""
        raise ConfigError(f"{where}: a region table needs both lower and upper{also}; {missing[0]} is missing")
    out = {k: _convert(Vector, value[k], f"{where}.{k}") for k in _BOUND_KEYS}
    for k in _BOUND_KEYS:
        _check_rule(_ANY_FINITE, out[k], f"{where}.{k}")
    lo, hi = (v if isinstance(v, tuple) else (v,) for v in (out["lower"], out["upper"]))
    if len(lo) > 1 and len(hi) > 1 and len(lo) != len(hi):
        raise ConfigError(f"{where}: lower has {len(lo)} entries and upper {len(hi)}; give one per state "
                          "(or a number for all)")
    n = max(len(lo), len(hi))
    for i in range(n):
        a, b = lo[i % len(lo)], hi[i % len(hi)]
        if a > b:
            at = f"[{i}]" if n > 1 else ""
            raise ConfigError(f"{where}: lower{at} = {a} is above upper{at} = {b}; lower must not exceed upper")
    return out


def _check_rule(rule: _Rule, value, where: str) -> None:
    """Raise :class:`ConfigError` naming ``where`` if ``value`` (or an entry of it) breaks ``rule``."""
    pred, text, finite = rule
    items = list(enumerate(value)) if isinstance(value, tuple) else [(None, value)]
    for i, v in items:
        at = where if i is None else f"{where}[{i}]"
        if finite and _number(v) and not math.isfinite(v):
            raise ConfigError(f"{at}: expected a finite number, got {v!r}")
        if not pred(v):
            raise ConfigError(f"{at}: expected {text}, got {v!r}")


def _describe(tp) -> str:
    if tp is Vector:
        return "a number or a list of numbers"
    if tp is Matrix:
        return "a list of lists of numbers (a matrix)"
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_describe(a) for a in get_args(tp) if a is not type(None))
    if origin is tuple:
        return "a list of regions (numbers or tables)" if get_args(tp)[0] is Region else "a list of numbers"
    if tp is Region:
        return "a number or a table"
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string",
            dict: "a table"}.get(tp, str(tp))


def _number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _convert(tp, value, where: str):
    """Check ``value`` against annotation ``tp``; return it normalised (lists -> tuples)."""
    origin = get_origin(tp)
    if tp is float:
        if not _number(value):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if math.isnan(value):
            raise ConfigError(f"{where}: expected a number, got NaN")
        return float(value)
    if tp is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return dict(value)
    if origin is Literal:
        if value not in get_args(tp):
            options = [str(a) for a in get_args(tp)]
            same_case = [a for a in options if a.lower() == str(value).lower()]
            near = same_case or difflib.get_close_matches(str(value), options, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise ConfigError(f"{where}: expected {_describe(tp)}, got {value!r}{hint}")
        return value
    if origin is tuple:
        item = get_args(tp)[0]
        if not isinstance(value, list | tuple) or not value:
            raise ConfigError(f"{where}: expected {_describe(tp)}, got {value!r}")
        out = tuple(_convert(item, v, f"{where}[{i}]") for i, v in enumerate(value))
        if tp is Matrix and len({len(row) for row in out}) > 1:
            raise ConfigError(f"{where}: expected a matrix with rows of equal length, got row lengths "
                              f"{[len(row) for row in out]}")
        return out
    if origin in (Union, types.UnionType):
        options = [a for a in get_args(tp) if a is not type(None)]
        if value is None and len(options) < len(get_args(tp)):
            return None
        if len(options) == 1 and get_args(options[0])[:1] == (Region,):  # a list of regions: its own errors
            return _convert(options[0], value, where)
        # The options accept disjoint values (number, flat list, list of lists): first fit
        # wins; otherwise report the error of the option of the same kind as the value.
        errors = []
        for a in options:
            try:
                return _convert(a, value, where)
            except ConfigError as exc:
                errors.append((a, exc))
        scalar = not isinstance(value, list | tuple)
        for a, exc in errors:
            if a is Matrix and "rows of equal length" in str(exc):
                raise exc
        for a, exc in errors:
            if scalar == (get_origin(a) is not tuple and a is not Matrix) and "expected a number," in str(exc):
                raise exc
        raise ConfigError(f"{where}: expected {_describe(tp)}, got {value!r}")
    raise ConfigError(f"{where}: unsupported annotation {tp}")  # pragma: no cover


def _from_dict(cls, data: dict, where: str, extra: dict | None = None):
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in fields(cls) if not f.metadata.get("internal")]
    for key in data:
        if key not in names:
            near = difflib.get_close_matches(key, names, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else f"; known keys: {', '.join(names)}"
            raise ConfigError(f"{where or 'top level'}: unknown key {key!r}{hint}")
    kwargs = {}
    for f in fields(cls):
        if f.metadata.get("internal"):
            continue
        if f.name not in data:
            if f.default is MISSING and f.default_factory is MISSING:  # pragma: no cover
                raise ConfigError(f"{where}.{f.name}: missing")
            continue
        tp = hints[f.name]
        sub = f"{where}.{f.name}" if where else f.name
        if is_dataclass(tp):
            kwargs[f.name] = _from_dict(tp, data[f.name], sub)
        else:
            value = _convert(tp, data[f.name], sub)
            if sub in _REGION_FIELDS and value is not None:
                value = _check_regions(value, sub, allow_file=_REGION_FIELDS[sub])
            rule = _RULES.get(sub)
            if rule is not None and value is not None:
                _check_rule(rule, value, sub)
            kwargs[f.name] = value
    return cls(**kwargs, **(extra or {}))


def config_from_dict(data: dict, *, source: str = "config") -> ExperimentConfig:
    """Build and validate an :class:`ExperimentConfig` from a nested dict.

    Raises
    ------
    ConfigError
        Naming ``source``, the field, what was expected and what was given.
    """
    given = given_keys(data)
    if {"evaluation.boxes", "evaluation.regions"} <= given:
        raise ConfigError(f"{source}: evaluation: give regions or boxes (the older spelling, cubes only), not both")
    return _validated(data, source, given)


def _validated(data: dict, source: str, given: frozenset[str] | None) -> ExperimentConfig:
    """The config of ``data``, validated with ``given`` as the keys its author gave (``None``: a
    config built in code, nothing left for the recipe)."""
    try:
        return _from_dict(ExperimentConfig, data, "", {"given": given})
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def given_keys(data: dict) -> frozenset[str]:
    """The keys a config dict sets: ``"seed"``, ``"training.epochs"`` ... (sections as ``"section.key"``)."""
    out = set()
    for k, v in data.items():
        if isinstance(v, dict) and k != "kwargs":
            out.add(k)
            out.update(f"{k}.{sub}" for sub in v)
        else:
            out.add(k)
    return frozenset(out)


def load_config(path: str | Path) -> ExperimentConfig:
    """Read and validate a TOML experiment config."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot be read: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return config_from_dict(data, source=str(path))


def default_config_path(name: str = "double_integrator") -> Path:
    """Path of a config shipped inside the package (``nldpc/configs/NAME.toml``)."""
    p = Path(__file__).resolve().parent.parent / "configs" / f"{name}.toml"
    if not p.is_file():
        shipped = sorted(q.stem for q in p.parent.glob("*.toml"))
        raise ConfigError(f"no shipped config {name!r}; shipped: {', '.join(shipped)}")
    return p


def with_overrides(cfg: ExperimentConfig, **sections: dict) -> ExperimentConfig:
    """Copy of ``cfg`` with fields of sections replaced, e.g. ``training={"epochs": 5}``."""
    data = config_data(cfg)
    for sec, values in sections.items():
        data[sec] = {**data[sec], **values}
    ev = sections.get("evaluation", {})
    if "regions" in ev and "boxes" not in ev:  # the one given replaces the other
        data["evaluation"].pop("boxes", None)
    elif "boxes" in ev and "regions" not in ev:
        data["evaluation"].pop("regions", None)
    # Validated with the keys given so far plus the overridden ones, not every key of ``data``: a
    # check that lets the recipe derive a key (``policy.base`` for ``Q_tangent``) must still see it as
    # left out.
    given = None if cfg.given is None else cfg.given | given_keys({s: dict(v) for s, v in sections.items()})
    return _validated(data, "overrides", given)


def config_data(cfg: ExperimentConfig) -> dict:
    """The config as a plain nested dict of TOML values (without the internal ``given``)."""
    data = _plain(asdict(cfg))
    data.pop("given", None)
    if "regions" in data["evaluation"]:  # regions replace boxes; writing both would not load back
        data["evaluation"].pop("boxes", None)
    return data


def _plain(obj):
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, tuple | list):
        return [_plain(v) for v in obj]
    return obj


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def config_to_toml(cfg: ExperimentConfig) -> str:
    """Serialise a config to TOML text that :func:`load_config` reads back unchanged."""
    data = config_data(cfg)
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for sec, values in data.items():
        if isinstance(values, dict):
            lines += ["", f"[{sec}]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"
