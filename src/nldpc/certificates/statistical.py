"""The paper's statistical certificate (Section IV, Theorem 1) with exact binomial bounds.

``m`` fresh i.i.d. initial states are rolled out in closed loop for ``T`` steps; the indicator
of a trajectory is 1 when the state constraints, the input constraints and the decrease
``V(x_{k+1}) < V(x_k)`` (at steps with ``|x_k|_inf >= r``) hold at every step and ``x_T`` is in
the terminal set. With ``sigma~`` the fraction of ones, at confidence ``1 - delta``::

    P(I = 1) >= sigma~ - sqrt(ln(2 / delta) / (2 m))        (Hoeffding, as in the paper)
    P(I = 1) >= p_CP                                       (Clopper-Pearson, exact, one-sided)

The Clopper-Pearson bound is the ``p`` at which ``P(Binomial(m, p) >= successes) = delta``,
computed by bisection on a log-space binomial tail and rounded down.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from ..evaluation import on_device
from ..problem import ControlProblem, InitialStates, UniformStates
from ..rollout import closed_loop
from ..sets import Box

__all__ = ["StatisticalCertificate", "SampleSize", "statistical_certificate", "hoeffding_lower",
           "clopper_pearson_lower", "samples_needed"]

CAUSES = ("state", "input", "decrease", "terminal")
_V_CHUNK = 8192


def _check(m: int, delta: float) -> None:
    if not isinstance(m, int | np.integer) or isinstance(m, bool) or m < 1:
        raise ValueError(f"m: expected an integer number of samples >= 1, got {m!r}")
    if not (isinstance(delta, int | float) and 0 < delta < 1):
        raise ValueError(f"delta: expected a confidence parameter in the open interval (0, 1), got {delta!r}")


def hoeffding_lower(successes: int, m: int, delta: float) -> float:
    """The paper's bound ``successes / m - sqrt(ln(2 / delta) / (2 m))`` (may be negative)."""
    _check(m, delta)
    return successes / m - math.sqrt(math.log(2.0 / delta) / (2.0 * m))


def _log_tail(k: int, m: int, p: float) -> float:
    """``log P(Binomial(m, p) >= k)``, summed in log space (binomial coefficients by recurrence)."""
    if k <= 0 or p >= 1.0:
        return 0.0
    if p <= 0.0:
        return -math.inf
    j = np.arange(k, m, dtype=float)
    log_c0 = math.lgamma(m + 1) - math.lgamma(k + 1) - math.lgamma(m - k + 1)
    log_c = np.concatenate([[log_c0], log_c0 + np.cumsum(np.log(m - j) - np.log(j + 1))])
    jj = np.arange(k, m + 1, dtype=float)
    terms = log_c + jj * math.log(p) + (m - jj) * math.log1p(-p)
    top = terms.max()
    return float(top + math.log(np.exp(terms - top).sum()))


def clopper_pearson_lower(successes: int, m: int, delta: float) -> float:
    """Exact one-sided lower confidence bound on a success probability, confidence ``1 - delta``.

    Parameters
    ----------
    successes : int
        Number of trajectories with indicator 1, ``0 <= successes <= m``.
    m : int
    delta : float, in (0, 1)

    Returns
    -------
    float
        ``p_L`` with ``P(Binomial(m, p_L) >= successes) <= delta``, rounded down (relative 1e-12);
        ``0`` for no successes.
    """
    _check(m, delta)
    if not 0 <= successes <= m:
        raise ValueError(f"successes: expected an integer in [0, m = {m}], got {successes!r}")
    if successes == 0:
        return 0.0
    if successes == m:
        return float(np.nextafter(math.exp(math.log(delta) / m), 0.0))
    target = math.log(delta)
    lo, hi = 0.0, successes / m
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if _log_tail(successes, m, mid) <= target:
            lo = mid
        else:
            hi = mid
    # Covers the float64 evaluation of the tail (a relative error far below 1e-12).
    return lo * (1.0 - 1e-12)


