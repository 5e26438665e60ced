"""The folded controller compiled ahead of time by PyTorch (``torch.export`` + AOTInductor).

TorchScript is deprecated upstream; PyTorch's deployment path is now ``torch.export`` followed
by AOTInductor, which compiles the exported graph to a shared library inside a ``.pt2``
package (loadable from Python with ``torch._inductor.aoti_load_package`` or from C++ with
``torch::inductor::AOTIModelPackageLoader``; no nldpc needed). With ``max_autotune`` the small
products of the policy become generated C++ kernels instead of library calls, which is what
makes one state per call cheap.

Compiling takes a C++ compiler and about half a minute; the package is for one state per
call, ``x (1, nx) -> u (1, nu)``, float32, one thread.
"""

from __future__ import annotations

from pathlib import Path

import torch

__all__ = ["compile_package", "load_package", "CompiledPolicy", "CompileError", "INDUCTOR_CONFIGS"]


class CompileError(RuntimeError):
    """torch could not export or compile the controller (old torch, no C++ compiler, ...)."""


# Generated GEMM kernels (CPP) with the library (ATEN) as fallback; weights folded as constants.
INDUCTOR_CONFIGS = {"freezing": True, "max_autotune": True, "max_autotune_gemm_backends": "CPP,ATEN"}


def compile_package(module: torch.nn.Module, nx: int, path: str | Path) -> Path:
    """Export ``module`` for inputs of shape ``(1, nx)`` and compile it into the package ``path``.

    Raises
    ------
    CompileError
        If torch cannot export or compile the module (for instance without a C++ compiler).
    """
    path = Path(path)
    example = torch.zeros(1, int(nx), dtype=torch.float32)
    try:
        with torch.no_grad():
            program = torch.export.export(module.eval(), (example,))
            torch._inductor.aoti_compile_and_package(program, package_path=str(path),
                                                     inductor_configs=dict(INDUCTOR_CONFIGS))
    except Exception as exc:  # torch raises many types here; the message says which step failed
        raise CompileError(
            f"AOTInductor export failed ({type(exc).__name__}: {str(exc)[:300]}); it needs torch >= 2.6 "
            "and a C++ compiler (g++ or clang++) on PATH"
        ) from exc
    return path


class CompiledPolicy:
    """A loaded ``.pt2`` controller: ``policy(x)`` with ``x`` of shape ``(1, nx)`` returns ``u``, ``(1, nu)``.

    Calls the package's runner directly (one C++ call per control step) where this torch
    exposes it, else the package's own Python wrapper.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.package = torch._inductor.aoti_load_package(str(self.path))
        self._run = getattr(getattr(self.package, "loader", None), "run", None)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if self._run is not None:
            return self._run([x])[0]
        return self.package(x)


def load_package(path: str | Path) -> CompiledPolicy:
    """Load a controller package written by :func:`nldpc.export.export_aoti`."""
    return CompiledPolicy(path)
