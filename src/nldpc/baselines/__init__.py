"""Numerical baselines: exact optimal costs, clipped LQR, linear MPC, nonlinear MPC (SQP).

Everything here imports with numpy alone; the solvers (``clarabel``, ``osqp``,
``scipy``) are the optional ``baselines`` extra and are imported only when a
baseline is built: ``pip install 'nldpc[baselines]'``.
"""

from .lqr import ClippedLQR
from .mpc import LinearMPC
from .nmpc import NonlinearMPC
from .optimal import OptimalCosts, optimal_costs

__all__ = ["ClippedLQR", "LinearMPC", "NonlinearMPC", "OptimalCosts", "optimal_costs"]