@dataclass(frozen=True)
class SampleSize:
    """Samples needed for ``P(I = 1) >= kappa`` at confidence ``1 - delta`` with ``failures`` failures."""

    kappa: float
    delta: float
    failures: int
    clopper_pearson: int
    hoeffding: int | None


def samples_needed(kappa: float, delta: float, *, failures: int = 0) -> SampleSize:
    """How many i.i.d. samples certify ``P(I = 1) >= kappa`` at confidence ``1 - delta``.

    With zero failures Clopper-Pearson needs ``m >= ln(1 / delta) / ln(1 / kappa)`` (1,375 for
    ``kappa = 0.99``, ``delta = 1e-6``) and Hoeffding ``m >= ln(2 / delta) / (2 (1 - kappa)^2)``
    (72,544). Both exist for any number of failures (both bounds tend to 1 as ``m`` grows), so
    ``hoeffding`` is always an integer.
    """
    if not 0 < kappa < 1:
        raise ValueError(f"kappa: expected a probability in (0, 1), got {kappa!r}")
    _check(1, delta)
    if not isinstance(failures, int) or failures < 0:
        raise ValueError(f"failures: expected an integer >= 0, got {failures!r}")

    def cp_ok(m: int) -> bool:
        return clopper_pearson_lower(m - failures, m, delta) >= kappa

    m = max(failures + 1, math.ceil(math.log(delta) / math.log(kappa)) - 1)
    hi = m
    while not cp_ok(hi):
        hi *= 2
    lo = max(failures, m // 2)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if cp_ok(mid):
            hi = mid
        else:
            lo = mid
    cp = hi
    L = math.log(2.0 / delta)
    # Hoeffding: (m - f)/m - sqrt(L/(2m)) >= kappa  <=>  (1-kappa) m - f >= sqrt(L m / 2).
    a = 1.0 - kappa
    disc = L / 2.0 + 4.0 * a * failures
    hm = math.ceil(((math.sqrt(L / 2.0) + math.sqrt(disc)) / (2.0 * a)) ** 2)
    while hm > 1 and hoeffding_lower(hm - 1 - failures, hm - 1, delta) >= kappa:
        hm -= 1
    while hoeffding_lower(hm - failures, hm, delta) < kappa:
        hm += 1
    return SampleSize(kappa, delta, failures, cp, hm)


@dataclass(frozen=True)
class StatisticalCertificate:
    """Result of :func:`statistical_certificate`; every probability carries its ``(m, delta)``."""

    m: int
    delta: float
    steps: int
    distribution: str
    seed: int
    ball: float
    terminal: str
    successes: int
    sigma_tilde: float
    hoeffding_lower: float
    clopper_pearson_lower: float
    failures: dict = field(default_factory=dict)
    failing_states: tuple = ()
    seconds: float = 0.0
    steps_per_second: float = 0.0
    dtype: str = "float32"

    def statement(self) -> str:
        """What holds, in plain language (a probabilistic statement, not a proof)."""
        causes = ", ".join(f"{k}: {v}" for k, v in self.failures.items() if k != "any")
        return (
            f"STATISTICAL (Theorem 1 of the paper; sampled, not a proof): from m = {self.m} i.i.d. initial states "
            f"drawn from {self.distribution} (seed {self.seed}), {self.successes} closed-loop trajectories of "
            f"{self.steps} steps satisfied the state and input constraints at every step, V(x_(k+1)) < V(x_k) at "
            f"every step with |x_k|_inf >= {self.ball:g}, and ended in {self.terminal} "
            f"(sigma~ = {self.sigma_tilde:.6f}). "
            f"With confidence at least 1 - delta = 1 - {self.delta:g}, a trajectory from this distribution has all "
            f"these properties with probability at least {self.clopper_pearson_lower:.6f} (exact Clopper-Pearson) "
            f"and at least {self.hoeffding_lower:.6f} (Hoeffding, as in the paper). Failures by cause: {causes}.")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["statement"] = self.statement()
        return d


def _distribution(problem: ControlProblem, distribution, box, level) -> tuple[InitialStates | None, str]:
    if isinstance(distribution, InitialStates):
        return distribution, type(distribution).__name__
    if distribution == "training":
        return problem.initial_states, f"the training distribution ({type(problem.initial_states).__name__})"
    b = box if box is not None else problem.state_set
    if not isinstance(b, Box) or not bool(torch.isfinite(b.lower).all() and torch.isfinite(b.upper).all()):
        raise ValueError("distribution 'box' / 'sublevel' needs a finite box (state constraints or box=)")
    desc = "the uniform distribution on the box " + ", ".join(
        f"[{lo:g}, {hi:g}]" for lo, hi in zip(b.lower.tolist(), b.upper.tolist(), strict=True))
    if distribution == "box":
        return UniformStates(b.lower, b.upper), desc
    if distribution == "sublevel":
        if level is None or not level > 0:
            raise ValueError("distribution 'sublevel' needs level > 0 (e.g. the verified level c)")
        return None, f"the uniform distribution on {{V <= {level:g}}} within that box"
    raise ValueError(f"distribution: expected 'box', 'training', 'sublevel' or an InitialStates, got {distribution!r}")


def _sublevel_sample(box: Box, lyapunov, level: float, n: int, gen: torch.Generator, dtype) -> torch.Tensor:
    out, have, tries = [], 0, 0
    lo, hi = box.lower.to(dtype), box.upper.to(dtype)
    while have < n:
        x = lo + (hi - lo) * torch.rand(max(4 * (n - have), 4096), lo.numel(), generator=gen, dtype=dtype)
        with torch.no_grad():
            x = x[lyapunov(x) <= level]
        out.append(x)
        have += x.shape[0]
        tries += 1
        if tries > 1000:
            raise ValueError(f"distribution 'sublevel': {{V <= {level:g}}} is too small to sample by rejection")
    return torch.cat(out)[:n]


def statistical_certificate(
    problem: ControlProblem,
    policy: torch.nn.Module,
    lyapunov: torch.nn.Module,
    *,
    m: int = 100_000,
    delta: float = 1e-6,
    steps: int = 50,
    distribution="box",
    box: Box | None = None,
    level: float | None = None,
    seed: int = 20240617,
    ball: float | None = None,
    terminal: Box | str | None = "problem",
    batch_size: int = 8192,
    failing_examples: int = 5,
    device: str | torch.device | None = None,
) -> StatisticalCertificate:
    """Theorem 1 of the paper on ``m`` fresh closed-loop rollouts.

    Parameters
    ----------
    problem, policy, lyapunov
    m : int, keyword-only
        Number of i.i.d. initial states (``>= 1``).
    delta : float, keyword-only
        Confidence parameter in ``(0, 1)``.
    steps : int, keyword-only
        Rollout length ``T``.
    distribution : {"box", "training", "sublevel"} or InitialStates, keyword-only
        Uniform on ``box`` (default: the state box), the problem's training distribution
        (with a fresh seed), or uniform on ``{V <= level}`` inside the box.
    seed : int, keyword-only
        Seed of the samples; pick one never used for training.
    ball : float, optional, keyword-only
        The decrease is required at steps with ``|x_k|_inf >= ball``; default as in the formal
        certificate, 1 % of the smallest half-width of the state box.
    terminal : Box, "problem" or None, keyword-only
        Terminal set required at step ``T``; ``"problem"`` uses the problem's terminal set
        and, without one, the ball ``|x|_inf <= ball``; ``None`` drops the requirement.
    batch_size : int, keyword-only
        Trajectories rolled out together.
    device : str or torch.device, optional, keyword-only
        Roll out on this device (copies of the plant and the networks; e.g. ``"cuda"``); the
        samples are drawn on the CPU from ``seed`` as without it, so the states are the same.

    Returns
    -------
    StatisticalCertificate
    """
    _check(m, delta)
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps: expected an integer >= 1, got {steps!r}")
    if ball is None:
        sb = problem.state_set
        half = 0.5 * (sb.upper - sb.lower) if isinstance(sb, Box) else torch.ones(problem.nx)
        ball = 0.01 * float(half.min()) if bool(torch.isfinite(half).all()) else 0.01
    dist, desc = _distribution(problem, distribution, box, level)
    if terminal == "problem":
        terminal = problem.terminal_set if problem.terminal_set is not None else Box.symmetric(ball, problem.nx)
    term_desc = "no terminal requirement" if terminal is None else (
        "the terminal box " + ", ".join(f"[{a:g}, {b:g}]" for a, b in zip(
            terminal.lower.tolist(), terminal.upper.tolist(), strict=True)) if isinstance(terminal, Box)
        else "the terminal set")
    sampler = lyapunov  # {V <= c} is sampled on the CPU, from the CPU generator
    if device is not None:
        problem, policy, lyapunov = on_device(problem, policy, lyapunov, device)
    dev = next(iter(policy.parameters())).device
    gen = torch.Generator().manual_seed(int(seed))
    counts = dict.fromkeys((*CAUSES, "any"), 0)
    examples: list = []
    plant = problem.plant
    dtype = next(iter(policy.parameters())).dtype
    t0 = time.perf_counter()
    done = 0
    with torch.no_grad():
        while done < m:
            b = min(batch_size, m - done)
            if dist is None:
                region = box if box is not None else problem.state_set
                x0 = _sublevel_sample(region, sampler, float(level), b, gen, dtype)
            else:
                x0 = dist.sample(b, generator=gen)
            x0 = x0.to(dtype)
            traj = closed_loop(plant, policy, x0.to(dev), steps)
            X, U = traj.x, traj.u
            nx = X.shape[-1]
            flat = X.reshape(-1, nx)
            # Chunks that stay in cache: several times faster than one pass over all the states.
            Vk = torch.cat([lyapunov(flat[i:i + _V_CHUNK]) for i in range(0, flat.shape[0], _V_CHUNK)])
            Vk = Vk.reshape(b, steps + 1)
            bad = {
                "state": ~problem.state_set.contains(X).all(1),
                "input": ~problem.input_set.contains(U).all(1),
                "decrease": ((Vk[:, 1:] >= Vk[:, :-1]) & (X[:, :-1].abs().amax(-1) >= ball)).any(1),
                "terminal": (~terminal.contains(X[:, -1]) if terminal is not None
                             else torch.zeros(b, dtype=torch.bool, device=dev)),
            }
            anyb = bad["state"] | bad["input"] | bad["decrease"] | bad["terminal"]
            for k, v in bad.items():
                counts[k] += int(v.sum())
            counts["any"] += int(anyb.sum())
            for i in torch.nonzero(anyb.cpu()).flatten()[: max(0, failing_examples - len(examples))].tolist():
                examples.append((tuple(x0[i].tolist()), tuple(k for k in CAUSES if bool(bad[k][i]))))
            done += b
    seconds = time.perf_counter() - t0
    succ = m - counts["any"]
    return StatisticalCertificate(
        m=int(m), delta=float(delta), steps=steps, distribution=desc, seed=int(seed), ball=float(ball),
        terminal=term_desc, successes=succ, sigma_tilde=succ / m, hoeffding_lower=hoeffding_lower(succ, m, delta),
        clopper_pearson_lower=clopper_pearson_lower(succ, m, delta), failures=counts,
        failing_states=tuple(examples), seconds=seconds, steps_per_second=m * steps / seconds,
        dtype=str(dtype).replace("torch.", ""))
