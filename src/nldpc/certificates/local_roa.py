"""A stand-alone local region of attraction of a nonlinear closed loop, from the Jacobian enclosure.

For a closed loop ``F(x) = f(x, pi(x))`` with ``F(0) = 0`` proven exactly, Lipschitz and
piecewise smooth on a box ``N = {|x_i| <= h_i}`` around the origin (smooth ops, ReLU units,
clamps), ``g(t) = F(t x)`` is absolutely continuous for ``x`` in ``N`` (the segment ``[0, x]``
lies in ``N``), so ``F(x) = int_0^1 g'(t) dt`` with ``g'(t) = F'(t x; x) = J_t x`` for a ``J_t`` in
the interval enclosure ``[M]`` of the closed loop's (generalized) Jacobian over ``N``
(:func:`~nldpc.certificates.local_nonlinear.closed_loop_jacobian_enclosure` with ``kinks=True``:
a kink's slope is enclosed by the interval of its one-sided slopes). ``{M x : M in [M]}`` is
convex and compact, so the average is in it: ``F(x) = M_x x`` with ``M_x`` in ``[M]``. If every member
``M`` of that enclosure satisfies ``M' P M - P <= -mu I`` with ``mu > 0``
(:func:`~nldpc.certificates.local._robust_decrease`, explicit rounding-error bounds), then
``V(x) = x' P x`` satisfies ``V(F(x)) <= V(x) - mu |x|^2`` on ``N``, and every sublevel set
``S = {x' P x <= beta}`` inside ``N`` is forward invariant, and every trajectory from ``S``
converges to the origin exponentially. ``S`` lies in ``N`` when ``beta (P^-1)_ii <= h_i^2`` (the
largest ``|x_i|`` on ``S`` is ``sqrt(beta (P^-1)_ii)``), with ``(P^-1)_ii`` bounded from above
rigorously (a residual bound of the computed inverse). ``N`` lies in the state box and the
input enclosure over ``N`` in the input box (or the policy's saturation box does), so ``S``
satisfies the constraints too. No branch and bound is needed: one enclosure per test.

:func:`local_roa` scales ``N`` with the ellipsoid's own axes, ``h = s w`` with
``w_i >= sqrt((P^-1)_ii)``, and searches the largest ``s`` that passes (halving from the largest
``s`` allowed by the state box, then bisection), for one ``P``; :func:`local_roa_candidates`
runs it for several ``P`` (the learned quadratic ``V``, the LQR/DARE ``P``, Lyapunov ``P`` of the
Jacobian at the origin) and orders them by volume. What is proven: the set ``S`` and the matrix
``P`` as recorded, for the real-arithmetic closed loop with the stored weights and the traced
step (the same model as :func:`~nldpc.certificates.verify_region`).
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from ..lqr import discrete_lyapunov
from .bounds import ROUND, down, gamma, up
from .eigen import lambda_max_upper
from .jacobian import NotDifferentiable, step_jacobian
from .local import _inverse_diagonal_upper, _robust_decrease
from .local_nonlinear import closed_loop_jacobian_enclosure
from .networks import QuadraticModel, UnsupportedModelError, cross_check, probe_states

__all__ = ["LocalROA", "local_roa", "local_roa_candidates"]

F64 = torch.float64


@dataclass(frozen=True)
class LocalROA:
    """A verified (or refused) local region of attraction ``S = {x' P x <= beta}``.

    Attributes
    ----------
    name : str
        Which ``P`` (e.g. ``"learned QuadraticLyapunov"``).
    verified : bool
        ``S`` is proven forward invariant, inside the constraints, with every trajectory from it
        converging to the origin (the ball closed: convergence to 0 itself).
    reason : str
        Why not, or a summary.
    P : tuple of tuple of float
        The matrix (symmetric, as used in the proof).
    beta : float
        The level of ``S`` (0 when not verified).
    half_widths : tuple of float
        The box ``N = {|x_i| <= h_i}`` of the Jacobian enclosure; ``S`` lies inside it.
    mu : float
        Proven decrease ``V(F(x)) - V(x) <= -mu |x|^2`` on ``N``.
    box : float
        The largest ``b`` with the cube ``|x_i| <= b`` inside ``S`` (rounded down).
    volume : float
        Volume of ``S`` (computed in floating point, for comparison only).
    spectral_radius : float
        Of the centre of the Jacobian enclosure over ``N``.
    enclosures : int
        Jacobian enclosures computed by the search.
    seconds : float
    """

    name: str
    verified: bool
    reason: str
    P: tuple = ()
    beta: float = 0.0
    half_widths: tuple = ()
    mu: float = float("nan")
    box: float = 0.0
    volume: float = 0.0
    spectral_radius: float = float("nan")
    enclosures: int = 0
    seconds: float = 0.0
    kind: str = "local_roa"

    def statement(self) -> str:
        """What is proven, in words."""
        if not self.verified:
            return f"local ROA ({self.name}): not verified: {self.reason}"
        h = ", ".join(f"{v:.4g}" for v in self.half_widths)
        return (f"local ROA ({self.name}): S = {{x' P x <= {self.beta:.6g}}} is verified, ball closed: F(0) = 0 "
                f"is proven exactly, on the box |x_i| <= ({h}) every matrix of the interval enclosure of the "
                f"closed loop's (generalized) Jacobian satisfies M' P M - P <= -{self.mu:.3g} I, so x' P x strictly "
                f"decreases there (mean-value theorem) and S, inside that box and the constraints, is forward "
                f"invariant with every trajectory from S converging to the origin. S contains the box "
                f"|x_i| <= {self.box:.4g}. This is a local certificate with its own V = x' P x, not a level of "
                f"the main certificate's V.")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["P"] = [list(r) for r in self.P]
        d["half_widths"] = list(self.half_widths)
        d["statement"] = self.statement()
        return d


def _zero_fixed(cl) -> str | None:
    """Why ``F(0) = 0`` is not proven exactly (``None`` when it is)."""
    pol = cl.policy
    if pol.offset is None and any(float(b.abs().max()) > 0 for _, b in pol.layers):
        return "pi(0) = 0 is not guaranteed: the policy has biases but no zero_at_origin"
    zx, zu = torch.zeros(cl.nx, dtype=F64), torch.zeros(pol.nu, dtype=F64)
    try:
        at0 = step_jacobian(cl.traced, zx, zx, zu, zu)
    except (NotDifferentiable, UnsupportedModelError) as exc:
        return f"the plant's step at the origin: {exc}"
    if not bool(((at0.value_lo == 0) & (at0.value_hi == 0)).all()):
        return "F(0) = 0 is not proven exactly (the step's value at 0 is only enclosed)"
    return None


def local_roa(cl, P, *, name: str = "x' P x", state_lower: torch.Tensor, state_upper: torch.Tensor,
              input_lower: torch.Tensor | None = None, input_upper: torch.Tensor | None = None,
              halvings: int = 40, bisections: int = 14) -> LocalROA:
    """The largest verified ``S = {x' P x <= beta}`` of the closed loop ``cl`` (see the module docstring).

    Parameters
    ----------
    cl : NonlinearClosedLoopModel
    P : array_like, shape (nx, nx)
        Symmetric positive definite.
    name : str, keyword-only
    state_lower, state_upper : Tensor, shape (nx,), keyword-only
        The state box; it must contain the origin in its interior.
    input_lower, input_upper : Tensor, shape (nu,), optional, keyword-only
        The input box (``None``: not checked, e.g. the policy's saturation lies inside it).
    halvings, bisections : int, keyword-only
        Work limits of the search for the scale ``s`` (each step one Jacobian enclosure).
    """
    t0 = time.perf_counter()
    n = cl.nx
    P = torch.as_tensor(np.asarray(P, dtype=float), dtype=F64)
    if tuple(P.shape) != (n, n):
        raise ValueError(f"P: expected shape ({n}, {n}), got {tuple(P.shape)}")
    P = 0.5 * (P + P.T)
    Pt = tuple(map(tuple, P.tolist()))

    def refuse(why: str, **kw) -> LocalROA:
        return LocalROA(name, False, why, P=Pt, seconds=time.perf_counter() - t0, **kw)

    why = _zero_fixed(cl)
    if why is not None:
        return refuse(why)
    if not float(lambda_max_upper(-P)) < 0:  # a proof that P is positive definite
        return refuse(f"P is not (provably) positive definite: eigenvalues {torch.linalg.eigvalsh(P).tolist()}")
    try:
        w = torch.sqrt(_inverse_diagonal_upper(P))
    except ValueError as exc:
        return refuse(str(exc))
    w = up(w * (1 + 4 * ROUND))
    room = torch.minimum(-state_lower.to(F64), state_upper.to(F64))
    if not bool((room > 0).all()):
        return refuse("the state box does not contain the origin in its interior")
    s_max = float(down((room / w).min() * (1 - 1e-9)))
    count = 0

    def test(s: float):
        nonlocal count
        count += 1
        h = up(s * w * (1 + 1e-12))  # below room (s <= s_max); sqrt(beta (P^-1)_ii) <= s w_i <= h_i for beta <= s^2
        try:
            Mc, Mr, ulo, uhi = closed_loop_jacobian_enclosure(cl, h, with_inputs=True, kinks=True)
        except NotDifferentiable as exc:
            return None, f"no generalized Jacobian enclosure on the box: {exc}"
        if not (bool(torch.isfinite(Mc).all()) and bool(torch.isfinite(Mr).all())):
            return None, "the Jacobian enclosure is not finite"
        if input_lower is not None and not bool((ulo >= input_lower.to(F64)).all()
                                                and (uhi <= input_upper.to(F64)).all()):
            return None, "the input enclosure leaves the input box"
        mu = _robust_decrease(Mc, Mr, P)
        if not mu > 0:
            return None, "the Jacobian enclosure is too wide for a robust decrease of x' P x (mu <= 0)"
        srad = float(np.abs(np.linalg.eigvals(Mc.numpy())).max())
        return (h, mu, srad), ""

    s, good = s_max, None
    res, why = test(s)
    if res is not None:
        good = (s, res)
    else:
        hi = s
        for _ in range(halvings):
            s *= 0.5
            res, why = test(s)
            if res is not None:
                good = (s, res)
                break
            hi = s
        if good is None:
            return refuse(f"no box around the origin passed ({why})", enclosures=count)
        lo = good[0]
        for _ in range(bisections):
            mid = 0.5 * (lo + hi)
            res, _ = test(mid)
            if res is not None:
                lo, good = mid, (mid, res)
            else:
                hi = mid
    s, (h, mu, srad) = good
    beta = float(down(torch.tensor(s * s * (1 - 1e-9), dtype=F64)))
    return LocalROA(name, True, "x' P x decreases on the box around S", P=Pt, beta=beta,
                    half_widths=tuple(h.tolist()), mu=mu, box=_box_inside(P, beta),
                    volume=_volume(P, beta), spectral_radius=srad, enclosures=count,
                    seconds=time.perf_counter() - t0)


def _box_inside(P: torch.Tensor, beta: float) -> float:
    """The largest ``b`` (rounded down) with ``|x_i| <= b`` inside ``{x' P x <= beta}``: the corners' maximum
    of ``s' P s`` (``n <= 12``; else ``sum |P_ij|``, an upper bound of it), rounded up."""
    n = P.shape[0]
    if n <= 12:
        corners = torch.tensor(list(itertools.product([-1.0, 1.0], repeat=n)), dtype=F64)
        c = float(((corners @ P) * corners).sum(1).max())
    else:
        c = float(P.abs().sum())
    c = float(up(torch.tensor(c * (1 + gamma(n * n + 2)), dtype=F64)))
    return float(down(torch.tensor(math.sqrt(beta / c) * (1 - 1e-12), dtype=F64)))


def _volume(P: torch.Tensor, beta: float) -> float:
    n = P.shape[0]
    logv = (0.5 * n) * math.log(math.pi) - math.lgamma(0.5 * n + 1) + 0.5 * n * math.log(beta) \
        - 0.5 * float(torch.linalg.slogdet(P).logabsdet)
    return math.exp(logv)


def local_roa_candidates(problem, policy, matrices: dict, *, seed: int = 0, halvings: int = 24,
                         bisections: int = 10) -> tuple[LocalROA, ...]:
    """:func:`local_roa` for each named ``P`` of ``matrices`` plus the discrete Lyapunov ``P`` of the Jacobian
    at the origin (``Q = I``), largest verified volume first.

    ``halvings``, ``bisections``: as :func:`local_roa`. The closed loop is the verifier's model of the
    run (``problem.plant``'s traced step, ``policy``), cross-checked against the real modules at probe
    states, as :func:`~nldpc.certificates.verify_region`.

    Raises
    ------
    UnsupportedModelError
        When the plant is linear (use the main certificate) or not modelled.
    """
    from .nonlinear import NonlinearClosedLoopModel, closed_loop_model
    from .verify import _boxes, _input_mode

    xlo, xhi, ulo, uhi = _boxes(problem)
    cl = closed_loop_model(problem.plant, policy)
    if not isinstance(cl, NonlinearClosedLoopModel):
        raise UnsupportedModelError("local_roa_candidates: the plant is linear (its main certificate closes the ball)")
    cross_check(cl, QuadraticModel.from_matrix(torch.eye(cl.nx, dtype=F64)), plant=problem.plant, policy=policy,
                states=probe_states(xlo, xhi, seed=seed))
    check_u = _input_mode(cl, ulo, uhi)[0]
    cands = dict(matrices)
    room = torch.minimum(-xlo, xhi)
    try:
        Mc, _ = closed_loop_jacobian_enclosure(cl, room * 1e-7)
        if float(np.abs(np.linalg.eigvals(Mc.numpy())).max()) < 1:
            cands.setdefault("Lyapunov P of the Jacobian at 0 (Q = I)", discrete_lyapunov(Mc.numpy(), np.eye(cl.nx)))
    except NotDifferentiable:
        pass
    uniq: dict = {}
    for name, P in cands.items():  # the same matrix under two names is tried once
        if not any(np.allclose(np.asarray(P, float), np.asarray(Q, float), rtol=1e-12, atol=0) for Q in uniq.values()):
            uniq[name] = P
    out = [local_roa(cl, P, name=name, state_lower=xlo, state_upper=xhi,
                     input_lower=None if check_u is None else ulo, input_upper=None if check_u is None else uhi,
                     halvings=halvings, bisections=bisections)
           for name, P in uniq.items()]
    return tuple(sorted(out, key=lambda r: (not r.verified, -r.volume)))
