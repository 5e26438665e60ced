"""The networks: the explicit policy, the Lyapunov candidates, their activations and fused ReLU kernels.

They know nothing of plants, training or run folders: ``(batch, nx)`` tensors in, tensors out.
"""

from __future__ import annotations

from .activations import ACTIVATIONS, SmoothReLU, activation
from .fused_relu import relu_network, stack_layers
from .lyapunov import ICNNLyapunov, QuadraticLyapunov
from .policy import SATURATIONS, MLPPolicy

__all__ = ["MLPPolicy", "SATURATIONS", "ICNNLyapunov", "QuadraticLyapunov", "SmoothReLU", "activation",
           "ACTIVATIONS", "relu_network", "stack_layers"]
