"""Fused forward and backward of the two ReLU networks that training evaluates every epoch.

* the policy's multilayer perceptron, ``z_i = relu(W_i z_{i-1} + b_i)``, linear output;
* the input-convex network of ``V``, ``z_i = relu(U_i z_{i-1} + W_i x + b_i)``, whose every
  layer also sees the input ``x`` (the pass-through).

Both compute the same function and the same gradients as the layer-by-layer autograd graph,
with less memory traffic, which is what bounds these small, wide-batch products on a CPU:

* every layer is **one** product ``A_i @ [z_{i-1}; (x); 1]`` with ``A_i = [W_i b_i]``, or
  ``[U_i W_i b_i]`` for the ICNN: the bias (and the ICNN's ``W_i x``) ride along in the same
  product instead of a separate bias copy, product and add;
* activations are kept **feature-major**, ``(units, batch)``, so ``[z; x; 1]`` is one contiguous
  block written in place by the product and the ReLU (no concatenation, no strided copies), and
  the backward pass is two products and one in-place mask per layer.

Sums are taken in another order (float32 differences of a few ulp). Second derivatives
(``create_graph=True``) are computed by recomputing the layer graph, so they are exact too,
only not fused.
"""

from __future__ import annotations

import torch

__all__ = ["relu_network", "stack_layers", "MIN_BATCH"]

# Below this many rows the policy runs layer by layer, which is faster there: stacking the matrices
# costs more than it saves (one state per call: 70 us layer by layer, 110 us fused, PVTOL policy).
# V always runs fused (its g(0) is a batch of one inside training, whose rounding must not change).
MIN_BATCH = 32

_mask_ = torch.ops.aten.threshold_backward.grad_input


def stack_layers(
    W: list[torch.Tensor], b: list[torch.Tensor | None], U: list[torch.Tensor] | None = None
) -> list[torch.Tensor]:
    """Per-layer matrices ``A_i = [W_i b_i]`` (MLP) or ``A_0 = [W_0 b_0]``, ``A_i = [U_i W_i b_i]`` (ICNN).

    Parameters
    ----------
    W : list of Tensor, shapes (w_i, w_{i-1}) for an MLP, (w_i, nx) for an ICNN
    b : list of Tensor or None, shapes (w_i,); ``None`` for a layer without bias
    U : list of Tensor, shapes (w_i, w_{i-1}), one fewer than ``W``; only for an ICNN

    Returns
    -------
    list of Tensor, shapes (w_i, in_i + 1)
    """
    bias = [Wi.new_zeros(Wi.shape[0]) if bi is None else bi for Wi, bi in zip(W, b, strict=True)]
    A = [torch.cat([W[0], bias[0][:, None]], 1)]
    if U is None:
        return A + [torch.cat([Wi, bi[:, None]], 1) for Wi, bi in zip(W[1:], bias[1:], strict=True)]
    return A + [torch.cat([Ui, Wi, bi[:, None]], 1) for Ui, Wi, bi in zip(U, W[1:], bias[1:], strict=True)]


def _forward(x: torch.Tensor, A: tuple[torch.Tensor, ...], through: bool):
    """Output ``(n_out, B)`` and the feature-major blocks ``[z_i; (x); 1]``, shapes (w_i + tail, B)."""
    B = x.shape[0]
    xa = torch.cat([x.T, x.new_ones(1, B)], 0)  # (nx + 1, B)
    tail = xa if through else xa[-1:]
    H, prev = [], xa
    for Ai in A[:-1]:
        w = Ai.shape[0]
        h = x.new_empty(w + tail.shape[0], B)
        torch.mm(Ai, prev, out=h[:w]).relu_()
        h[w:] = tail
        H.append(h)
        prev = h
    return A[-1] @ prev, xa, H


def _reference(x: torch.Tensor, A: tuple[torch.Tensor, ...], through: bool) -> torch.Tensor:
    """The same network as plain differentiable ops (for second derivatives); shape (B, n_out)."""
    xa = torch.cat([x, torch.ones_like(x[:, :1])], 1)
    z = x
    for i, Ai in enumerate(A):
        if i == 0 or not through:
            pre = z @ Ai[:, :-1].T + Ai[:, -1]
        else:
            pre = z @ Ai[:, : -xa.shape[1]].T + xa @ Ai[:, -xa.shape[1]:].T
        z = pre if i == len(A) - 1 else torch.relu(pre)
    return z


class _ReLUNetwork(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, through: bool, *A: torch.Tensor) -> torch.Tensor:
        out, xa, H = _forward(x, A, through)
        ctx.save_for_backward(x, xa, *A, *H)
        ctx.n_layers, ctx.through = len(A), through
        return out.T

    @staticmethod
    def backward(ctx, gout: torch.Tensor):
        saved = ctx.saved_tensors
        n, through = ctx.n_layers, ctx.through
        x, xa, A, H = saved[0], saved[1], saved[2 : n + 2], saved[n + 2 :]
        need = (ctx.needs_input_grad[0], *ctx.needs_input_grad[2:])
        if torch.is_grad_enabled():
            # create_graph=True: differentiate the recomputed layer graph, so that the returned
            # gradients are themselves differentiable.
            with torch.enable_grad():
                inputs = [t for t, nd in zip((x, *A), need, strict=True) if nd]
                got = iter(torch.autograd.grad(_reference(x, A, through), inputs, gout, create_graph=True))
            grads = [next(got) if nd else None for nd in need]
            return (grads[0], None, *grads[1:])
        nx = x.shape[1]
        dpre = gout.T  # (n_out, B): gradient of the output pre-activation
        dA: list[torch.Tensor | None] = [None] * n
        dxT = None
        for i in range(n - 1, 0, -1):
            h = H[i - 1]
            w = h.shape[0] - (nx + 1 if through else 1)
            dA[i] = dpre @ h.T
            # Gradient of z (and of the pass-through x) in one product; z gets the ReLU mask in place.
            rows = w + nx if through else w
            dh = A[i][:, :rows].T @ dpre
            if through and need[0]:
                dxT = dh[w:] if dxT is None else dxT.add_(dh[w:])
            dpre = _mask_(dh[:w], h[:w], 0.0, grad_input=dh[:w])
        dA[0] = dpre @ xa.T
        dx = None
        if need[0]:
            first = A[0][:, :nx].T
            dx = (first @ dpre if dxT is None else dxT.addmm_(first, dpre)).T
        return (dx, None, *dA)


def relu_network(x: torch.Tensor, A: list[torch.Tensor], *, input_convex: bool = False) -> torch.Tensor:
    """Evaluate a ReLU network from its stacked layer matrices (see :func:`stack_layers`).

    Parameters
    ----------
    x : Tensor, shape (batch, nx)
    A : list of Tensor
        ``[A_0, ..., A_k]``; hidden layers use ReLU, the last is linear.
    input_convex : bool, keyword-only
        ``True`` for the ICNN layout (every layer after the first also reads ``x``).

    Returns
    -------
    Tensor, shape (batch, n_out)
    """
    if torch.is_grad_enabled() and (x.requires_grad or any(a.requires_grad for a in A)):
        return _ReLUNetwork.apply(x, input_convex, *A)
    return _forward(x, tuple(A), input_convex)[0].T
