"""The Lyapunov condition at the equilibrium, as a differentiable training penalty.

Near the equilibrium (the origin of the deviation coordinates training works in) the closed
loop is ``x+ = M x + o(|x|)`` with ``M = A + B J``: ``A, B`` the plant's Jacobians at
``(x_e, u_e)`` (:meth:`~nldpc.plants.base.Plant.linearization`, the origin of the shifted model)
and ``J = d[pi(x)]_0/dx (0)`` the policy's. A ``V`` with ``V(x) = x' P x + o(|x|^2)`` decreases
on every direction near the origin iff ``M' P M - P < 0``; a local certificate
(:mod:`nldpc.certificates.local_roa`) needs it with a margin. Trajectories never show ``V`` that
condition (the decrease penalty leaves out the ball around the origin), so it is added as

    Q_local * [ ReLU(e(M, P) + margin) + ReLU(rho(M)^2 - (1 - margin)) ]
    e(M, P) = lambda_max(P^-1/2 (M' P M - P) P^-1/2) = ||L' M L^-T||_2^2 - 1,  P = L L'

``e`` is the worst relative change of ``x' P x`` per step on the linearized loop (``e <= -margin``
iff ``M' P M <= (1 - margin) P``), scale-free as the relative decrease penalty is. The first
hinge shapes ``V`` only (``M`` enters it detached); the second asks of the policy what no ``V``
can give, a spectral radius ``rho(M) <= sqrt(1 - margin)`` (differentiable through ``J``, the
policy's Jacobian at the origin by autograd), and is zero for a policy that has it. Together they
are what a local certificate needs: ``rho(M)^2 < 1 - margin`` iff some ``P`` has ``e < -margin``.
Letting the first hinge bend the policy too would push it towards contracting in whatever
``P`` the first epochs have (``P = I`` at the start), against the control objective.
``P``, the local quadratic form of ``V``:

* :class:`~nldpc.nn.lyapunov.QuadraticLyapunov`: its ``P``;
* :class:`~nldpc.nn.lyapunov.ICNNLyapunov` with ``offset = "tangent"``: half its Hessian at 0,
  ``eps I + R'R + (1/2) Hess g(0)`` with the ReLU output (``g(x) - g(0) - grad g(0)' x >= 0``, so the
  output ReLU is the identity on it), ``eps I + R'R`` with the smoothed ReLU output (``O(|x|^4)``),
  ``R`` the learned quadratic term (``quadratic_rank``; none: ``R = 0``).
  For piecewise-linear hidden units (ReLU, leaky ReLU) ``Hess g(0) = 0``: without ``R`` the local
  form is ``eps |x|^2`` whatever the weights, and the term constrains the policy alone (``|M|_2 < 1``);
* an ICNN with ``offset = "value"`` is refused: it is ``ReLU(grad g(0)' x) + ...`` near 0,
  not differentiable there, and has no local quadratic form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..lqr import discrete_lyapunov
from ..nn.lyapunov import ICNNLyapunov, QuadraticLyapunov, top_factor

__all__ = ["LocalLyapunov", "local_form", "closed_loop_matrix", "policy_jacobian", "tangent_penalty", "local_excess",
           "local_lyapunov_penalty",
           "local_lyapunov_check", "feasible_start", "quadratic_start"]


def local_form(lyapunov: torch.nn.Module) -> torch.Tensor:
    """``P`` with ``V(x) = x' P x + o(|x|^2)`` at the origin, float64, shape ``(nx, nx)``.

    Differentiable in ``V``'s parameters when grad mode is on.

    Raises
    ------
    ValueError
        For an ICNN with ``offset = "value"`` or a ``V`` of another type.
    """
    if isinstance(lyapunov, QuadraticLyapunov):
        return lyapunov.P.double()
    if not isinstance(lyapunov, ICNNLyapunov):
        raise ValueError(f"the local Lyapunov term needs a QuadraticLyapunov or an ICNNLyapunov, "
                         f"got {type(lyapunov).__name__}")
    if lyapunov.offset != "tangent":
        raise ValueError("the local Lyapunov term needs lyapunov.offset = 'tangent' for an ICNN: with 'value', "
                         "V = ReLU(grad g(0)' x) + ... near the origin has no local quadratic form")
    nx = lyapunov.nx
    p = next(lyapunov.parameters())
    eye = torch.eye(nx, dtype=torch.float64, device=p.device)
    P = lyapunov.eps * eye
    if lyapunov.R is not None:
        R = lyapunov.R.double()
        P = P + R.T @ R
    # ReHU(h) = h^2 / 2d with h = O(|x|^2): no curvature; piecewise-linear g: Hess g(0) = 0 exactly.
    if lyapunov.activation_name in ("smooth_relu", "relu", "leaky_relu"):
        return P
    outer = torch.is_grad_enabled()
    with torch.enable_grad():
        H = torch.autograd.functional.hessian(lambda x: lyapunov.g_layers(x[None])[0],
                                              torch.zeros(nx, dtype=p.dtype, device=p.device),
                                              create_graph=outer)
    H = H.double()
    return P + 0.25 * (H + H.T)


def closed_loop_matrix(problem, policy: torch.nn.Module) -> torch.Tensor:
    """``M = A + B d[pi(x)]_0/dx (0)``, float64, shape ``(nx, nx)``; differentiable in the policy.

    ``A, B`` are ``problem.plant.linearization()`` (the Jacobians at the equilibrium of the
    deviation coordinates), computed once per problem.
    """
    A, B = problem.local_linearization
    J = policy_jacobian(problem, policy)
    return A.to(J.device) + B.to(J.device) @ J.double()


def tangent_penalty(problem, policy: torch.nn.Module) -> torch.Tensor:
    """``||J - K||_F^2 / ||K||_F^2``: the policy's Jacobian at the origin against its LQR base gain; 0-d float64.

    ``J = d[pi(x)]_0/dx (0)`` (:func:`policy_jacobian`, differentiable in the policy) and ``K`` the
    first gain of the policy's base (``policy.base_gains[0]``, the LQR gain). Why: near the
    equilibrium no constraint is active, and there the constrained optimum (MPC with the DARE
    terminal cost) is the LQR law, so the policy should have its tangent. Trajectories do not hold
    it: states of size ``1e-3`` cost nothing in the loss, and on the nonlinear PVTOL one run in
    three let the residual network's gain at the origin drift (spectral radius of the linearized
    loop 0.945 against the LQR's 0.819; its states converged too slowly to reach the 0.01 ball).

    Raises
    ------
    ValueError
        If the policy has no base gains (``policy.base = "none"``) or they are all 0.
    """
    K = getattr(policy, "base_gains", None)
    if K is None:
        raise ValueError("objective.Q_tangent: the policy has no LQR base (policy.base = 'lqr' is needed)")
    K0 = K[0].double()
    scale = float((K0 * K0).sum())
    if scale == 0:
        raise ValueError("objective.Q_tangent: the policy's base gain is 0")
    J = policy_jacobian(problem, policy).double()
    return ((J - K0.to(J.device)) ** 2).sum() / scale


def policy_jacobian(problem, policy: torch.nn.Module) -> torch.Tensor:
    """``d[pi(x)]_0/dx`` at the origin, shape ``(nu, nx)`` in the policy's dtype; differentiable in the policy."""
    nx, nu = problem.nx, problem.nu
    p = next(policy.parameters(), None)
    dtype = p.dtype if p is not None else torch.get_default_dtype()
    outer = torch.is_grad_enabled()
    with torch.enable_grad():
        x0 = torch.zeros(1, nx, dtype=dtype, device=None if p is None else p.device, requires_grad=True)
        u = policy.first_action(x0)[0]
        rows = [torch.autograd.grad(u[j], x0, create_graph=outer, retain_graph=True, allow_unused=True)[0]
                for j in range(nu)]
    return torch.stack([torch.zeros(nx, dtype=dtype, device=x0.device) if r is None else r[0] for r in rows])


