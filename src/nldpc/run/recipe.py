"""The default recipe: every training knob a config leaves out, derived from the problem.

A config that gives only the problem -- the plant, the constraint boxes, ``Q_x``, ``Q_u``
and the region of initial states ``initial_states.low / high`` -- is completed here when
training starts (``recipe = "derived"``, the default; ``"fixed"`` keeps the library's
constants). A value the config gives always wins; only the keys it leaves out are derived.
The completed config is what the run folder's ``config.toml`` holds, so a run is reproduced
from it without this module.

The derivation
--------------
From the linearization ``(A, B)`` at the origin and the stage weights:

1. **LQR.** ``K, P`` of the DARE with ``Q_x, Q_u``; ``rho`` the spectral radius of
   ``A + B K`` and ``tau = -1 / ln(rho)`` the closed loop's slowest time constant, in steps.
2. **Saturation.** ``kappa >= 1``: the largest ratio ``|(K x)_j| / bound_j`` over the
   corners of the region (and 2048 points drawn in it), i.e. how far the unconstrained LQR
   asks beyond the input box; saturated transients last about ``tau * sqrt(kappa)`` longer.
   ``t_s = tau * max(1, sqrt(kappa))``.
3. **Horizon and rollout.** ``horizon N = clip(ceil(2 t_s), 10, 20)`` (the policy's
   sequence spans the transient), ``rollout_steps T = clip(ceil(6 t_s), 20, 60)`` (a
   closed-loop rollout long enough that ``exp(-6) < 0.3 %`` of the transient is left;
   the rest is priced by the DARE terminal cost ``x_T' P x_T``), but for an open-loop
   unstable plant at most ``T_lost = floor(ln(100) / ln(lambda))`` and never below ``N``,
   with ``lambda > 1`` the spectral radius of ``A``. Why: a trajectory the policy loses
   (it leaves the box; with bounded inputs the unstable mode then runs free) grows like
   ``lambda^k``, so its stage costs and violations like ``lambda^(2k)``; over a longer
   rollout these few lost trajectories dominate the mean loss and its gradient, and
   training stalls with the dev violations constant instead of saving the states that can
   still be saved. ``lambda^T <= 100`` bounds a lost trajectory's growth over the rollout
   at 100 x (cost 10^4 x). Measured on the double integrator (``lambda = 1.2``, same
   seed, 70-100 epochs): ``T = 30`` stalls at a mean dev state violation of 0.11 whatever
   the multipliers, margin or ``Q_h``; ``T = 25 = T_lost`` falls to 0.004 by epoch 70.
4. **Cost scale.** ``c0 = mean x0' P x0`` over the region: the LQR cost-to-go of a typical
   initial state; the loss's objective term is about ``c0 / T`` per step.
5. **Penalty weights** (starting values; dual ascent adapts them, see
   :mod:`nldpc.training.multipliers`): ``Q_V = c0 / T`` (a 100 % relative decrease
   excess costs as much as an average step), ``Q_h = 100 c0 / (T s_x)`` with ``s_x`` the
   smallest finite half-width of the state box (a violation of 1 % of the box costs as much
   as an average step), ``Q_g`` the same with the input box (moot with saturation).
   ``Q_tangent = 10 c0 / T``: the policy's Jacobian at the origin off its LQR base gain by about
   32 % (relative Frobenius norm, squared: 0.1) costs as much as an average step
   (:func:`~nldpc.training.local_lyapunov.tangent_penalty`). Why: next to the equilibrium no
   constraint is active and the constrained optimum is the LQR law, but states of size ``1e-3``
   cost nothing in the trajectories' loss, so nothing held the residual network's gain there. On
   the nonlinear PVTOL (commit 010791c, seed 1) it drifted to a linearized loop of spectral radius
   0.945 (the LQR's 0.819) and the policy reached the 0.01 ball in 50 steps from 23.5 % of the
   held-out states; with the term (commit 83bccf2) 0.820 / 0.883 for seeds 0 / 1 and 100 %.
   Why 10: with ``c0 / T`` (commit 83bccf2) the pendulum's gain stayed 0.8 % off (slowest pole
   0.868, the LQR's 0.854), and 8 of the 896 held-out states that the nonlinear MPC brings to the
   0.01 ball in 50 steps ended at 0.0097-0.0108 (reach 99.1 / 99.4 % for seeds 0 / 1, floor 99.5 %);
   with ``10 c0 / T`` (commit 82241e7 with this line, both seeds on all ten problems) 99.7 / 99.7 %
   (100.0 / 99.8 % at commit 92f382c), and no other
   problem's row moved beyond its seed-to-seed spread (the wide PVTOL's violations 6 / 5 against
   5 / 5, the wide double integrator's cost 1.104 / 1.042 against 1.121 / 1.041).
   Three ways to pin the gain harder were measured on the suite and not adopted
   (``benchmarks/RESULTS.md``, "Problem suite"): ``100 c0 / T`` (commit cb67139; the stiff term
   fought the rest of the loss: the double integrator's cost 1.042, decrease 98.3 %, the wide
   PVTOL's violations 10 / 31); the tangent by construction, ``policy.base_tangent`` (commit
   2e8af5f; every floor of the problems' own regions met, but the policy is a discontinuous
   function of the weights, and the wide regions broke: 20 and 76 state violations); and a dead
   zone of the residual at the origin, ``policy.dead_zone = 0.05`` (commit e4a81d3; the wide double
   integrator's cost 1.011 / 1.022 instead of 1.121 / 1.041, but the wide PVTOL's violations 8 / 11
   and the pendulum 99.8 / 99.4 %). Both options stay in the library.
6. **Margin.** ``training_margin = 0.03 s_x``: training keeps 3 % of the smallest half-width
   away from the state box, room for the overshoot of states between the training samples.
7. **Decrease.** ``decrease_penalty = "relative"``, ``decrease_ball`` = the evaluation's
   ball, ``decrease_rate = min(0.02, (1 - rho^2) / 4)``: a quarter of the per-step decrease
   of the LQR's own ``x' P x``, at most 2 %.
8. **Structure.** Policy: residual on the LQR predictive law (``base = "lqr"``),
   ``pi(0) = 0``, clamped to the input box, inputs scaled by the region (``input_scale``);
   ``width = max(20, 4 nx)``. ``V`` an ICNN of 4 layers of ``max(32, 8 nx)`` with the tangent
   offset (a quadratic ``V`` cannot decrease along the saturated transients: 63 % on the
   double integrator), plus the learned quadratic ``x' R'R x`` (``quadratic_rank = nx``,
   ``quadratic_init = "zero"``: 0 through the joint phase, started at the frozen policy's
   linearized closed loop's Lyapunov matrix when the ``V`` phase starts) when the LQR's closed
   loop does not contract the Euclidean norm, ``||A + B K||_2 >= 1``. Why: next to the origin a
   ReLU ICNN is affine and the tangent offset removes that piece, so ``V = eps |x|^2`` there,
   which decreases along ``x+ = M x`` only where ``|M x| < |x|``. On the cart-pole
   (``||A + B K||_2 = 2.87``) half of the 159 held-out trajectories that broke the decrease
   broke it at ``|x| = 0.010-0.016``, with ``V ~ 3e-7``; with the term (at lr ``1e-3``, no
   thinning) 10 of 1000 broke it (84.1 -> 99.0 %), the joint phase and so the policy bit for
   bit the same. Not for the double integrator (``0.71``): there the term cost decrease
   (97.9 -> 96.8 %). Its weights drawn for states of the region's size (``init_scale =
   "region"``: the states of the maglev plant are millimetres, and with the default draw its
   ``V`` decreased along 73.6 % of the held-out trajectories, and the joint phase's dual ascent
   raised ``Q_V`` to its ceiling, costing 36 % over the nonlinear MPC; drawn at scale, 100 %
   and 0.996), fitted again in a second phase on the closed loop (300 epochs, lr 3e-3,
   over the evaluation's number of steps). That phase also fits on the converging closed
   loops of ``2 n_train`` states drawn in the whole state box (``lyapunov_region`` = the
   box, when it is finite): the trajectories from the region overshoot it (on the double
   integrator from ``|x_i| <= 4`` out to ``|x| ~ 7``), and a ``V`` fitted only on the
   region's own trajectories is flat out there -- 29 of the 725 held-out trajectories broke
   the decrease at ``|x_k| = 3-7``, none of them near the ball. 300 epochs: with 500, the
   dev penalty was within 2-4 x of its best from epoch ~100 on and only oscillated (full
   batch, lr 3e-3); the phase took 54 % of the training time. (Mini-batches,
   ``training.lyapunov_batch_size``, were measured and not adopted: on the double integrator
   batches of 64-512 trajectories gave 98.5-98.8 % decrease but 250 gave 97.9 %, the full
   batch's number: within the spread of the shuffle; 1000 full-batch epochs gave 99.2 % at
   2.7 x the time.)
   The phase stops early after 100 epochs (a third of them) without a better dev penalty, or
   at a dev penalty of 0 (``lyapunov_patience = 100``): on the suite's ten problems (commit
   1581b60's runs) the best epochs were 5-212, and a patience of 100 keeps every one of them
   (the same ``V``, bit for bit) while skipping 46-295 of the 300 epochs on seven problems
   (PVTOL 137, the wide PVTOL 153); 50 would have picked another, 9 x worse, epoch on the
   wide double integrator and on the cart-pole.
   Past the joint phase's rollout ``T`` the phase keeps every ``s``-th pair, ``s = max(1,
   floor((steps - T) / T))`` (``lyapunov_thin_after = T``, ``lyapunov_thin_every = s``): the
   transient, which the policy was trained on, is fitted pair by pair, and a long slow tail with
   at most about ``2 T`` pairs, each standing for ``s``. On the cart-pole (``T = 23`` of 200
   steps, ``s = 7``) the phase took 275-318 s of its 363 s, thinned 49-52 s, its ``V``
   decreasing along 99.6-99.9 % of the held-out trajectories; the problems whose evaluation is
   about ``2 T`` steps long keep every pair (``s = 1``).
9. **Data and optimiser.** Uniform initial states in the region, only those the QP of the
   linearization brings to the origin (``stabilizable_only``), 1000 train + 1000 dev;
   closed-loop rollouts, AdamW lr ``5e-3`` on scaled inputs, 300 epochs (the dev split picks
   the epoch), ``multipliers = "dual_ascent"`` with ceiling ``multiplier_max = 100``. Why
   ``5e-3``: with ``1e-3`` the joint phase had not converged in 300 epochs -- the double
   integrator's cost was 1.061 x the optimum and its ``V`` decreased along 97.9 %, and over
   the wide region ``|x_i| <= 10`` the policy crept to the origin, reaching the ball in 50
   steps from 0.4 % of the stabilizable states (12.2 % after 900 epochs); ``3e-3`` gave
   91.6 %, ``1e-2`` 100 % (and 1.001, 99.7 % on ``|x_i| <= 4``; PVTOL 1.014 -> 1.009 and 3
   state violations -> 0), but with ``1e-2`` the pendulum's dev loss was flat from epoch 1
   and its noise picked epoch 10 (reach 98.6 %), and coupled4 reached 99.3 % of the states
   implicit MPC brings home; ``5e-3`` gave 99.6 % and 100 %. A cosine decay of ``3e-3`` gave
   22.5 % on the wide region. With the derived
   recipe the splits keep the states the QP brings to the origin inside the *training* box
   (the box less the margin), so the dev violations the multipliers chase are avoidable.
10. **Mining** (``training.mine_states = 50 n_train``, :mod:`nldpc.training.mining`; not under
    ``torchrun``, which does not support it). At four points of the joint phase the current
    policy's closed loop is simulated from ``50 n_train`` initial states drawn in the region, and
    up to ``n_train / 40`` of those that break the training boxes and that the QP stabilizes ride
    along in the constraint penalties. Why: the held-out states that break the box sit at the
    region's corners, which 1000 training states in 6-D barely sample (PVTOL: ``|theta_0| > 0.95``,
    ``thetadot`` beyond 5 after one step, the torque unsaturated). Measured on the suite (commit
    375f09f with ``--set training.mine_states=50000``, what this derives for 1000 training states):
    the held-out state violations went to 0 on PVTOL (1 before), PVTOL nonlinear (6) and random8
    (1), and on the wide PVTOL from 12 to 6; PVTOL's cost rose from 1.008 to 1.030 (seed 1:
    0 violations, 1.007); the double integrator, cart-pole, maglev, coupled4 and pendulum rows
    stayed as they were. It was not derived while the joint phase's lr was ``1e-3``: on PVTOL's
    seed 1 the mined states, priced at the multipliers' ``Q_h`` (100 x its start), then made the
    policy so cautious that it reached the origin from 24 % of the held-out states.
11. **Certificate.** ``certify.basin`` on for a finite state box with ``nx <= 3``: the
    certificate also proves the verified basin (:mod:`nldpc.certificates.basin`), whose raster
    of at most ``2^20`` cells is too coarse to prove much in more dimensions (4-D cart-pole:
    16.8 -> 20.0 % of its converging samples; 6-D PVTOL: nothing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..plants.base import Plant
from ..sets import Box
from .config import ConfigError, ExperimentConfig, config_data, config_from_dict, given_keys

__all__ = ["Derivation", "derive", "derive_config", "PROBLEM_KEYS"]

# Step 3: how much a trajectory the policy loses may grow over the rollout.
_LOST_GROWTH = 100.0

# Keys that state the problem, never derived.
PROBLEM_KEYS = ("plant", "constraints.x_min", "constraints.x_max", "constraints.u_min", "constraints.u_max",
                "constraints.terminal_min", "constraints.terminal_max", "objective.Q_x", "objective.Q_u",
                "initial_states.low", "initial_states.high", "initial_states.scale", "evaluation")


@dataclass(frozen=True)
class Derivation:
    """The quantities of the derivation (module docstring) and the knobs they give.

    Attributes
    ----------
    rho, tau, kappa, settle, cost_scale, state_scale, input_scale : float
        Spectral radius, time constant (steps), saturation ratio, ``t_s``, ``c0``, ``s_x``, ``s_u``.
    open_loop_rho : float
        ``lambda``, the spectral radius of the linearization's ``A`` (step 3's cap when ``> 1``).
    closed_loop_gain : float
        ``||A + B K||_2`` (step 8: the learned quadratic term when ``>= 1``).
    values : dict
        ``{"section.key": value}`` for every derivable knob.
    """

    rho: float
    tau: float
    kappa: float
    settle: float
    cost_scale: float
    state_scale: float
    input_scale: float
    open_loop_rho: float
    closed_loop_gain: float
    values: dict


def _region(cfg: ExperimentConfig, state_box: Box, nx: int) -> tuple[np.ndarray, np.ndarray]:
    s = cfg.initial_states
    given = cfg.given or frozenset()
    if "initial_states.low" in given or "initial_states.high" in given:
        lo = np.broadcast_to(np.asarray(s.low, float), (nx,)).copy()
        hi = np.broadcast_to(np.asarray(s.high, float), (nx,)).copy()
    elif "initial_states.scale" in given:
        sc = np.broadcast_to(np.asarray(s.scale, float), (nx,))
        lo, hi = -3 * sc, 3 * sc
    else:
        lo, hi = state_box.lower.double().numpy(), state_box.upper.double().numpy()
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ConfigError("initial_states: give the region of initial states as initial_states.low and "
                              "initial_states.high (the state box is not finite, so it cannot serve as the region)")
    return lo, hi


def _finite_half_width(box: Box) -> float:
    half = ((box.upper - box.lower) / 2).double().numpy()
    half = half[np.isfinite(half)]
    return float(half.min()) if half.size else math.inf


def derive(cfg: ExperimentConfig, plant: Plant | None = None) -> Derivation:
    """Derive every knob of the default recipe from the problem of ``cfg``.

    Parameters
    ----------
    cfg : ExperimentConfig
        Only its problem data is read (:data:`PROBLEM_KEYS`).
    plant : Plant, optional
        The built plant (built from ``cfg`` if not given).

    Returns
    -------
    Derivation

    Raises
    ------
    ConfigError
        If the linearization has no stabilizing LQR, or there is no region of initial states.
    """
    from .build import _lqr, build_problem

    base = replace(cfg, objective=replace(cfg.objective, horizon=1, terminal_cost="none"))
    problem = build_problem(base, plant)
    nx = problem.nx
    A, B = problem.plant.linearization()
    K, P = _lqr(problem, "the default recipe (recipe = 'derived')")
    rho = float(np.abs(np.linalg.eigvals(A + B @ K)).max())
    gain = float(np.linalg.norm(A + B @ K, 2))  # step 8: does eps |x|^2 decrease along the linearized loop?
    tau = -1.0 / math.log(max(rho, 1e-12)) if rho > 0 else 0.0
    lo, hi = _region(cfg, problem.state_set, nx)
    gen = np.random.default_rng(0)
    pts = lo + (hi - lo) * gen.random((2048, nx))
    if nx <= 12:
        corners = np.array(np.meshgrid(*[(a, b) for a, b in zip(lo, hi, strict=True)])).reshape(nx, -1).T
        pts = np.concatenate([pts, corners])
    ub, lb = problem.input_set.upper.double().numpy(), problem.input_set.lower.double().numpy()
    u = pts @ K.T
    with np.errstate(divide="ignore"):
        ratio = np.where(u > 0, u / ub, np.where(u < 0, u / lb, 0.0))
    kappa = float(max(1.0, np.nanmax(np.where(np.isfinite(ratio), ratio, 0.0))))
    settle = max(tau, 1.0) * math.sqrt(kappa)
    horizon = int(min(max(math.ceil(2 * settle), 10), 20))
    steps = int(min(max(math.ceil(6 * settle), 20), 60))
    lam = float(np.abs(np.linalg.eigvals(A)).max())
    if lam > 1:  # step 3: a lost trajectory grows at most 100 x over the rollout
        steps = max(min(steps, int(math.floor(math.log(_LOST_GROWTH) / math.log(lam)))), horizon)
    cost = float(np.mean(np.einsum("bi,ij,bj->b", pts, P, pts)))
    s_x = _finite_half_width(problem.state_set)
    s_u = _finite_half_width(problem.input_set)
    per_step = cost / steps
    finite_u = math.isfinite(s_u)
    box = problem.state_set
    box_lo, box_hi = box.lower.double().numpy(), box.upper.double().numpy()
    finite_box = bool(np.all(np.isfinite(box_lo)) and np.all(np.isfinite(box_hi)))
    given = cfg.given or frozenset()
    n_train = int(cfg.initial_states.n_train) if "initial_states.n_train" in given else 1000
    ec = cfg.evaluation
    icnn = "lyapunov.type" not in given or cfg.lyapunov.type == "icnn"
    # Step 8's thinning, on the rollout and V-phase lengths the run will have (given or derived).
    head = int(cfg.training.rollout_steps) if "training.rollout_steps" in given else steps
    head = head or (int(cfg.objective.horizon) if "objective.horizon" in given else horizon)  # (0: the horizon)
    v_steps = int(cfg.training.lyapunov_steps) if "training.lyapunov_steps" in given else int(ec.steps)
    base_lqr = "policy.base" not in given or cfg.policy.base == "lqr"
    values = {
        "objective.horizon": horizon,
        "objective.terminal_cost": "dare",
        "objective.Q_V": _round(per_step),
        "objective.Q_h": _round(100 * per_step / s_x) if math.isfinite(s_x) else 1.0,
        "objective.Q_g": _round(100 * per_step / s_u) if finite_u else 1.0,
        "objective.decrease_penalty": "relative",
        "objective.decrease_rate": _round(min(0.02, (1 - rho**2) / 4)),
        "objective.decrease_ball": ec.ball,
        # (a policy the config gives without the LQR base has no gain to compare with)
        "objective.Q_tangent": _round(10 * per_step) if base_lqr else 0.0,
        "constraints.training_margin": _round(0.03 * s_x) if math.isfinite(s_x) else 0.0,
        "initial_states.distribution": "uniform",
        "initial_states.low": [float(v) for v in lo],
        "initial_states.high": [float(v) for v in hi],
        "initial_states.stabilizable_only": True,
        "initial_states.n_train": n_train,
        "initial_states.n_dev": 1000,
        "initial_states.n_test": 200,
        "policy.width": max(20, 4 * nx),
        "policy.saturation": "clamp" if finite_u else "none",
        "policy.zero_at_origin": True,
        "policy.base": "lqr",
        "policy.input_scale": "region",
        "lyapunov.type": "icnn",
        "lyapunov.layers": 4,
        "lyapunov.width": max(32, 8 * nx),
        "lyapunov.offset": "tangent",
        "lyapunov.init_scale": "region",
        # (a V the config makes quadratic has no ICNN part to add the term to)
        "lyapunov.quadratic_rank": 0 if gain < 1 or not icnn else nx,
        "lyapunov.quadratic_init": "zero",
        "training.epochs": 300,
        "training.lr": 5e-3,
        "training.rollout": "closed_loop",
        "training.rollout_steps": steps,
        "training.multipliers": "dual_ascent",
        "training.lyapunov_epochs": 300,
        "training.lyapunov_region": ({"lower": [float(v) for v in box_lo], "upper": [float(v) for v in box_hi]}
                                     if finite_box else 0.0),
        "training.lyapunov_samples": 2 * n_train if finite_box else 0,
        "training.lyapunov_lr": 3e-3,
        "training.lyapunov_steps": ec.steps,
        "training.lyapunov_thin_after": head,
        "training.lyapunov_thin_every": max(1, (v_steps - head) // head),
        "training.lyapunov_patience": 100,
        "training.multiplier_max": 100.0,
        "training.mine_states": 50 * n_train,
        # The basin's raster (at most 2^20 cells) is fine enough to prove much up to 3 states.
        "certify.basin": bool(finite_box and nx <= 3),
    }
    return Derivation(rho, tau, kappa, settle, cost, s_x, s_u, lam, gain, values)


def _round(v: float) -> float:
    """Three significant digits: the derived numbers read well in a config and carry no false precision."""
    return float(f"{v:.3g}")


def derive_config(cfg: ExperimentConfig, plant: Plant | None = None) -> ExperimentConfig:
    """``cfg`` with every knob it does not give filled by :func:`derive` (``recipe = "derived"``).

    A config with ``recipe = "fixed"``, or built in Python (``cfg.given is None``), is returned
    as it is. The result counts every key as given, so deriving again changes nothing.
    """
    if cfg.recipe != "derived" or cfg.given is None:
        return cfg
    d = derive(cfg, plant)
    given = cfg.given
    data = config_data(cfg)
    for key, value in d.values.items():
        sec, name = key.split(".")
        # A distribution the config names keeps its own parameters (low/high are then unused).
        if key in given or (sec == "initial_states" and name in ("low", "high", "distribution")
                            and "initial_states.distribution" in given):
            continue
        data[sec][name] = value
    out = config_from_dict(data, source="default recipe")
    return replace(out, given=given_keys(data))

