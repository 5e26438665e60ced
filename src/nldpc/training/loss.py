"""The NLDPC loss (paper eq. DPC), term by term.

For ``m`` initial states and a rollout of ``T`` steps::

    L = 1/(mT) sum_i [ sum_k l(x_k, u_k) + x_T' P x_T ]          (objective)
      + Q_V * mean_{i,k} ReLU(V(F(x_k)) - (1 - alpha) V(x_k))      (Lyapunov decrease)
        [or, with decrease_penalty = "relative", that excess divided by V(x_k), for
         ||x_k|| >= decrease_ball]
      + Q_h * mean_{i,k} ||ReLU(h(x_k))||_2,  k = 1..T             (state constraints)
      + Q_g * mean_{i,k} ||ReLU(g(u_k))||_2,  k = 0..T-1           (input constraints)
      + Q_f * mean_i ||ReLU(h_f(x_T))||_2                          (terminal set)
      + Q_local * ReLU(e(M, P) + margin)                          (local Lyapunov condition)
      + Q_tangent * ||J - K||_F^2 / ||K||_F^2                     (the policy's tangent at 0)

The last two terms are the Lyapunov condition on the closed loop's linearization at the
equilibrium and the policy's Jacobian there against its LQR base gain
(:mod:`nldpc.training.local_lyapunov`); they do not depend on the batch.

The decrease penalty is always taken on the closed-loop map ``F(x) = f(x, [pi(x)]_0)``
at the visited states: for a closed-loop rollout ``F(x_k) = x_{k+1}``; for the paper's
open-loop rollout ``F`` is evaluated separately, since the certificate is about ``F``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from ..nn.lyapunov import QuadraticLyapunov
from ..problem import ControlProblem
from ..rollout import Trajectory, closed_loop, open_loop

__all__ = ["LossTerms", "nldpc_loss", "decrease_penalty", "trajectory_decrease_penalty", "ROLLOUTS"]

ROLLOUTS = ("closed_loop", "open_loop")


@dataclass(frozen=True)
class LossTerms:
    """Every term of the loss as a 0-d tensor; ``total`` is their weighted sum."""

    total: torch.Tensor
    objective: torch.Tensor
    lyapunov: torch.Tensor
    state: torch.Tensor
    input: torch.Tensor
    terminal: torch.Tensor
    local: torch.Tensor
    tangent: torch.Tensor

    def items(self) -> dict[str, float]:
        """Plain floats by term name, for logs."""
        return {f.name: float(getattr(self, f.name).detach()) for f in fields(self)}

    def first_nonfinite(self) -> str | None:
        """Name of the first non-finite term, or ``None`` (components before ``total``)."""
        for f in (*fields(self)[1:], fields(self)[0]):
            if not torch.isfinite(getattr(self, f.name)).all():
                return f.name
        return None


def decrease_penalty(
    problem: ControlProblem, v_now: torch.Tensor, v_next: torch.Tensor, x_now: torch.Tensor
) -> torch.Tensor:
    """Mean Lyapunov decrease penalty over visited states.

    Parameters
    ----------
    problem : ControlProblem
        Supplies ``decrease_rate``, ``decrease_penalty`` and ``decrease_ball``.
    v_now, v_next : Tensor, shape (...)
        ``V(x_k)`` and ``V(F(x_k))``.
    x_now : Tensor, shape (..., nx)
        The states ``x_k``.

    Returns
    -------
    Tensor, 0-d
    """
    excess = torch.relu(v_next - (1.0 - problem.decrease_rate) * v_now)
    if problem.decrease_penalty == "absolute":
        return excess.mean()
    # Relative: scale-free, so it cannot be lowered by shrinking V, and small states count
    # as much as large ones. States inside the ball are left out, as in the certificate.
    outside = x_now.norm(dim=-1) >= problem.decrease_ball
    ratio = excess / torch.where(outside, v_now, torch.ones_like(v_now))
    return torch.where(outside, ratio, torch.zeros_like(ratio)).mean()


def trajectory_decrease_penalty(problem: ControlProblem, lyapunov: torch.nn.Module,
                                x: torch.Tensor, *, thin_after: int = 0, thin_every: int = 1) -> torch.Tensor:
    """:func:`decrease_penalty` along closed-loop trajectories, ``V`` evaluated only where it counts.

    With the relative penalty a pair ``(x_k, x_{k+1})`` with ``||x_k|| < decrease_ball`` contributes
    exactly 0, so ``V`` is evaluated only at the ``x_k`` outside the ball and their successors
    when those are at most nine tenths of the states (half for a :class:`~nldpc.QuadraticLyapunov`,
    cheaper per state than the gather; on a converged trajectory most states lie inside it:
    58 % on the double integrator's ``V`` phase); the mean is still over every pair. The value is that of
    ``decrease_penalty(problem, V(x[:, :-1]), V(x[:, 1:]), x[:, :-1])``.

    Parameters
    ----------
    problem : ControlProblem
    lyapunov : torch.nn.Module
        ``V: (batch, nx) -> (batch,)``.
    x : Tensor, shape (m, T + 1, nx)
        Trajectories with ``x[:, k + 1] = F(x[:, k])``.
    thin_after, thin_every : int, keyword-only
        With ``thin_every = s > 1`` and ``1 <= thin_after = h < T``, the pairs from step ``h`` on
        are kept every ``s``-th (``k = h, h + s, ...``), each standing for the ``T - h`` tail
        pairs in the mean: ``(h P_head + (T - h) P_tail) / T``, with ``P_head`` the penalty of
        the first ``h`` pairs and ``P_tail`` the mean over the kept tail pairs. A slowly
        converging tail (the cart-pole's 200 steps) then costs ``V`` evaluations of about
        ``(T - h) / s`` pairs instead of ``T - h``; ``thin_every = 1`` is every pair.

    Returns
    -------
    Tensor, 0-d
    """
    m, t1, nx = x.shape
    T = t1 - 1
    if thin_every > 1 and 1 <= thin_after < T:
        ks = torch.arange(thin_after, T, thin_every, device=x.device)
        tail = torch.stack([x[:, ks], x[:, ks + 1]], dim=2).reshape(-1, 2, nx)  # each kept pair a trajectory
        head = trajectory_decrease_penalty(problem, lyapunov, x[:, :thin_after + 1])
        return (thin_after * head + (T - thin_after) * trajectory_decrease_penalty(problem, lyapunov, tail)) / T

    def everywhere() -> torch.Tensor:
        v = lyapunov(x.reshape(-1, nx)).reshape(m, t1)
        return decrease_penalty(problem, v[:, :-1], v[:, 1:], x[:, :-1])

    if problem.decrease_penalty == "absolute":  # every pair counts
        return everywhere()
    outside = x[:, :-1].norm(dim=-1) >= problem.decrease_ball
    need = torch.zeros((m, t1), dtype=torch.bool, device=x.device)
    need[:, :-1] = outside
    need[:, 1:] |= outside
    # A quadratic V costs less per state than the gather and scatter (PVTOL's, 57 % needed): the
    # gather only below half the states. A network's cost is its layers': the gather pays from
    # a tenth saved (DI seed 5's ICNN V phase at 52.5 % needed: 47 ms a step against 94 ms).
    if int(need.sum()) > (0.5 if isinstance(lyapunov, QuadraticLyapunov) else 0.9) * need.numel():
        return everywhere()
    if not need.any():  # every state in the ball: the penalty is 0, still a function of V's weights
        need[0, 0] = True
    vals = lyapunov(x[need])
    v = vals.new_zeros((m, t1)).masked_scatter(need, vals)  # 0 where no pair reads it
    return decrease_penalty(problem, v[:, :-1], v[:, 1:], x[:, :-1])


def nldpc_loss(
    problem: ControlProblem,
    policy: torch.nn.Module,
    lyapunov: torch.nn.Module,
    x0: torch.Tensor,
    *,
    rollout: str = "open_loop",
    steps: int | None = None,
    cost_rows: int | None = None,
) -> tuple[LossTerms, Trajectory]:
    """Evaluate the loss on a batch of initial states.

    Parameters
    ----------
    problem : ControlProblem
    policy : MLPPolicy
    lyapunov : torch.nn.Module
        ``V: (batch, nx) -> (batch,)``.
    x0 : Tensor, shape (m, nx)
    rollout : {"open_loop", "closed_loop"}, keyword-only
    steps : int, optional, keyword-only
        Closed-loop rollout length ``T``; defaults to the horizon. Open loop always uses ``N``.
    cost_rows : int, optional, keyword-only
        Only the first ``cost_rows`` rows of ``x0`` enter the objective and the decrease penalty;
        every row enters the constraint penalties (the rows after them are states mined for the
        constraints, :mod:`nldpc.training.mining`). Default: all rows.

    Returns
    -------
    terms : LossTerms
    trajectory : Trajectory
    """
    plant = problem.plant
    nx = problem.nx
    m = x0.shape[0]
    if rollout == "closed_loop":
        traj = closed_loop(plant, policy, x0, steps or problem.horizon)
        # F(x_k) = x_{k+1}: one evaluation of V on all visited states serves both sides.
        v_all = lyapunov(traj.x.reshape(-1, nx)).reshape(traj.x.shape[:2])
        v_now, v_next = v_all[:, :-1], v_all[:, 1:]
    elif rollout == "open_loop":
        traj = open_loop(plant, policy, x0)
        flat = traj.x[:, :-1].reshape(-1, nx)
        # F(x_0) = f(x_0, [pi(x_0)]_0) is x_1 of the rollout already; only x_1 .. x_{N-1} need
        # the policy again (none for N = 1, the paper's setting).
        f_flat = traj.x[:, 1:2]
        if traj.steps > 1:
            inner = traj.x[:, 1:-1].reshape(-1, nx)
            f_inner = plant.step(inner, policy.first_action(inner)).reshape(m, -1, nx)
            f_flat = torch.cat([f_flat, f_inner], 1)
        f_flat = f_flat.reshape(-1, nx)
        # V(x_k) and V(F(x_k)) in one batch: half the calls through the network.
        v_both = lyapunov(torch.cat([flat, f_flat]))
        v_now, v_next = v_both[: flat.shape[0]], v_both[flat.shape[0]:]
    else:
        raise ValueError(f"training.rollout: expected one of {ROLLOUTS}, got {rollout!r}")
    T = traj.steps
    r = m if cost_rows is None else int(cost_rows)
    if not 0 < r <= m:
        raise ValueError(f"nldpc_loss: cost_rows must be in 1..{m} (the batch), got {cost_rows}")

    stage = problem.stage_cost(traj.x[:r, :-1], traj.u[:r]).sum(1)
    if problem.terminal_cost is not None:
        xT = traj.x[:r, -1]
        stage = stage + ((xT @ problem.terminal_cost.to(xT)) * xT).sum(-1)
    objective = stage.sum() / (r * T)

    rows = v_now.shape[0] * r // m  # closed loop: (m, T) values; open loop: (m T,) flattened row-major
    lyap = decrease_penalty(problem, v_now[:rows], v_next[:rows],
                            traj.x[:, :-1].reshape(*v_now.shape, nx)[:rows])

    state = problem.state_set.violation(traj.x[:, 1:]).mean()
    inp = problem.input_set.violation(traj.u).mean()
    if problem.terminal_set is not None:
        terminal = problem.terminal_set.violation(traj.x[:, -1]).mean()
    else:
        terminal = torch.zeros((), dtype=x0.dtype, device=x0.device)

    if problem.Q_local > 0:
        from .local_lyapunov import local_lyapunov_penalty

        local = local_lyapunov_penalty(problem, policy, lyapunov).to(dtype=x0.dtype, device=x0.device)
    else:
        local = torch.zeros((), dtype=x0.dtype, device=x0.device)
    if problem.Q_tangent > 0:
        from .local_lyapunov import tangent_penalty

        tangent = tangent_penalty(problem, policy).to(dtype=x0.dtype, device=x0.device)
    else:
        tangent = torch.zeros((), dtype=x0.dtype, device=x0.device)

    total = (
        objective
        + problem.Q_V * lyap
        + problem.Q_h * state
        + problem.Q_g * inp
        + problem.Q_terminal * terminal
        + problem.Q_local * local
        + problem.Q_tangent * tangent
    )
    return LossTerms(total, objective, lyap, state, inp, terminal, local, tangent), traj
