"""The trained modules as float64 functions with sound bound propagation.

The verifier reasons about the **real-arithmetic function defined by the stored weights**
(float32 weights are exact in float64): the policy's first action, the linear plant
(within a stated relative radius, by default the float32 rounding of its matrices), and
the Lyapunov function. Constants the modules compute at run time (``net(0)`` for a policy
with ``zero_at_origin``, ``g(0)`` and ``grad g(0)`` of an ICNN, ``softplus(U_raw)``) are
enclosed in intervals, so the bounds hold whatever their exact values. Rounding of the
policy's own float32 evaluation on a device is not covered.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..lyapunov import ICNNLyapunov, QuadraticLyapunov
from ..plants import LinearPlant, Plant
from ..policy import MLPPolicy
from .bounds import ROUND, LinBounds, down, gamma, imatmul, interval_mul, quad_diff_upper, to_centre_radius, up
from .relax import Clamp, Monotone, ReLU, SmoothReLU, TanhSaturation, relax, scalar_function, square_lines

__all__ = ["PolicyModel", "ICNNModel", "QuadraticModel", "ClosedLoopModel", "lyapunov_model",
           "closed_loop_model", "UnsupportedModelError"]

F64 = torch.float64


class UnsupportedModelError(ValueError):
    """The policy, plant or Lyapunov function lacks the structure the verifier needs."""


def _point(x: torch.Tensor) -> LinBounds:
    """Zero-radius cells at the rows of ``x (M, n)``: bounds become rigorous enclosures."""
    x = x.to(F64)
    return LinBounds.cells(x, torch.zeros_like(x))


def _activate(z: LinBounds, fn: Monotone) -> LinBounds:
    lo, hi = z.concretize()
    return z.lines(*relax(fn, lo, hi))


def _act_name(module: torch.nn.Module) -> str:
    from ..activations import SmoothReLU as TorchSmoothReLU

    if isinstance(module, torch.nn.ReLU):
        return "relu"
    if isinstance(module, torch.nn.LeakyReLU):
        return "leaky_relu"
    if isinstance(module, TorchSmoothReLU):
        return "smooth_relu"
    if isinstance(module, torch.nn.Tanh):
        return "tanh"
    return type(module).__name__.lower()


@dataclass(frozen=True, eq=False)
class PolicyModel:
    """First action ``u0(x) = sat(net(x / s) - net(0) + K x)`` of an :class:`~nldpc.MLPPolicy`."""

    layers: tuple[tuple[torch.Tensor, torch.Tensor], ...]
    first_rad: torch.Tensor | None
    act: Monotone
    offset: tuple[torch.Tensor, torch.Tensor] | None
    K: torch.Tensor | None
    saturation: Monotone | None
    sat_box: tuple[torch.Tensor, torch.Tensor] | None
    nx: int
    nu: int

    @classmethod
    def from_module(cls, policy: MLPPolicy) -> PolicyModel:
        if not isinstance(policy, MLPPolicy):
            raise UnsupportedModelError(f"the verifier needs an nldpc.MLPPolicy, got {type(policy).__name__}")
        mods = list(policy.net)
        lins = [m for m in mods if isinstance(m, torch.nn.Linear)]
        acts = {_act_name(m) for m in mods if not isinstance(m, torch.nn.Linear)}
        if len(acts) > 1:
            raise UnsupportedModelError(f"policy: mixed hidden activations {sorted(acts)}")
        name = acts.pop() if acts else "relu"
        try:
            act = scalar_function(name, leaky_slope=next(
                (m.negative_slope for m in mods if isinstance(m, torch.nn.LeakyReLU)), 0.01))
        except ValueError as exc:
            raise UnsupportedModelError(f"policy hidden activation: {exc}") from None
        nu = policy.nu
        layers = []
        for i, lin in enumerate(lins):
            W = lin.weight.detach().to(F64)
            b = lin.bias.detach().to(F64) if lin.bias is not None else torch.zeros(W.shape[0], dtype=F64)
            if i == len(lins) - 1:  # only the first action matters: rows 0..nu-1 of the (N, nu) output
                W, b = W[:nu], b[:nu]
            layers.append((W, b))
        scale = policy.input_scale.detach().to(F64)
        first_rad = None
        if not torch.all(scale == 1.0):
            W0 = layers[0][0] / scale[None, :]
            layers[0] = (W0, layers[0][1])
            first_rad = up(2 * ROUND * W0.abs())
        sat, box = None, None
        if policy.saturation != "none":
            lo, hi = policy.u_lower.detach().to(F64), policy.u_upper.detach().to(F64)
            sat = Clamp(lo, hi) if policy.saturation == "clamp" else TanhSaturation(lo, hi)
            box = (lo, hi)
        K = policy.base_gains[0].detach().to(F64) if policy.base_gains is not None else None
        model = cls(tuple(layers), first_rad, act, None, K, sat, box, policy.nx, nu)
        if policy.zero_at_origin:
            lo, hi = model.net_bounds(_point(torch.zeros(1, policy.nx))).concretize()
            model = cls(tuple(layers), first_rad, act, (lo[:, 0], hi[:, 0]), K, sat, box, policy.nx, nu)
        return model

    def net_bounds(self, xb: LinBounds) -> LinBounds:
        """``net(x / s)`` restricted to the first action, without offset, base law or saturation."""
        z = xb
        for i, (W, b) in enumerate(self.layers):
            z = z.affine(W, b, b, W_rad=self.first_rad if i == 0 else None)
            if i < len(self.layers) - 1:
                z = _activate(z, self.act)
        return z

    def raw_bounds(self, xb: LinBounds) -> LinBounds:
        """Unsaturated first action, ``(nu, M)``."""
        v = self.net_bounds(xb)
        if self.offset is not None:
            v = v.shift(-self.offset[1], -self.offset[0])
        if self.K is not None:
            v = v.add(xb.affine(self.K))
        return v

    def bounds(self, xb: LinBounds) -> tuple[LinBounds, LinBounds]:
        """``(raw, u)``: unsaturated and applied first action, each ``(nu, M)``."""
        raw = self.raw_bounds(xb)
        return raw, (raw if self.saturation is None else _activate(raw, self.saturation))


@dataclass(frozen=True, eq=False)
class ICNNModel:
    """``V(y) = s(g(y) - g(0) [- grad g(0)' y]) + eps ||y||^2`` of an :class:`~nldpc.ICNNLyapunov`."""

    W: tuple[tuple[torch.Tensor, torch.Tensor], ...]
    U: tuple[tuple[torch.Tensor, torch.Tensor], ...]
    act: Monotone
    act_out: Monotone
    eps: float
    g0: tuple[torch.Tensor, torch.Tensor]
    grad0: tuple[torch.Tensor, torch.Tensor] | None
    nx: int
    convex = True

    @classmethod
    def from_module(cls, V: ICNNLyapunov) -> ICNNModel:
        name = V.activation_name
        if name not in ("relu", "smooth_relu", "leaky_relu"):
            raise UnsupportedModelError(
                f"ICNN activation {name!r} is not supported by the verifier (supported: relu, smooth_relu, "
                "leaky_relu; torch's softplus has a threshold that breaks exact convexity)")
        act = SmoothReLU(V.act.d) if name == "smooth_relu" else scalar_function(name)
        out = getattr(V, "act_out", V.act)
        out_name = _act_name(out)
        if out_name not in ("relu", "smooth_relu"):
            raise UnsupportedModelError(f"ICNN output activation {out_name!r} is not supported (relu, smooth_relu)")
        act_out = SmoothReLU(out.d) if out_name == "smooth_relu" else ReLU()
        Ws = tuple((lin.weight.detach().to(F64), lin.bias.detach().to(F64)) for lin in V.W)
        Us = []
        for raw in V.U_raw:
            U = F.softplus(raw.detach().to(F64))
            Us.append((U, up(8 * ROUND * U)))
        model = cls(Ws, tuple(Us), act, act_out, float(V.eps), (torch.zeros(1), torch.zeros(1)), None, V.nx)
        lo, hi = model.g_bounds(_point(torch.zeros(1, V.nx))).concretize()
        g0 = (lo[0], hi[0])
        grad0 = model._grad_at_zero() if V.offset == "tangent" else None
        return cls(Ws, tuple(Us), act, act_out, float(V.eps), g0, grad0, V.nx)

    def g_bounds(self, yb: LinBounds) -> LinBounds:
        """The convex network ``g(y)``, ``(1, M)``."""
        W0, b0 = self.W[0]
        z = _activate(yb.affine(W0, b0, b0), self.act)
        last = len(self.W) - 1
        for i in range(1, len(self.W)):
            Wi, bi = self.W[i]
            Ui, Ur = self.U[i - 1]
            pre = yb.affine(Wi, bi, bi).add(z.affine(Ui, W_rad=Ur, nonneg=True))
            z = pre if i == last else _activate(pre, self.act)
        return z

    def _grad_at_zero(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Interval of ``grad g(0)``, shape ``(nx,)`` each (the activation pattern at 0, enclosed)."""
        zero = _point(torch.zeros(1, self.nx))
        pres = []
        z = None
        for i, (Wi, bi) in enumerate(self.W):
            pre = zero.affine(Wi, bi, bi)
            if i > 0:
                pre = pre.add(z.affine(self.U[i - 1][0], W_rad=self.U[i - 1][1], nonneg=True))
            lo, hi = pre.concretize()
            pres.append((lo[:, 0], hi[:, 0]))
            if i < len(self.W) - 1:
                z = _activate(pre, self.act)
        # Reverse mode: delta = dg/dpre_i, grad = sum_i W_i' delta_i.
        dc, dr = torch.ones(1, dtype=F64), torch.zeros(1, dtype=F64)
        gc, gr = torch.zeros(self.nx, dtype=F64), torch.zeros(self.nx, dtype=F64)
        for i in range(len(self.W) - 1, -1, -1):
            if i < len(self.W) - 1:
                sl, sh = self._slope_interval(*pres[i])
                lo, hi = interval_mul(sl, sh, down(dc - dr), up(dc + dr))
                dc, dr = to_centre_radius(lo, hi)
            Wt = self.W[i][0].T
            c, r = imatmul(Wt, torch.zeros_like(Wt), dc, dr)
            gc, gr = gc + c, up(gr + r + gamma(2) * (gc.abs() + c.abs()))
            if i > 0:
                Ut, Urt = self.U[i - 1][0].T, self.U[i - 1][1].T
                dc, dr = imatmul(Ut, Urt, dc, dr)
        return gc, gr

    def _slope_interval(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Interval of the activation's derivative over ``[lo, hi]`` (it is non-decreasing)."""
        if isinstance(self.act, SmoothReLU):
            d = self.act.d
            a, b = lo.clamp(0.0, d) / d, hi.clamp(0.0, d) / d
            return (a * (1 - 2 * ROUND)).clamp(min=0.0), up(b * (1 + 2 * ROUND)).clamp(max=1.0)
        neg = torch.full_like(lo, getattr(self.act, "a", 0.0))
        one = torch.ones_like(lo)
        return torch.where(lo > 0, one, neg), torch.where(hi < 0, neg, one)

    def learned(self, yb: LinBounds) -> LinBounds:
        """The convex part ``s_out(g(y) - g(0) [- grad g(0)' y])``, ``(1, M)``."""
        h = self.g_bounds(yb)
        if self.grad0 is None:
            h = h.shift(-self.g0[1], -self.g0[0])
        else:
            dc, dr = self.grad0
            lin = yb.affine(-dc[None, :], -self.g0[1], -self.g0[0], W_rad=dr[None, :])
            h = h.add(lin)
        return _activate(h, self.act_out)

    def quadratic(self, yb: LinBounds) -> LinBounds:
        """``eps ||y||^2``, ``(1, M)``."""
        lo, hi = yb.concretize()
        sq = yb.lines(*square_lines(lo, hi))
        return sq.affine(torch.full((1, self.nx), self.eps, dtype=F64), nonneg=True)

    def bounds(self, yb: LinBounds) -> LinBounds:
        """``V(y)``, ``(1, M)``."""
        return self.learned(yb).add(self.quadratic(yb))

    def lower(self, yb: LinBounds, vb: LinBounds) -> torch.Tensor:
        """``inf V`` over each cell, ``(M,)``: the better of the linear bound ``vb`` and
        ``eps sum_i min y_i^2`` (the learned part is ``>= 0``)."""
        lo, hi = yb.concretize()
        sqmin = torch.where((lo <= 0) & (hi >= 0), torch.zeros_like(lo), torch.minimum(lo * lo, hi * hi))
        floor = down(self.eps * sqmin.sum(0) * (1 - gamma(self.nx + 4)))
        return torch.maximum(vb.concretize()[0][0], floor)

    def pair(self, xb: LinBounds, fb: LinBounds) -> tuple[LinBounds, LinBounds, torch.Tensor]:
        """``(V(x), V(F(x)), sup (V(F(x)) - V(x)))`` over each cell; the last of shape ``(M,)``."""
        lx, lf = self.learned(xb), self.learned(fb)
        qx, qf = self.quadratic(xb), self.quadratic(fb)
        vx, vf = lx.add(qx), lf.add(qf)
        diff = vf.sub(vx)
        eps_I = torch.eye(self.nx, dtype=F64) * self.eps
        split = up(lf.sub(lx).concretize()[1][0] + quad_diff_upper(eps_I, xb, fb))
        return vx, vf, torch.minimum(diff.concretize()[1][0], split)


@dataclass(frozen=True, eq=False)
class QuadraticModel:
    """``V(y) = y' P y`` as ``sum_k lam_k (q_k' y)^2`` plus a bounded remainder ``y' E y``."""

    Q: torch.Tensor
    lam: torch.Tensor
    err: float
    P: torch.Tensor
    nx: int
    convex = True

    @classmethod
    def from_matrix(cls, P, *, radius: float = 0.0) -> QuadraticModel:
        """From a symmetric positive-definite ``P (nx, nx)`` known within ``radius`` (entrywise)."""
        P = torch.as_tensor(P, dtype=F64)
        P = 0.5 * (P + P.T)
        lam, Q = torch.linalg.eigh(P)
        if not torch.all(lam > 0):
            raise UnsupportedModelError(f"quadratic V: P must be positive definite, eigenvalues {lam.tolist()}")
        n = P.shape[0]
        recon = (Q * lam) @ Q.T
        err = torch.linalg.norm(P - recon) + gamma(2 * n + 4) * torch.linalg.norm((Q.abs() * lam) @ Q.abs().T)
        err = float(up(err + n * radius + 4 * ROUND * torch.linalg.norm(P)))
        return cls(Q, lam, err, P, n)

    @classmethod
    def from_module(cls, V: QuadraticLyapunov) -> QuadraticModel:
        if V.P_fixed is not None:
            return cls.from_matrix(V.P_fixed.detach().to(F64))
        L = V.L.detach().to(F64)
        P = L @ L.T + V.eps * torch.eye(V.nx, dtype=F64)
        rad = float(gamma(V.nx + 2) * ((L.abs() @ L.abs().T).max() + V.eps))
        return cls.from_matrix(P, radius=rad)

    def bounds(self, yb: LinBounds) -> LinBounds:
        w = yb.affine(self.Q.T.contiguous())
        lo, hi = w.concretize()
        sq = w.lines(*square_lines(lo, hi))
        v = sq.affine(self.lam[None, :], nonneg=True)
        ylo, yhi = yb.concretize()
        r2 = torch.maximum(ylo * ylo, yhi * yhi).sum(0, keepdim=True)
        return v.widen(up(self.err * r2 * (1 + gamma(self.nx + 2))))

    def lower(self, yb: LinBounds, vb: LinBounds) -> torch.Tensor:
        """``inf V`` over each cell, ``(M,)``: the better of the linear bound ``vb`` and the
        interval bound ``sum_k lam_k min (q_k' y)^2`` minus the remainder."""
        w = yb.affine(self.Q.T.contiguous())
        lo, hi = w.concretize()
        sqmin = torch.where((lo <= 0) & (hi >= 0), torch.zeros_like(lo), torch.minimum(lo * lo, hi * hi))
        ylo, yhi = yb.concretize()
        r2 = torch.maximum(ylo * ylo, yhi * yhi).sum(0)
        floor = down((self.lam @ sqmin) * (1 - gamma(self.nx + 4)) - up(self.err * r2 * (1 + gamma(self.nx + 2))))
        return torch.maximum(vb.concretize()[0][0], floor)

    def pair(self, xb: LinBounds, fb: LinBounds) -> tuple[LinBounds, LinBounds, torch.Tensor]:
        """``(V(x), V(F(x)), sup (V(F(x)) - V(x)))`` over each cell; the last of shape ``(M,)``."""
        vx, vf = self.bounds(xb), self.bounds(fb)
        diff = vf.sub(vx)
        return vx, vf, torch.minimum(diff.concretize()[1][0], quad_diff_upper(self.P, xb, fb))


def lyapunov_model(V: torch.nn.Module) -> ICNNModel | QuadraticModel:
    """The verifier's view of a Lyapunov module (ICNN or quadratic)."""
    if isinstance(V, ICNNLyapunov):
        return ICNNModel.from_module(V)
    if isinstance(V, QuadraticLyapunov):
        return QuadraticModel.from_module(V)
    if isinstance(V, ICNNModel | QuadraticModel):
        return V
    raise UnsupportedModelError(
        f"the verifier needs an nldpc.ICNNLyapunov or nldpc.QuadraticLyapunov (convex, with a known structure), "
        f"got {type(V).__name__}")


@dataclass(frozen=True, eq=False)
class ClosedLoopModel:
    """``F(x) = A x + B u0(x)`` for all ``A, B`` within ``A_rad, B_rad`` of the stored matrices."""

    A: torch.Tensor
    B: torch.Tensor
    A_rad: torch.Tensor
    B_rad: torch.Tensor
    policy: PolicyModel

    @property
    def nx(self) -> int:
        return int(self.A.shape[0])

    def step(self, xb: LinBounds) -> tuple[LinBounds, LinBounds, LinBounds]:
        """``(raw, u, F)``: bounds of the unsaturated and applied input and of the next state."""
        raw, u = self.policy.bounds(xb)
        nxt = xb.affine(self.A, W_rad=self.A_rad).add(u.affine(self.B, W_rad=self.B_rad))
        return raw, u, nxt


def closed_loop_model(plant: Plant, policy: MLPPolicy, *, plant_rtol: float | None = None) -> ClosedLoopModel:
    """The verifier's view of ``x+ = A x + B [pi(x)]_0``.

    Parameters
    ----------
    plant : LinearPlant
    policy : MLPPolicy
    plant_rtol : float, optional, keyword-only
        Relative radius of the plant matrices. Default: the rounding of the stored dtype
        (``2^-24`` for float32), so a plant given in decimals and stored in float32 is covered.
    """
    if not isinstance(plant, LinearPlant):
        raise UnsupportedModelError(
            f"the formal verifier supports linear plants only (nldpc.LinearPlant); got {type(plant).__name__}. "
            "Nonlinear plants need sound bounds of their step function, which this version does not provide")
    A32, B32 = plant.A.detach(), plant.B.detach()
    if plant_rtol is None:
        plant_rtol = float(torch.finfo(A32.dtype).eps)  # = 2 u of that dtype, i.e. one ulp
    A, B = A32.to(F64), B32.to(F64)
    return ClosedLoopModel(A, B, up(plant_rtol * A.abs()), up(plant_rtol * B.abs()), PolicyModel.from_module(policy))
