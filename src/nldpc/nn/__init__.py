"""The networks: the explicit policy, the Lyapunov candidates, their activations and fused ReLU kernels.

They know nothing of plants, training or run folders: ``(batch, nx)`` tensors in, tensors out.
Each network has one exact description (:mod:`.describe`, :func:`describe_policy`,
:func:`describe_lyapunov`) that the verifier, the exporters and the fused kernels read.
"""

from __future__ import annotations

from .activations import ACTIVATIONS, SmoothReLU, activation
from .describe import ACTIVATION_NAMES, Activation, Dense, UndescribableModuleError
from .fused_relu import relu_network, stack_layers
from .lyapunov import ICNNDescription, ICNNLyapunov, QuadraticDescription, QuadraticLyapunov, describe_lyapunov
from .policy import SATURATIONS, MLPPolicy, PolicyDescription, describe_policy

__all__ = ["MLPPolicy", "SATURATIONS", "ICNNLyapunov", "QuadraticLyapunov", "SmoothReLU", "activation",
           "ACTIVATIONS", "relu_network", "stack_layers", "describe_policy", "describe_lyapunov", "PolicyDescription",
           "ICNNDescription", "QuadraticDescription", "Activation", "Dense", "ACTIVATION_NAMES",
           "UndescribableModuleError"]
