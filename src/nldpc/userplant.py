"""Plants built by the user's own Python code, named in a config.

Protocol: ``plant = { type = "python", factory = "SPEC", kwargs = {...} }`` where SPEC is
``"path/to/file.py:make_plant"`` (relative to the working directory) or
``"package.module:make_plant"``. ``make_plant(**kwargs)`` must return a
:class:`nldpc.Plant` (e.g. ``nldpc.FunctionPlant(f, nx=..., nu=...)`` or a subclass with a
batched, differentiable ``step(x, u)``) whose equilibrium is the origin.
"""

from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path

from .config import ConfigError
from .plants import Plant

__all__ = ["load_user_plant", "resolve_callable"]


def resolve_callable(spec: str | None, *, field: str = "plant.factory"):
    """The callable named by ``"file.py:name"`` or ``"module:name"``."""
    if not spec or ":" not in spec:
        raise ConfigError(f"{field}: expected 'path/to/file.py:function' or 'package.module:function', got {spec!r}")
    target, _, attr = spec.rpartition(":")
    if target.endswith(".py"):
        path = Path(target)
        if not path.is_file():
            raise ConfigError(f"{field}: file {str(path)!r} does not exist (relative paths start at {Path.cwd()})")
        mod_spec = importlib.util.spec_from_file_location(f"nldpc_user_{path.stem}", path)
        module = importlib.util.module_from_spec(mod_spec)
        try:
            mod_spec.loader.exec_module(module)
        except Exception as exc:  # noqa: BLE001 - user code, reported with context
            raise ConfigError(f"{field}: importing {path} failed: {type(exc).__name__}: {exc}") from exc
    else:
        try:
            module = importlib.import_module(target)
        except ImportError as exc:
            raise ConfigError(f"{field}: cannot import module {target!r}: {exc}") from None
    fn = getattr(module, attr, None)
    if fn is None or not callable(fn):
        names = [n for n in dir(module) if not n.startswith("_") and callable(getattr(module, n))]
        raise ConfigError(f"{field}: {target!r} has no callable {attr!r}; it has: {', '.join(names) or 'none'}")
    return fn


def load_user_plant(spec: str | None, kwargs: dict | None = None) -> Plant:
    """Call the user's factory and check that it returned a :class:`Plant`."""
    fn = resolve_callable(spec)
    try:
        plant = fn(**(kwargs or {}))
    except TypeError as exc:
        raise ConfigError(f"plant.kwargs: calling {spec} failed: {exc}") from None
    if not isinstance(plant, Plant):
        raise ConfigError(
            f"plant.factory: {spec} returned {type(plant).__name__}, expected an nldpc.Plant "
            "(wrap a function f(x, u) with nldpc.FunctionPlant(f, nx=..., nu=...))"
        )
    return plant