def local_excess(M: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    """``lambda_max(P^-1/2 (M' P M - P) P^-1/2) = ||L' M L^-T||_2^2 - 1`` with ``P = L L'``; 0-d.

    Parameters
    ----------
    M, P : Tensor, shape (nx, nx)
        ``P`` symmetric positive definite.
    """
    L = torch.linalg.cholesky(0.5 * (P + P.T))
    Nt = torch.linalg.solve_triangular(L, (L.T @ M).T, upper=False)  # (L' M L^-T)'
    return torch.linalg.eigvalsh(Nt @ Nt.T).max() - 1.0


def local_lyapunov_penalty(problem, policy: torch.nn.Module, lyapunov: torch.nn.Module, *,
                           margin: float | None = None, M: torch.Tensor | None = None) -> torch.Tensor:
    """``ReLU(e(M, P) + margin) + ReLU(rho(M)^2 - 1 + margin)`` (module docstring), 0-d float64.

    The second hinge is left out when ``M`` carries no gradient (a frozen policy: no ``V`` can
    change it).

    Parameters
    ----------
    problem : ControlProblem
        Its plant's linearization; ``problem.local_margin`` unless ``margin`` is given.
    policy, lyapunov : torch.nn.Module
    margin : float, optional, keyword-only
    M : Tensor, shape (nx, nx), optional, keyword-only
        The closed-loop matrix, when the policy is fixed (computed once by the caller).
    """
    margin = problem.local_margin if margin is None else float(margin)
    M = closed_loop_matrix(problem, policy) if M is None else M
    out = torch.relu(local_excess(M.detach(), local_form(lyapunov)) + margin)
    if M.requires_grad:
        rho2 = torch.linalg.eigvals(M).abs().max() ** 2
        # Only when active: eigvals' backward is singular at repeated eigenvalues, even times 0.
        if float(rho2.detach()) > 1 - margin:
            out = out + (rho2 - (1 - margin))
    return out


@dataclass(frozen=True)
class LocalLyapunov:
    """The local condition of a trained pair.

    Attributes
    ----------
    lambda_max : float
        ``lambda_max(M' P M - P)`` (unnormalized; ``< 0`` iff the condition holds).
    excess : float
        ``e(M, P)``: the worst relative change of ``x' P x`` per step on the linearized loop.
    spectral_radius : float
        Of ``M`` (``< 1`` is necessary for any ``P``).
    """

    lambda_max: float
    excess: float
    spectral_radius: float

    def items(self) -> dict[str, float]:
        return {"local_lambda_max": self.lambda_max, "local_excess": self.excess,
                "local_spectral_radius": self.spectral_radius}


def local_lyapunov_check(problem, policy: torch.nn.Module, lyapunov: torch.nn.Module) -> LocalLyapunov:
    """:class:`LocalLyapunov` of ``policy`` and ``V`` (no gradient)."""
    with torch.no_grad():
        M = closed_loop_matrix(problem, policy)
        P = local_form(lyapunov)
        e = float(local_excess(M, P))
    Mn, Pn = M.cpu().numpy(), P.cpu().numpy()
    S = Mn.T @ Pn @ Mn - Pn
    return LocalLyapunov(float(np.linalg.eigvalsh(0.5 * (S + S.T)).max()), e,
                         float(np.abs(np.linalg.eigvals(Mn)).max()))


def feasible_start(problem, lyapunov: torch.nn.Module, M: torch.Tensor, *, tol: float = 1e-3) -> float:
    """Move a ``V`` whose local form ``P`` misses the local condition to ``P + mu P_m``, which meets it.

    ``P_m`` solves ``M_s' P_m M_s - P_m = -I`` for ``M_s = M / sqrt(1 - margin - tol)``, so
    ``M' P_m M <= (1 - margin - tol) P_m`` strictly, and the smallest ``mu`` (up to a factor 1.5,
    ``P_m`` scaled to ``P``'s trace) is taken: a conic combination, ``e(M, .) <= -margin - tol/2``.
    The ``V``-only phase starts from it, so that its hinge starts inactive and is touched only by
    small violations: a large active hinge (``P = I`` has ``e = 30`` on PVTOL) fills AdamW's
    second moments with gradients four orders above the decrease penalty's, and the fit of the
    decrease then stalls for thousands of epochs after the hinge is met.

    Applies to a learned quadratic ``V`` (``L`` is moved) and to an ICNN with a full-rank
    quadratic term (``quadratic_rank = nx``, tangent offset; ``R`` is moved so that ``R'R``
    gains ``mu P_m``, which adds ``mu x' P_m x`` to ``V`` everywhere).

    Returns
    -------
    float
        ``mu`` (0: ``V`` already met the condition, is neither of those, or no ``P`` can:
        ``rho(M)^2 >= 1 - margin - tol``).
    """
    quadratic = isinstance(lyapunov, QuadraticLyapunov) and lyapunov.L is not None
    icnn = (isinstance(lyapunov, ICNNLyapunov) and lyapunov.offset == "tangent" and lyapunov.R is not None
            and lyapunov.R.shape[0] == lyapunov.nx)
    if not (quadratic or icnn):
        return 0.0
    margin = problem.local_margin
    Mn = M.detach().cpu().double().numpy()
    with torch.no_grad():
        P = local_form(lyapunov).cpu().numpy()

    def e(Q: np.ndarray) -> float:
        return float(local_excess(torch.as_tensor(Mn), torch.as_tensor(Q)))

    if e(P) + margin + tol / 2 <= 0:
        return 0.0
    Ms = Mn / np.sqrt(1.0 - margin - tol)
    if not np.abs(np.linalg.eigvals(Ms)).max() < 1:
        return 0.0
    Pm = discrete_lyapunov(Ms, np.eye(Mn.shape[0]))
    Pm = Pm * (np.trace(P) / np.trace(Pm))
    mu = 1e-3
    while e(P + mu * Pm) + margin + tol / 2 > 0:
        mu *= 1.5
        if mu > 1e9:  # pragma: no cover - P_m alone meets it by tol
            return 0.0
    with torch.no_grad():
        if quadratic:
            Pn = P + mu * Pm - lyapunov.eps * np.eye(Mn.shape[0])
            lyapunov.L.copy_(torch.as_tensor(np.linalg.cholesky(Pn), dtype=lyapunov.L.dtype))
        else:
            R = lyapunov.R.detach().double().cpu().numpy()
            G = R.T @ R + mu * Pm
            # R_new' R_new = G: the transposed Cholesky factor.
            lyapunov.R.copy_(torch.as_tensor(np.linalg.cholesky(0.5 * (G + G.T)).T, dtype=lyapunov.R.dtype))
    return float(mu)


def quadratic_start(problem, lyapunov: torch.nn.Module, M: torch.Tensor, states: torch.Tensor, *,
                    tol: float = 1e-3, fraction: float = 0.1) -> bool:
    """Start an ICNN's all-zero quadratic term at a Lyapunov matrix of the frozen policy's linearized loop.

    With ``lyapunov.quadratic_init = "zero"`` the term ``||R x||^2`` is 0 through the joint phase
    (``R = 0`` is a stationary point: its gradient ``2 R x x'`` vanishes), so it does not shape
    the policy there: started at ``diag(1 / s^2)`` it pushed PVTOL's policy to contract that norm
    (cost 1.098 of the optimum against 1.014), at the LQR's cost-to-go the double integrator's
    saturated policy (cost 4.96). At the start of the ``V`` phase ``R`` (``r`` rows) is set to the
    ``r`` largest eigenpairs of ``P_m`` scaled so that the mean of ``x' R'R x`` over
    ``states (m, nx)`` is ``fraction`` times the mean of ``V`` there, ``P_m`` solving
    ``M_s' P_m M_s - P_m = -I`` for ``M_s = M / sqrt(1 - margin - tol)``: ``x' R'R x``
    decreases by the local margin on the linearized loop and leaves the far states to the ICNN
    part (normalised to the mean of ``V`` itself, the double integrator's ``V`` decreased along
    88.4 % of the held-out trajectories: a quadratic cannot decrease along its saturated
    transients).

    Returns
    -------
    bool
        Whether ``R`` was set (not for another ``V``, a non-zero ``R``, or ``rho(M_s) >= 1``).
    """
    if not (isinstance(lyapunov, ICNNLyapunov) and lyapunov.R is not None) or bool((lyapunov.R != 0).any()):
        return False
    Ms = M.detach().cpu().double().numpy() / np.sqrt(1.0 - problem.local_margin - tol)
    if not np.abs(np.linalg.eigvals(Ms)).max() < 1:
        return False
    Pm = discrete_lyapunov(Ms, np.eye(Ms.shape[0]))
    X = states.detach().cpu().double().numpy()
    with torch.no_grad():
        v = float(lyapunov(states.to(lyapunov.R)).double().mean())
    Pm = Pm * (fraction * v / float(np.mean(np.einsum("bi,ij,bj->b", X, Pm, X))))
    with torch.no_grad():
        lyapunov.R.copy_(top_factor(0.5 * (Pm + Pm.T), Pm.shape[0], lyapunov.R.shape[0]))
    return True
